"""A real-rig episode with every part at its true boundary and nothing attached.

The arm is lerobot's Feetech bus on the STS3215 emulator; the D455 is a librealsense software
device streaming a table with a box on it; pi0.5 is a tiny random-weight export on OpenVINO.
Only the detector is a stand-in (a fixed box), because random-weight Grounding DINO boxes
nothing in particular; its own tests are in test_grounding_dino.py.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")
pytest.importorskip("lerobot.motors.feetech", reason="lerobot's Feetech bus")
pytest.importorskip("torch")

from test_d455 import SoftwareD455, _intr  # noqa: E402
from test_pi05 import train_tokenizer  # noqa: E402
from test_so101 import deg_to_raw, raw_to_deg, write_calibration  # noqa: E402

from edge_runtime.device_map import load_device_map  # noqa: E402
from edge_runtime.episode import run_real_episode  # noqa: E402
from edge_runtime.perception.detector import Detection  # noqa: E402
from edge_runtime.policy.pi05.config import ServingShape  # noqa: E402
from edge_runtime.policy.pi05.export import export, random_model  # noqa: E402
from edge_runtime.real_rig import Rig, arm_config, camera_config  # noqa: E402
from edge_runtime.runner import Run  # noqa: E402
from hardware.calibration.extrinsics import load_extrinsics, save_extrinsics  # noqa: E402
from hardware.camera import Extrinsics  # noqa: E402
from hardware.realsense.d455 import D455Camera, intrinsics_from_rs  # noqa: E402
from hardware.so101.arm import SO101Arm  # noqa: E402
from hardware.so101.emulator import FeetechEmulator  # noqa: E402

SIZE, FX = (320, 240), 300.0  # the software camera: 1.3 mm per pixel at the box's top
BOX = (130, 90, 190, 150)  # pixels of the box's top in the camera image


class FixedBox:
    name = "fixed box (test stand-in)"

    def detect(self, image, phrase):
        return [Detection(BOX, 0.9, phrase)]


def _scene():
    """Camera 0.5 m above the table, looking straight down; a 10 cm box under the image center."""
    W, H = SIZE
    depth = np.full((H, W), 500, np.uint16)
    depth[BOX[1] : BOX[3], BOX[0] : BOX[2]] = 400
    color = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)  # texture for the flow
    return depth, color


def test_a_real_rig_episode_runs_perception_pi05_and_the_shield_on_the_emulated_arm(tmp_path):
    start = {1: deg_to_raw(0), 2: deg_to_raw(-30), 3: deg_to_raw(40), 4: deg_to_raw(10), 5: 2000, 6: 2000}
    pose = Extrinsics(np.diag([1.0, -1.0, -1.0]), np.array([0.3, 0.0, 0.5]))  # z down, x along base x
    save_extrinsics(tmp_path / "ext.yaml", "123", pose, "test", 0.0, 0)
    model = random_model("tiny", seed=1)
    tokenizer = train_tokenizer(tmp_path / "tokenizer.model")
    export(model, tmp_path / "pi05", ServingShape(2, 64, model.spec.chunk_size), "f32", {}, tokenizer)

    with FeetechEmulator(start=start) as emu:
        cal = write_calibration(tmp_path / "cal")
        policy = f"{{kind: pi05, export: {tmp_path / 'pi05'}, task: pick, steps: 2}}"
        (tmp_path / "rig.yaml").write_text(
            f"arm: {{backend: so101, port: {emu.port}, id: test_arm, calibration_dir: {cal}}}\n"
            f"camera: {{backend: d455, serial: '123', extrinsics: {tmp_path / 'ext.yaml'}}}\n"
            "workloads:\n"
            f"  policy: {{device: CPU, cadence: chunk, options: {policy}}}\n"
            "  namer: {device: CPU, cadence: reset, options: {phrase: box}}\n"
            "  barrier: {device: CPU, cadence: step}\n  flow: {device: CPU, cadence: stride 5}\n"
        )
        dmap = load_device_map(tmp_path / "rig.yaml")
        run = Run(dmap, episodes=1, realtime=True, seed=0, log_dir=None)
        run.load_policy()
        sw = SoftwareD455(baseline=0.0, width=SIZE[0], height=SIZE[1], fx=FX)
        depth, color = _scene()
        stop = threading.Event()

        def stream():
            while not stop.wait(1 / 30):
                sw.push(depth, color)

        pusher = threading.Thread(target=stream, daemon=True)
        pusher.start()
        cam = D455Camera(camera_config(dmap))
        cam.attach(
            sw.sync.try_wait_for_frames,
            0.001,
            intrinsics_from_rs(_intr(FX, *SIZE)),
            load_extrinsics(cam.config.extrinsics),
        )
        arm = SO101Arm(arm_config(dmap))
        arm.connect()
        rig = Rig(arm=arm, camera=cam, detector=FixedBox())
        since = len(emu.goals)
        try:
            summary = run_real_episode(run, rig, 0, steps=30)
            hazard = run.loop.hazard
        finally:
            stop.set()
            pusher.join(timeout=1)
            rig.close()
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
