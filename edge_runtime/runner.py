"""`edge-runtime run`: the robot loop with the status server.

On the simulated backends, each episode is a new scene from `scenes` (an SO-101 sweep past a
moving hazard) under one of the six motion conditions in turn, run by the one episode driver
(`episode.SimEpisodeDriver`) with the device map's configuration (`deployed` on the default
map). At reset the namer names the hazard, the detector boxes it in the external camera (oracle
boxes from the segmentation render, or Grounding DINO when the device map gives a model
directory), the depth fit makes its ellipsoid, and the flow tracker carries it at the flow
cadence. In real time, the simulated camera renders in its own thread, like a real camera's stream.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from hardware.sim.motion import CONDITIONS

from .device_map import DEVICE_MAPS_DIR, DeviceMapError, available_devices, load_device_map, resolve
from .energy import open_meter
from .episode import SimEpisodeDriver, deployed_config
from .policy.worker import PolicyWorker
from .run_log import RunLog, write_atomic
from .scenes import INITS_PER_SCENE, make_episode
from .scheduler import FATAL_FAULTS, ControlLoop
from .shield import Shield
from .telemetry import Telemetry

IMPLEMENTED = {"barrier", "policy", "flow", "detector", "namer"}


class HardwareUnavailable(RuntimeError):
    """A backend named in the device map cannot be used on this machine."""


def _is_real(dmap) -> bool:
    return dmap.arm.backend != "sim" or dmap.camera.backend != "sim"


def _release_heap() -> None:
    """Between episodes: collect the finished episode's reference cycles now (world, camera and
    loop refer to each other; left to the cyclic collector they pile up for dozens of episodes,
    ~65 MB each), then give freed heap back to the OS (a scene compile leaves ~300 MB of
    freed-but-held glibc arenas otherwise)."""
    import gc

    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _limit_arenas() -> None:
    """Two glibc malloc arenas instead of 8 per core: threads that come and go (server, policy)
    otherwise each keep a fragmented arena. No effect off glibc."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, 2)  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


