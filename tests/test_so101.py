"""The SO-101 backend against the Feetech emulator: lerobot's real bus code on a pseudo-terminal.

Everything a goal does is checked on the wire, by the emulator: limits, the step bound, the first
command, holds and torque-off on each injected fault.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from edge_runtime.robots import so101_shield

pytest.importorskip("lerobot.motors.feetech", reason="lerobot's Feetech bus (see README: Real robot)")

from hardware.arm import ARM_KEYS, GRIPPER_KEY
from hardware.so101.arm import MOTOR_NAMES, ArmUnavailable, SO101Arm, SO101Config, load_calibration
from hardware.so101.emulator import ERROR_OVERLOAD, FeetechEmulator, checksum, packet
from hardware.so101.safety import ArmFault

RANGE = (500, 3500)  # calibrated encoder range of every joint in the test calibration
MID = sum(RANGE) / 2


def raw_to_deg(raw: float) -> float:
    """lerobot's degrees mode: zero at the middle of the calibrated range, 4095 counts per turn."""
    return (raw - MID) * 360.0 / 4095


def deg_to_raw(deg: float) -> int:
    return round(deg * 4095 / 360.0 + MID)


def write_calibration(directory, arm_id="test_arm"):
    directory.mkdir(parents=True, exist_ok=True)
    cal = {
        m: {"id": i + 1, "drive_mode": 0, "homing_offset": 0, "range_min": RANGE[0], "range_max": RANGE[1]}
        for i, m in enumerate(MOTOR_NAMES)
    }
    (directory / f"{arm_id}.json").write_text(json.dumps(cal, indent=4))
    return directory


@pytest.fixture
def rig(tmp_path):
    start = {
        1: deg_to_raw(10),
        2: deg_to_raw(-20),
        3: deg_to_raw(30),
        4: deg_to_raw(0),
        5: deg_to_raw(5),
        6: 2000,
    }
    with FeetechEmulator(start=start) as emu:
        cfg = SO101Config(port=emu.port, id="test_arm", calibration_dir=write_calibration(tmp_path / "cal"))
        yield emu, cfg


def _eventually(condition, within_s: float = 5.0) -> bool:
    """Whether `condition()` holds before `within_s` runs out: the emulator serves the wire on its own
    thread and may still be working through writes the arm sent without waiting for an answer."""
    t_end = time.monotonic() + within_s
    while not condition():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.01)
    return True


def _goals_deg(emu, since=0):
    """Arm-joint goals on the wire, per servo id, in degrees."""
    out = {i: [] for i in range(1, 6)}
    for g in emu.goals[since:]:
        if g.servo_id in out:
            out[g.servo_id].append(raw_to_deg(g.raw))
    return out


def test_protocol_framing_matches_the_feetech_checksum():
    assert packet(1, 0x01) == bytes([0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB])  # PING id 1, from Feetech's manual
    assert checksum([0x01, 0x04, 0x02, 0x38, 0x02]) == 0xBE  # READ 2 bytes at 56


def test_connect_reads_in_degrees_and_the_first_command_starts_from_the_measured_position(rig):
    emu, cfg = rig
    with SO101Arm(cfg) as arm:
        assert all(emu.torque(i) == 1 for i in range(1, 7))
        obs = arm.get_observation()
        assert set(obs) == {*ARM_KEYS, GRIPPER_KEY}
        assert obs["shoulder_pan.pos"] == pytest.approx(10, abs=0.2)
        assert obs["elbow_flex.pos"] == pytest.approx(30, abs=0.2)
        since = len(emu.goals)
        sent = arm.send_action({k: 90.0 for k in ARM_KEYS})  # far from where the arm stands
        start = np.array([obs[k] for k in ARM_KEYS])
        step = np.array([sent[k] for k in ARM_KEYS]) - start
        assert np.max(np.abs(step)) == pytest.approx(cfg.max_step_deg, abs=0.2)  # the longest joint's step
        assert np.all(step > 0)  # every joint heads toward 90 deg: the step was scaled, not clipped apart
        arm.get_observation()  # a round trip: the emulator has handled the (unanswered) sync write
        first = _goals_deg(emu, since)
        measured = {1: 10, 2: -20, 3: 30, 4: 0, 5: 5}
        for i, goals in first.items():
            assert len(goals) == 1 and abs(goals[0] - measured[i]) <= cfg.max_step_deg + 0.1
    assert all(emu.torque(i) == 0 for i in range(1, 7))  # torque off on disconnect


