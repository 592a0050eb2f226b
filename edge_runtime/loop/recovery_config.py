"""The stall recovery's configuration (`recovery` in the device map): when a stall is declared,
the tuck detour's pose and speed, and how a planned detour is asked for, followed and planned
again (`loop.recovery` says what each does)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from pydantic import Field, Strict

from ..configuration import bounded, check_bounds, count, dataclass_from_dict

# SO-101 (lerobot's joint order): upper arm back, forearm folded up, wrist level. Every guard is
# then within 10 cm of the pan axis and over 20 cm above the table.
SO101_TUCK: tuple[float | None, ...] = (None, -0.3, -1.45, 0.0, None)


@dataclass(frozen=True)
class RecoveryConfig:
    enabled: Annotated[bool, Strict()] = False
    tuck: Annotated[
        tuple[Annotated[float, bounded(-10, 10)] | None, ...], Field(min_length=1, max_length=16)
    ] = SO101_TUCK
    progress_min: Annotated[float, bounded(0, 1, open_lo=True)] = 0.25
    stall_steps: Annotated[int, count(1, 10_000)] = 10
    # steps (0.5 s at 20 Hz); 0: consecutive steps only. 10, not 20: a tracked hazard's radius
    # shrinks at each measurement and lets a step through, so a crawl restarted the consecutive
    # count and took the whole second to show (dev seeds 3103 and 3105 at 0.05 m/s, 70 blocked
    # episodes: success 65 -> 66 of 70, median time 1.94x / 2.27x -> 1.76x / 1.92x unshielded)
    stall_window: Annotated[int, count(0, 10_000)] = 10
    # rad/s (max over joints), within the SO-101's 4 deg a step at 20 Hz (1.4 rad/s). 1.2, not the
    # policy's 0.8: on dev seed 3101 (36 episodes) blocked scenes took a median 4.18 s against 4.78 s,
    # same success, no collision; the shield still filters every step of the detour.
    speed: Annotated[float, bounded(0, 10, open_lo=True)] = 1.2
    swing_margin: Annotated[float, bounded(0, 3.2, open_lo=True)] = 0.3
    waypoint_tol: Annotated[float, bounded(0, 1, open_lo=True)] = 0.03
    # share of the steps asked toward a waypoint that counts as getting closer (0: any 1 mrad). Off:
    # 0.2 on dev seeds 3103/3105 at 0.05 m/s kept blocked success (43/48, 44/46) and was slower
    follow_progress: Annotated[float, bounded(0, 1)] = 0.0
    max_steps: Annotated[int, count(1, 100_000)] = 100
    cooldown_steps: Annotated[int, count(1, 100_000)] = 20
    replan_steps: Annotated[int, count(1, 10_000)] = 10
    # off: on fresh seed 2069 replanning cost more episodes than it saved
    replans: Annotated[int, count(0, 100)] = 0
    # A stuck planned path is planned again, whatever `replans` says, up to `course_replans` times
    # per recovery, when the hazard is farther than `course_error_m` from where the course the plan
    # was made against puts it by now (a circling hazard taken for a straight one before its
    # track showed the turn, a shuttling one that reversed): the plan's premise failed.
    course_error_m: Annotated[float, bounded(0, 1, open_lo=True)] = 0.02
    course_replans: Annotated[int, count(0, 100)] = 2
    # A path that ends at a clear pose near a covered goal (the planner's `goal_search_rad`): on
    # arrival, wait `goal_wait_steps` and plan for the goal itself (from the `goal_waits` budget)
    # instead of handing the policy a state next to the hazard it was never shown.
    reach_goal: Annotated[bool, Strict()] = True
    goal_wait_steps: Annotated[int, count(1, 10_000)] = 10  # a covered goal: hold this long, then plan again
    goal_waits: Annotated[int, count(0, 100)] = 6  # ... this many times per recovery, then the tuck detour
    # steps of a suspected stall before the path is asked for; 0: off
    plan_ahead: Annotated[int, count(0, 10_000)] = 0
    # rad (max over joints) the arm may creep meanwhile
    plan_ahead_tol: Annotated[float, bounded(0, 1, open_lo=True)] = 0.1
    # A hazard estimate too uncertain to follow the policy by: go to the tuck pose (at `speed`)
    # instead of standing where the hazard was lost; a hazard lost beside the arm walks into a
    # still arm (seeds 2127 and 2129 at 0.15 m/s; both replayed without contact). On dev seed 3107
    # (36 episodes per speed) it changed no guard-feasible outcome.
    retreat_when_lost: Annotated[bool, Strict()] = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "tuck", tuple(self.tuck))
        check_bounds(self, "recovery")

    @classmethod
    def from_dict(cls, data: dict, where: str = "recovery") -> RecoveryConfig:
        return dataclass_from_dict(cls, data, where)
