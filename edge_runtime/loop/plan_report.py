"""What the loop tells the telemetry of a plan the stall recovery took: its time, its length, and
which way the recovery went with it (followed, a yield, a wait for a covered goal, the tuck)."""

from __future__ import annotations

from ..telemetry import Telemetry
from .recovery import StallRecovery

# how a recovery started, by what it did at once with a plan asked ahead (None: no plan, the tuck)
RECOVERY_TAKEN = {
    "followed": "following the path planned ahead",
    "wait": "waiting for the covered goal",
    "tuck": "detour via the tuck pose",
    None: "detour via the tuck pose",
}


def report_plan(tel: Telemetry, rec: StallRecovery, step: int) -> None:
    """The plan the recovery took at this step, to telemetry (counters and one event)."""
    plan = rec.plans[-1]
    tel.record_latency("planner", plan.ms)
    tel.count("plans")
    if rec.taken == "followed" and plan.wait_s > 0:
        tel.count("yields")
        tel.event(
            "plan",
            "planner",
            f"step {step}: yield: holding {plan.wait_s:.1f} s while the hazard passes, then "
            f"straight to the goal ({plan.length_rad:.2f} rad; {plan.ms:.0f} ms, {plan.checks} checks)",
        )
    elif rec.taken == "followed":
        moved = plan.goal_moved_rad
        tel.event(
            "plan",
            "planner",
            f"step {step}: {0 if plan.waypoints is None else len(plan.waypoints)} waypoints, "
            f"{plan.length_rad:.2f} rad, "
            f"{plan.ms:.0f} ms, {plan.checks} checks"
            + (f"; to a clear pose {moved:.2f} rad from the covered goal" if moved else ""),
        )
    elif rec.taken == "wait":
        tel.count("goal_waits")
        tel.event(
            "plan",
            "planner",
            f"step {step}: the goal is covered by the hazard ({plan.ms:.0f} ms); "
            f"holding {rec.config.goal_wait_steps} steps, then planning again",
        )
    else:
        tel.count("planner_fallbacks")
        tel.event("plan", "planner", f"step {step}: {plan.status} after {plan.ms:.0f} ms; tuck detour")
