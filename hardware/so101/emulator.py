"""A bus of Feetech STS3215 servos on a pseudo-terminal, speaking the protocol lerobot uses.

The real SDK (feetech-servo-sdk, through lerobot's FeetechMotorsBus) opens `emulator.port` like a
USB serial adapter. Each servo has the STS3215's 256-byte register file: EEPROM/RAM values lerobot
reads at connect (model number 777, firmware version, ID, limits, homing offset), and a position
loop: with torque on, Present_Position moves toward Goal_Position at a bounded speed, clamped to
the Min/Max_Position_Limit registers as the firmware does.

Protocol 0 (half duplex, little-endian words):
  instruction  FF FF id len instr params.. checksum     len = len(params) + 2
  status       FF FF id len error params.. checksum     checksum = ~(id + len + ... ) & 0xFF
  PING 0x01, READ 0x02 [addr, n], WRITE 0x03 [addr, data..], SYNC_READ 0x82 [addr, n, ids..],
  SYNC_WRITE 0x83 [addr, n, (id, data..)..]; id 0xFE broadcasts (ping answers from every servo).

Faults are injected per servo: no reply, a corrupted checksum, an error status, a slow reply,
garbage positions (valid packets whose Present_Position is random) and line noise (a share of the
replies replaced by random bytes).
Every goal that reaches a servo is logged (`goals`), so tests check what was on the wire. The bus
runs in a process of its own (`FeetechEmulator` starts it and talks to it through a pipe).
"""

from __future__ import annotations

import multiprocessing
import os
import pty
import random
import select
import sys
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Any

PING, READ, WRITE, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83
BROADCAST = 0xFE
STS3215_MODEL = 777

# Register addresses (STS/SMS series control table, as lerobot's feetech tables name them).
FIRMWARE_MAJOR, FIRMWARE_MINOR, MODEL_NUMBER, ID = 0, 1, 3, 5
MIN_LIMIT, MAX_LIMIT, HOMING_OFFSET = 9, 11, 31
TORQUE_ENABLE, GOAL_POSITION, LOCK, PRESENT_POSITION, STATUS, MOVING = 40, 42, 55, 56, 65, 66
ERROR_OVERLOAD = 0x20


def checksum(body: bytes | list[int]) -> int:
    return ~sum(body) & 0xFF


def packet(servo_id: int, code: int, params: bytes | list[int] = b"") -> bytes:
    body = bytes([servo_id, len(params) + 2, code, *params])
    return b"\xff\xff" + body + bytes([checksum(body)])


def _sign_magnitude(raw: int, sign_bit: int) -> int:
    return -(raw & ((1 << sign_bit) - 1)) if raw & (1 << sign_bit) else raw


@dataclass
class Fault:
    no_reply: bool = False
    bad_checksum: bool = False
    error_status: int = 0  # an error byte (e.g. ERROR_OVERLOAD) in every status packet
    delay_s: float = 0.0
    garbage_position: bool = False  # Present_Position reads back as a random count, in a valid packet
    noise: float = 0.0  # the share of replies replaced on the wire by as many random bytes
    lost_write_replies: int = 0  # the next N answers to a write are lost; the writes take effect


@dataclass
class GoalRecord:
    t: float
    servo_id: int
    raw: int  # Goal_Position as written (present-position frame, encoder counts)


@dataclass
class Servo:
    servo_id: int
    regs: bytearray = field(default_factory=lambda: bytearray(256))
    actual: float = 2048.0  # the encoder's actual position (counts)
    speed: float = 4000.0  # counts per second toward the goal with torque on
    fault: Fault = field(default_factory=Fault)

    def __post_init__(self) -> None:
        r = self.regs
        r[FIRMWARE_MAJOR], r[FIRMWARE_MINOR] = 3, 10
        r[MODEL_NUMBER : MODEL_NUMBER + 2] = STS3215_MODEL.to_bytes(2, "little")
        r[ID] = self.servo_id
        r[MAX_LIMIT : MAX_LIMIT + 2] = (4095).to_bytes(2, "little")
        self.set_word(GOAL_POSITION, int(self.actual))
        self._t = time.monotonic()

    def word(self, addr: int) -> int:
        return int.from_bytes(self.regs[addr : addr + 2], "little")

    def set_word(self, addr: int, value: int) -> None:
        self.regs[addr : addr + 2] = (int(value) & 0xFFFF).to_bytes(2, "little")

    @property
    def homing(self) -> int:
        return _sign_magnitude(self.word(HOMING_OFFSET), 11)

    def step(self) -> None:
        """Advance the position loop to now and refresh Present_Position."""
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if self.regs[TORQUE_ENABLE]:
            lo, hi = self.word(MIN_LIMIT), self.word(MAX_LIMIT)
            target = min(max(self.word(GOAL_POSITION), lo), hi) + self.homing
            delta = target - self.actual
            self.actual += max(-self.speed * dt, min(self.speed * dt, delta))
        self.regs[MOVING] = int(
            self.regs[TORQUE_ENABLE] and abs(self.word(GOAL_POSITION) + self.homing - self.actual) > 1
        )
        self.set_word(PRESENT_POSITION, (round(self.actual) - self.homing) % 4096)
        self.regs[STATUS] = self.fault.error_status  # the firmware latches its error bits here too

    def write(self, addr: int, data: bytes) -> None:
        self.regs[addr : addr + len(data)] = data


