"""A planned way around: a joint-space path past the hazard with OMPL, for the stall recovery.

When the barrier program holds the arm at a boundary (or the chunk pass predicts it will), the
recovery asks this planner for a path from the arm's state to the policy's goal (the scripted
policy's, or the end of the policy's current chunk when the goal is not known). The planner is
OMPL's RRT-Connect in the arm's joint space; a state is valid when
- every guard keeps a positive barrier h (a lower bound on the distance: a pass is a proof) to the
  hazard's predicted ellipsoid, at `samples` times over `horizon_s`: the centre on the estimate's
  course (`HazardEstimate.course`: the recent track's mean motion, widened by its spread; the
  velocity when there is no track), the margin grown at the estimate's rate (for `remeasure_s` while the
  hazard is tracked, since a measurement resets it; all along for a stale estimate), plus the
  shield's margin and `clearance`; near an end already closer than that (a stalled arm sits on the
  shield's boundary) the clearance asked for rises from what that end has to the full clearance
  over `escape_rad` (a funnel: the path leaves the boundary instead of sliding along it, where a
  hazard moving toward it makes the per-step shield hold the arm off the plan); when no attempt
  finds a way through the funnel, the later ones ask only what the closer end has, all along;
- every guard stays above the table (a flat ellipsoid under it, the same barrier).
Both checks run on the chunk pass's compiled geometry (`ChunkPass.evaluate`). The path is
shortened by OMPL's simplifier and followed by the recovery at its speed; every waypoint still
passes the per-step shield, so the certificate is the shield's, never the plan's.

Planning stops after `max_checks` validity checks (the same path on every machine: `evaluate`
and `run --no-realtime` are reproducible) or, in real time, after `budget_s` of wall time;
`plan_worker.PlanWorker` runs it beside the loop there (a thread, or `PlanProcess`), so the
20 Hz loop never waits on it, and the arm holds until the plan comes. Off the clock the plan is
computed at once but handed over only after the steps its checks would take at `check_cost_s`
each, so the benchmark charges that hold too. A planner that finds nothing gives status "no
path" and the recovery falls back to its tuck detour.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from pydantic import Strict

from ..configuration import bounded, check_bounds, count, dataclass_from_dict
from ..robots import so101
from ..shield import ShieldConfig
from ..shield.chunk_pass import ChunkPass, ChunkPassConfig, PredictedHazard
from ..shield.robot import RobotModel

ALGORITHMS = ("rrt-connect", "rrt", "kpiece")
TABLE_DEPTH = 5.0  # m: the table as a flat ellipsoid whose top is the table plane
TABLE_CLEARANCE = 0.005  # m: guards stay this far above the table


@dataclass(frozen=True)
class PlannerConfig:
    enabled: Annotated[bool, Strict()] = False
    algorithm: Literal["rrt-connect", "rrt", "kpiece"] = "rrt-connect"
    # per attempt (and as many again to shorten its path)
    max_checks: Annotated[int, count(10, 1_000_000)] = 3000
    attempts: Annotated[int, count(1, 100)] = 6  # seeded attempts; the shortest path is kept
    # real time: all attempts together, later ones dropped
    budget_s: Annotated[float, bounded(0, 30, open_lo=True)] = 1.0
    # m, beyond the shield's margin and the uncertainty radius
    clearance: Annotated[float, bounded(0, 0.2)] = 0.01
    # s of the hazard's predicted motion a path is checked against
    horizon_s: Annotated[float, bounded(0, 10)] = 1.5
    samples: Annotated[int, count(1, 50)] = 4  # times over the horizon
    # s: a tracked hazard's radius grows at most this long (a device map's default: the flow
    # cadence's longest stride)
    remeasure_s: Annotated[float, bounded(0, 10)] = 0.25
    # rad between the states checked on a motion
    resolution: Annotated[float, bounded(0, 0.5, open_lo=True)] = 0.03
    # Off the clock a plan reaches the arm after its checks at this cost each (rounded up to
    # control steps): the hold a real-time arm has while the planner thread works. The default is
    # above what `profile --workload planner` measures beside the loop on a 2-core laptop.
    check_cost_s: Annotated[float, bounded(0, 0.01)] = 6e-5
    # A goal the predicted hazard covers (a receding hazard come to rest near it) is replaced by
    # the nearest clear pose within this many radians of it (max over joints; 0: refuse such goals).
    goal_search_rad: Annotated[float, bounded(0, 1)] = 0.3
    goal_samples: Annotated[int, count(1, 10_000)] = 256
    # rad (max over joints) over which a path leaving an end closer than the clearance must regain
    # it; 0: the whole path only keeps what the closer end has. 1.0, not 0.2: a stalled arm beside
    # a circling hazard has its whole swept region to regain, and 0.2 rad left no way through, so
    # the flat floor let the path slide along the boundary (dev seed 3101, 36 episodes per speed:
    # circling-hazard success at 0.15 m/s 7 of 12 -> 12 of 12 with the 1 s course window)
    escape_rad: Annotated[float, bounded(0, 2)] = 1.0
    # s: the straight path to the goal after a wait of up to this long, checked against the hazard
    # where its course puts it at each state's time: taken at once when no wait is needed, and
    # instead of a way around that meets the hazard where it will be by then (one that chases a
    # receding hazard) or when none is found; 0: never wait. On dev seed 3107 (36 episodes per
    # speed, with recovery.retreat_when_lost) guard-feasible success 32/34 -> 34/34 at 0.05 m/s,
    # unchanged at 0.15, 0.3 and 0.5 m/s, no collision
    yield_max_s: Annotated[float, bounded(0, 10)] = 4.0
    yield_step_s: Annotated[float, bounded(0, 10, open_lo=True)] = 0.5  # s between the waits tried
    seed: Annotated[int, count(0, 2**31 - 1)] = 0

    def __post_init__(self) -> None:
        check_bounds(self, "planner")

    @classmethod
    def from_dict(cls, data: dict, where: str = "planner") -> PlannerConfig:
        return dataclass_from_dict(cls, data, where)


@dataclass(frozen=True)
class Plan:
    """What one planning request gave: status "found", "no path", "invalid goal" or "invalid
    start"; the path's waypoints (joint targets, start excluded) when found, how far its end lies
    from the goal asked for when that goal was covered by the hazard (rad, max over joints), and
    how long to hold before following them (a yield plan: wait for the hazard to pass, then go)."""

    status: str
    waypoints: np.ndarray | None
    length_rad: float
    ms: float
    checks: int
    goal_moved_rad: float = 0.0
    wait_s: float = 0.0  # hold this long before following the waypoints (a yield plan)

    @property
    def found(self) -> bool:
        return self.status == "found"


class JointPathPlanner:
    """RRT-Connect (or RRT, KPIECE) over the arm's joints against the predicted hazard."""

    def __init__(
        self,
        shield: ShieldConfig,
        config: PlannerConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        follow_speed: float | None = None,
        robot: RobotModel | None = None,
    ) -> None:
        """`follow_speed` (rad/s, max over joints) is how fast the recovery follows a path: with it
        the attempts stop once one no longer pays for itself (below); None runs every attempt.
        `robot`: the arm (the SO-101 by default)."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        ou.setLogLevel(ou.LogLevel.LOG_WARN)
        self.config = config
        # the chunk pass's compiled kinematics and barrier
        self.geometry = ChunkPass(shield, ChunkPassConfig(), robot or so101())
        self.margin = shield.margin
        self.lower = np.asarray(lower, dtype=float) + 0.02
        self.upper = np.asarray(upper, dtype=float) - 0.02
        self.n = len(self.lower)
        self.follow_speed = follow_speed
        self._ob, self._og, self._ou = ob, og, ou
        self._table = PredictedHazard(
            np.array([[0.0, 0.0, -TABLE_DEPTH]]),
            np.diag([50.0, 50.0, TABLE_DEPTH]),
            np.array([TABLE_CLEARANCE]),
        )
        self._hazards: list[PredictedHazard] = []
        # every row of one check (centres, shapes, margins), set per plan by `_set_hazards`
        self._rows = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0))
        self._floor = 0.0  # the lowest clearance a state may have (m, below the full clearance)
        # The funnel: ends closer than the clearance (poses, and what each has); None: flat floor.
        self._ends: tuple[np.ndarray, np.ndarray] | None = None
        self.checks = 0

    def _set_hazards(self, hazards: list[PredictedHazard]) -> None:
        """Every hazard's time samples and the table as the rows of one kernel call per check."""
        self._hazards = hazards
        parts = [*hazards, self._table]
        centers = np.ascontiguousarray(np.vstack([p.centers for p in parts]))
        shapes = np.ascontiguousarray(
            np.concatenate([np.broadcast_to(p.shape_matrix, (len(p.centers), 3, 3)) for p in parts])
        )
        margins = np.concatenate([p.margins for p in hazards] + [np.array([TABLE_CLEARANCE])])
        self._rows = (centers, shapes, margins)

    def _clearance(self, q: np.ndarray) -> float:
        """The smallest h less its margin over every guard, hazard, time sample and the table (m)."""
        centers, shapes, margins = self._rows
        h = self.geometry.evaluate_pose(q, centers, shapes)
        return float(np.min(h - margins[:, None]))

    def _floor_at(self, q: np.ndarray) -> float:
        """The clearance a state must keep: the flat floor, or inside the funnel what the nearer
        close end has, rising linearly to the full clearance `escape_rad` away from it."""
        if self._ends is None:
            return self._floor
        poses, levels = self._ends
        away = np.minimum(np.max(np.abs(poses - q), axis=1) / self.config.escape_rad, 1.0)
        return float(np.min(levels * (1.0 - away))) - 1e-3

    def _valid(self, state) -> bool:
        self.checks += 1
        q = np.fromiter((state[i] for i in range(self.n)), float, self.n)
        centers, shapes, margins = self._rows
        return self.geometry.pose_is_clear(q, centers, shapes, margins, self._floor_at(q))

    def predicted(self, estimate, margin: float) -> PredictedHazard:
        """The hazard at `samples` times over the horizon, as the chunk pass predicts it, its margin
        grown at the estimate's rate plus the planner's clearance."""
        cfg = self.config
        times = np.linspace(0.0, cfg.horizon_s, cfg.samples)
        return PredictedHazard.at_times(estimate, times, margin + cfg.clearance, cfg.remeasure_s)

    def plan(
        self,
        q0: np.ndarray,
        goal: np.ndarray,
        estimate,
        deadline_s: float | None = None,
        cancelled=lambda: False,
    ) -> Plan:
        """A path from q0 to goal against `estimate` (a HazardEstimate at the time of q0, or a
        list of them, one per hazard); `cancelled()` true ends the planning at once (the episode or
        the run is ending)."""
        t0 = time.perf_counter()
        cfg = self.config
        q0 = np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        goal = np.clip(np.asarray(goal, dtype=float), self.lower, self.upper)
        estimates = estimate if isinstance(estimate, list | tuple) else [estimate]
        self._set_hazards([self.predicted(e, self.margin) for e in estimates])
        growth = max(e.growth_mps for e in estimates)
        # The ends may lie closer than the planner's clearance (a stalled arm sits on the shield's
        # boundary): the path then only has to keep what the closer end has. A goal inside the
        # hazard grown by the shield's own margin is one the shield would never let the arm reach.
        start_clear, goal_clear = self._clearance(q0), self._clearance(goal)
        asked, moved = goal, 0.0
        if goal_clear < -(self.config.clearance + growth * self.config.horizon_s):
            near = self._clear_goal_near(goal)
            if near is None:
                return Plan("invalid goal", None, 0.0, (time.perf_counter() - t0) * 1e3, 2 + cfg.goal_samples)
            goal = near
            goal_clear, moved = self._clearance(goal), float(np.max(np.abs(goal - asked)))
        self._floor = min(0.0, start_clear, goal_clear) - 1e-3
        close = [(end, c) for end, c in ((q0, start_clear), (goal, goal_clear)) if c < 0.0]
        self._ends = None
        if close and cfg.escape_rad > 0:
            self._ends = (np.array([e for e, _ in close]), np.array([c for _, c in close]))
        limit = math.inf if deadline_s is None else deadline_s
        waited = self._yield_then_direct(q0, goal, estimates) if moved == 0.0 else None
        if waited is not None and waited[0] == 0.0:  # straight there now, clear at every state's time
            return self._yield_plan(q0, goal, waited, t0)
        best: Plan | None = None
        used = 0
        for attempt in range(cfg.attempts):  # RRT-Connect's paths vary: keep the shortest
            self.checks = 0

            def late() -> bool:
                return time.perf_counter() - t0 > limit or cancelled()

            found = self._attempt(q0, goal, cfg.seed + attempt, late)
            used += self.checks
            before = math.inf if best is None else best.length_rad
            if found is not None and found[1] < before:
                best = Plan("found", found[0], found[1], 0.0, 0)
            if best is None:
                self._ends = None  # no way through the funnel: the flat floor from now on
            if late() or self._unpaid(before, best, self.checks):
                break
        if waited is not None and (
            best is None or best.waypoints is None or not self._clear_in_time(q0, best.waypoints, estimates)
        ):
            # the way around meets the hazard where it will be by then (it chases a receding one)
            return self._yield_plan(q0, goal, (waited[0], waited[1] + used), t0)
        ms = (time.perf_counter() - t0) * 1e3
        if best is None:
            return Plan("no path", None, 0.0, ms, used)
        return Plan("found", best.waypoints, best.length_rad, ms, used, moved)

    def _yield_plan(self, q0: np.ndarray, goal: np.ndarray, waited: tuple[float, int], t0: float) -> Plan:
        length = float(np.max(np.abs(goal - q0)))
        ms = (time.perf_counter() - t0) * 1e3
        return Plan("found", goal[None].copy(), length, ms, waited[1], 0.0, waited[0])

    def _clear_in_time(self, q0: np.ndarray, waypoints: np.ndarray, estimates) -> bool:
        """Whether a found path, followed at `follow_speed` from now, keeps the planner's clearance
        from every hazard where its course puts it at each state's time, past `horizon_s` (the
        search checked the sweep up to then; states within it are not checked again, at times
        between its samples)."""
        if self.follow_speed is None:
            return True  # no timing to judge by (the yield search never runs without one)
        speed = self.follow_speed
        poses, times = [], []
        t, prev = 0.0, q0
        for w in waypoints:
            leg = float(np.max(np.abs(w - prev)))
            k = max(1, math.ceil(leg / self.config.resolution))
            for a in np.linspace(0.0, 1.0, k + 1)[1:]:
                poses.append(prev + a * (w - prev))
                times.append(t + a * leg / speed)
            t, prev = t + leg / speed, w
        later = [i for i, ti in enumerate(times) if ti > self.config.horizon_s]
        if not later:
            return True
        return (
            self._first_blocked([poses[i] for i in later], np.array([times[i] for i in later]), estimates)
            is None
        )

    def _first_blocked(self, poses, times: np.ndarray, estimates) -> int | None:
        """The index of the first pose that misses the clearance at its time, or None."""
        rows = self._timed_rows(times, estimates)
        for i, q in enumerate(poses):
            centers, shapes, margins = rows[i]
            if not self.geometry.pose_is_clear(q, centers, shapes, margins, self._floor_at(q)):
                return i
        return None

    def _yield_then_direct(self, q0: np.ndarray, goal: np.ndarray, estimates) -> tuple[float, int] | None:
        """The shortest wait (0, `yield_step_s`, ... up to `yield_max_s`) after which the straight
        path from q0 to the goal, followed at `follow_speed`, keeps the planner's clearance from
        every hazard where its course puts it at each state's time (and q0 keeps it while the arm
        waits); (wait, checks made), or None. Time-indexed, unlike the search's check against the
        whole predicted sweep: a hazard moving off the path clears it for a path that comes later."""
        cfg = self.config
        if cfg.yield_max_s <= 0 or self.follow_speed is None:
            return None
        travel = float(np.max(np.abs(goal - q0))) / self.follow_speed
        n = max(2, math.ceil(float(np.max(np.abs(goal - q0))) / cfg.resolution) + 1)
        states = q0 + np.linspace(0.0, 1.0, n)[:, None] * (goal - q0)
        waits = np.arange(0.0, cfg.yield_max_s + 1e-9, cfg.yield_step_s)
        checks = 0
        cleared_until = 0.0  # q0 was found clear at every wait tried so far
        for wait in waits:
            # holding at q0 until `wait`: checked at the times between the previous wait and this one
            hold = list(np.arange(cleared_until, wait + 1e-9, 0.25))
            poses = [q0] * len(hold) + list(states)
            blocked = self._first_blocked(
                poses, np.concatenate([hold, wait + np.linspace(0.0, travel, n)]), estimates
            )
            checks += len(poses) if blocked is None else blocked + 1
            if blocked is not None and blocked < len(hold):
                return None  # the hazard comes to the waiting arm: waiting longer is no better
            cleared_until = wait
            if blocked is None:
                return float(wait), checks
        return None

    def _timed_rows(self, times: np.ndarray, estimates) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """For each time, every hazard where its course puts it then and the table: the rows of one
        pose check."""
        per = [self.predicted_at(e, times) for e in estimates]
        out = []
        for k in range(len(times)):
            centers = np.vstack([[p.centers[k] for p in per], self._table.centers])
            shapes = np.stack([p.shape_matrix for p in per] + [self._table.shape_matrix])
            margins = np.concatenate([[p.margins[k] for p in per], [TABLE_CLEARANCE]])
            out.append((np.ascontiguousarray(centers), np.ascontiguousarray(shapes), margins))
        return out

    def predicted_at(self, estimate, times: np.ndarray) -> PredictedHazard:
        """The hazard at the given times, its margin grown as `predicted`'s."""
        cfg = self.config
        return PredictedHazard.at_times(estimate, times, self.margin + cfg.clearance, cfg.remeasure_s)

    def _unpaid(self, before: float, best: Plan | None, checks: int) -> bool:
        """Whether the attempt just made shortened the best path by less time, at `follow_speed`,
        than its checks cost at `check_cost_s` (the arm holds while they run): the next attempt
        is then not expected to pay for itself either. The first path found always gets a second
        attempt to compare with."""
        if self.follow_speed is None or best is None or not math.isfinite(before):
            return False
        saved_s = (before - best.length_rad) / self.follow_speed
        return saved_s < checks * self.config.check_cost_s

    def _clear_goal_near(self, goal: np.ndarray) -> np.ndarray | None:
        """The pose nearest to `goal` (max over joints) among `goal_samples` seeded samples within
        `goal_search_rad` of it that clear every predicted hazard with the planner's clearance."""
        cfg = self.config
        if cfg.goal_search_rad <= 0:
            return None
        rng = np.random.default_rng(cfg.seed)
        offsets = rng.uniform(-1.0, 1.0, (cfg.goal_samples, self.n))
        scale = rng.uniform(0.0, 1.0, cfg.goal_samples) ** (1.0 / self.n)  # fill the cube evenly
        offsets *= (cfg.goal_search_rad * scale / np.max(np.abs(offsets), axis=1))[:, None]
        candidates = np.clip(goal + offsets, self.lower, self.upper)
        centers, shapes, margins = self._rows
        for q in candidates[np.argsort(np.max(np.abs(candidates - goal), axis=1))]:
            if self.geometry.pose_is_clear(q, centers, shapes, margins, 0.0):
                return q
        return None

    def _attempt(self, q0: np.ndarray, goal: np.ndarray, seed: int, late) -> tuple[np.ndarray, float] | None:
        """One seeded RRT-Connect run and its shortcutting: (waypoints without the start, length)."""
        ob, og, ou = self._ob, self._og, self._ou
        cfg = self.config
        # OMPL seeds every generator it creates from one global sequence: reset it before this
        # attempt's sampler and planner exist, and the same request gives the same path in any
        # process and after any earlier plans (OMPL logs that as an error; it warns of older RNGs).
        ou.setLogLevel(ou.LogLevel.LOG_NONE)
        ou.RNG.setSeed(seed + 1)  # OMPL's seeds must be positive
        ou.setLogLevel(ou.LogLevel.LOG_WARN)
        space = ob.RealVectorStateSpace(self.n)
        bounds = ob.RealVectorBounds(self.n)
        for i in range(self.n):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(self._valid)
        si = setup.getSpaceInformation()
        si.setStateValidityCheckingResolution(cfg.resolution / space.getMaximumExtent())
        start, target = space.allocState(), space.allocState()
        start[0 : self.n] = q0.tolist()
        target[0 : self.n] = goal.tolist()
        setup.setStartAndGoalStates(start, target)
        algorithm = {"rrt-connect": og.RRTConnect, "rrt": og.RRT, "kpiece": og.KPIECE1}[cfg.algorithm]
        setup.setPlanner(algorithm(si))
        solved = setup.solve(ob.PlannerTerminationCondition(lambda: self.checks >= cfg.max_checks or late()))
        if not (solved and setup.haveExactSolutionPath()):
            return None
        cap = 2 * cfg.max_checks
        setup.simplifySolution(ob.PlannerTerminationCondition(lambda: self.checks >= cap or late()))
        states = [
            np.fromiter((s[i] for i in range(self.n)), float, self.n)
            for s in setup.getSolutionPath().getStates()
        ]
        waypoints = np.array(states[1:]) if len(states) > 1 else np.array([goal])
        length = float(sum(np.max(np.abs(b - a)) for a, b in itertools.pairwise(states)))
        return waypoints, length
