"""Train a small goal-conditioned ACT in simulation and save it as a lerobot checkpoint.

    python scripts/train_sim_policy.py --out checkpoints/sim-act
    edge-runtime evaluate --policy lerobot:checkpoints/sim-act --configs unshielded,deployed

1. Demonstrations. The scripted waypoint policy drives the simulated SO-101 from each scene's
   start to its goal, on the benchmark generator's scenes of a training seed (never one the
   benchmark reports), with the hazard put away at the table's far corner. Half the episodes
   start from the scene's start pose and half from a point part way along the way to the goal;
   every start is jittered, so the data covers states off the straight path, where the shield
   leaves the arm after it turned a command aside. Each goes on for `--linger` steps at its goal
   after reaching it: a policy that never saw the arm stop at its goal drives on past it. Each
   control step is one frame, written with lerobot's own `LeRobotDataset` by the runtime's
   `DatasetRecorder` (`run --dataset`'s writer): the state is the five joints, the environment
   state the goal minus the joints (`--goal error`, the default: near the goal the policy sees
   how far it still is, rather than two absolute vectors to compare) or the goal's joints
   (`--goal joints`), all in degrees; the action, the target sent. No image: the policy never
   sees the hazard (the shield does).
2. Training. lerobot's own training script (`lerobot.scripts.lerobot_train`) on that dataset: an
   ACT (transformer encoder-decoder with its VAE) 20 actions a chunk, small enough for a CPU.
3. Saved. The last checkpoint's `pretrained_model` (config, weights, the pre/post-processors
   with the dataset's normalization) is copied to `--out`, which lerobot's PolicyServer loads,
   with one step put first in its preprocessor (`edge_runtime.policy.lerobot_goal`): the server
   passes a policy only its state and images, so the client sends the goal after the joints in
   the state, and the step makes the environment state from it again.

Needs lerobot 0.6 with its dataset, training and async-inference parts (Python 3.12:
`pip install -e '.[train]'`).
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from edge_runtime.policy.lerobot_async import GOAL_INPUTS

TRAIN_SEED = 9001  # the scenes the demonstrations are drawn from; the benchmark reports others
AWAY = (-0.45, 0.5)  # x, y on the table where the hazard is put: beyond the arm's reach
REPO_ID = "local/sim-demos"


def hazard_away(ep):
    """The episode with its hazard put away at `AWAY` and no still hazards: the policy's own reach."""
    return replace(ep, scene=replace(ep.scene, spec=replace(ep.scene.spec, hazard_position=AWAY, still=())))


def demo_episodes(seed: int, count: int, jitter: float):
    """`count` episodes of the generator's scenes with the hazard put away, their starts spread
    over the way to the goal (deterministic in seed)."""
    from edge_runtime.bench.scenes import make_episode, probe_shield

    kin = probe_shield().kin
    rng = np.random.default_rng([seed, count])
    for key in range(count):
        ep = hazard_away(make_episode(seed, key))
        along = 0.0 if key % 2 == 0 else rng.uniform(0.1, 0.7)
        q0 = ep.q_start + along * (ep.q_goal - ep.q_start) + rng.normal(scale=jitter, size=5)
        q0[4] = ep.q_start[4]
        q0 = np.clip(q0, kin.lower + 0.05, kin.upper - 0.05)
        yield replace(ep, q_start=q0)


def record(
    dataset: Path, episodes: int, seed: int, jitter: float, linger: int, goal: str = "error"
) -> tuple[int, int]:
    """Run the scripted demonstrations and write them; (episodes saved, frames)."""
    from edge_runtime.app.dataset_recording import DatasetRecorder
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
    from edge_runtime.loop.episode import EpisodeConfig, SimEpisodeDriver
    from hardware.descriptions import SO101_ARM_JOINTS

    dmap = load_device_map(DEVICE_MAPS_DIR / "sim.yaml")
    drv = SimEpisodeDriver(dmap, realtime=False)
    joints = tuple(f"{j}.pos" for j in SO101_ARM_JOINTS)
    cfg = EpisodeConfig("unshielded", None)
    reached = 0
    with DatasetRecorder(
        dataset,
        round(1.0 / dmap.period),
        joints,
        "reach the goal",
        repo_id=REPO_ID,
        with_images=False,
        goal=goal,
    ) as rec:
        for i, ep in enumerate(demo_episodes(seed, episodes, jitter)):
            outcome = drv.run(ep, "stationary", cfg, recorder=rec, index=i, linger_steps=linger)
            reached += int(outcome.success)
            rec.flush()
        stats = rec.close()
    if stats.errors or stats.episodes != episodes:
        raise RuntimeError(f"recording lost episodes: {stats}")
    print(
        f"train_sim_policy: {stats.episodes} demonstrations ({reached} reach the goal), {stats.steps} frames"
    )
    return stats.episodes, stats.steps


