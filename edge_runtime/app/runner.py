"""`edge-runtime run`: the robot loop with the status server.

On the simulated backends (the default), each episode is a new scene: an SO-101 sweep past a
hazard that stands or moves in one of six ways, in turn, shielded as the device map says
(`deployed` on the default map). At reset the namer names the hazard, the detector boxes it in
the external camera (oracle boxes from the simulator's segmentation, or Grounding DINO when the
device map names an export), the depth fit makes its ellipsoid, and the flow tracker carries it.
In real time the simulated camera renders in a process of its own, as a real camera streams.
With arm.backend so101 and camera.backend d455 the same loop drives the real rig.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from hardware.sim.motion import MAX_SPEED, SPEED

from .. import IMPORTED_AT
from ..device_map import DEVICE_MAPS_DIR, DeviceMap, DeviceMapError, load_device_map
from ..loop.scheduler import FATAL_FAULTS
from .console import HelpFormatter, Refused, status_line, summary_doc, summary_text
from .energy import PowerSampler, open_meter
from .run_log import RunLog, write_atomic
from .run_models import HardwareUnavailable
from .session import Session, is_real_rig

if TYPE_CHECKING:
    from .real_rig import RigParts

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
DEFAULT_EPISODES = 4


@contextmanager
def stop_signals_end_run(end: Callable[[], None]) -> Iterator[dict]:
    """Ctrl-C, SIGTERM (`docker stop`, systemd) and SIGHUP (a closed terminal) end the run: the
    first calls `end` (the loop ends before its next step, the arm holds, torque goes off, the
    summary is written); nothing is raised into the loop, so no planner pipe, render request or
    bus write is cut halfway (with the exception raised wherever the main thread was, a child run
    under load once missed its 30 s shutdown).
    A second signal before the clean-up forces a KeyboardInterrupt; during the clean-up
    (`got["closing"]` set) it is ignored. Yields {"signum": ...} once one came."""
    got: dict = {}

    def interrupt(signum, frame) -> None:
        if "signum" not in got:
            got["signum"] = signum
            end()
        elif not got.get("closing") and not got.get("forced"):
            got["forced"] = True
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, interrupt) for sig in STOP_SIGNALS}
    try:
        yield got
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-runtime run", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument(
        "--device-map", type=Path, default=DEVICE_MAPS_DIR / "sim.yaml", help="the device map (YAML)"
    )
    p.add_argument(
        "--episodes", type=int, default=DEFAULT_EPISODES, help="episodes to run (a new scene each)"
    )
    p.add_argument("--episode-s", type=float, default=30.0, help="real rig: seconds per episode")
    p.add_argument("--no-realtime", action="store_true", help="run as fast as possible (sim time only)")
    p.add_argument("--port", type=int, help="status server port (default from the device map; 0: any free)")
    p.add_argument("--host", help="status server host (default: the device map's, 127.0.0.1)")
    p.add_argument("--no-server", action="store_true", help="do not serve the status dashboard")
    p.add_argument("--seed", type=int, default=0, help="scene seed (the scenes of `evaluate --seed`)")
    p.add_argument(
        "--hazard-speed",
        type=float,
        default=SPEED,
        metavar="M_PER_S",
        help=f"simulated hazard's speed in every moving condition (m/s, at most {MAX_SPEED:g})",
    )
    p.add_argument(
        "--hazards",
        type=int,
        choices=(1, 2),
        default=1,
        help="simulated scenes: 2 adds a still hazard beside the sweep (both detected, tracked and shielded)",
    )
    p.add_argument("--summary-json", type=Path, help="write the run's episodes and latencies here")
    p.add_argument(
        "--serve-after",
        type=float,
        default=2.0,
        metavar="S",
        help="keep the status server up S seconds after the run, so open dashboards get the summary",
    )
    p.add_argument(
        "--record",
        type=Path,
        metavar="FILE.rrd",
        help="write a rerun recording of every episode here (needs the rerun extra)",
    )
    p.add_argument(
        "--dataset",
        type=Path,
        metavar="DIR",
        help="write every episode to a new lerobot dataset here: camera, state, the shield's and the "
        "policy's actions, h per row, intervention and recovery flags (needs lerobot 0.6)",
    )
    p.add_argument(
        "--log-dir",
        type=Path,
        default=Path("runs"),
        help="per-episode logs go to LOG_DIR/<run-id>/ (the newest 20 runs and 50 episodes a run are kept)",
    )
    return p


def _refused_recording(args, real_rig: bool) -> str | None:
    """Why the recording options asked for cannot run, or None: checked before anything starts."""
    if args.dataset is not None and args.record is not None:
        return "--dataset and --record are one recorder each; choose one"
    for flag, value in (("--record", args.record), ("--dataset", args.dataset)):
        if value is not None and real_rig:
            return f"{flag} covers simulated episodes only for now"
    return None


def launch_seconds(entered: float, program: str) -> float:
    """Seconds from the start of this program's work to now: from `main` when called as a library,
    from the package's first import when it is the `edge-runtime` program itself (its imports
    count then). Not the process's start time: `bash -c '...; exec edge-runtime run'` keeps the
    shell's process, and with it the time of everything the shell ran first."""
    since = entered
    if Path(program).name in ("edge-runtime", "cli.py"):
        since = min(since, IMPORTED_AT)
    return time.time() - since


