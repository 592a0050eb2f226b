"""The physical SO-101 follower through lerobot's FeetechMotorsBus (feetech-servo-sdk underneath).

Units and names are lerobot's: "<motor>.pos", degrees for the five arm joints (degrees mode, zero
at the middle of the calibrated range, which is also the zero of `so101_new_calib.xml`), 0..100
for the gripper. Calibration is lerobot's JSON file for this arm's id, in lerobot's directory
(`$HF_LEROBOT_CALIBRATION/robots/so101_follower/<id>.json`, by default under
~/.cache/huggingface/lerobot/calibration), or the directory given as `calibration_dir`.

Around the bus sits our own safety layer (`safety.py`), whatever the policy and the shield do:
- every goal is inside the model's joint limits (less a margin) and within `max_step_deg` of the
  previous goal; the first is anchored at the position measured at connect;
- a read waits for its status packet as long as the Feetech SDK allows (it times every packet
  itself: about 34 ms, two 16 ms USB latency timers and 2 ms; `io_timeout_ms` bounds the rest of
  the bus's waits). A read that fails returns the last good observation and the arm holds (no
  new goal is sent; the servos keep their last one) until failures last `hold_s`; then torque
  goes off on every servo that answers and `ArmFault` is raised;
- every `status_every` reads the servos' Status registers are read; an error bit (voltage, sensor,
  temperature, current, overload) turns torque off and raises `ArmFault`;
- a reading no servo could have reached since the last good one (`max_speed_deg_s` times the time
  between them, plus `reading_slack_deg`) is refused and held like a failed read; `implausible_trip`
  of them in a row trip. So does a bus on which more than `bus_max_failed` of the last
  `bus_window` reads failed or were refused, even while some get through;
- torque goes off on disconnect, also when the context manager exits on an exception.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hardware.arm import ARM_KEYS, GRIPPER_KEY, Arm
from hardware.descriptions import SO101_ARM_JOINTS, SO101_GRIPPER_JOINT, so101_mjcf

from .safety import ArmFault, BusHealth, CommandGuard, CommWatchdog, ReadingCheck

log = logging.getLogger(__name__)
MOTOR_NAMES = (*SO101_ARM_JOINTS, SO101_GRIPPER_JOINT)
STATUS_BITS = {0: "voltage", 1: "sensor", 2: "temperature", 3: "current", 5: "overload"}
TORQUE_OFF_RETRIES = 2  # a dropped status packet must not leave a servo powered


class ArmUnavailable(RuntimeError):
    """The arm cannot be reached or is not set up (port, lerobot, calibration)."""


@dataclass(frozen=True)
class SO101Config:
    port: str
    id: str = "my_so101_follower"
    calibration_dir: Path | None = None
    max_step_deg: float = 4.0  # per command: 80 deg/s at 20 Hz
    gripper_max_step: float = 10.0  # per command, 0..100 units
    limit_margin_deg: float = 2.0
    io_timeout_ms: int = 20
    # Setup is not on the 20 Hz path: it waits longer for an answer, and one lost there (a busy
    # host) is retried, not fatal.
    setup_timeout_ms: int = 100
    setup_retries: int = 2
    hold_s: float = 0.25
    status_every: int = 10
    # The STS3215 turns about 270 deg/s unloaded at 12 V; faster than this is no motion but a bad value.
    max_speed_deg_s: float = 400.0
    reading_slack_deg: float = 5.0
    implausible_trip: int = 3
    bus_window: int = 50
    bus_max_failed: float = 0.3


def lerobot_calibration_dir() -> Path:
    """Where lerobot keeps SO-101 follower calibrations (it honours $HF_LEROBOT_CALIBRATION)."""
    base: str | Path | None = os.environ.get("HF_LEROBOT_CALIBRATION")
    if base is None:
        home = (
            os.environ.get("HF_LEROBOT_HOME")
            or Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "lerobot"
        )
        base = Path(home) / "calibration"
    return Path(base).expanduser() / "robots" / "so101_follower"


def load_calibration(path: Path) -> dict:
    """lerobot's calibration JSON -> {motor: MotorCalibration}; errors name the file and the key."""
    if not path.is_file():
        raise ArmUnavailable(
            f"no SO-101 calibration at {path}: run `lerobot-calibrate --robot.type=so101_follower "
            f"--robot.port=<port> --robot.id={path.stem}` first (or set arm.calibration_dir)"
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ArmUnavailable(f"{path}: not JSON ({exc})") from None
    from lerobot.motors import MotorCalibration

    out = {}
    for motor in MOTOR_NAMES:
        entry = raw.get(motor)
        if not isinstance(entry, dict):
            raise ArmUnavailable(f"{path}: key {motor!r} missing")
        try:
            out[motor] = MotorCalibration(
                **{k: int(entry[k]) for k in ("id", "drive_mode", "homing_offset", "range_min", "range_max")}
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ArmUnavailable(f"{path}: {motor}: {exc!r}") from None
    return out


def model_limits_deg(margin: float) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(so101_mjcf()))
    rng = np.array([model.jnt_range[model.joint(j).id] for j in SO101_ARM_JOINTS])
    return np.degrees(rng[:, 0]) + margin, np.degrees(rng[:, 1]) - margin


class SO101Arm(Arm):
    """lerobot-shaped arm: connect, get_observation, send_action, disconnect; a context manager."""

    name = "so101"

    def __init__(
        self,
        config: SO101Config,
        limits_deg: tuple[np.ndarray, np.ndarray] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.clock = clock
        lo, hi = limits_deg if limits_deg is not None else model_limits_deg(config.limit_margin_deg)
        lo, hi = np.append(lo, 0.0), np.append(hi, 100.0)
        step = np.append(np.full(len(SO101_ARM_JOINTS), config.max_step_deg), config.gripper_max_step)
        self.guard = CommandGuard(list(MOTOR_NAMES), lo, hi, step)
        self.watchdog = CommWatchdog(config.hold_s, clock)
        self.readings = ReadingCheck(
            list(SO101_ARM_JOINTS), config.max_speed_deg_s, config.reading_slack_deg, config.implausible_trip
        )
        self.bus_health = BusHealth(config.bus_window, config.bus_max_failed)
        self.bus: Any = None  # lerobot's FeetechMotorsBus while connected
        self._last_obs: dict[str, float] | None = None
        self._reads = 0
        self.stale_discards = 0  # times late answers were found waiting before a question, and dropped
        self.faulted: str | None = None
        self.passive = False

    @property
    def calibration_path(self) -> Path:
        return (self.config.calibration_dir or lerobot_calibration_dir()) / f"{self.config.id}.json"

    @property
    def read_faults(self) -> int:
        """Reads so far that failed or were refused as implausible (each one held the arm)."""
        return self.bus_health.failed_total

    @property
    def is_connected(self) -> bool:
        return self.bus is not None

    def _open_bus(self, bus_class, motors, calibration, attempts: int = 3, pause_s: float = 0.2):
        """The bus, connected: its motor check pings every servo once, and one answer lost at
        connect (a freshly plugged adapter, a busy host) is not yet a missing servo, so the check
        is tried `attempts` times before the arm is called unavailable."""
        last = ""
        for attempt in range(attempts):
            bus = bus_class(self.config.port, motors, calibration)
            try:
                bus.connect()
                return bus
            except (ConnectionError, OSError, RuntimeError) as exc:
                lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
                last = " ".join(lines)[:300]
                port = getattr(bus, "port_handler", None)
                if port is not None:
                    try:
                        port.closePort()  # the next attempt opens it afresh
                    except Exception:  # already closed, or never opened
                        pass
                if attempt + 1 < attempts:
                    time.sleep(pause_s)
        raise ArmUnavailable(f"SO-101 on {self.config.port}: {last} (after {attempts} attempts)")

    def connect(self, torque: bool = True) -> None:
        """Open the bus and take control; `torque=False` only reads (calibration by hand)."""
        problems = []
        try:
            from lerobot.motors import Motor, MotorNormMode
            from lerobot.motors.feetech import FeetechMotorsBus, OperatingMode
        except ImportError as exc:
            problems.append(
                f"lerobot's Feetech bus is not installed ({exc}): "
                "pip install -e '.[robot]' (in the edge-runtime checkout)"
            )
        if not Path(self.config.port).exists():
            problems.append(f"serial port {self.config.port} does not exist (is the arm's USB plugged in?)")
        calibration = None
        try:
            calibration = load_calibration(self.calibration_path)
        except (ArmUnavailable, ImportError) as exc:
            problems.append(str(exc))
        if problems:
            raise ArmUnavailable("; ".join(problems))
        motors = {
            m: Motor(
                i + 1,
                "sts3215",
                MotorNormMode.RANGE_0_100 if m == SO101_GRIPPER_JOINT else MotorNormMode.DEGREES,
            )
            for i, m in enumerate(MOTOR_NAMES)
        }
        bus = self._open_bus(FeetechMotorsBus, motors, calibration)
        self.bus = bus
        try:
            bus.set_timeout(self.config.setup_timeout_ms)
            present, asked = self._configure(bus, calibration, OperatingMode.POSITION.value, torque)
            bus.set_timeout(self.config.io_timeout_ms)
            self.passive = not torque
        except ArmFault:
            self._torque_off()
            raise
        except (ConnectionError, OSError, RuntimeError) as exc:
            self._torque_off()
            raise ArmUnavailable(f"SO-101 on {self.config.port}: setup failed: {exc}") from None
        self._last_obs = self._as_obs(present)
        self.readings.start(self._arm_deg(present), asked)
        self.watchdog.ok()

    def _configure(
        self, bus, calibration, position_mode: int, torque: bool
    ) -> tuple[dict[str, float], float]:
        """Write the calibration and the servos' settings, read where they stand (and when that was
        asked) and, with `torque`, hold there with torque on. Every step is idempotent (torque goes
        off first), so a lost answer (lerobot's calibration, motor setup and torque calls do not all
        retry) repeats the whole sequence, up to `setup_retries` times."""
        attempt_max = self.config.setup_retries
        for attempt in range(attempt_max + 1):
            try:
                self._discard_stale_input()
                if not bus.is_calibrated:
                    bus.write_calibration(calibration)  # the file is the reference, as lerobot's does
                # Not lerobot's `torque_disabled()`: it turns torque back on with whatever goal the
                # servos hold, and an arm moved by hand since then would jump there. The goal is set first.
                bus.disable_torque()
                bus.configure_motors()
                for motor in MOTOR_NAMES:
                    bus.write("Operating_Mode", motor, position_mode)
                    bus.write("P_Coefficient", motor, 16)
                    bus.write("I_Coefficient", motor, 0)
                    bus.write("D_Coefficient", motor, 32)
                bus.write("Max_Torque_Limit", SO101_GRIPPER_JOINT, 500)
                bus.write("Protection_Current", SO101_GRIPPER_JOINT, 250)
                bus.write("Overload_Torque", SO101_GRIPPER_JOINT, 25)
                asked = self.clock()
                present = bus.sync_read("Present_Position")
                if torque:
                    self.guard.start(np.array([present[m] for m in MOTOR_NAMES]))
                    bus.sync_write("Goal_Position", present)  # hold where it stands when torque comes on
                    bus.enable_torque()
                return present, asked
            except (ConnectionError, OSError, RuntimeError) as exc:
                if attempt == attempt_max:
                    raise
                log.warning("SO-101 setup: %s; trying again (%d of %d)", exc, attempt + 1, attempt_max)
        raise AssertionError("unreachable")

    @staticmethod
    def _arm_deg(values: dict[str, float]) -> np.ndarray:
        return np.array([values[m] for m in SO101_ARM_JOINTS], float)

    @staticmethod
    def _as_obs(values: dict[str, float]) -> dict[str, float]:
        return {f"{m}.pos": float(values[m]) for m in MOTOR_NAMES}

    def _torque_off(self) -> None:
        """Torque off servo by servo, so a dead one cannot keep the others powered: one quick pass
        over all six, then retries for those that did not confirm."""
        if self.bus is None:
            return
        self._abandon_transaction()
        failed: dict[str, Exception] = {}
        for retries, motors in ((0, MOTOR_NAMES), (TORQUE_OFF_RETRIES, None)):
            for motor in motors if motors is not None else tuple(failed):
                try:
                    self.bus.write("Torque_Enable", motor, 0, num_retry=retries)
                    failed.pop(motor, None)
                except Exception as exc:
                    failed[motor] = exc
        for motor, err in failed.items():
            log.warning("torque off failed on %s: %s", motor, err)

    def _abandon_transaction(self) -> None:
        """A transaction cut short (Ctrl-C or SIGTERM between a packet and its answer) leaves the
        SDK's port marked busy, and every later write answers "Port is in use": torque would stay on.
        The loop is the bus's only user, so at torque-off the cut transaction is given up: the busy
        mark cleared, a half-received answer dropped (as lerobot does on disconnect)."""
        port = self.bus.port_handler
        port.is_using = False
        try:
            port.ser.reset_input_buffer()
        except (AttributeError, OSError) as exc:
            log.warning("clearing %s before torque off: %s", self.config.port, exc)

    def _trip(self, why: str) -> None:
        self.faulted = why
        self._torque_off()
        raise ArmFault(f"SO-101 on {self.config.port}: {why}; torque is off")

    def next_target_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Arm joint targets (rad) the next `send_action` passes unchanged: inside the joint limits
        and within the step bound of the last goal. The shield certifies inside this box."""
        if self.guard.last is None:
            return None
        n = len(ARM_KEYS)
        last, step = self.guard.last[:n], self.guard.max_step[:n]
        lo = np.maximum(self.guard.lower[:n], last - step)
        hi = np.minimum(self.guard.upper[:n], last + step)
        return np.radians(lo), np.radians(hi)

    def get_observation(self) -> dict[str, float]:
        if self.bus is None:
            raise ArmUnavailable("SO-101 is not connected")
        if self.faulted:
            raise ArmFault(f"SO-101 faulted earlier: {self.faulted}")
        self._reads += 1
        try:
            self._discard_stale_input()
            asked = self.clock()
            present = self.bus.sync_read("Present_Position")
            answered = self.clock()
            if self.config.status_every and self._reads % self.config.status_every == 0:
                self._check_status()
        except (ConnectionError, OSError) as exc:
            return self._failed_read(str(exc).strip())
        why = self.readings.check(self._arm_deg(present), asked, answered)
        if why is not None:
            if self.readings.tripped:
                self._trip(f"implausible readings, {self.readings.in_a_row} in a row: {why}")
            return self._failed_read(f"implausible reading: {why}")
        self.bus_health.record(True)
        self.watchdog.ok()
        self._last_obs = self._as_obs(present)
        return dict(self._last_obs)

    def _failed_read(self, why: str) -> dict[str, float]:
        """The last good observation, and the arm holds (no new goal goes out) meanwhile."""
        if self.bus_health.record(False):
            self._trip(
                f"bus unreliable: {self.bus_health.failed()} of the last {self.bus_health.window} reads "
                f"failed or were refused (last: {why})"
            )
        if self.watchdog.failed(why):
            self._trip(f"no answer for {self.config.hold_s:.2f} s ({self.watchdog.last_error})")
        if self._last_obs is None:
            raise ArmFault(f"SO-101: no good reading since connecting ({why})")
        return dict(self._last_obs)

    def _discard_stale_input(self) -> None:
        """Bytes waiting before a question are late answers to an earlier one, and the SDK matches
        an answer by servo id only (no flush, no length check): read as this question's answer, a
        late Present_Position would read as Status error bits, or a late Status as a position."""
        ser = getattr(self.bus.port_handler, "ser", None)
        if ser is not None and ser.in_waiting:
            ser.reset_input_buffer()
            self.stale_discards += 1

    def _check_status(self) -> None:
        self._discard_stale_input()
        status = self.bus.sync_read("Status", normalize=False)
        bad = {m: v for m, v in status.items() if v & sum(1 << b for b in STATUS_BITS)}
        if bad:
            text = ", ".join(
                f"{m}: {'+'.join(n for b, n in STATUS_BITS.items() if v & (1 << b))}" for m, v in bad.items()
            )
            self._trip(f"servo error status ({text})")

    def send_action(self, action: dict[str, float]) -> dict[str, float]:
        """Send the guarded goal; returns what was sent (lerobot's convention). Holds while failing."""
        if self.bus is None:
            raise ArmUnavailable("SO-101 is not connected")
        if self.faulted:
            raise ArmFault(f"SO-101 faulted earlier: {self.faulted}")
        if self.passive:
            raise ArmUnavailable("SO-101 was connected with torque off (read only)")
        if self.guard.last is None:
            raise ArmUnavailable("SO-101 has not been read since connecting")
        previous = self.guard.last.copy()
        requested = previous.copy()
        keys = [*ARM_KEYS, GRIPPER_KEY]
        for i, key in enumerate(keys):
            if key in action:
                requested[i] = float(action[key])
        if self.watchdog.holding:
            return {k: float(v) for k, v in zip(keys, previous, strict=True)}
        goal = self.guard.apply(requested)
        try:
            self.bus.sync_write(
                "Goal_Position", {m: float(g) for m, g in zip(MOTOR_NAMES, goal, strict=True)}
            )
        except (ConnectionError, OSError) as exc:
            self.guard.last = previous
            if self.watchdog.failed(str(exc)):
                self._trip(f"writes failing for {self.config.hold_s:.2f} s ({exc})")
            return {k: float(v) for k, v in zip(keys, previous, strict=True)}
        return {k: float(v) for k, v in zip(keys, goal, strict=True)}

    def disconnect(self) -> None:
        if self.bus is None:
            return
        self._torque_off()
        try:
            self.bus.disconnect(disable_torque=False)
        except Exception as exc:
            log.warning("closing %s: %s", self.config.port, exc)
        self.bus = None
