"""A run's state, shared by its episodes: the shield, the policy thread, the telemetry, the models
built once (namer, detector, pi0.5), halt and resume. The simulated driver (`episode.SimEpisodeDriver`)
and the real rig's (`real_rig.run_real_episode`) both work from a `Session`.
"""

from __future__ import annotations

import os
import tempfile
import threading
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from hardware.sim.motion import CONDITIONS, SPEED

from ..bench.scenes import INITS_PER_SCENE, make_episode
from ..device_map import DeviceMap
from ..device_resolution import available_devices, resolve
from ..device_sections import policy_threads
from ..loop.assembly import EpisodeAssembly
from ..loop.episode import SimEpisodeDriver, deployed_config
from ..loop.plan_worker import PlanProcess
from ..loop.scheduler import ControlLoop
from ..policy.factory import episode_policy
from ..policy.worker import PolicyWorker
from ..robots import so101_shield
from ..server.scene_view import SceneView
from ..shield import Shield
from ..telemetry import Telemetry
from .memory import limit_arenas, release_heap
from .run_log import RunLog

if TYPE_CHECKING:
    from ..policy.pi05.runtime import Pi05Runtime
    from .dataset_recording import DatasetRecorder
    from .recording import EpisodeRecorder

IMPLEMENTED = {"barrier", "policy", "flow", "detector", "namer"}


class HardwareUnavailable(RuntimeError):
    """A backend named in the device map cannot be used on this machine."""


def is_real_rig(dmap: DeviceMap) -> bool:
    return dmap.arm.backend != "sim" or dmap.camera.backend != "sim"