class FeetechEmulator:
    """Servos with the given ids on a pty; `port` is the path to open. Use as a context manager.

    The bus runs in a process of its own, as a real one runs on its own hardware: a thread in the
    caller's interpreter waits for the interpreter lock, and on a loaded host its answers missed
    the SDK's 20 ms window while the caller spun in the SDK's receive loop or rendered (a setup
    failed in CI that way). Faults are set, and what reached the wire is read, through a pipe."""

    def __init__(
        self, ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6), start: dict[int, int] | None = None
    ) -> None:
        self._ids, self._start = tuple(ids), dict(start or {})
        self._conn: Any = None  # a multiprocessing Connection while the emulator runs
        self._proc: Any = None  # its process
        self._lock = threading.Lock()
        self._final: dict | None = None  # the bus as it stood when closed: still readable after
        self.port = ""

    def __enter__(self) -> FeetechEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a caller with threads or GL contexts
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve_bus, args=(child, self._ids, self._start), name="feetech-emulator", daemon=True
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(30.0):
            self.close()
            raise RuntimeError("the Feetech emulator process did not start within 30 s")
        self.port = self._conn.recv()

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            self._final = self._call("snapshot")
            self._call("stop")
        except (OSError, EOFError, RuntimeError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()
        self._proc = None

    def _call(self, name: str, *args):
        if self._proc is None:
            if self._final is not None and name in ("goals", "torque_log", "packets", "torque"):
                value = self._final[name]
                return value[args[0]] if args else value
            raise RuntimeError(f"the Feetech emulator is not running (asked for {name})")
        with self._lock:
            self._conn.send((name, args))
            ok, value = self._conn.recv()
        if not ok:
            raise RuntimeError(f"emulator {name}{args}: {value}")
        return value

    def set_fault(self, servo_id: int, **kwargs) -> None:
        self._call("set_fault", servo_id, Fault(**kwargs))

    def fault(self, servo_id: int) -> Fault:
        """The servo's faults as they stand now (a lost-answer count goes down as answers are lost)."""
        return self._call("fault", servo_id)

    def clear_faults(self) -> None:
        self._call("clear_faults")

    def present(self, servo_id: int) -> int:
        return self._call("present", servo_id)

    def move_by_hand(self, servo_id: int, counts: int) -> None:
        """Torque off, someone moves the joint: the position changes, the goal register does not."""
        self._call("move_by_hand", servo_id, counts)

    def torque(self, servo_id: int) -> int:
        return self._call("torque", servo_id)

    @property
    def goals(self) -> list[GoalRecord]:
        """Every goal that reached a servo so far, in order."""
        return self._call("goals")

    @property
    def torque_log(self) -> list[tuple[float, int, int]]:
        """(time, servo id, Torque_Enable value) of every torque write so far."""
        return self._call("torque_log")

    @property
    def packets(self) -> int:
        return self._call("packets")


def _serve_bus(conn, ids: tuple[int, ...], start: dict[int, int]) -> None:
    """The emulator process: the bus on its own thread, the caller's requests on this one."""
    bus = ServoBus(ids, start)
    bus.start()
    conn.send(bus.port)
    try:
        while True:
            try:
                name, args = conn.recv()
            except (EOFError, OSError):
                return  # the caller is gone
            if name == "stop":
                conn.send((True, None))
                return
            try:
                conn.send((True, getattr(bus, name)(*args)))
            except Exception as exc:  # told to the caller, who raises it
                conn.send((False, f"{type(exc).__name__}: {exc}"))
    finally:
        bus.close()


class ServoBus:
    """The servos and the wire, in the emulator's process."""

    def __init__(self, ids: tuple[int, ...], start: dict[int, int]) -> None:
        self.servos = {i: Servo(i) for i in ids}
        for i, counts in start.items():  # power-up: the goal register reads the position
            self.servos[i].actual = float(counts)
            self.servos[i].set_word(GOAL_POSITION, counts)
            self.servos[i].step()
        self._goals: list[GoalRecord] = []
        self._torque_log: list[tuple[float, int, int]] = []
        self._packets = 0
        self._rng = random.Random(0)  # faults draw from it: a run of the emulator is repeatable
        self._lock = threading.Lock()
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="feetech-wire", daemon=True)

    def start(self) -> None:
        # A real servo answers within a millisecond; at the default 5 ms switch interval the
        # wire's thread could wait that long behind a request from the caller.
        sys.setswitchinterval(1e-4)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def set_fault(self, servo_id: int, fault: Fault) -> None:
        with self._lock:
            self.servos[servo_id].fault = fault

    def fault(self, servo_id: int) -> Fault:
        with self._lock:
            return self.servos[servo_id].fault

    def clear_faults(self) -> None:
        with self._lock:
            for s in self.servos.values():
                s.fault = Fault()

    def present(self, servo_id: int) -> int:
        with self._lock:
            s = self.servos[servo_id]
            s.step()
            return s.word(PRESENT_POSITION)

    def move_by_hand(self, servo_id: int, counts: int) -> None:
        with self._lock:
            self.servos[servo_id].actual = float(counts)
            self.servos[servo_id].step()

    def torque(self, servo_id: int) -> int:
        with self._lock:
            return self.servos[servo_id].regs[TORQUE_ENABLE]

    def goals(self) -> list[GoalRecord]:
        with self._lock:
            return list(self._goals)

    def torque_log(self) -> list[tuple[float, int, int]]:
        with self._lock:
            return list(self._torque_log)

    def packets(self) -> int:
        return self._packets

    def snapshot(self) -> dict:
        """What the caller may still read once the bus is closed."""
        return {
            "goals": self.goals(),
            "torque_log": self.torque_log(),
            "packets": self._packets,
            "torque": {i: self.torque(i) for i in self.servos},
        }

    # --- the wire -----------------------------------------------------------------------------
    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                buf += os.read(self._master, 4096)
            except OSError:
                return
            while True:
                start = buf.find(b"\xff\xff")
                if start < 0:
                    buf.clear()
                    break
                del buf[:start]
                if len(buf) < 4:
                    break
                total = buf[3] + 4
                if len(buf) < total:
                    break
                frame, buf[:] = bytes(buf[:total]), buf[total:]
                if checksum(frame[2:-1]) != frame[-1]:
                    continue  # a servo ignores a corrupt instruction
                self._handle(frame[2], frame[4], frame[5:-1])

    def _reply(self, servo: Servo, params: bytes = b"") -> None:
        f = servo.fault
        if f.no_reply:
            return
        if f.delay_s:
            time.sleep(f.delay_s)
        out = bytearray(packet(servo.servo_id, f.error_status, params))
        if f.bad_checksum:
            out[-1] ^= 0xFF
        if f.noise and self._rng.random() < f.noise:
            out = bytearray(self._rng.randbytes(len(out)))
        os.write(self._master, bytes(out))

    def _registers(self, servo: Servo, addr: int, n: int) -> bytes:
        """What a read of `n` registers at `addr` answers (garbage positions applied)."""
        data = bytearray(servo.regs[addr : addr + n])
        if servo.fault.garbage_position and addr <= PRESENT_POSITION < addr + n - 1:
            off = PRESENT_POSITION - addr
            data[off : off + 2] = self._rng.randrange(4096).to_bytes(2, "little")
        return bytes(data)

    def _write(self, servo: Servo, addr: int, data: bytes) -> None:
        t = time.monotonic()
        servo.step()
        servo.write(addr, data)
        if addr <= GOAL_POSITION < addr + len(data) - 1:
            off = GOAL_POSITION - addr
            self._goals.append(GoalRecord(t, servo.servo_id, int.from_bytes(data[off : off + 2], "little")))
        if addr <= TORQUE_ENABLE < addr + len(data):
            self._torque_log.append((t, servo.servo_id, data[TORQUE_ENABLE - addr]))

    def _handle(self, sid: int, instr: int, params: bytes) -> None:
        self._packets += 1
        with self._lock:
            targets = list(self.servos.values()) if sid == BROADCAST else [self.servos.get(sid)]
            if instr == PING:
                for s in targets:
                    if s is not None:
                        self._reply(s)
            elif instr == READ and targets[0] is not None:
                s = targets[0]
                s.step()
                addr, n = params[0], params[1]
                self._reply(s, self._registers(s, addr, n))
            elif instr == WRITE:
                for s in targets:
                    if s is not None:
                        self._write(s, params[0], params[1:])
                        if sid == BROADCAST:
                            continue
                        if s.fault.lost_write_replies > 0:
                            s.fault.lost_write_replies -= 1
                        else:
                            self._reply(s)
            elif instr == SYNC_READ:
                addr, n = params[0], params[1]
                for i in params[2:]:
                    s = self.servos.get(i)
                    if s is not None:
                        s.step()
                        self._reply(s, self._registers(s, addr, n))
            elif instr == SYNC_WRITE:
                addr, n = params[0], params[1]
                body = params[2:]
                for k in range(0, len(body), n + 1):
                    s = self.servos.get(body[k])
                    if s is not None:
                        self._write(s, addr, body[k + 1 : k + 1 + n])