def test_a_signal_inside_a_bus_transaction_still_turns_torque_off(rig):
    """Ctrl-C or SIGTERM lands while the loop waits for a servo's answer: the SDK's port stays
    marked busy, and torque-off must still reach every servo."""
    emu, cfg = rig
    arm = SO101Arm(cfg)
    arm.connect()
    port = arm.bus.port_handler
    read = port.readPort

    def interrupted(length):
        port.readPort = read
        raise KeyboardInterrupt

    port.readPort = interrupted
    with pytest.raises(KeyboardInterrupt):
        arm.get_observation()
    assert port.is_using  # what the cut transaction left behind
    arm.disconnect()
    assert _eventually(lambda: [emu.torque(i) for i in range(1, 7)] == [0] * 6)


def test_an_answer_lost_during_setup_is_retried_not_fatal(rig):
    """A busy host or a noisy cable loses a servo's answer while the arm is configured: setup is
    off the 20 Hz path, so the write is sent again (the loop's reads are not retried: they hold)."""
    emu, cfg = rig
    emu.set_fault(6, lost_write_replies=cfg.setup_retries)
    with SO101Arm(cfg) as arm:
        assert emu.fault(6).lost_write_replies == 0  # every lost answer was met by a retry
        assert arm.bus.read("D_Coefficient", "gripper", normalize=False) == 32
        assert all(emu.torque(i) == 1 for i in range(1, 7))
    emu.set_fault(6, lost_write_replies=1)
    strict = SO101Config(**{**cfg.__dict__, "setup_retries": 0})
    with pytest.raises(ArmUnavailable, match="setup failed"):
        SO101Arm(strict).connect()
    assert all(emu.torque(i) == 0 for i in range(1, 7))


def test_a_late_answer_is_not_taken_for_the_answer_to_the_next_question(rig):
    """Servos answering after the SDK stopped waiting (a busy host, a slow adapter) leave their
    packets in the input buffer; the SDK matches answers by servo id only, so the next question
    would read them: stale Present_Position bytes taken for Status read as error bits."""
    emu, cfg = rig
    with SO101Arm(cfg) as arm:
        emu.set_fault(1, delay_s=0.15)  # servo 1, and so every servo after it, answers late
        arm.get_observation()  # times out: the arm holds
        emu.clear_faults()
        time.sleep(0.3)  # the late answers have arrived by now
        arm._check_status()
        assert not arm.faulted and arm.stale_discards >= 1
        assert arm.get_observation()["shoulder_pan.pos"] == pytest.approx(10, abs=0.2)


def test_an_arm_moved_by_hand_does_not_jump_back_when_torque_comes_on(rig):
    emu, cfg = rig
    with SO101Arm(cfg):
        pass  # torque is off again, the goal registers still hold the old pose
    emu.move_by_hand(1, deg_to_raw(60))
    with SO101Arm(cfg) as arm:
        time.sleep(0.05)
        assert arm.get_observation()["shoulder_pan.pos"] == pytest.approx(60, abs=0.2)


def test_goals_on_the_wire_stay_inside_limits_and_the_step_bound(rig):
    emu, cfg = rig
    rng = np.random.default_rng(0)
    with SO101Arm(cfg) as arm:
        lo, hi = arm.guard.lower[:5], arm.guard.upper[:5]
        since = len(emu.goals)
        held = 0  # a read that timed out on a loaded machine makes the arm hold: that goal is not sent
        for k in range(80):  # wild requests, far outside the joints' range: first one way, then random
            target = np.full(5, 400.0 if k < 40 else -400.0) if k < 60 else rng.uniform(-400, 400, 5)
            held += arm.watchdog.holding
            arm.send_action(dict(zip(ARM_KEYS, target, strict=True)))
            arm.get_observation()
        wire = _goals_deg(emu, since)
        assert arm.guard.clipped > 0
    assert held < 10
    tol = 360 / 4095  # one encoder count
    for i, goals in wire.items():
        g = np.array(goals)
        assert len(g) == 80 - held
        assert g.min() >= lo[i - 1] - tol and g.max() <= hi[i - 1] + tol
        assert np.max(np.abs(np.diff(g))) <= cfg.max_step_deg + tol
        assert g.max() > hi[i - 1] - 1  # the limit was actually reached


SILENT_FAULTS = [{"no_reply": True}, {"bad_checksum": True}, {"delay_s": 0.1}]  # the SDK waits ~34 ms


