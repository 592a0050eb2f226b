"""The parts a control loop is assembled from, the same on the simulated and the real rig: the
loop's configuration from the device map, the flow tracker, the stall recovery and the pan frame
it swings about, and the telemetry a perception fault or a hazard leaving the view writes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..bench.scenes import probe_shield
from ..device_map import DeviceMap
from ..shield import Shield
from ..telemetry import Telemetry
from .plan_worker import PlanWorker
from .recovery import RecoveryConfig, StallRecovery
from .scheduler import LoopConfig


def loop_config(dmap: DeviceMap, realtime: bool, hazard_stride: int, uncertainty: bool) -> LoopConfig:
    """The loop's configuration from the device map: the same for simulated and real episodes."""
    flow = dmap.flow_options
    return LoopConfig(
        period=dmap.period,
        realtime=realtime,
        hazard_stride=hazard_stride,
        extrapolate=uncertainty and dmap.uncertainty.extrapolate,
        prefetch=dmap.policy_options.prefetch(),
        hazard_min_stride=min(flow.min_stride, hazard_stride),
        hazard_travel=1e-3 * flow.travel_mm,
    )


def flow_tracker(dmap: DeviceMap):
    """The tracker, its displacement gate at the fastest hazard the uncertainty model assumes."""
    from ..perception.flow import FlowConfig, FlowTracker

    base = FlowConfig()
    unc = dmap.uncertainty
    return FlowTracker(
        replace(base, max_speed=max(base.max_speed, 1.2 * unc.max_speed)) if unc.enabled else base
    )


def recovery_progress(recovery: StallRecovery | None) -> float | None:
    """The progress share below which a chunk counts as stalled, where a recovery can act on it."""
    return None if recovery is None else recovery.config.progress_min


def make_recovery(dmap: DeviceMap, shield: Shield | None, planner: PlanWorker | None = None) -> StallRecovery:
    rc = dmap.recovery if dmap.recovery.enabled else RecoveryConfig(enabled=True)
    kin = (shield or probe_shield()).kin
    return StallRecovery(
        replace(rc, enabled=True),
        kin.n,
        dmap.period,
        *pan_frame(shield),
        limits=(kin.lower, kin.upper),
        planner=planner,
    )


def perception_fault(tel: Telemetry, why: str) -> None:
    """A frame the tracker cannot trust: counted, shown in /status, and the estimate goes stale."""
    tel.count("perception_faults")
    tel.event("perception_fault", "flow", f"{why}; the estimate is held and its radius grows")


def hazard_left_view(tel: Telemetry, why: str) -> None:
    """The hazard went out through the image border: counted, shown in /status and the events."""
    tel.count("hazard_left_view")
    tel.event("hazard_left_view", "flow", why)


def pan_frame(shield: Shield | None) -> tuple[tuple[float, float], float, float]:
    """From the model: where the pan axis stands (the shoulder body's origin), and how the arm's
    world bearing about it follows the pan joint (bearing = offset + sign * pan)."""
    kin = (shield or probe_shield()).kin
    kin.update(np.zeros(kin.n))
    origin = kin.data.xpos[kin.body_id("shoulder")][:2].copy()

    def bearing(pan: float) -> float:
        q = np.zeros(kin.n)
        q[0] = pan
        kin.update(q)
        rel = kin.end_effector()[0][:2] - origin
        return float(np.arctan2(rel[1], rel[0]))

    b0 = bearing(0.0)
    sign = float(np.sign(np.remainder(bearing(0.1) - b0 + np.pi, 2 * np.pi) - np.pi))
    return (float(origin[0]), float(origin[1])), sign, b0
