"""How precisely a lerobot checkpoint reaches its goals on its own, with the hazard put away.

    python scripts/policy_reach.py --policy checkpoints/sim-act --seed 3107 --episodes 24

Each episode is a benchmark scene of `--seed` with its hazard moved beyond the arm's reach (as in
the training demonstrations), driven unshielded and off the clock by the checkpoint through the
benchmark's own driver (`evaluate --policy`'s). Prints, per episode, whether the end effector came
within the success radius, how close it came, and the joint errors at the end; then the count.
Needs lerobot 0.6 (Python 3.12).
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="a lerobot checkpoint directory")
    p.add_argument("--policy-python", help="the interpreter with lerobot 0.6 that serves it (default: this)")
    p.add_argument("--seed", type=int, default=3107, help="scene seed")
    p.add_argument("--episodes", type=int, default=24, help="episode keys 0 .. N-1")
    args = p.parse_args(argv)

    from train_sim_policy import hazard_away  # where the demonstrations put the hazard

    from edge_runtime.bench.scenes import end_effector_position, make_episode
    from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
    from edge_runtime.loop.episode import EpisodeConfig
    from profiling.learned_policy import PolicyChoice, learned_driver

    choice = PolicyChoice.parse(f"lerobot:{args.policy}", args.policy_python)
    drv = learned_driver(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), choice)
    reached = 0
    for key in range(args.episodes):
        ep = hazard_away(make_episode(args.seed, key))
        out = drv.run(ep, "stationary", EpisodeConfig("unshielded", None), keep_log=True)
        q = np.array(out.log["q"])
        goal = end_effector_position(ep.q_goal)
        dist = [float(np.linalg.norm(end_effector_position(x) - goal)) for x in q]
        err = np.degrees(np.abs(q[-1] - ep.q_goal)).round(1)
        reached += int(out.success)
        print(f"key {key}: reached {out.success}, closest {100 * min(dist):.1f} cm, joint errors (deg) {err}")
    print(f"policy_reach: {reached} of {args.episodes} episodes reached the goal (seed {args.seed})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
