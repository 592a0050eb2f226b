"""Save a small random-weight lerobot ACT policy for the SO-101 to a local directory.

    python scripts/lerobot_tiny_policy.py --out /tmp/tiny-act

lerobot's `PolicyServer` then serves it from that path (no Hugging Face Hub access needed): the
policy, its config and its pre/post-processors, all saved with lerobot's own `save_pretrained`.
Its features are an SO-101 follower's: six joint positions in degrees and one camera, `front`.
The weights are random, so its actions mean nothing; the normalization statistics keep them
within a few degrees of the arm's middle pose. Runs where lerobot 0.6 is installed (Python 3.12).
"""

from __future__ import annotations

import argparse
from pathlib import Path

JOINTS = 6  # shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="directory to save the policy to")
    p.add_argument("--chunk", type=int, default=50, help="actions per chunk (ACT's chunk_size)")
    p.add_argument("--image", type=int, nargs=2, default=(96, 128), metavar=("H", "W"), help="policy input")
    p.add_argument("--seed", type=int, default=0, help="weight seed")
    p.add_argument(
        "--arch",
        choices=("tiny", "act"),
        default="tiny",
        help="tiny: a 64-wide transformer, for tests; act: lerobot's ACT defaults (512 wide, 8 heads, "
        "4 encoder layers, 1 decoder layer, VAE), what an SO-101 user trains, for timing",
    )
    args = p.parse_args(argv)

    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    torch.manual_seed(args.seed)
    h, w = args.image
    config = ACTConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(JOINTS,)),
            "observation.images.front": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(JOINTS,))},
        chunk_size=args.chunk,
        n_action_steps=args.chunk,
        **(
            {"dim_model": 64, "n_heads": 2, "dim_feedforward": 128, "n_encoder_layers": 1, "use_vae": False}
            if args.arch == "tiny"
            else {}
        ),
        n_decoder_layers=1,
        pretrained_backbone_weights=None,  # no download: a random ResNet-18
        device="cpu",
    )
    policy = ACTPolicy(config)
    deg = {"mean": torch.zeros(JOINTS), "std": torch.full((JOINTS,), 2.0)}
    stats = {
        "observation.state": {"mean": torch.zeros(JOINTS), "std": torch.full((JOINTS,), 30.0)},
        "action": deg,
        "observation.images.front": {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)},
    }
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    args.out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(args.out)
    pre.save_pretrained(args.out)
    post.save_pretrained(args.out)
    print(f"lerobot_tiny_policy: saved act to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