@pytest.mark.parametrize("fault", SILENT_FAULTS)
def test_a_silent_servo_leads_to_a_hold_then_torque_off(rig, fault):
    emu, cfg = rig
    arm = SO101Arm(cfg)
    arm.connect()
    before = arm.get_observation()
    emu.set_fault(3, **fault)
    since = len(emu.goals)
    stale = arm.get_observation()  # the read fails: the last good observation comes back
    assert stale == before and arm.watchdog.holding
    held = arm.send_action({k: before[k] + 3 for k in ARM_KEYS})
    assert held["shoulder_pan.pos"] == pytest.approx(before["shoulder_pan.pos"], abs=0.2)
    arm.get_observation()
    assert len(emu.goals) == since  # nothing new went on the wire while holding
    t_end = time.monotonic() + 2.0
    with pytest.raises(ArmFault, match="no answer"):
        while time.monotonic() < t_end:
            arm.get_observation()
            time.sleep(0.01)
    emu.clear_faults()
    assert _eventually(lambda: [emu.torque(i) for i in (1, 2, 4, 5, 6)] == [0] * 5)
    with pytest.raises(ArmFault, match="faulted earlier"):
        arm.send_action({k: 0.0 for k in ARM_KEYS})
    arm.disconnect()


def test_random_positions_on_one_servo_are_refused_held_and_trip(rig):
    """Valid packets, wrong values: the elbow's Present_Position reads back at random. No such
    reading reaches the loop; the arm holds, and a few in a row turn torque off."""
    emu, cfg = rig
    arm = SO101Arm(cfg)
    arm.connect()
    before = arm.get_observation()
    emu.set_fault(3, garbage_position=True)
    seen = []
    with pytest.raises(ArmFault, match="implausible readings, 3 in a row: elbow_flex read"):
        for _ in range(200):
            seen.append(arm.get_observation()["elbow_flex.pos"])
            arm.send_action({k: before[k] for k in ARM_KEYS})
    assert arm.readings.refused >= 3
    # what the loop was given never moved faster than a servo can (the elbow stands still here)
    assert np.max(np.abs(np.array(seen) - before["elbow_flex.pos"])) <= cfg.reading_slack_deg
    emu.clear_faults()
    assert _eventually(lambda: [emu.torque(i) for i in range(1, 7)] == [0] * 6)
    arm.disconnect()


def test_a_noisy_bus_trips_even_while_some_reads_get_through(rig):
    """A share of the replies is random bytes: each failed read resets nothing, and the good
    ones in between keep the watchdog from ever timing out; the bus's failure rate trips."""
    emu, cfg = rig
    arm = SO101Arm(cfg)
    arm.connect()
    for i in range(1, 7):
        emu.set_fault(i, noise=0.1)  # about half the six-servo reads fail
    good = 0
    with pytest.raises(ArmFault, match=r"bus unreliable: \d+ of the last 50 reads"):
        for _ in range(400):
            arm.get_observation()
            good += not arm.watchdog.holding
    assert good > 0  # the watchdog alone would have seen answers
    emu.clear_faults()
    assert _eventually(lambda: [emu.torque(i) for i in range(1, 7)] == [0] * 6)
    arm.disconnect()


def test_a_short_dropout_recovers_without_tripping(rig):
    emu, cfg = rig
    with SO101Arm(cfg) as arm:
        emu.set_fault(2, no_reply=True)
        arm.get_observation()
        assert arm.watchdog.holding
        emu.clear_faults()
        arm.get_observation()
        assert not arm.watchdog.holding and arm.faulted is None
        since = len(emu.goals)
        arm.send_action({k: 0.0 for k in ARM_KEYS})
        arm.get_observation()
        assert len(emu.goals) == since + 6


def test_a_servo_error_status_turns_torque_off(rig):
    emu, cfg = rig
    with SO101Arm(cfg) as arm:
        emu.set_fault(4, error_status=ERROR_OVERLOAD)
        with pytest.raises(ArmFault, match="wrist_flex: overload"):
            for _ in range(cfg.status_every + 1):
                arm.get_observation()
        emu.clear_faults()
        assert all(emu.torque(i) == 0 for i in range(1, 7))


def test_a_joint_outside_its_limits_at_connect_is_refused_with_torque_off(tmp_path):
    with FeetechEmulator(start={2: deg_to_raw(125)}) as emu:  # shoulder_lift's limit is about 98 deg
        cfg = SO101Config(port=emu.port, id="test_arm", calibration_dir=write_calibration(tmp_path))
        arm = SO101Arm(cfg)
        with pytest.raises(ArmFault, match="shoulder_lift at 12"):
            arm.connect()
        assert all(emu.torque(i) == 0 for i in range(1, 7))
        assert emu.goals == []


