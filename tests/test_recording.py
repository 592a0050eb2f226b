"""The rerun recorder: what it writes reads back, and what it cannot keep is counted."""

import numpy as np
import pytest

from edge_runtime.shield.ellipsoid import Ellipsoid

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from edge_runtime.app.recording import EpisodeRecorder  # noqa: E402


def _rows(path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _step(rec, k, color=None):
    hazard = Ellipsoid(np.array([0.2, 0.0, 0.05]), np.eye(3), np.array([0.03, 0.02, 0.04]))
    guards = (np.zeros((2, 3)) + k * 1e-3, np.stack([np.eye(3)] * 2), np.full((2, 3), 0.02))
    rec.step(
        k, np.zeros(5), np.ones(5), np.array([0.01, 0.02]), hazard, guards, np.array([0.2, 0, 0.05]), color
    )


def test_two_episodes_read_back_under_their_prefixes(tmp_path):
    path = tmp_path / "r.rrd"
    with EpisodeRecorder(path, frame_every=2) as rec:
        for ep in range(2):
            rec.start_episode(ep, {"condition": "moving"}, ("gripper", "wrist"))
            for k in range(6):
                _step(rec, k, np.zeros((8, 8, 3), np.uint8) if k % 2 == 0 else None)
            rec.end_episode({"collision": False, "steps": 6})
    assert rec.stats.steps == 12 and rec.stats.frames == 6 and not rec.stats.errors
    rows = _rows(path)
    for ep in range(2):
        p = f"/episode_{ep}"
        assert rows[f"{p}/h/gripper"] == rows[f"{p}/h/wrist"] == 6
        assert rows[f"{p}/command/shield/joint4"] == rows[f"{p}/command/policy/joint0"] == 6
        assert rows[f"{p}/world/hazard/estimate"] == rows[f"{p}/world/guards"] == 6
        assert rows[f"{p}/world/camera/image/rgb"] == 3
        assert f"{p}/outcome" in rows and f"{p}/description" in rows


def test_a_full_queue_drops_frames_and_counts_them(tmp_path):
    rec = EpisodeRecorder(tmp_path / "r.rrd", queue_size=1)
    rec._queue.put(("episode", "episode_0", {}, ()))  # the writer may or may not have taken it yet
    for k in range(50):
        _step(rec, k, np.zeros((4, 4, 3), np.uint8))
    stats = rec.close()
    assert stats.dropped_frames + stats.dropped_steps > 0
    assert stats.steps + stats.dropped_steps == 50 and stats.frames + stats.dropped_frames == 50


def test_a_bad_item_is_an_error_not_the_end_of_the_recording(tmp_path):
    with EpisodeRecorder(tmp_path / "r.rrd") as rec:
        rec.start_episode(0, {}, ("gripper",))
        rec.step(0, None, np.ones(5), None, None, (np.zeros((1, 3)), np.zeros((1, 2)), np.ones((1, 3))))
        _step(rec, 1)
    assert rec.stats.steps == 1 and len(rec.stats.errors) == 1
    assert _rows(tmp_path / "r.rrd")["/episode_0/h/gripper"] == 1