class Run:
    def __init__(self, dmap, episodes: int, realtime: bool, seed: int, run_log: RunLog | None) -> None:
        self.dmap = dmap
        self.episodes = episodes
        self.realtime = realtime
        self.seed = seed
        self.run_log = run_log if run_log is not None and run_log.enabled else None
        self.tel = Telemetry()
        self.stop_event = threading.Event()
        self.halted = False
        self._driver: SimEpisodeDriver | None = None
        self._rig_loop: ControlLoop | None = None
        self.summaries: list[dict] = []
        self.shield = Shield.for_so101(dmap.shield)  # one model for the whole run; z is reset per episode
        self.worker = PolicyWorker(lambda q: None)  # one policy thread for the whole run
        self.pi05 = None  # Pi05Runtime when the device map's policy is pi0.5 (compiled once per run)
        self._namer = None
        self._detector = None
        _limit_arenas()

    def namer(self):
        """The hazard namer, built once per run (a VLM takes seconds to compile)."""
        from .perception.namer import ConfiguredNamer, VlmNamer

        if self._namer is None:
            w = self.dmap.workloads
            opts = w["namer"].options if "namer" in w else {}
            if opts.get("model_dir"):
                self._namer = VlmNamer(opts["model_dir"], w["namer"].device, opts.get("candidates"))
            else:
                self._namer = ConfiguredNamer(opts.get("phrase", "hazard"), opts.get("candidates"))
        return self._namer

    def model_detector(self):
        """Grounding DINO when the device map names an export (built once per run), else None."""
        from .perception.grounding_dino import GroundingDinoDetector

        w = self.dmap.workloads
        opts = w["detector"].options if "detector" in w else {}
        if self._detector is None and opts.get("model_dir"):
            self._detector = GroundingDinoDetector(opts["model_dir"], w["detector"].device)
        return self._detector

    def load_policy(self) -> None:
        """Compile pi0.5 when the device map asks for it; HardwareUnavailable says what is missing."""
        opts = self.dmap.workloads["policy"].options
        kind = opts.get("kind", "scripted")
        if kind == "scripted":
            return
        if kind != "pi05":
            raise HardwareUnavailable(
                f"{self.dmap.path}: workloads.policy.options.kind {kind!r} (scripted, pi05)"
            )
        for key in ("export", "task"):
            if not opts.get(key):
                raise HardwareUnavailable(
                    f"{self.dmap.path}: workloads.policy.options.{key} is required for pi05"
                )
        from .policy.pi05.runtime import Pi05Runtime, Pi05RuntimeError

        devices, _ = available_devices()
        device = resolve(self.dmap, devices)["policy"].device
        try:
            self.pi05 = Pi05Runtime(
                Path(opts["export"]),
                device=device,
                steps=int(opts.get("steps", 5)),
                cache_dir=opts.get("cache_dir"),
            )
        except (Pi05RuntimeError, OSError, ValueError) as exc:
            raise HardwareUnavailable(f"pi0.5 policy: {exc}") from None

    # control endpoints: stop halts the arm (it holds its last safe command) until resume
    def request_halt(self) -> None:
        self.halted = True
        if self.loop is not None:
            self.loop.paused = True
        self.tel.set(state="halted")

    def request_resume(self) -> None:
        self.halted = False
        if self.loop is not None:
            self.loop.paused = False
        self.tel.set(state="running")

    def request_exit(self) -> None:
        """End the run after the current step (Ctrl-C, a soak's deadline)."""
        self.stop_event.set()
        if self.loop is not None:
            self.loop.stop_requested = True
        self.tel.set(state="stopping")

    def describe_devices(self) -> list[str]:
        devices, why = available_devices()
        resolved = resolve(self.dmap, devices)
        table, lines = {}, []
        for name, r in resolved.items():
            note = r.note or self._backend_note(name)
            table[name] = {
                "requested": r.requested,
                "device": r.device,
                "full_name": r.full_name,
                "note": note,
            }
            target = f"{r.device} ({r.full_name})" if r.device else "unavailable"
            lines.append(f"  {name:9s} -> {target}{'  [' + note + ']' if note else ''}")
        if why:
            lines.append(f"  ({why})")
        self.tel.set(devices=table)
        unresolved = [n for n, r in resolved.items() if r.device is None and n in IMPLEMENTED]
        if unresolved:
            raise HardwareUnavailable(
                "no device for " + ", ".join(f"{n} ({resolved[n].note})" for n in unresolved)
            )
        return lines

    def _backend_note(self, name: str) -> str:
        opts = self.dmap.workloads[name].options if name in self.dmap.workloads else {}
        if name == "detector":
            return (
                "Grounding DINO (OpenVINO)"
                if opts.get("model_dir")
                else "oracle boxes from the simulator's segmentation"
            )
        if name == "namer":
            return (
                "VLM (OpenVINO GenAI)"
                if opts.get("model_dir")
                else f"configured phrase {opts.get('phrase', 'hazard')!r}"
            )
        if name == "policy":
            if opts.get("kind") == "pi05":
                return f"pi0.5 on OpenVINO ({opts.get('export')}, {opts.get('steps', 5)} flow steps)"
            return "scripted waypoint policy"
        if name == "flow":
            return "sparse LK on the external camera"
        return ""

    def _episode_policy(self, ep, camera):
        """pi0.5 for the driver's episodes (only used when the device map asks for it)."""
        from .policy.pi05.joint_policy import Pi05JointPolicy

        opts = self.dmap.workloads["policy"].options
        latest = {"rgb": camera.read().color if camera is not None else None}

        def images() -> list[np.ndarray]:
            if latest["rgb"] is None:
                raise RuntimeError("no camera frame for pi0.5 (reset perception failed)")
            if camera is not None and hasattr(camera, "publish"):
                latest["rgb"] = camera.read().color  # the streaming camera is read off the loop thread
            return [latest["rgb"]]

        kin = self.shield.kin
        return Pi05JointPolicy(self.pi05, opts["task"], images, (kin.lower, kin.upper))

    @property
    def driver(self) -> SimEpisodeDriver:
        if self._driver is None:
            self._driver = SimEpisodeDriver(
                self.dmap,
                self.tel,
                realtime=self.realtime,
                worker=self.worker,
                namer=self.namer(),
                detector=self.model_detector(),
                policy_factory=self._episode_policy if self.pi05 is not None else None,
                shield=self.shield,
            )
        return self._driver

    @property
    def loop(self) -> ControlLoop | None:
        return self._driver.loop if self._driver is not None else self._rig_loop

    def run_episode(self, index: int) -> dict:
        """Episode `index`: a new scene every episode, the six conditions in turn."""
        _release_heap()  # the previous episode's world is gone by now
        ep = make_episode(self.seed, index * INITS_PER_SCENE)
        condition = CONDITIONS[index % len(CONDITIONS)]
        driver = self.driver
        driver.halted = self.halted
        self.tel.set(state="halted" if self.halted else "running")
        self.tel.set(episode={**ep.describe(), "index": index, "condition": condition})
        outcome = driver.run(ep, condition, deployed_config(self.dmap), keep_log=self.run_log is not None)
        summary = {"episode": index, **outcome.to_dict()}
        self.tel.count("episodes")
        self.tel.count("collisions", int(outcome.collision))
        self.tel.count("contacts", int(outcome.contact))
        self.tel.count("successes", int(outcome.success))
        if self.run_log is not None:  # after the episode, off the control path
            self.run_log.write_episode(index, {**summary, **outcome.log})
        self.summaries.append(summary)
        if outcome.interrupted:
            raise KeyboardInterrupt
        return summary


STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@contextmanager
def stop_signals_interrupt() -> Iterator[dict]:
    """SIGTERM (`docker stop`, systemd) and SIGHUP (a closed terminal) end the run as Ctrl-C does:
    the arm holds, torque goes off, the summary is written. Yields {"signum": ...} once one came."""
    got: dict = {}

    def interrupt(signum, frame) -> None:
        if "signum" in got:
            return  # one is enough: a second must not break into the clean-up
        got["signum"] = signum
        raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, interrupt) for sig in STOP_SIGNALS}
    try:
        yield got
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _status_line(tel: Telemetry, ep: int, total: int) -> str:
    s = tel.snapshot()
    b = s["latency"].get("barrier", {})
    c = s["counters"]
    h = s["hazard"].get("min_h_m")
    hmm = f"{1e3 * h:6.1f} mm" if h is not None and np.isfinite(h) else "   -   "
    nan = float("nan")
    return (
        f"[{s['state']}] episode {ep}/{total} step {c['steps']:6d} | barrier p50 {b.get('p50_ms', nan):.3f}"
        f" p99 {b.get('p99_ms', nan):.3f} ms | jitter p99 {s['jitter']['p99_ms']:.2f} ms"
        f" | interventions {c['interventions']} holds {c['holds']} | min h {hmm}"
    )


def episode_lines(summaries: list[dict]) -> list[str]:
    """One line per simulated episode, with the benchmark's metric definitions."""
    if not summaries or "condition" not in summaries[0]:
        return []
    lines = [
        f"  {'ep':>3s} {'condition':11s} {'scene':9s} {'placement':9s} {'approach':9s} "
        f"{'collision':9s} {'success':7s} {'t (s)':>6s} {'stalled':7s} {'recoveries':>10s}"
    ]
    for e in summaries:
        t = e.get("time_to_success_s")
        lines.append(
            f"  {e['episode']:3d} {e['condition']:11s} {e['scene']['type']:9s} {e['scene']['placement']:9s} "
            f"{e['scene']['approach']:9s} {'yes' if e['collision'] else 'no':9s} "
            f"{'yes' if e['success'] else 'no':7s} {'-' if t is None else f'{t:.2f}':>6s} "
            f"{'yes' if e['stalled'] else 'no':7s} {e['recoveries']:10d}"
        )
    return lines


def summary_doc(run: Run, energy: dict) -> dict:
    """What `--summary-json` writes: every episode and the per-workload latencies."""
    s = run.tel.snapshot()
    return {
        "device_map": str(run.dmap.path),
        "seed": run.seed,
        "realtime": run.realtime,
        "episodes": run.summaries,
        "counters": s["counters"],
        "latency": s["latency"],
        "jitter": s["jitter"],
        "energy": energy,
    }


