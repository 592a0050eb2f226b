"""A real-rig episode with every part at its true boundary and nothing attached.

The arm is lerobot's Feetech bus on the STS3215 emulator; the D455 is a librealsense software
device streaming a table with a box on it; pi0.5 is a tiny random-weight export on OpenVINO.
Only the detector is a stand-in (a fixed box), because random-weight Grounding DINO boxes
nothing in particular; its own tests are in test_grounding_dino.py.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", exc_type=ImportError)  # libusb missing: skip
pytest.importorskip("lerobot.motors.feetech", reason="lerobot's Feetech bus")
pytest.importorskip("torch")

from test_d455 import SoftwareD455, _intr  # noqa: E402
from test_pi05 import train_tokenizer  # noqa: E402
from test_so101 import deg_to_raw, raw_to_deg, write_calibration  # noqa: E402

from edge_runtime.app.real_rig import (  # noqa: E402
    RigParts,
    arm_config,
    camera_config,
    run_real_episode,
)
from edge_runtime.app.session import Session  # noqa: E402
from edge_runtime.device_map import load_device_map  # noqa: E402
from edge_runtime.perception.detector import Detection  # noqa: E402
from edge_runtime.policy.pi05.config import ServingShape  # noqa: E402
from edge_runtime.policy.pi05.export import export, random_model  # noqa: E402
from hardware.calibration.extrinsics import load_extrinsics, save_extrinsics  # noqa: E402
from hardware.camera import Extrinsics  # noqa: E402
from hardware.realsense.d455 import D455Camera, intrinsics_from_rs  # noqa: E402
from hardware.so101.arm import SO101Arm  # noqa: E402
from hardware.so101.emulator import FeetechEmulator  # noqa: E402

SIZE, FX = (320, 240), 300.0  # the software camera: 1.3 mm per pixel at the box's top
pytestmark = pytest.mark.slow  # minutes of export, install or real-time runs

BOX = (130, 90, 190, 150)  # pixels of the box's top in the camera image
BOX2 = (30, 20, 70, 60)  # a second, lower box (6 cm) near the image's corner


class FixedBox:
    name = "fixed box (test stand-in)"

    def __init__(self, boxes=(BOX,)) -> None:
        self.boxes = boxes

    def detect(self, image, phrase):
        return [Detection(b, 0.9 - 0.1 * i, phrase) for i, b in enumerate(self.boxes)]


def _scene(second: bool = False):
    """Camera 0.5 m above the table, looking straight down; a 10 cm box under the image center
    (and a 6 cm one near the corner)."""
    W, H = SIZE
    depth = np.full((H, W), 500, np.uint16)
    depth[BOX[1] : BOX[3], BOX[0] : BOX[2]] = 400
    if second:
        depth[BOX2[1] : BOX2[3], BOX2[0] : BOX2[2]] = 440
    color = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)  # texture for the flow
    return depth, color


def test_a_real_rig_episode_runs_perception_pi05_and_the_shield_on_the_emulated_arm(tmp_path):
    start = {1: deg_to_raw(0), 2: deg_to_raw(-30), 3: deg_to_raw(40), 4: deg_to_raw(10), 5: 2000, 6: 2000}
    with FeetechEmulator(start=start) as emu:
        bench = _RigOnTheBench(tmp_path, emu)
        run = Session(load_device_map(bench.path), realtime=True, seed=0, run_log=None)
        rig = bench.open_rig(run)
        arm = rig.arm
        since = len(emu.goals)
        try:
            summary = run_real_episode(run, rig, 0, steps=30)
            hazard = run.loop.hazard
        finally:
            bench.close()
            rig.close()
            run.close()
        wire = [g for g in emu.goals[since:] if g.servo_id == 1]
    assert summary == {"episode": 0, "steps": 30, "hazard": "box"}
    # The fit put the box where the camera sees it: under the camera, on its top face 10 cm up,
    # as wide as the 8 cm face (the MVEE of a square reaches its corners: 5.7 cm).
    assert np.allclose(hazard.center, [0.3, 0.0, 0.1], atol=0.01)
    assert np.sort(hazard.semi_axes)[-1] == pytest.approx(0.0566, abs=0.005)
    lat = run.tel.snapshot()["latency"]
    assert {"policy", "policy_encode", "policy_cache", "policy_loop", "barrier", "hazard"} <= set(lat)
    goals = np.array([raw_to_deg(g.raw) for g in wire])
    assert len(goals) >= 30 and np.max(np.abs(np.diff(goals))) <= arm.config.max_step_deg + 0.1
    assert emu.torque(1) == 0  # the rig closed: torque off


def test_a_real_rig_episode_fits_tracks_and_shields_against_two_boxes(tmp_path):
    start = {1: deg_to_raw(0), 2: deg_to_raw(-30), 3: deg_to_raw(40), 4: deg_to_raw(10), 5: 2000, 6: 2000}
    with FeetechEmulator(start=start) as emu:
        bench = _RigOnTheBench(tmp_path, emu, boxes=(BOX, BOX2), max_hazards=2)
        run = Session(load_device_map(bench.path), realtime=True, seed=0, run_log=None)
        rig = bench.open_rig(run)
        try:
            summary = run_real_episode(run, rig, 0, steps=20)
            estimates = run.loop.estimates
            shield = run.loop.shield
        finally:
            bench.close()
            rig.close()
            run.close()
    assert summary["steps"] == 20 and len(estimates) == 2 and shield.n_hazards == 2
    tall, low = (e.ellipsoid.center for e in estimates)
    assert np.allclose(tall, [0.3, 0.0, 0.1], atol=0.01)
    assert abs(low[2] - 0.06) < 0.01 and np.linalg.norm(low[:2] - tall[:2]) > 0.1  # its own fit, apart
    assert emu.torque(1) == 0


class _RigOnTheBench:
    """The rig of the test above, for `edge-runtime run` itself: `open_rig` is swapped for one that
    connects the emulated arm and the software D455 (nothing else of `run` is replaced)."""

    def __init__(self, tmp_path, emu, boxes=(BOX,), max_hazards: int = 1) -> None:
        self.boxes = boxes
        pose = Extrinsics(np.diag([1.0, -1.0, -1.0]), np.array([0.3, 0.0, 0.5]))
        save_extrinsics(tmp_path / "ext.yaml", "123", pose, "test", 0.0, 0)
        export(
            random_model("tiny", seed=1),
            tmp_path / "pi05",
            ServingShape(2, 64, random_model("tiny", seed=1).spec.chunk_size),
            "f32",
            {},
            train_tokenizer(tmp_path / "tokenizer.model"),
        )
        cal = write_calibration(tmp_path / "cal")
        policy = f"{{kind: pi05, export: {tmp_path / 'pi05'}, task: pick, steps: 2}}"
        self.path = tmp_path / "rig.yaml"
        self.path.write_text(
            f"arm: {{backend: so101, port: {emu.port}, id: test_arm, calibration_dir: {cal}}}\n"
            f"camera: {{backend: d455, serial: '123', extrinsics: {tmp_path / 'ext.yaml'}}}\n"
            "workloads:\n"
            f"  policy: {{device: CPU, cadence: chunk, options: {policy}}}\n"
            "  namer: {device: CPU, cadence: reset, options: {phrase: box}}\n"
            "  barrier: {device: CPU, cadence: step}\n  flow: {device: CPU, cadence: stride 5}\n"
            f"  detector: {{device: CPU, cadence: reset, options: {{max_hazards: {max_hazards}}}}}\n"
        )
        self.streaming = threading.Event()
        self.streaming.set()
        self.frames = 0
        self._stop = threading.Event()
        self._pusher: threading.Thread | None = None

    def open_rig(self, run) -> RigParts:
        run.models.load_policy()
        sw = SoftwareD455(baseline=0.0, width=SIZE[0], height=SIZE[1], fx=FX)
        depth, color = _scene(second=len(self.boxes) > 1)

        def stream():
            while not self._stop.wait(1 / 30):
                if self.streaming.is_set():
                    sw.push(depth, color)
                    self.frames += 1

        self._pusher = threading.Thread(target=stream, daemon=True)
        self._pusher.start()
        cam = D455Camera(camera_config(run.dmap))
        cam.attach(
            sw.sync.try_wait_for_frames,
            0.001,
            intrinsics_from_rs(_intr(FX, *SIZE)),
            load_extrinsics(cam.config.extrinsics),
        )
        arm = SO101Arm(arm_config(run.dmap))
        arm.connect()
        return RigParts(arm=arm, camera=cam, detector=FixedBox(self.boxes))

    def close(self) -> None:
        self._stop.set()
        if self._pusher is not None:
            self._pusher.join(timeout=1)


def _run_on_the_bench(tmp_path, monkeypatch, during):
    """`edge-runtime run` on the bench rig; `during(bench)` runs on a thread once the arm moves."""
    import edge_runtime.app.real_rig as real_rig
    from edge_runtime.app import runner

    # `during` may signal this very process: a SIGTERM that comes after `run` has restored the
    # handlers must land here, not end pytest (and with it CI).
    late_signals: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: late_signals.append(signum))
    with FeetechEmulator(start={2: deg_to_raw(-30), 3: deg_to_raw(40), 5: 2000, 6: 2000}) as emu:
        bench = _RigOnTheBench(tmp_path, emu)
        monkeypatch.setattr(real_rig, "open_rig", bench.open_rig)
        running = threading.Event()
        fired = threading.Event()

        def watch():
            t_end = time.monotonic() + 120
            while running.is_set() and len(emu.goals) < 20 and time.monotonic() < t_end:
                time.sleep(0.02)  # until the loop drives the arm
            if running.is_set() and len(emu.goals) >= 20:
                fired.set()
                during(bench)

        running.set()
        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        try:
            code = runner.main(["--device-map", str(bench.path), "--no-server", "--episode-s", "60"])
        finally:
            running.clear()
            bench.close()
            watcher.join(timeout=5)
            signal.signal(signal.SIGTERM, previous)
        assert fired.is_set(), f"the run ended (exit {code}) before it sent 20 goals ({len(emu.goals)})"
        assert not late_signals, "the signal came after the run had ended"
        torque = [emu.torque(i) for i in range(1, 7)]
        # on the wire, after the end: nothing more was sent once torque went off
        last_off = max(t for t, _, value in emu.torque_log if value == 0)
        late_goals = [g for g in emu.goals if g.t > last_off]
    return code, torque, late_goals


def test_sigterm_ends_the_run_with_torque_off_on_the_wire(tmp_path, monkeypatch, capsys):
    code, torque, late = _run_on_the_bench(
        tmp_path, monkeypatch, lambda bench: os.kill(os.getpid(), signal.SIGTERM)
    )
    out, err = capsys.readouterr()
    assert code == 128 + signal.SIGTERM, err
    assert torque == [0] * 6 and late == []
    assert "episodes" in out  # the summary was still written


def test_a_camera_that_stops_ends_the_run_with_one_line_and_torque_off(tmp_path, monkeypatch, capsys):
    code, torque, late = _run_on_the_bench(tmp_path, monkeypatch, lambda bench: bench.streaming.clear())
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert torque == [0] * 6 and late == []
    assert len(err) == 1 and "CameraStopped" in err[0] and "no frame for" in err[0]