class Session:
    def __init__(
        self,
        dmap: DeviceMap,
        realtime: bool,
        seed: int,
        run_log: RunLog | None,
        hazard_speed: float = SPEED,
        hazards: int = 1,
    ) -> None:
        self.dmap = dmap
        self.realtime = realtime
        self.seed = seed
        self.hazard_speed = hazard_speed  # m/s, the simulated hazard in every moving condition
        self.hazards = hazards  # simulated scenes: 2 adds a still hazard beside the sweep
        self.run_log = run_log if run_log is not None and run_log.enabled else None
        self.tel = Telemetry()
        self.scene_view = SceneView()  # the dashboard's camera panel
        self.stop_event = threading.Event()
        self.halted = False
        self.halt_switch = threading.Event()  # read by every loop at every step: no stop is lost
        self.end_switch = threading.Event()  # a stop signal came: every loop ends at its next step
        self._driver: SimEpisodeDriver | None = None
        self._assembly: EpisodeAssembly | None = None  # the real rig's episodes (the driver's in sim)
        self.summaries: list[dict] = []
        self.tel.enter_phase("loading the arm model")
        self.shield = so101_shield(dmap.shield)  # one model for the whole run; z is reset per episode
        self.flow_threads = dmap.flow_options.apply()  # OpenCV's pool is per process: set it once
        self.worker = PolicyWorker()  # one policy thread for the whole run
        # Pi05Runtime when the device map's policy is pi0.5 (compiled once per run)
        self.pi05: Pi05Runtime | None = None
        self.remote = None  # LerobotAsyncClient when the policy is served by a lerobot PolicyServer
        self.policy_server = None  # LocalPolicyServer when this run serves a local checkpoint
        self._namer = None
        self._detector = None
        # a rerun recording or a lerobot dataset
        self.recorder: EpisodeRecorder | DatasetRecorder | None = None
        self._plan_processes: dict[str, PlanProcess] = {}
        limit_arenas()
        self.render_server = None  # real time in simulation: one render process for the run
        if realtime and dmap.camera.backend == "sim" and dmap.arm.backend == "sim":
            from hardware.sim.render_process import RenderServer
            from hardware.sim.scene import SceneSpec

            self.render_server = RenderServer(warm=SceneSpec())
            self.render_server.start()  # it starts while the first scene is made
        if realtime and dmap.recovery.enabled and dmap.planner.enabled:
            self.plan_process(self.shield)  # it takes seconds to start: before the first stall

    def namer(self):
        """The hazard namer, built once per run (a VLM takes seconds to compile)."""
        from ..perception.namer import ConfiguredNamer, VlmNamer

        if self._namer is None:
            w = self.dmap.workloads
            opts = self.dmap.namer_options
            if opts.model_dir:
                self._namer = VlmNamer(opts.model_dir, w["namer"].device, opts.candidates)
            else:
                self._namer = ConfiguredNamer(opts.phrase, opts.candidates)
        return self._namer

    def model_detector(self):
        """Grounding DINO when the device map names an export (built once per run), else None."""
        from ..perception.grounding_dino import GroundingDinoDetector

        w = self.dmap.workloads
        model_dir = self.dmap.detector_options.model_dir
        if self._detector is None and model_dir:
            device = w["detector"].device
            props = self.dmap.detector_options.openvino_properties(device)
            self._detector = GroundingDinoDetector(model_dir, device, properties=props)
        return self._detector

    def load_policy(self) -> None:
        """Compile pi0.5 when the device map asks for it; HardwareUnavailable says what is missing."""
        opts = self.dmap.policy_options
        if opts.kind == "scripted":
            return
        if opts.kind == "lerobot-async":
            self.remote = self._connect_remote_policy()
            return
        if opts.kind == "lerobot":
            self.remote = self._serve_local_policy()
            return
        for key in ("export", "task"):
            if getattr(opts, key) is None:
                raise HardwareUnavailable(
                    f"{self.dmap.path}: workloads.policy.options.{key} is required for pi05"
                )
        from ..policy.pi05.runtime import Pi05Runtime, Pi05RuntimeError

        devices, _ = available_devices()
        device = resolve(self.dmap, devices)["policy"].device
        if device is None or opts.export is None:
            raise HardwareUnavailable(
                f"{self.dmap.path}: no device for the pi0.5 policy (requested and fallbacks)"
            )
        try:
            self.pi05 = Pi05Runtime(
                Path(opts.export),
                device=device,
                steps=opts.steps,
                cache_dir=None if opts.cache_dir is None else Path(opts.cache_dir),
                properties=opts.openvino_properties(device, default_threads=policy_threads()),
            )
        except (Pi05RuntimeError, OSError, ValueError) as exc:
            raise HardwareUnavailable(f"pi0.5 policy: {exc}") from None

    # control endpoints: stop halts the arm (it holds its last safe command) until resume
    def request_halt(self) -> None:
        self.halt_switch.set()
        self.halted = True
        if self.loop is not None:
            self.loop.paused = True
        self.tel.set(state="halted")

    def request_resume(self) -> None:
        self.halt_switch.clear()
        self.halted = False
        if self.loop is not None:
            self.loop.paused = False
        self.tel.set(state="running")

    def request_end(self) -> None:
        """A stop signal (Ctrl-C, SIGTERM, SIGHUP): the episode ends before its next step, the arm
        holds and the episode is logged as interrupted; the run ends after it."""
        self.end_switch.set()
        self.stop_event.set()
        self.tel.set(state="stopping")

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
        dmap = self.dmap
        if name == "detector":
            return (
                "Grounding DINO (OpenVINO)"
                if dmap.detector_options.model_dir
                else "oracle boxes from the simulator's segmentation"
            )
        if name == "namer":
            namer = dmap.namer_options
            return "VLM (OpenVINO GenAI)" if namer.model_dir else f"configured phrase {namer.phrase!r}"
        if name == "policy":
            policy = dmap.policy_options
            if policy.kind == "lerobot":
                where = self.policy_server.address if self.policy_server is not None else "127.0.0.1"
                return (
                    f"lerobot PolicyServer started here at {where} "
                    f"({policy.policy_type} {policy.pretrained}, "
                    f"{policy.actions_per_chunk} actions a chunk, on its {policy.server_device})"
                )
            if policy.kind == "lerobot-async":
                return (
                    f"lerobot PolicyServer at {policy.server} ({policy.policy_type} {policy.pretrained}, "
                    f"{policy.actions_per_chunk} actions a chunk, on its {policy.server_device})"
                )
            if policy.kind == "pi05":
                props = policy.openvino_properties(self.dmap.workloads["policy"].device, policy_threads())
                knobs = ", ".join(f"{k}={v}" for k, v in props.items() if k != "PERFORMANCE_HINT")
                return f"pi0.5 on OpenVINO ({policy.export}, {policy.steps} flow steps; {knobs})"
            return "scripted waypoint policy"
        if name == "flow":
            threads = dmap.flow_options.threads
            return f"sparse LK on the external camera, {threads or 'default'} OpenCV thread(s)"
        return ""

    def _serve_local_policy(self):
        """A local lerobot checkpoint: its PolicyServer started here on loopback, then handshaken
        as a remote one. A missing checkpoint or a server that cannot start is one line."""
        opts = self.dmap.policy_options
        for key in ("pretrained", "task"):
            if getattr(opts, key) is None:
                raise HardwareUnavailable(
                    f"{self.dmap.path}: workloads.policy.options.{key} is required for lerobot"
                )
        checkpoint = Path(opts.pretrained).expanduser()
        if not (checkpoint / "config.json").is_file():
            raise HardwareUnavailable(
                f"{self.dmap.path}: workloads.policy.options.pretrained: {checkpoint} is not a lerobot "
                "checkpoint directory (no config.json; `python scripts/lerobot_tiny_policy.py --out DIR` "
                "saves a random-weight ACT to try)"
            )
        from ..policy.lerobot_async import RemotePolicyUnavailable
        from ..policy.local_server import LocalPolicyServer

        log = Path(tempfile.gettempdir()) / f"edge-runtime-policy-server-{os.getpid()}.log"
        server = LocalPolicyServer(
            opts.python,
            round(1.0 / self.dmap.period),
            log_path=log,
            restarts=opts.server_restarts,
            threads=policy_threads(),  # one core left to the loop, as for pi0.5
        )
        self.tel.enter_phase("starting the policy server")
        try:
            server.start()
        except RemotePolicyUnavailable as exc:
            raise HardwareUnavailable(str(exc)) from None
        self.policy_server = server
        options = replace(opts.remote_options(), server=server.address, pretrained=str(checkpoint.resolve()))
        try:
            return self._connect_remote_policy(options)
        except HardwareUnavailable:
            server.stop()
            self.policy_server = None
            raise

    def _connect_remote_policy(self, options=None):
        """The lerobot PolicyServer named in the map (or started here: `options`), handshaken now:
        a server that is down is one line (exit 2), not a run of held episodes."""
        opts = self.dmap.policy_options
        for key in ("pretrained", "task"):
            if options is None and getattr(opts, key) is None:
                raise HardwareUnavailable(
                    f"{self.dmap.path}: workloads.policy.options.{key} is required for lerobot-async"
                )
        try:
            from ..policy.lerobot_async import LerobotAsyncClient, RemotePolicyUnavailable
        except ImportError as exc:
            raise HardwareUnavailable(
                f"policy lerobot-async: needs lerobot's async inference ({exc.name} is missing): "
                "pip install -e '.[remote]'"
            ) from None
        height, width = self._camera_shape()
        client = LerobotAsyncClient(options or opts.remote_options(), (height, width, 3))
        try:
            client.connect(timeout_s=max(2.0, opts.timeout_ms / 1e3))
        except RemotePolicyUnavailable as exc:
            raise HardwareUnavailable(str(exc)) from None
        return client

    def _camera_shape(self) -> tuple[int, int]:
        cam = self.dmap.camera
        return (cam.height or 480, cam.width or 640)

    def _episode_policy(self, ep, rig):
        """pi0.5 or the remote policy for the driver's episodes (when the device map asks for it)."""
        kin = self.shield.kin
        task = self.dmap.policy_options.task
        return episode_policy(task, (kin.lower, kin.upper), rig.image_feed(), self.pi05, self.remote)

    def plan_process(self, shield: Shield) -> PlanProcess:
        """The run's planner process for this shield's configuration (started once, in real time:
        its validity checks then never share the loop's interpreter)."""
        key = repr(shield.config)
        if key not in self._plan_processes:
            kin = shield.kin
            self._plan_processes[key] = PlanProcess(
                shield.config, self.dmap.planner, kin.lower, kin.upper, self.dmap.recovery.speed
            )
        return self._plan_processes[key]

    def close(self) -> None:
        """Stop the planner processes and the policy server this run started (the run is over)."""
        if self.remote is not None:
            self.remote.close()
        if self.policy_server is not None:
            self.policy_server.stop()
        for proc in self._plan_processes.values():
            proc.close()
        self._plan_processes.clear()
        if self.render_server is not None:
            self.render_server.close()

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
                policy_factory=self._episode_policy if self.pi05 or self.remote else None,
                shield=self.shield,
                halt=self.halt_switch,
                end=self.end_switch,
                plan_process=self.plan_process if self.realtime else None,
                view=self.scene_view,
                render_server=self.render_server,
            )
        return self._driver

    @property
    def assembly(self) -> EpisodeAssembly:
        """How this run's episodes are assembled: the simulated driver, or the same assembly on
        the real rig."""
        if not is_real_rig(self.dmap):
            return self.driver
        if self._assembly is None:
            self._assembly = EpisodeAssembly(
                self.dmap,
                self.tel,
                realtime=True,
                worker=self.worker,
                halt=self.halt_switch,
                end=self.end_switch,
                view=self.scene_view,
                plan_process=self.plan_process,
                shield=self.shield,
            )
        return self._assembly

    @property
    def loop(self) -> ControlLoop | None:
        """The episode's loop while it runs (and the last one after), so that halt reaches it."""
        built = self._driver if self._driver is not None else self._assembly
        return built.loop if built is not None else None

    def attach_loop(self, loop: ControlLoop) -> None:
        """The loop is built: a halt that came before it holds it from its first step."""
        loop.paused = self.halted

    def run_episode(self, index: int) -> dict:
        """Episode `index`: a new scene every episode, the six conditions in turn."""
        release_heap()  # the previous episode's world is gone by now
        self.tel.enter_phase("making the scene")
        ep = make_episode(self.seed, index * INITS_PER_SCENE, self.hazard_speed, self.hazards)
        condition = CONDITIONS[index % len(CONDITIONS)]
        self.tel.enter_phase("starting the episode")
        driver = self.driver
        driver.halted = self.halted
        self.tel.set(state="halted" if self.halted else "running")
        self.tel.start_episode({**ep.describe(), "index": index, "condition": condition})
        outcome = driver.run(
            ep,
            condition,
            deployed_config(self.dmap),
            keep_log=self.run_log is not None,
            recorder=self.recorder,
            index=index,
        )
        summary = {"episode": index, **outcome.to_dict()}
        self.tel.count("episodes")
        self.tel.count("collisions", int(outcome.collision))
        self.tel.count("contacts", int(outcome.contact))
        self.tel.count("successes", int(outcome.success))
        if self.run_log is not None:  # after the episode, off the control path
            self.run_log.write_episode(index, {**summary, **outcome.log})
        self.summaries.append(summary)
        self.tel.finish_episode(summary)
        if outcome.interrupted:
            raise KeyboardInterrupt
        return summary