def summary_text(run: Run, energy: dict) -> str:
    s = run.tel.snapshot()
    c = s["counters"]
    lines = [
        *episode_lines(run.summaries),
        f"episodes {c['episodes']} | collisions {c['collisions']} | contacts {c['contacts']} | "
        f"successes {c['successes']} | interventions {c['interventions']} of {c['steps']} steps | "
        f"holds {c['holds']} | infeasible {c['infeasible']} | overruns {c['overruns']} | "
        f"late chunks {c['chunks_late']} | recoveries {c['recoveries']}",
        f"loop jitter p50 {s['jitter']['p50_ms']:.2f} ms, p99 {s['jitter']['p99_ms']:.2f} ms",
    ]
    for name, lat in sorted(s["latency"].items()):
        lines.append(
            f"  {name:8s} p50 {lat['p50_ms']:8.3f} ms  p99 {lat['p99_ms']:8.3f} ms  ({lat['count']} calls)"
        )
    if energy.get("available"):
        lines.append(
            f"energy: {energy['energy_j']:.1f} J above the {energy['idle_w']:.1f} W idle floor "
            f"over {energy['seconds']:.1f} s"
        )
    else:
        lines.append(f"energy: unavailable ({energy['reason']})")
    lines.append(f"resident memory {s['memory']['rss_bytes'] / 2**20:.1f} MiB")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="edge-runtime run", description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--device-map", type=Path, default=DEVICE_MAPS_DIR / "sim.yaml", help="the device map (YAML)"
    )
    p.add_argument("--episodes", type=int, default=4, help="episodes to run (a new scene each)")
    p.add_argument("--episode-s", type=float, default=30.0, help="real rig: seconds per episode")
    p.add_argument("--no-realtime", action="store_true", help="run as fast as possible (sim time only)")
    p.add_argument("--port", type=int, help="status server port (default from the device map; 0: any free)")
    p.add_argument("--host", help="status server host (default 127.0.0.1)")
    p.add_argument("--no-server", action="store_true", help="do not serve the status dashboard")
    p.add_argument("--seed", type=int, default=0, help="scene seed (the scenes of `evaluate --seed`)")
    p.add_argument("--summary-json", type=Path, help="write the run's episodes and latencies here")
    p.add_argument(
        "--log-dir",
        type=Path,
        default=Path("runs"),
        help="per-episode logs go to LOG_DIR/<run-id>/ (the newest 20 runs and 50 episodes a run are kept)",
    )
    args = p.parse_args(argv)
    if args.episodes < 1:
        print(f"edge-runtime run: --episodes must be at least 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        dmap = load_device_map(args.device_map)
    except DeviceMapError as exc:
        print(f"edge-runtime run: {exc}", file=sys.stderr)
        return 2
    run = Run(dmap, args.episodes, not args.no_realtime, args.seed, RunLog(args.log_dir))
    rig = None
    try:
        lines = run.describe_devices()
        if _is_real(dmap):
            from .real_rig import RigUnavailable, open_rig

            try:
                rig = open_rig(run)
            except RigUnavailable as exc:
                raise HardwareUnavailable(str(exc)) from None
        else:
            run.load_policy()
    except HardwareUnavailable as exc:
        print(f"edge-runtime run: {exc}", file=sys.stderr)
        return 2
    print(f"device map {dmap.path}:")
    print("\n".join(lines))

    meter, why = open_meter(dmap.energy)
    energy = {"available": False, "reason": why}
    if meter is not None:
        meter.measure_idle(1.0)
        e0 = meter.sample()
    run.tel.set(energy=energy)

    server = None
    if not args.no_server:
        from .server.app import StatusServer, create_app

        token = os.environ.get(dmap.server.token_env, "") or None if dmap.server.token_env else None
        app = create_app(
            run.tel,
            token,
            run.request_halt,
            run.request_resume,
            max_streams=dmap.server.max_streams,
            docs=dmap.server.docs,
        )
        host = args.host or dmap.server.host
        port = dmap.server.port if args.port is None else args.port
        server = StatusServer(app, host, port)
        try:
            server.start()
        except OSError as exc:
            if rig is not None:
                rig.close()  # torque off: the arm must not stay powered without a loop
            print(f"edge-runtime run: {exc}", file=sys.stderr)
            return 2
        print(f"status: http://{host}:{server.port}/  (JSON at /status, Prometheus at /metrics)")

    current = {"ep": 0}
    done = threading.Event()

    def report() -> None:
        tty = sys.stdout.isatty()
        while not done.wait(0.5 if tty else 5.0):
            line = _status_line(run.tel, current["ep"], args.episodes)
            print("\r" + line if tty else line, end="" if tty else "\n", flush=True)

    reporter = threading.Thread(target=report, daemon=True)
    reporter.start()
    code = 0
    with stop_signals_interrupt() as got_signal:
        try:
            for k in range(args.episodes):
                if run.stop_event.is_set():
                    break
                current["ep"] = k + 1
                if rig is None:
                    run.run_episode(k)
                else:
                    from .episode import run_real_episode

                    run_real_episode(run, rig, k, round(args.episode_s * dmap.rate_hz))
        except KeyboardInterrupt:
            run.request_exit()
            code = 128 + got_signal["signum"] if "signum" in got_signal else 130
        except FATAL_FAULTS as exc:  # the loop held the arm; torque goes off below
            print(f"\nedge-runtime run: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 1
        except Exception as exc:  # a bus write that failed, on the rig: the same clean end
            if rig is None:
                raise
            print(f"\nedge-runtime run: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 1
        finally:
            if rig is not None:
                rig.close()
            done.set()
            reporter.join(timeout=1.0)
            if meter is not None:
                reading = meter.between(e0, meter.sample())
                energy = {
                    "available": True,
                    "energy_j": reading.joules - meter.idle_w * reading.seconds,
                    "idle_w": meter.idle_w,
                    "seconds": reading.seconds,
                    "power_w": reading.watts - meter.idle_w,
                }
                run.tel.set(energy=energy)
            run.tel.set(state="stopped")
            print()
            print(summary_text(run, energy))
            if args.summary_json is not None:
                try:
                    write_atomic(args.summary_json, json.dumps(summary_doc(run, energy), indent=2) + "\n")
                except OSError as exc:
                    print(
                        f"edge-runtime run: warning: {args.summary_json} not written: {exc}", file=sys.stderr
                    )
            if server is not None:
                server.stop()
    return code


if __name__ == "__main__":
    sys.exit(main())