def train_command(dataset: Path, work: Path, args) -> list[str]:
    """lerobot's training script and its options for a small ACT on the CPU."""
    return [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_train",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset}",
        "--policy.type=act",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--policy.chunk_size={args.chunk}",
        f"--policy.n_action_steps={args.chunk}",
        f"--policy.dim_model={args.width}",
        f"--policy.n_heads={max(1, args.width // 32)}",
        f"--policy.dim_feedforward={4 * args.width}",
        f"--policy.n_encoder_layers={args.layers}",
        "--policy.n_decoder_layers=1",
        f"--policy.n_vae_encoder_layers={args.layers}",
        f"--policy.optimizer_lr={args.lr}",
        f"--policy.dropout={args.dropout}",
        f"--output_dir={work}",
        f"--steps={args.steps}",
        f"--batch_size={args.batch}",
        f"--save_freq={args.steps}",
        f"--log_freq={max(1, args.steps // 10)}",
        f"--num_workers={args.loaders}",
        f"--seed={args.seed}",
        "--wandb.enable=false",
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="directory to save the checkpoint to (new)")
    p.add_argument("--episodes", type=int, default=400, help="scripted demonstrations to record")
    p.add_argument("--scene-seed", type=int, default=TRAIN_SEED, help="the demonstrations' scene seed")
    p.add_argument("--jitter", type=float, default=0.12, help="start-pose jitter (rad, per joint)")
    p.add_argument(
        "--linger", type=int, default=10, help="steps a demonstration goes on at its goal after reaching it"
    )
    p.add_argument(
        "--goal",
        choices=GOAL_INPUTS,
        default="error",
        help="the policy's environment state: the goal's joints, or the goal minus the arm's joints",
    )
    p.add_argument("--steps", type=int, default=9000, help="training steps")
    p.add_argument("--batch", type=int, default=32, help="batch size")
    p.add_argument("--loaders", type=int, default=2, help="data-loading worker processes (0: in the trainer)")
    p.add_argument("--chunk", type=int, default=20, help="actions per chunk")
    p.add_argument("--width", type=int, default=128, help="the transformer's width (dim_model)")
    p.add_argument("--layers", type=int, default=2, help="encoder layers (and the VAE encoder's)")
    p.add_argument("--lr", type=float, default=3e-4, help="learning rate")
    p.add_argument("--dropout", type=float, default=0.0, help="the transformer's dropout")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--work", type=Path, help="where the dataset and the training run go (default: OUT.work)")
    args = p.parse_args(argv)
    if args.out.exists():
        p.error(f"--out {args.out} exists already")
    work = args.work or args.out.with_name(args.out.name + ".work")
    if work.exists():
        p.error(f"{work} exists already (remove it, or pass --work)")
    missing = [m for m in ("lerobot", "accelerate") if importlib.util.find_spec(m) is None]
    if missing:
        print(
            f"train_sim_policy: needs {', '.join(missing)}: on Python 3.12, pip install -e '.[train]'",
            file=sys.stderr,
        )
        return 2
    t0 = time.monotonic()
    record(work / "dataset", args.episodes, args.scene_seed, args.jitter, args.linger, args.goal)
    t1 = time.monotonic()
    run = subprocess.run(train_command(work / "dataset", work / "train", args), check=False)
    if run.returncode != 0:
        print(f"train_sim_policy: lerobot's training exited with code {run.returncode}", file=sys.stderr)
        return run.returncode
    model = work / "train" / "checkpoints" / "last" / "pretrained_model"
    shutil.copytree(model, args.out)
    from edge_runtime.policy.lerobot_goal import insert_goal_step

    insert_goal_step(args.out, goal=args.goal)  # the goal travels in the state through the server
    size = sum(f.stat().st_size for f in args.out.rglob("*") if f.is_file())
    print(
        f"train_sim_policy: saved {args.out} ({size / 1e6:.1f} MB); recording {t1 - t0:.0f} s, "
        f"training {time.monotonic() - t1:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
