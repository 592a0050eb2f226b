"""The models a run builds once and lends every episode: the hazard namer, the detector, and the
policy (pi0.5 compiled here, or a lerobot PolicyServer: one this run starts for a local checkpoint,
or one elsewhere), each loaded on first use; a part that cannot load is one line
(`HardwareUnavailable`), not a run of held episodes."""

from __future__ import annotations

import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from ..device_map import DeviceMap
from ..device_resolution import available_devices, resolve
from ..device_sections import policy_threads
from ..telemetry import Telemetry

if TYPE_CHECKING:
    from ..policy.pi05.runtime import Pi05Runtime


class HardwareUnavailable(RuntimeError):
    """A backend named in the device map cannot be used on this machine."""


class RunModels:
    def __init__(self, dmap: DeviceMap, telemetry: Telemetry) -> None:
        self.dmap, self.tel = dmap, telemetry
        self.pi05: Pi05Runtime | None = None
        self.remote = None  # LerobotAsyncClient when the policy is served by a lerobot PolicyServer
        self.policy_server = None  # LocalPolicyServer when this run serves a local checkpoint
        self._namer = None
        self._detector = None

    @property
    def learned(self) -> bool:
        """Whether a learned policy is loaded (else the scripted one drives)."""
        return self.pi05 is not None or self.remote is not None

    @property
    def takes_goal(self) -> bool:
        """Whether the loaded policy is given each episode's goal (a goal-conditioned checkpoint),
        so that a stall recovery heads for that goal too."""
        return self.remote is not None and self.remote.options.layout.goal

    def episode_policy(self, joint_limits, ep):
        """The learned policy for one episode (the server's client, else pi0.5), given its goal."""
        from ..policy.factory import episode_policy

        task = self.dmap.policy_options.task
        return episode_policy(task, joint_limits, self.pi05, self.remote, ep.q_goal)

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

    def backend_note(self, name: str) -> str:
        """What runs the workload, in words (for the device table)."""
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
        from ..policy.lerobot_async import ObservationLayout, RemotePolicyUnavailable
        from ..policy.local_server import LocalPolicyServer

        try:
            layout, camera_key = ObservationLayout.of_checkpoint(checkpoint)
        except ValueError as exc:
            raise HardwareUnavailable(
                f"{self.dmap.path}: workloads.policy.options.pretrained: {exc}"
            ) from None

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
        options = replace(
            opts.remote_options(),
            server=server.address,
            pretrained=str(checkpoint.resolve()),
            layout=layout,
            camera_key=camera_key or opts.camera_key,
        )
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

    def close(self) -> None:
        """Stop the policy server this run started and its client (the run is over)."""
        if self.remote is not None:
            self.remote.close()
        if self.policy_server is not None:
            self.policy_server.stop()