def test_missing_port_and_missing_calibration_are_clear(tmp_path):
    with pytest.raises(ArmUnavailable, match=r"no SO-101 calibration at .*lerobot-calibrate"):
        SO101Arm(SO101Config(port="/dev/null", id="nobody", calibration_dir=tmp_path)).connect()
    cfg = SO101Config(port="/dev/ttyNOPE9", id="test_arm", calibration_dir=write_calibration(tmp_path))
    with pytest.raises(ArmUnavailable, match="/dev/ttyNOPE9"):
        SO101Arm(cfg).connect()
    (tmp_path / "bad.json").write_text(json.dumps({"shoulder_pan": {"id": 1}}))
    with pytest.raises(ArmUnavailable, match=r"bad\.json: shoulder_pan: KeyError"):
        load_calibration(tmp_path / "bad.json")


def test_the_shielded_control_loop_drives_the_emulated_arm_within_bounds(rig):
    """The whole control path on the wire: scheduler -> shield -> SO101Arm -> lerobot -> servos."""
    from edge_runtime.loop.scheduler import ControlLoop, LoopConfig
    from edge_runtime.policy.scripted import WaypointPolicy
    from edge_runtime.shield.ellipsoid import Ellipsoid
    from edge_runtime.telemetry import Telemetry

    emu, cfg = rig
    far = Ellipsoid(np.array([0.0, -0.6, 0.1]), np.eye(3), np.array([0.03, 0.03, 0.03]))
    with SO101Arm(cfg) as arm:
        since = len(emu.goals)
        goal = np.radians([60.0, 40.0, -50.0, 30.0, 20.0])  # far from the start: the step bound matters
        loop = ControlLoop(
            arm, so101_shield(), WaypointPolicy(goal, max_speed=3.0), lambda: (far, np.zeros(3)),
            Telemetry(), LoopConfig(realtime=False, background_policy=False),
        )  # fmt: skip
        loop.run(40)
        loop.close()
        arm.get_observation()
        wire = _goals_deg(emu, since)
        final = arm.get_observation()
    tol = 360 / 4095
    for goals in wire.values():
        g = np.array(goals)
        assert len(g) >= 40 and np.max(np.abs(np.diff(g))) <= cfg.max_step_deg + tol
    assert wire[1][-1] > 40 and final["shoulder_pan.pos"] > 10  # there, bounded step by bounded step


def test_every_goal_the_shielded_loop_sends_is_the_certified_target(rig):
    """The shield certifies inside the arm's own step and limit box, so the arm never rescales it.
    Needs the whole runtime (DAQP), so CI's lerobot-0.6 pass skips it by its name ("shielded")."""
    from edge_runtime.loop.scheduler import ControlLoop, LoopConfig
    from edge_runtime.policy.scripted import WaypointPolicy
    from edge_runtime.shield import ShieldConfig
    from edge_runtime.shield.ellipsoid import Ellipsoid
    from edge_runtime.telemetry import Telemetry

    _, cfg = rig
    hazard = Ellipsoid(np.array([0.15, 0.2, 0.1]), np.eye(3), np.array([0.03, 0.03, 0.08]))
    shield = so101_shield(ShieldConfig(command_limit=3.0))  # 8.6 deg a step: wider than the arm's 4
    certified, sent = [], []
    filter_joint_target = shield.filter_joint_target

    def recorded(*args, **kwargs):
        target, result = filter_joint_target(*args, **kwargs)
        certified.append(target.copy())
        return target, result

    shield.filter_joint_target = recorded
    with SO101Arm(cfg) as arm:
        goal = np.radians([60.0, 40.0, -50.0, 30.0, 20.0])  # far: the step bound is what limits
        loop = ControlLoop(
            arm, shield, WaypointPolicy(goal, max_speed=3.0), lambda: (hazard, np.zeros(3)),
            Telemetry(), LoopConfig(realtime=False, background_policy=False),
        )  # fmt: skip
        loop.run(40, lambda k, outcome: sent.append(outcome.target.copy()))
        loop.close()
        clipped = arm.guard.clipped
    assert len(sent) == len(certified) == 40
    assert np.max(np.abs(np.array(sent) - np.array(certified))) < 1e-6
    assert clipped == 0


def test_connect_tries_the_motor_check_again_before_calling_a_servo_missing(rig):
    """The elbow does not answer the first ping: connect waits and checks again, and a servo that
    never answers is named as unavailable after the last attempt."""
    emu, cfg = rig
    emu.set_fault(3, no_reply=True)
    threading.Timer(0.15, emu.clear_faults).start()  # answers again before the second attempt
    arm = SO101Arm(cfg)
    arm.connect()
    assert arm.is_connected and arm.get_observation()["elbow_flex.pos"] == pytest.approx(30.0, abs=0.5)
    arm.disconnect()
    emu.set_fault(3, no_reply=True)
    with pytest.raises(ArmUnavailable, match=r"after 3 attempts"):
        SO101Arm(cfg).connect()
