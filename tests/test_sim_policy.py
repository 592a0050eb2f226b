"""A policy learned in simulation: scripted demonstrations recorded with the runtime's lerobot
dataset writer, an ACT trained on them with lerobot's own training script
(`scripts/train_sim_policy.py`, here a tiny one for a few steps), and the benchmark run with it
(`evaluate --policy lerobot:DIR`) through lerobot's PolicyServer. Needs lerobot 0.6 with its
training extra (Python 3.12: CI runs this file in `.venv-lerobot`)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import require_lerobot_async

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_sim_policy", ROOT / "scripts" / "train_sim_policy.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    require_lerobot_async()
    pytest.importorskip(
        "accelerate", reason="lerobot's training needs its training extra (lerobot[training])"
    )
    out = tmp_path_factory.mktemp("sim") / "act"
    cmd = [sys.executable, str(ROOT / "scripts" / "train_sim_policy.py"), "--out", str(out)]
    cmd += [
        "--episodes",
        "4",
        "--steps",
        "20",
        "--batch",
        "8",
        "--loaders",
        "0",
        "--width",
        "32",
        "--layers",
        "1",
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900)  # killed past it
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "train_sim_policy: 4 demonstrations" in run.stdout
    return out


def test_the_demonstrations_load_in_lerobot_with_each_episodes_goal(trained):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from edge_runtime.bench.scenes import make_episode

    script = _script()
    ds = LeRobotDataset(script.REPO_ID, root=trained.with_name("act.work") / "dataset")
    assert ds.num_episodes == 4 and ds.fps == 20
    assert "observation.images.camera" not in ds.features and "shield.h" not in ds.features  # unshielded
    frame = ds[0]  # the goal's error: the goal minus the joints (the script's default input)
    error = frame["observation.environment_state"].numpy()
    goal = error + frame["observation.state"].numpy()
    np.testing.assert_allclose(goal, np.degrees(make_episode(script.TRAIN_SEED, 0).q_goal), atol=1e-3)


def test_the_checkpoint_splits_the_goal_off_the_state_it_is_sent(trained):
    import torch
    from lerobot.processor import PolicyProcessorPipeline

    from edge_runtime.policy.lerobot_async import ObservationLayout
    from edge_runtime.policy.lerobot_goal import GoalFromState

    layout, camera = ObservationLayout.of_checkpoint(trained)
    assert layout == ObservationLayout(gripper=False, goal=True, camera=False) and camera is None
    pre = PolicyProcessorPipeline.from_pretrained(trained, config_filename="policy_preprocessor.json")
    assert isinstance(pre.steps[0], GoalFromState) and pre.steps[0].goal == "error"
    state = torch.tensor([[10.0, -20.0, 30.0, 0.0, 5.0, 40.0, 10.0, -10.0, 20.0, 0.0]])
    a = pre({"observation.state": state.clone(), "task": "reach the goal"})
    moved = state.clone()
    moved[0, 5] += 30.0  # move only the goal
    b = pre({"observation.state": moved, "task": "reach the goal"})
    assert a["observation.state"].shape == (1, 5) and a["observation.environment_state"].shape == (1, 5)
    torch.testing.assert_close(a["observation.state"], b["observation.state"])
    assert not torch.allclose(a["observation.environment_state"], b["observation.environment_state"])
    both = state.clone()
    both[0, [0, 5]] += 30.0  # the joint and its goal together: the same error
    c = pre({"observation.state": both, "task": "reach the goal"})
    torch.testing.assert_close(a["observation.environment_state"], c["observation.environment_state"])
    assert not torch.allclose(a["observation.state"], c["observation.state"])


def test_the_benchmark_runs_with_the_trained_policy(trained, tmp_path):
    from profiling.evaluate import main

    out = tmp_path / "eval.json"
    args = ["--policy", f"lerobot:{trained}", "--configs", "unshielded,deployed", "--conditions"]
    code = main([*args, "stationary", "--episodes", "1", "--workers", "1", "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["policy"] == f"lerobot:{trained}"
    (scene,) = doc["scene_entries"]
    outcomes = scene["episodes"]["0"]["conditions"]["stationary"]["outcomes"]
    assert set(outcomes) == {"unshielded", "deployed"}
    assert outcomes["unshielded"]["holds"] == 0  # off the clock every step had the server's chunk


def test_run_drives_the_arm_with_the_committed_learned_policy(tmp_path, capsys, monkeypatch):
    """`edge-runtime run --device-map device_maps/sim-learned.yaml`: the checkpoint committed in
    checkpoints/sim-act, served on loopback, every action through the shield."""
    require_lerobot_async()
    from edge_runtime.app.cli import main

    monkeypatch.chdir(ROOT)  # the map names the checkpoint relative to the repository's root
    summary = tmp_path / "summary.json"
    args = ["run", "--device-map", "device_maps/sim-learned.yaml", "--episodes", "1", "--no-realtime"]
    code = main([*args, "--no-server", "--seed", "5", "--summary-json", str(summary)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "lerobot PolicyServer started here" in out
    doc = json.loads(summary.read_text())
    assert len(doc["episodes"]) == 1 and doc["counters"]["steps"] > 0, doc["counters"]
    # off the clock every step had the server's chunk: the learned policy drove, not a hold
    assert doc["counters"]["chunks_late"] == 0, doc["counters"]
