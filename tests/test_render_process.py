"""The simulated camera's render process: same pixels as in-process, newest state, safe failures."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from multiprocessing import shared_memory

import mujoco
import numpy as np
import pytest

from hardware.camera import CameraStopped
from hardware.sim.camera import SimRGBDCamera
from hardware.sim.render_process import ProcessSimCamera
from hardware.sim.scene import SceneSpec
from hardware.sim.world import SimWorld

Q0 = np.array([0.0, -0.5, 0.5, 0.3, 0.0])
DEADLINE_S = 60.0  # generous: a loaded CI machine spawns an interpreter and a GL context


def _wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def world():
    w = SimWorld(SceneSpec())
    w.reset(Q0)
    yield w
    w.close()


def test_frames_match_the_in_process_render_and_follow_the_published_state(world):
    local = SimRGBDCamera(world)
    local.connect()
    expected = local.read()
    cam = ProcessSimCamera(world)
    cam.connect()
    try:
        first = cam.read(timeout=DEADLINE_S)
        assert np.array_equal(first.color, expected.color)
        np.testing.assert_allclose(first.depth, expected.depth, atol=1e-6)
        np.testing.assert_allclose(first.extrinsics.rotation, expected.extrinsics.rotation, atol=1e-12)
        assert first.timestamp == expected.timestamp and cam.last_render_ms > 0
        # Move the arm, publish: the newest frame shows the new state, stamped with its sim time.
        for _ in range(10):
            world.step(Q0 + np.array([0.4, 0.0, 0.0, 0.0, 0.0]), None, 0.05)
        cam.publish()
        _wait_for(lambda: cam.read().timestamp == world.time, "a frame of the published state")
        moved = cam.read()
        assert not np.array_equal(moved.color, first.color)
        # After mj_step the world's body poses lag its qpos by one substep; the renderer poses the
        # bodies from the published qpos, so compare against the same.
        mujoco.mj_kinematics(world.model, world.data)
        mujoco.mj_camlight(world.model, world.data)
        assert np.array_equal(moved.color, local.read().color)
    finally:
        cam.disconnect()
        local.disconnect()


def test_a_killed_renderer_stops_the_camera_without_hanging_the_loop(world):
    cam = ProcessSimCamera(world)
    cam.connect()
    name = cam._shm.name
    try:
        cam.read(timeout=DEADLINE_S)
        cam._proc.kill()
        cam._proc.join(timeout=DEADLINE_S)
        for _ in range(3):
            world.step(Q0, None, 0.05)
            cam.publish(force=True)  # never blocks on the dead process
        with pytest.raises(CameraStopped, match="render process exited"):
            cam.read()
    finally:
        cam.disconnect()
    assert not cam.is_connected
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)  # the block was unlinked


def test_read_before_connect_says_so(world):
    with pytest.raises(CameraStopped, match="not connected"):
        ProcessSimCamera(world).read()


SCRIPT = """
import os, sys
import numpy as np
from hardware.sim.scene import SceneSpec
from hardware.sim.world import SimWorld
from hardware.sim.render_process import ProcessSimCamera

if __name__ == "__main__":
    world = SimWorld(SceneSpec())
    world.reset(np.zeros(5))
    cam = ProcessSimCamera(world)
    cam.connect()
    cam.read(timeout=60)
    print(cam._proc.pid, flush=True)
    os._exit(0)  # the loop's process dies without disconnecting
"""


def test_the_renderer_exits_when_the_loop_process_is_gone(spawn, tmp_path):
    script = tmp_path / "orphan.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    parent = spawn([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    out, _ = parent.communicate(timeout=DEADLINE_S * 2)
    pid = int(out.strip().splitlines()[-1])

    def gone() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie waiting for its (re-parented) reaper counts as gone
            return open(f"/proc/{pid}/stat").read().split()[2] == "Z"
        except OSError:
            return True

    try:
        _wait_for(gone, f"render process {pid} to exit")
    finally:
        if not gone():
            os.kill(pid, 9)


def test_one_render_server_serves_episode_after_episode():
    """The run's render process takes each episode's scene as a job: same pixels as in-process,
    the same process throughout, and one that died is started again by the next episode."""
    from hardware.sim.render_process import RenderServer

    with RenderServer(warm=SceneSpec()) as server:
        pids = []
        for spec in (SceneSpec(), SceneSpec(hazard_position=(0.25, 0.05))):
            w = SimWorld(spec)
            w.reset(Q0)
            local = SimRGBDCamera(w)
            local.connect()
            cam = ProcessSimCamera(w, server=server)
            cam.connect()
            try:
                assert np.array_equal(cam.read(timeout=DEADLINE_S).color, local.read().color)
                pids.append(cam._proc.pid)
            finally:
                cam.disconnect()
                local.disconnect()
                w.close()
            assert server.process.is_alive()  # the episode ended, the server did not
        assert pids[0] == pids[1] == server.process.pid
        server.process.kill()
        server.process.join(timeout=DEADLINE_S)
        w = SimWorld(SceneSpec())
        w.reset(Q0)
        cam = ProcessSimCamera(w, server=server)
        cam.connect()
        try:
            cam.read(timeout=DEADLINE_S)
            assert cam._proc.pid != pids[0] and cam._proc.is_alive()
        finally:
            cam.disconnect()
            w.close()
    assert server.process is None


def test_a_real_time_rig_re_detects_with_the_renderer_it_made_before_the_loop(monkeypatch):
    """In real time the oracle's re-detections render on the episode's segmentation renderer, made
    with the rig's cameras: a renderer made mid-episode holds the interpreter lock for a quarter
    of a second and stops the loop meanwhile."""
    from edge_runtime.loop.sim_rig import SimRig

    w = SimWorld(SceneSpec(hazard_position=(0.25, 0.0)))
    w.reset(Q0)
    rig = SimRig(w, 0.05, realtime=True)
    try:
        frame = rig.reset_frame(track=True)
        assert rig.segmenter is not None
        rig.perception_done(tracking=True)
        made = []
        monkeypatch.setattr(SimRGBDCamera, "connect", lambda self: made.append(self))
        with rig.redetector(0) as detector:
            boxes = detector.detect(frame.color, "object")
        assert made == [] and len(boxes) == 1  # no renderer made now; the hazard found
    finally:
        rig.close()
    assert rig.segmenter is None
