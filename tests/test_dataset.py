"""`run --dataset`: shielded episodes written with lerobot's own dataset writer, read back with its
own loader, frame for frame what the run's episode logs say the arm and the shield did."""

import json

import numpy as np
import pytest

pytest.importorskip(
    "lerobot.datasets.lerobot_dataset",
    reason="needs lerobot 0.6's dataset writer (Python 3.12: pip install -e '.[dataset]')",
    exc_type=ImportError,
)

from edge_runtime.app.cli import main
from edge_runtime.app.dataset_recording import DatasetRecorder

pytestmark = pytest.mark.slow


def test_a_run_writes_a_dataset_lerobot_loads_back(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, logs = tmp_path / "shielded", tmp_path / "logs"
    args = ["run", "--episodes", "2", "--no-realtime", "--no-server", "--seed", "3"]
    code = main([*args, "--dataset", str(root), "--log-dir", str(logs)])
    out = capsys.readouterr().out
    assert code == 0, out
    episodes = [json.loads(p.read_text()) for p in sorted(logs.glob("*/episode_*.json"))]
    frames = sum(e["steps"] for e in episodes)
    assert f"dataset: {root}: 2 episodes, {frames} frames" in out and "not saved" not in out

    ds = LeRobotDataset("local/edge-runtime", root=root)
    assert ds.num_episodes == 2 and ds.fps == 20 and ds.num_frames == frames
    assert ds.features["observation.state"]["names"][0] == "shoulder_pan.pos"
    assert ds.features["shield.h"]["shape"] == (6,)  # one row per guard, one hazard
    first = episodes[0]
    n = first["steps"]
    rows = [ds[i] for i in range(n)]
    assert rows[0]["observation.images.camera"].shape == (3, 480, 640)  # lerobot hands images CHW
    assert rows[0]["task"] == "reach the goal"
    # The episode's frames are the log's steps: what was sent, what the policy asked, where the arm was.
    # in degrees, as lerobot's SO-101 follower records them (the logs are in radians)
    sent = np.stack([r["action"].numpy() for r in rows])
    np.testing.assert_allclose(sent, np.degrees(first["targets"]), atol=1e-3)
    np.testing.assert_allclose(
        np.stack([r["observation.state"].numpy() for r in rows]), np.degrees(first["q"]), atol=2e-3
    )
    asked = np.stack([r["action.policy"].numpy() for r in rows])
    logged = np.array([np.full(5, np.nan) if v is None else v for v in first["nominal"]], dtype=float)
    np.testing.assert_allclose(asked, np.degrees(logged), atol=2e-3)
    recovering = [bool(r["shield.recovering"].item()) for r in rows]
    assert recovering == [p != "policy" for p in first["phase"]]
    assert [bool(r["shield.held"].item()) for r in rows] == first["held"]
    h_min = np.array([np.nan if v is None else v for v in first["h_min"]], dtype=float)
    got = np.array([float(r["shield.h"].min()) for r in rows])
    np.testing.assert_allclose(got, h_min, atol=1e-4)
    assert ds[n]["episode_index"].item() == 1 and ds[n]["frame_index"].item() == 0


def test_a_step_the_writer_could_not_take_discards_its_episode_not_the_dataset(tmp_path):
    """A dataset with a gap is wrong at its fps: the episode the writer fell behind in is not
    saved, and the run says so; the episodes around it are."""
    import threading

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rec = DatasetRecorder(tmp_path / "ds", 20, ("a", "b"), "hold still", queue_size=8)
    stuck, episode = threading.Event(), [0]
    write = rec._write_step

    def slow_writer(*args):  # a disk that stalls during the second episode
        if episode[0] == 1:
            stuck.wait(30)
        write(*args)

    rec._write_step = slow_writer
    for episode[0], steps in enumerate((3, 40, 4)):
        rec.start_episode(episode[0], {}, ("gripper",))
        for k in range(steps):
            rec.step(
                k, np.zeros(2), np.full(2, k, float), np.ones(1), state=np.zeros(2), corrected=k % 2 == 0
            )
        rec.end_episode({})
        if episode[0] == 1:
            stuck.set()
        rec.flush()  # each episode taken whole before the next (the first also opens the dataset)
    stats = rec.close()
    assert stats.episodes == 2 and stats.episodes_discarded == 1 and stats.dropped_steps == 32, stats
    ds = LeRobotDataset("local/edge-runtime", root=tmp_path / "ds")
    assert ds.num_episodes == 2 and ds.num_frames == 7
    assert [bool(ds[i]["shield.intervened"].item()) for i in range(3)] == [True, False, True]
    assert ds[3]["action"].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(ds[6]["action"].numpy(), np.degrees([3.0, 3.0]), rtol=1e-6)
    with pytest.raises(FileExistsError, match="exists already"):
        DatasetRecorder(tmp_path / "ds", 20, ("a", "b"), "again")


@pytest.mark.parametrize("goal", ["joints", "error"])
def test_a_goal_conditioned_dataset_carries_each_episodes_goal_as_its_environment_state(tmp_path, goal):
    """What `scripts/train_sim_policy.py` trains on: the joints, and as the environment state the
    episode's goal joints (or the goal minus the joints, step by step), all in degrees; an episode
    without its goal is refused at its start."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rec = DatasetRecorder(tmp_path / "ds", 20, ("a.pos", "b.pos"), "reach the goal", goal=goal)
    with pytest.raises(ValueError, match="q_goal"):
        rec.start_episode(0, {}, ("gripper",))
    goals = ([0.5, -0.25], [1.0, 0.0])
    for index, q_goal in enumerate(goals):
        rec.start_episode(index, {"q_goal": q_goal}, ("gripper",))
        for k in range(3):
            rec.step(k, None, np.full(2, 0.1 * k), np.ones(1), state=np.full(2, 0.1 * k))
        rec.end_episode({})
    stats = rec.close()
    assert stats.episodes == 2 and not stats.errors, stats
    ds = LeRobotDataset("local/edge-runtime", root=tmp_path / "ds")
    prefix = "goal_" if goal == "joints" else "goal_error_"
    assert ds.features["observation.environment_state"]["names"] == [f"{prefix}a.pos", f"{prefix}b.pos"]
    np.testing.assert_allclose(ds[2]["observation.state"].numpy(), np.degrees([0.2, 0.2]), rtol=1e-5)
    for frame, q_goal, q in ((2, goals[0], 0.2), (4, goals[1], 0.1)):
        want = np.degrees(q_goal) - (0.0 if goal == "joints" else np.degrees([q, q]))
        got = ds[frame]["observation.environment_state"].numpy()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


def test_a_dataset_refuses_an_unknown_goal_input(tmp_path):
    with pytest.raises(ValueError, match="goal 'relative' is not one of"):
        DatasetRecorder(tmp_path / "ds", 20, ("a.pos",), "reach the goal", goal="relative")