def _device_map(args) -> DeviceMap:
    if args.episodes < 1:
        raise Refused(f"--episodes must be at least 1, got {args.episodes}")
    if not (0 < args.hazard_speed <= MAX_SPEED):
        raise Refused(f"--hazard-speed must be in (0, {MAX_SPEED:g}] m/s, got {args.hazard_speed:g}")
    try:
        dmap = load_device_map(args.device_map, check_models=False)
        if not is_real_rig(dmap):
            dmap = load_device_map(args.device_map)  # a simulated run refuses a missing export here
        # on the real rig a missing export is one of the parts `open_rig` lists, all at once
    except DeviceMapError as exc:
        raise Refused(str(exc)) from None
    refused = _refused_recording(args, is_real_rig(dmap))
    if refused is not None:
        raise Refused(refused)
    return dmap


def _open(run: Session) -> RigParts | None:
    """The real rig's parts (None in simulation), and the policy loaded; HardwareUnavailable
    says what is missing."""
    if not is_real_rig(run.dmap):
        run.models.load_policy()
        return None
    from .real_rig import RigUnavailable, open_rig

    try:
        return open_rig(run)
    except RigUnavailable as exc:
        raise HardwareUnavailable(str(exc)) from None


def _attach_recorder(args, run: Session) -> None:
    """A rerun recording or a lerobot dataset of every episode, where asked (Refused: why not)."""
    dmap = run.dmap
    if args.record is not None:
        from .recording import EpisodeRecorder  # rerun-sdk: a missing one is one line (extras)

        run.recorder = EpisodeRecorder(args.record, frame_every=dmap.flow_stride)
        print(f"recording: {args.record} (view with `rerun {args.record}`)")
    if args.dataset is None:
        return
    from hardware.descriptions import SO101_ARM_JOINTS

    from .dataset_recording import DatasetRecorder

    task = dmap.policy_options.task or "reach the goal"
    joints = tuple(f"{j}.pos" for j in SO101_ARM_JOINTS)  # lerobot's SO-101 feature names
    try:
        run.recorder = DatasetRecorder(args.dataset, round(1.0 / dmap.period), joints, task)
    except ImportError as exc:
        raise Refused(
            f"--dataset needs lerobot 0.6's dataset writer ({exc.name} is missing): "
            "on Python 3.12, pip install -e '.[dataset]'"
        ) from None
    except (FileExistsError, ValueError) as exc:
        raise Refused(f"--dataset: {exc}") from None
    print(f"dataset: {args.dataset} (lerobot v3; task {task!r})")


def _close_recorder(args, run: Session) -> None:
    from .dataset_recording import DatasetRecorder

    if isinstance(run.recorder, DatasetRecorder):
        stats = run.recorder.close()
        print(
            f"dataset: {args.dataset}: {stats.episodes} episodes, {stats.steps} frames"
            + (
                f"; {stats.episodes_discarded} episodes not saved ({stats.dropped_steps} steps the "
                "writer fell behind on)"
                if stats.episodes_discarded
                else ""
            )
            + (f"; {len(stats.errors)} write errors: {stats.errors[0]}" if stats.errors else "")
        )
    elif run.recorder is not None:
        written = run.recorder.close()
        dropped = written.dropped_steps + written.dropped_frames
        print(
            f"recording: {args.record}: {written.steps} steps, {written.frames} frames"
            + (f", {dropped} dropped (the writer fell behind)" if dropped else "")
            + (f", {len(written.errors)} write errors: {written.errors[0]}" if written.errors else "")
        )


class EnergyWatch:
    """RAPL psys over the run, its idle power measured first; `finish()` gives the run's energy
    above idle (or why there is none)."""

    def __init__(self, run: Session) -> None:
        self.meter, why = open_meter(run.dmap.energy)
        self.energy: dict = {"available": False, "reason": why}
        self.sampler: PowerSampler | None = None
        if self.meter is not None:
            self.meter.measure_idle(1.0)
            self.e0 = self.meter.sample()
            self.energy = {"available": True, "reason": "", "idle_w": self.meter.idle_w}
            self.sampler = PowerSampler(self.meter, run.tel).start()
        run.tel.set(energy=self.energy)

    def finish(self, run: Session) -> dict:
        if self.sampler is not None:
            self.sampler.stop()
        meter = self.meter
        if meter is not None and meter.idle_w is not None:
            reading = meter.between(self.e0, meter.sample())
            self.energy = {
                "available": True,
                "energy_j": reading.joules - meter.idle_w * reading.seconds,
                "idle_w": meter.idle_w,
                "seconds": reading.seconds,
                "power_w": reading.watts - meter.idle_w,
            }
            run.tel.set(energy=self.energy)
        return self.energy


