"""Stall recovery: when the barrier program holds the arm at a boundary, take a way around.

A per-step barrier filter only corrects the next command. Against a hazard beside the forearm of a
5-joint arm it can settle at a boundary equilibrium: the program is feasible, one or two rows are
active, and the arm barely moves (a CBF deadlock). `StallRecovery` notices that from the program's
own result and replaces the policy's nominal with a short detour; the barrier program still filters
every command of the detour, so the certificate is unchanged.

Detection: a barrier row is active and the filtered step achieves less than `progress_min` of the
nominal step (its projection on the nominal direction; negative when pushed back), for
`stall_steps` consecutive steps; or, over the last `stall_window` steps, the arm achieved less than
`progress_min` of the progress they asked for in all, with a row active on at least half of them.
The window catches a crawl: a hazard circling beside the arm lets a step through now and then,
which restarts the consecutive count, while the arm creeps on at a fraction of the policy's speed
until the episode runs out.

The detour, each leg at `speed` (rad/s, max over joints):
1. tuck: the joints that `tuck` names go to the tuck pose (upright, close to the base); the pan and
   wrist roll stay;
2. swing: the pan joint turns, in the direction the policy was turning, to `swing_margin` past the
   hazard's bearing from the base (plus its angular half-width), unless it is past it already; a
   moving hazard is swung past where its velocity puts it at the end of the detour, if farther;
3. hand back: the policy gets a fresh chunk from the new state.
A waypoint the arm gets no closer to for 1 s (the barrier program holds it off) is skipped, and a
recovery that has not finished after `max_steps` hands back as well. Waypoints stay 0.02 rad inside
the joint limits. After a hand-back, stalls
are not counted for `cooldown_steps`.

With a planner (`planner` in the device map, edge_runtime/planner.py), the detour is a planned
path instead: from the stalled state to the policy's goal, or to where its chunk was heading,
planned with OMPL against every guard and the hazard's predicted motion. The arm holds while the
plan is computed (off the control thread, within a budget); when no path is found it takes the tuck
detour above, and the fallback is counted. A planned waypoint the arm gets no closer to for
`replan_steps` (the hazard moved into the path, or turned where the plan extrapolated it straight)
is planned again from where the arm is, against the hazard as it is now, up to `replans` times per
recovery (0 by default); each replan holds the arm as the first plan did and restarts the
`max_steps` count. Whatever `replans` says, a stuck path is planned again, up to
`course_replans` times per recovery, when the hazard is farther than `course_error_m` from where
the course of the estimate the plan was made against puts it by now: the plan's premise failed
(a circling hazard taken for a straight one before its track showed the turn). A goal the
predicted hazard covers even after the planner's search for a clear pose near it (a receding
hazard come to rest there) is waited for: the arm holds `goal_wait_steps` and the path is
planned again against the newest estimate, up to `goal_waits` times per recovery, before the
tuck detour runs (a hazard that moves on leaves the goal free, and the tuck would only take the
arm away from it). A path that ends at such a clear pose near the goal is, on arrival
(`reach_goal`), one of those waits too: the arm holds there and the goal itself is planned for
again, instead of handing the policy a state beside the hazard that its data never showed.

Planning ahead: a stall takes `stall_steps` (or a full `stall_window`) to confirm, and a plan
takes a few steps more. Once the last `plan_ahead` steps alone look like a stall (too little
progress, a row active on at least half of them), the path is asked for at once, while the arm is
still under the policy; when the stall is confirmed the recovery takes that plan (or waits for
the rest of it) instead of starting a new one. A suspicion that lapses (the arm makes progress
again) cancels the plan; so does a plan whose start the arm has left by more than
`plan_ahead_tol` or that has waited `stall_steps` since it came back.

Another arm needs its own tuck pose: a pose whose guards are all close to the pan axis and high
above the table (`tuck` in the device map's `recovery` section, radians per joint, null to keep).
"""

