"""What the runtime's lerobot client sends a checkpoint, read from the checkpoint itself: the arm's
joints, the gripper and the goal where it was trained on them, the camera where it takes images.
Runs with the test extra only (a checkpoint's config.json is JSON; no lerobot, no torch)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from edge_runtime.device_map import DEVICE_MAPS_DIR, load_device_map
from edge_runtime.policy.lerobot_async import (
    GOAL_STEP,
    LerobotAsyncPolicy,
    ObservationLayout,
    RemotePolicyOptions,
)
from edge_runtime.policy.observation import ImageFeed, Observation
from profiling.learned_policy import PolicyChoice, with_policy


def _checkpoint(tmp_path, state=6, goal=None, cameras=(), goal_step=True, name="ckpt"):
    path = tmp_path / name
    path.mkdir()
    features = {"observation.state": {"type": "STATE", "shape": [state]}}
    if goal is not None:
        features["observation.environment_state"] = {"type": "ENV", "shape": [goal]}
    for cam in cameras:
        features[f"observation.images.{cam}"] = {"type": "VISUAL", "shape": [3, 96, 128]}
    config = {"type": "act", "input_features": features, "chunk_size": 20, "n_action_steps": 16}
    (path / "config.json").write_text(json.dumps(config))
    steps = [{"registry_name": "to_batch_processor", "config": {}}]
    if goal_step:
        steps.insert(0, {"class": GOAL_STEP, "config": {"width": 5}})
    (path / "policy_preprocessor.json").write_text(json.dumps({"name": "p", "steps": steps}))
    return path


@pytest.mark.parametrize(
    ("state", "goal", "cameras", "names", "camera_key"),
    [
        (6, None, ("front",), 6, "front"),  # an SO-101 follower's checkpoint: lerobot's usual one
        (5, None, ("wrist",), 5, "wrist"),
        (5, 5, (), 10, None),  # scripts/train_sim_policy.py's: joints, then the goal; no image
        (6, 5, ("front",), 11, "front"),
    ],
)
def test_the_layout_is_read_from_the_checkpoint(tmp_path, state, goal, cameras, names, camera_key):
    layout, key = ObservationLayout.of_checkpoint(_checkpoint(tmp_path, state, goal, cameras))
    assert key == camera_key and layout.camera == bool(cameras)
    assert layout.state_dim == names == len(layout.state_names())
    assert layout.state_names()[:5] == [
        "shoulder_pan.pos",
        "shoulder_lift.pos",
        "elbow_flex.pos",
        "wrist_flex.pos",
        "wrist_roll.pos",
    ]
    assert ("gripper.pos" in layout.state_names()) == (state == 6)
    assert layout.goal == (goal is not None)
    if goal is not None:  # the goal last: the checkpoint's first preprocessor step takes the last 5
        assert layout.state_names()[-5:] == [f"goal_{n}" for n in layout.state_names()[:5]]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"state": 7}, r"observation.state.shape is \[7\]"),
        ({"state": 5, "goal": 3}, r"environment_state.shape is \[3\]"),
        ({"state": 5, "goal": 5, "goal_step": False}, "PolicyServer does not pass"),
        ({"cameras": ("front", "wrist")}, "2 cameras"),
    ],
)
def test_a_checkpoint_the_client_cannot_feed_is_refused_naming_file_and_key(tmp_path, kwargs, match):
    path = _checkpoint(tmp_path, **kwargs)
    with pytest.raises(ValueError, match=match) as err:
        ObservationLayout.of_checkpoint(path)
    assert str(path / "config.json") in str(err.value)


def test_a_folder_without_a_config_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"config\.json.*unreadable"):
        ObservationLayout.of_checkpoint(tmp_path)


def _policy(layout, goal=None):
    client = SimpleNamespace(options=RemotePolicyOptions(pretrained="ckpt", layout=layout, camera_key="cam"))
    return LerobotAsyncPolicy(client, "reach the goal", goal=goal)  # type: ignore[arg-type]


def test_a_goal_conditioned_policy_is_sent_the_goal_in_degrees_after_the_joints():
    q, goal = np.array([0.1, -0.2, 0.3, 0.0, 0.5]), np.array([1.0, 0.5, -0.5, 0.2, 0.0])
    policy = _policy(ObservationLayout(gripper=False, goal=True, camera=False), goal)
    obs = policy.observation(Observation(q))  # no camera: none is read
    layout = policy.client.options.layout
    assert list(obs) == [*layout.state_names(), "task"]
    np.testing.assert_allclose([obs[n] for n in layout.state_names()], np.degrees(np.r_[q, goal]))


def test_a_goal_conditioned_policy_without_a_goal_is_refused():
    with pytest.raises(ValueError, match=r"goal joints.*this rig gives none"):
        _policy(ObservationLayout(gripper=False, goal=True, camera=False))


def test_a_follower_policy_is_sent_the_gripper_and_the_camera_frame():
    frame = np.zeros((4, 6, 3), np.uint8)
    feed = ImageFeed(lambda: frame, lambda: [frame])
    obs = _policy(ObservationLayout()).observation(Observation(np.zeros(5), feed))
    assert obs["gripper.pos"] == 0.0 and obs["cam"] is frame and obs["task"] == "reach the goal"
    assert not any(k.startswith("goal_") for k in obs)


def test_evaluate_policy_choice_parses_and_makes_the_map_serve_the_checkpoint(tmp_path):
    path = _checkpoint(tmp_path, 5, 5)
    choice = PolicyChoice.parse(f"lerobot:{path}", "/opt/py312/bin/python")
    assert choice.learned and choice.checkpoint == path.resolve()
    dmap = with_policy(load_device_map(DEVICE_MAPS_DIR / "sim.yaml"), choice)
    opts = dmap.policy_options
    assert (opts.kind, opts.pretrained, opts.python) == (
        "lerobot",
        str(path.resolve()),
        "/opt/py312/bin/python",
    )
    assert opts.actions_per_chunk == 16 and opts.policy_type == "act"  # the checkpoint's n_action_steps
    assert dmap.workloads["policy"].cadence.kind == "chunk"
    assert not PolicyChoice.parse("scripted").learned
    for bad, match in (
        ("lerobot:", "use scripted or lerobot:DIR"),
        ("act:x", "use scripted"),
        (f"lerobot:{tmp_path / 'none'}", "unreadable"),
    ):
        with pytest.raises(ValueError, match=match):
            PolicyChoice.parse(bad)
    with pytest.raises(ValueError, match="--policy-python is for"):
        PolicyChoice.parse("scripted", "python3")


def test_evaluate_with_a_checkpoint_its_server_cannot_serve_is_one_line_and_exit_2(tmp_path, capsys):
    from profiling.evaluate import main

    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'No module named lerobot' >&2\nexit 3\n")
    fake.chmod(0o755)
    path = _checkpoint(tmp_path, 5, 5)
    code = main(["--policy", f"lerobot:{path}", "--policy-python", str(fake), "--episodes", "1"])
    err = capsys.readouterr().err
    # the first worker's failure ends the run: after the progress bar, one line and no traceback
    last = err.strip().splitlines()[-1]
    assert code == 2 and "Traceback" not in err, err
    assert last.startswith(f"edge-runtime evaluate: --policy lerobot:{path.resolve()}: policy server")
    assert "exited with code 3 at start: No module named lerobot" in last
