"""A run's state, shared by its episodes: the shield, the policy thread, the telemetry, the
models (`RunModels`: namer, detector, policy), the planner and render processes, halt, resume and
end. Episodes are assembled by the simulated driver (`loop.episode.SimEpisodeDriver`) or, on the
real rig, the same `EpisodeAssembly` (`real_rig.run_real_episode`).
"""

from __future__ import annotations

import threading
from functools import partial
from typing import TYPE_CHECKING

from hardware.sim.motion import CONDITIONS, SPEED

from ..bench.scenes import INITS_PER_SCENE, make_episode
from ..device_map import DeviceMap
from ..device_resolution import available_devices, resolve
from ..loop.assembly import EpisodeAssembly
from ..loop.episode import SimEpisodeDriver, deployed_config
from ..loop.plan_worker import PlanProcess
from ..loop.scheduler import ControlLoop
from ..policy.worker import PolicyWorker
from ..robots import so101_shield
from ..server.scene_view import SceneView
from ..shield import Shield
from ..telemetry import Telemetry
from .memory import limit_arenas, release_heap
from .run_log import RunLog
from .run_models import HardwareUnavailable, RunModels

if TYPE_CHECKING:
    from .dataset_recording import DatasetRecorder
    from .recording import EpisodeRecorder

IMPLEMENTED = {"barrier", "policy", "flow", "detector", "namer"}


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
        self.models = RunModels(dmap, self.tel)  # namer, detector and policy, each built once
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
            note = r.note or self.models.backend_note(name)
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
        self.models.close()
        for proc in self._plan_processes.values():
            proc.close()
        self._plan_processes.clear()
        if self.render_server is not None:
            self.render_server.close()

    @property
    def driver(self) -> SimEpisodeDriver:
        if self._driver is None:
            kin = self.shield.kin
            learned = partial(self.models.episode_policy, (kin.lower, kin.upper))
            self._driver = SimEpisodeDriver(
                self.dmap,
                self.tel,
                realtime=self.realtime,
                worker=self.worker,
                namer=self.models.namer(),
                detector=self.models.model_detector(),
                policy_factory=learned if self.models.learned else None,
                policy_takes_goal=self.models.takes_goal,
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