from __future__ import annotations

import math

import numpy as np

from .plan_worker import PlanWorker
from .planner import Plan
from .recovery_config import RecoveryConfig


class StallRecovery:
    """Watches each filtered step; while recovering, supplies the nominal target instead of the policy."""

    def __init__(
        self,
        config: RecoveryConfig,
        n_joints: int,
        dt: float,
        pan_origin=(0.0, 0.0),
        pan_sign: float = 1.0,
        pan_offset: float = 0.0,
        limits: tuple[np.ndarray, np.ndarray] | None = None,
        planner: PlanWorker | None = None,
    ) -> None:
        """`pan_origin` is where the pan axis meets the table; the arm's world bearing about it is
        `pan_offset + pan_sign * q[0]` (the SO-101's pan turns clockwise seen from above)."""
        if len(config.tuck) != n_joints:
            raise ValueError(f"recovery.tuck has {len(config.tuck)} entries for a {n_joints}-joint arm")
        self.config = config
        self.dt = dt
        self.pan_origin = np.asarray(pan_origin, dtype=float)
        self.pan_sign, self.pan_offset = math.copysign(1.0, pan_sign), float(pan_offset)
        self.limits = None if limits is None else (np.asarray(limits[0]) + 0.02, np.asarray(limits[1]) - 0.02)
        self._best = math.inf  # closest approach to the current waypoint
        self._since_best = 0
        self.waypoints: list[np.ndarray] = []
        self.stalled_for = 0
        # the last steps (stall_window, plan_ahead): the progress each asked for and made, and
        # whether a row held
        self._window = np.zeros((max(config.stall_window, config.plan_ahead, 1), 3))
        self._filled = 0
        self.cooldown = 0
        self.steps_in = 0
        self.recoveries = 0
        self.handed_back = False  # set for one step when a detour ends: the policy restarts
        self.planner = planner
        self.planning = False  # a plan was asked for and has not come back yet
        self._fallback: tuple = ()  # the tuck detour's arguments, should the plan fail
        self.plans: list[Plan] = []  # this episode's plans (bounded by its recoveries)
        # what this recovery did with its last plan: "followed" (a stuck one is replanned), "wait", "tuck"
        self.taken: str | None = None
        self.fallbacks = 0  # plans that found nothing: the tuck detour ran instead
        self.goal: np.ndarray | None = None  # the policy's goal, where known (a planner's target)
        self._plan_goal = np.zeros(n_joints)  # this recovery's planned-for goal (set by `start`)
        self.replans = 0  # this recovery's replans
        self.waiting = 0  # steps left to hold for a covered goal before planning again
        self._goal_waits_left = 0
        self.goal_waits = 0  # this episode's waits for a covered goal
        self.yields = 0  # this episode's yield plans (a wait, then the straight path)
        # a plan asked for before the stall was confirmed: its start, goal, age (steps since it
        # came back) and the plan (None while it is computed)
        self._ahead: tuple[np.ndarray, np.ndarray] | None = None
        self._ahead_plan: Plan | None = None
        self._ahead_age = 0
        self.ahead_taken = 0  # this episode's recoveries that started from a plan asked ahead
        self.ahead_dropped = 0  # ... and plans asked ahead that were cancelled or went stale
        self._resubmit = False  # a plan is due once the planner has dropped an abandoned one
        self._clock = 0  # control steps seen (observed or recovering)
        self._asked: tuple = (None, 0)  # the hazard estimate the last plan was asked against, and when
        self.course_replans = 0  # this recovery's replans for a hazard off its predicted course
        self._short = False  # the path followed ends at a clear pose near a covered goal

    @property
    def _worker(self) -> PlanWorker:
        """The planner, in the states that only a recovery with one reaches."""
        if self.planner is None:
            raise RuntimeError("this recovery has no planner")
        return self.planner

    @property
    def active(self) -> bool:
        return bool(self.waypoints) or self.planning or self.waiting > 0

    def reset(self) -> None:
        self.waypoints.clear()
        self.stalled_for = self.cooldown = self.steps_in = self._filled = 0
        self.handed_back = False
        self.planning = False
        self.plans = []
        self.taken = None
        self.fallbacks = 0
        self.replans = 0
        self.waiting = self.goal_waits = self.yields = 0
        self._ahead, self._ahead_plan, self._ahead_age = None, None, 0
        self.ahead_taken = self.ahead_dropped = 0
        self._resubmit = False
        self._asked, self.course_replans, self._short = (None, 0), 0, False

    def observe(self, q: np.ndarray, nominal: np.ndarray, sent: np.ndarray, active_rows: bool) -> bool:
        """After a policy step: True when this step completes a stall (a detour should start)."""
        self._clock += 1
        if not self.config.enabled or self.active:
            return False
        if self.planner is not None and self._worker.abandoned:
            self._worker.poll()  # drains an abandoned plan's answer
        if self.cooldown > 0:
            self.cooldown -= 1
            return False
        want = nominal - q
        norm2 = float(want @ want)
        if norm2 < (0.05 * self.config.speed * self.dt) ** 2:  # at the policy's target: no stall
            self.stalled_for = self._filled = 0
            self._drop_ahead()
            return False
        progress = float((sent - q) @ want) / norm2
        if not active_rows:
            self.stalled_for = 0
        else:
            self.stalled_for = self.stalled_for + 1 if progress < self.config.progress_min else 0
        self._record(math.sqrt(norm2), min(progress, 1.0), active_rows)
        if self._ahead is not None:
            self._age_ahead(q)
        return self.stalled_for >= self.config.stall_steps or self._crawling()

    def _record(self, asked: float, progress: float, active_rows: bool) -> None:
        """Add this step to the window."""
        n = len(self._window)
        self._window[self._filled % n] = asked, progress * asked, active_rows
        self._filled += 1

    def _stalling(self, m: int) -> bool:
        """Whether the last m steps made too little progress, a row active on half of them."""
        n = len(self._window)
        if m < 1 or self._filled < m or m > n:
            return False
        start = (self._filled - m) % n  # the ring's last m rows: one slice, or two across its end
        sums = self._window[start : start + m].sum(axis=0)
        if start + m > n:
            sums += self._window[: start + m - n].sum(axis=0)
        asked_sum, made, rows = sums
        return rows >= 0.5 * m and made < self.config.progress_min * asked_sum

    def _crawling(self) -> bool:
        """True when the full window made too little progress."""
        n = self.config.stall_window
        return n > 0 and self._stalling(n)

    @property
    def wants_plan_ahead(self) -> bool:
        """Whether the loop should ask for a path now: the last `plan_ahead` steps look like a
        stall, a planner is attached and no plan asked ahead is held or pending."""
        m = self.config.plan_ahead
        return bool(
            self.planner is not None
            and m > 0
            and self._ahead is None
            and not self._worker.busy
            and self.ready
            and (self.stalled_for >= m or self._stalling(m))
        )

    def plan_ahead(self, q: np.ndarray, goal: np.ndarray, estimate) -> None:
        """Ask for the path a confirmed stall would ask for, from here, before it is confirmed."""
        self._ahead = (np.array(q, dtype=float), np.array(goal, dtype=float))
        self._ahead_plan, self._ahead_age = None, 0
        self._ask(q, goal, estimate)

    def _age_ahead(self, q: np.ndarray) -> None:
        """Poll a plan asked ahead; cancel it once the suspicion lapses, the arm has left its start
        or it has waited too long since it came back."""
        if self._ahead is None:
            return
        start = self._ahead[0]
        if self._ahead_plan is None:
            self._ahead_plan = self._worker.poll()
        else:
            self._ahead_age += 1
        lapsed = self.stalled_for == 0 and not self._stalling(self.config.plan_ahead)
        left = float(np.max(np.abs(q - start))) > self.config.plan_ahead_tol
        if lapsed or left or self._ahead_age > self.config.stall_steps:
            self._drop_ahead()

    def _drop_ahead(self) -> None:
        if self._ahead is None:
            return
        if self._ahead_plan is None:
            self._worker.abandon()  # the search stops; the loop does not wait for it
        self._ahead, self._ahead_plan, self._ahead_age = None, None, 0
        self.ahead_dropped += 1

    @property
    def phase(self) -> str:
        """What the recovery is doing, for the per-step log: "planning", "waiting" (a covered
        goal), "following" (a path or the tuck detour), or "policy" (none running)."""
        if not self.active:
            return "policy"
        return "planning" if self.planning else "waiting" if self.waiting > 0 else "following"

    @property
    def ready(self) -> bool:
        """Whether a detour may start now (enabled, none running, out of the cooldown)."""
        return self.config.enabled and not self.active and self.cooldown == 0

    def start(
        self,
        q: np.ndarray,
        nominal: np.ndarray,
        hazard_center: np.ndarray,
        hazard_radius: float,
        hazard_velocity: np.ndarray | None = None,
        estimate=None,
        goal: np.ndarray | None = None,
    ) -> None:
        """Start a detour from the stalled state (q) toward where the policy was heading: a planned
        path to `goal` against `estimate` when a planner is attached, else (or when it finds
        nothing) the tuck detour. A moving hazard is swung past where it will be when the detour
        ends, if that is farther along."""
        self.recoveries += 1
        self.steps_in = 0
        self.stalled_for = self._filled = 0
        self._best, self._since_best = math.inf, 0
        self.replans = self.course_replans = 0
        self.taken = None
        self._short = False
        self.waiting, self._goal_waits_left = 0, self.config.goal_waits
        if self.planner is not None and estimate is not None and goal is not None:
            self._fallback = (q.copy(), np.array(nominal), hazard_center, hazard_radius, hazard_velocity)
            self._plan_goal = np.array(goal, dtype=float)
            self.waypoints = []
            ahead = self._ahead
            if ahead is not None and float(np.max(np.abs(ahead[0] - q))) <= self.config.plan_ahead_tol:
                self._plan_goal = ahead[1]
                self.ahead_taken += 1
                plan, self._ahead, self._ahead_plan = self._ahead_plan, None, None
                if plan is None:
                    self.planning = True  # the search asked ahead is still running: wait for it
                else:
                    self._take_plan(plan)
                return
            self._drop_ahead()
            self.planning = True
            if self._worker.busy:  # an abandoned search is still ending: ask once it has
                self._resubmit = True
            else:
                self._ask(q, goal, estimate)
            return
        self._drop_ahead()
        self._tuck_detour(q, nominal, hazard_center, hazard_radius, hazard_velocity)

    def retreat(self, q: np.ndarray) -> np.ndarray:
        """One speed-capped step from q toward the tuck pose (the joints `tuck` names; the others
        stay): where the arm goes while the hazard estimate is too uncertain to move by."""
        cfg = self.config
        tuck = np.array([q[j] if v is None else v for j, v in enumerate(cfg.tuck)], dtype=float)
        if self.limits is not None:
            tuck = np.clip(tuck, *self.limits)
        delta = tuck - q
        scale = float(np.max(np.abs(delta))) / (cfg.speed * self.dt)
        return q + (delta / scale if scale > 1.0 else delta)

    def _tuck_detour(self, q, nominal, hazard_center, hazard_radius, hazard_velocity) -> None:
        cfg = self.config
        tuck = np.array([q[j] if v is None else v for j, v in enumerate(cfg.tuck)], dtype=float)
        turn = float(nominal[0] - q[0])
        centers = [np.asarray(hazard_center[:2], dtype=float)]
        if hazard_velocity is not None and np.any(hazard_velocity[:2]):
            # the tuck, a swing of up to a quarter turn, and a second for the hand-back
            duration = float(np.max(np.abs(tuck - q))) / cfg.speed + math.pi / 2 / cfg.speed + 1.0
            centers.append(centers[0] + duration * np.asarray(hazard_velocity[:2], dtype=float))
        bearings, half_widths = [], []
        for c in centers:
            rel = c - self.pan_origin
            # the hazard's bearing as a pan angle, wrapped next to the arm's own (q[0])
            pan = self.pan_sign * (math.atan2(rel[1], rel[0]) - self.pan_offset)
            bearings.append(q[0] + math.remainder(pan - q[0], 2 * math.pi))
            half_widths.append(math.atan2(hazard_radius, max(float(np.linalg.norm(rel)), 1e-3)))
        direction = math.copysign(1.0, turn if abs(turn) > 1e-6 else bearings[0] - q[0])
        past = direction * max(
            direction * b + w + cfg.swing_margin for b, w in zip(bearings, half_widths, strict=True)
        )
        self.waypoints = [tuck]
        if (past - q[0]) * direction > 0:
            swung = tuck.copy()
            swung[0] = past
            self.waypoints.append(swung)
        if self.limits is not None:  # a waypoint past a joint limit would never be reached
            self.waypoints = [np.clip(w, *self.limits) for w in self.waypoints]

    def _take_plan(self, plan: Plan) -> None:
        """A finished plan: follow it, or fall back to the tuck detour when it found nothing."""
        self.planning = False
        self.plans.append(plan)
        self._best, self._since_best = math.inf, 0
        self._short = plan.found and plan.goal_moved_rad > 0.0
        if plan.found and plan.waypoints is not None:
            self.taken = "followed"
            self.waypoints = [np.asarray(w, dtype=float) for w in plan.waypoints]
            if self.limits is not None:
                self.waypoints = [np.clip(w, *self.limits) for w in self.waypoints]
            if plan.wait_s > 0:  # a yield plan: hold while the hazard passes, then follow
                self.yields += 1
                self.waiting = math.ceil(plan.wait_s / self.dt - 1e-9)
        elif plan.status == "invalid goal" and self._goal_waits_left > 0:
            self._wait_for_goal()
        else:
            self.taken = "tuck"
            self.fallbacks += 1
            self._tuck_detour(*self._fallback)

    def _wait_for_goal(self) -> None:
        """Hold `goal_wait_steps`, then plan for this recovery's goal again (a covered goal)."""
        self.taken = "wait"
        self._short = False
        self.waypoints = []
        self._goal_waits_left -= 1
        self.goal_waits += 1
        self.waiting = self.config.goal_wait_steps

    def target(self, q: np.ndarray, estimate=None) -> np.ndarray:
        """The detour's next joint target (speed-capped, toward the current waypoint); the arm
        holds where it is while a plan is computed. `estimate` is the hazard as it is now (one
        estimate or a list), for a replan when a planned path gets stuck."""
        cfg = self.config
        self.steps_in += 1
        self._clock += 1
        if self.planning:
            plan = self._worker.poll()
            if self._resubmit:  # an abandoned search was ending: ask now, from where the arm is
                if self._worker.busy:
                    return q.copy()
                self._resubmit = False
                if estimate is not None:
                    self._ask(q, self._plan_goal, estimate)
                    return q.copy()
                self.planning = False  # nothing to plan against: the tuck detour
                self.fallbacks += 1
                self._tuck_detour(*self._fallback)
            elif plan is None:
                return q.copy()
            else:
                self._take_plan(plan)
        if self.waiting > 0:
            self.waiting -= 1
            if self.waiting == 0:
                if self.waypoints:  # a yield plan's wait is over: its path starts now
                    self.steps_in = 0
                else:
                    self._plan_again(q, estimate)
            return q.copy()
        while self.waypoints:
            gap = float(np.max(np.abs(self.waypoints[0] - q)))
            # Closer by a share of the steps asked since the best approach, or held off: an arm
            # the barrier lets creep a milliradian a step behind a hazard moving along its path is
            # not following it.
            asked = cfg.follow_progress * min(self._best, cfg.speed * self.dt) * (self._since_best + 1)
            if gap < self._best - max(1e-3, asked):
                self._best, self._since_best = gap, 0
            else:
                self._since_best += 1
            if self._since_best >= cfg.replan_steps:
                why = self._replan_reason(estimate)
                if why is not None:
                    self._replan(q, estimate, why)
                    return q.copy()
            # reached, or no closer for a second (the barrier program holds it off): move on
            if gap >= cfg.waypoint_tol and self._since_best < 20:
                break
            self.waypoints.pop(0)
            self._best, self._since_best = math.inf, 0
        if not self.waypoints and self._short and cfg.reach_goal and self._goal_waits_left > 0:
            self._wait_for_goal()  # at the clear pose near a covered goal: the goal itself next
            return q.copy()
        if not self.waypoints or self.steps_in > cfg.max_steps:
            self.finish()
            return q.copy()
        delta = self.waypoints[0] - q
        scale = float(np.max(np.abs(delta))) / (cfg.speed * self.dt)
        return q + (delta / scale if scale > 1.0 else delta)

    def _replan_reason(self, estimate) -> str | None:
        """Why a stuck planned path is planned again: "stuck" within the `replans` budget, or
        "course" (the hazard left the course the plan assumed) within `course_replans`; None."""
        if self.taken != "followed" or estimate is None:
            return None
        if self.replans - self.course_replans < self.config.replans:
            return "stuck"
        if self.course_replans < self.config.course_replans and self._off_course(estimate):
            return "course"
        return None

    def _plan_again(self, q: np.ndarray, estimate) -> None:
        """After a wait for a covered goal: plan against the newest estimate (none: the tuck)."""
        if estimate is None:
            self.fallbacks += 1
            self._tuck_detour(*self._fallback)
            return
        self._submit(q, estimate)

    def _replan(self, q: np.ndarray, estimate, why: str = "stuck") -> None:
        """A new path from where the arm is held, against the hazard as it is now."""
        self.replans += 1
        self.course_replans += why == "course"
        self._submit(q, estimate)

    def _submit(self, q: np.ndarray, estimate) -> None:
        """Ask for a path from q to this recovery's goal; the arm holds until it comes, and the
        `max_steps` count starts over."""
        self.steps_in = 0
        self.waypoints = []
        self._best, self._since_best = math.inf, 0
        self.planning = True
        self._ask(q, self._plan_goal, estimate)

    def _ask(self, q: np.ndarray, goal: np.ndarray, estimate) -> None:
        """Submit a plan, keeping what it was asked against (`_off_course`)."""
        self._asked = (estimate, self._clock)
        self._worker.submit(q, goal, estimate)

    def _off_course(self, estimate) -> bool:
        """Whether a hazard is now farther than `course_error_m` from where the course of the
        estimate the plan was asked against put it by now (the plan's premise failed)."""
        then, asked_at = self._asked
        if then is None or estimate is None:
            return False
        was = then if isinstance(then, list | tuple) else [then]
        now = estimate if isinstance(estimate, list | tuple) else [estimate]
        if len(was) != len(now):
            return True
        elapsed = np.array([(self._clock - asked_at) * self.dt])
        return any(
            float(np.linalg.norm(a.course(elapsed)[0][0] - b.ellipsoid.center)) > self.config.course_error_m
            for a, b in zip(was, now, strict=True)
        )

    def close(self) -> None:
        """End a plan in progress (the episode is over)."""
        if self.planner is not None:
            self._worker.close()
        self.planning = self._resubmit = False

    def finish(self) -> None:
        self.waypoints.clear()
        self.planning = False
        self.waiting = 0
        self.cooldown = self.config.cooldown_steps
        self.handed_back = True