def _start_server(args, run: Session):
    """The status dashboard, or None (`--no-server`); OSError: its port cannot be bound."""
    if args.no_server:
        return None
    from ..server.app import StatusServer, create_app

    dmap = run.dmap
    token_env = dmap.server.token_env
    token = (os.environ.get(token_env) or None) if token_env else None
    app = create_app(
        run.tel,
        token,
        run.request_halt,
        run.request_resume,
        max_streams=dmap.server.max_streams,
        docs=dmap.server.docs,
        scene=run.scene_view,
    )
    host = args.host or dmap.server.host
    port = dmap.server.port if args.port is None else args.port
    server = StatusServer(app, host, port, dmap.server.max_connections, dmap.server.head_timeout_s)
    if server.note:
        print(f"edge-runtime run: status server: {server.note}", file=sys.stderr)
    server.start()
    print(f"status: http://{host}:{server.port}/  (JSON at /status, Prometheus at /metrics)")
    return server


class StatusReporter:
    """The console's status line: redrawn in place on a terminal, a line every 5 s otherwise."""

    def __init__(self, run: Session, episodes: int) -> None:
        self.run, self.episodes, self.current = run, episodes, 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._report, daemon=True)

    def _report(self) -> None:
        tty = sys.stdout.isatty()
        while not self.done.wait(0.5 if tty else 5.0):
            width = shutil.get_terminal_size((80, 24)).columns - 1  # the last column would wrap
            line = status_line(self.run.tel, self.current, self.episodes, width)
            print("\r" + line.ljust(width) if tty else line, end="" if tty else "\n", flush=True)

    def __enter__(self) -> StatusReporter:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()
        self.thread.join(timeout=1.0)


def _episodes(args, run: Session, rig: RigParts | None, got_signal: dict, ended: dict, status) -> int:
    """Run the episodes until the last, a stop or a fault; the exit code (0: all ran)."""
    code = 0
    try:
        for k in range(args.episodes):
            if "signum" in got_signal:
                break  # it came between episodes (the cut episode, if any, raised below)
            if run.stop_event.is_set():
                ended["why"] = "exit requested over HTTP"
                break
            status.current = k + 1
            if rig is None:
                run.run_episode(k)
            else:
                from .real_rig import run_real_episode

                run_real_episode(run, rig, k, round(args.episode_s * run.dmap.rate_hz))
    except KeyboardInterrupt:  # the episode a signal cut, or a second Ctrl-C
        got_signal.setdefault("signum", signal.SIGINT)
    except FATAL_FAULTS as exc:  # the loop held the arm; torque goes off below
        print(f"\nedge-runtime run: {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 1
        ended["why"] = f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # a bus write that failed, on the rig: the same clean end
        ended["why"] = f"{type(exc).__name__}: {exc}"
        if rig is None:
            raise
        print(f"\nedge-runtime run: {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 1
    return code


def _summarize(args, run: Session, energy: dict, ended: dict) -> None:
    doc = summary_doc(run, energy, ended)
    run.tel.set(state="finished", summary=doc)
    print()
    print(summary_text(run, energy, ended))
    if args.summary_json is not None:
        try:
            write_atomic(args.summary_json, json.dumps(doc, indent=2) + "\n")
        except OSError as exc:
            print(f"edge-runtime run: warning: {args.summary_json} not written: {exc}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    entered = time.time()
    args = build_parser().parse_args(argv)
    try:
        dmap = _device_map(args)
    except Refused as exc:
        print(f"edge-runtime run: {exc}", file=sys.stderr)
        return 2
    run = Session(
        dmap, not args.no_realtime, args.seed, RunLog(args.log_dir), args.hazard_speed, args.hazards
    )
    run.tel.set(launch_s=launch_seconds(entered, sys.argv[0]))
    rig = None
    try:
        rig = _open(run)
        lines = run.describe_devices()  # after the start: a policy server started here has its port now
        print(f"device map {dmap.path}:")
        print("\n".join(lines))
        _attach_recorder(args, run)
        watch = EnergyWatch(run)
        server = _start_server(args, run)
    except (HardwareUnavailable, Refused, OSError) as exc:
        if rig is not None:
            rig.close()  # torque off: the arm must not stay powered without a loop
        run.close()  # the render process and anything else the session started
        print(f"edge-runtime run: {exc}", file=sys.stderr)
        return 2
    ended = {"asked": args.episodes, "why": None}  # why the run ended before its last episode
    with stop_signals_end_run(run.request_end) as got_signal, StatusReporter(run, args.episodes) as status:
        code = 0
        try:
            code = _episodes(args, run, rig, got_signal, ended, status)
        finally:
            got_signal["closing"] = True
            if "signum" in got_signal and code == 0:
                run.request_exit()
                code = 128 + got_signal["signum"]
                sig = signal.Signals(got_signal["signum"])
                ended["why"] = "interrupted (Ctrl-C)" if sig == signal.SIGINT else f"signal {sig.name}"
            if rig is not None:
                rig.close()
            run.close()
            status.__exit__()
            _summarize(args, run, watch.finish(run), ended)
            _close_recorder(args, run)
            if server is not None:
                run.stop_event.wait(max(0.0, args.serve_after))  # a stop signal ends the wait
                server.stop()
    return code


if __name__ == "__main__":
    sys.exit(main())
