"""The planner where the loop meets it: `PlanWorker` (a plan off the clock, in a thread, or in the
planner's own process) and `PlanProcess` (that process). The 20 Hz loop never waits on a plan."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from ..shield import ShieldConfig
from .planner import JointPathPlanner, Plan, PlannerConfig


def _serve(conn, cancel, shield: ShieldConfig, config: PlannerConfig, lower, upper, follow_speed) -> None:
    """The planner process: one plan per request (q0, goal, estimates, sent_at), answered with its
    Plan; the budget counts from when the request was sent (time.monotonic is system-wide)."""
    planner = JointPathPlanner(shield, config, lower, upper, follow_speed)
    conn.send("ready")
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        q0, goal, estimates, sent_at = request
        budget = config.budget_s - (time.monotonic() - sent_at)
        try:
            plan = planner.plan(q0, goal, estimates, max(budget, 0.0), cancel.is_set)
        except Exception as exc:  # a planner fault is a failed plan: the detour takes over
            plan = Plan(f"error: {type(exc).__name__}: {exc}", None, 0.0, 0.0, 0)
        conn.send(plan)


class PlanProcess:
    """The planner in a process of its own, for real time. OMPL calls back into Python for every
    validity check; in a thread of the loop's process those callbacks share its interpreter lock,
    and the 20 Hz step's p99 grew 3x beside it (`profile --workload planner`). One process serves a
    whole run (it takes seconds to start: imports, the compiled geometry), one request at a time."""

    def __init__(
        self,
        shield: ShieldConfig,
        config: PlannerConfig,
        lower: np.ndarray,
        upper: np.ndarray,
        follow_speed: float | None = None,
    ):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # a fork of a process with a GL context can hang
        self.config = config
        self._conn, child = ctx.Pipe()
        self._cancel = ctx.Event()
        args = (child, self._cancel, shield, config, np.asarray(lower), np.asarray(upper), follow_speed)
        self._proc = ctx.Process(target=_serve, args=args, name="planner", daemon=True)
        self._proc.start()
        child.close()
        self._ready = False
        self._pending = False
        self.error: str | None = None  # why the process can no longer plan

    def _alive(self) -> bool:
        if self.error is None and not self._proc.is_alive():
            self.error = f"the planner process ended (exit code {self._proc.exitcode})"
        return self.error is None

    def submit(self, q0: np.ndarray, goal: np.ndarray, estimates) -> bool:
        """Send a request; False when the process cannot take one (it ended, or one is pending)."""
        if self._pending or not self._alive():
            return False
        self._cancel.clear()
        try:
            self._conn.send((np.asarray(q0), np.asarray(goal), estimates, time.monotonic()))
        except (BrokenPipeError, OSError) as exc:
            self.error = f"the planner process is gone ({type(exc).__name__})"
            return False
        self._pending = True
        return True

    def poll(self, timeout: float = 0.0) -> Plan | None:
        """The answer to the pending request, if it has come (within `timeout` seconds)."""
        while self._pending:
            try:
                if not self._conn.poll(timeout):
                    if not self._alive():
                        self._pending = False
                        return Plan(f"error: {self.error}", None, 0.0, 0.0, 0)
                    return None
                got = self._conn.recv()
            except (EOFError, OSError):
                self._alive()
                self.error = self.error or "the planner process closed its pipe"
                self._pending = False
                return Plan(f"error: {self.error}", None, 0.0, 0.0, 0)
            if got == "ready":
                self._ready = True
                continue
            self._pending = False
            return got
        return None

    @property
    def busy(self) -> bool:
        return self._pending

    def abandon(self) -> None:
        """Ask the pending search to stop, without waiting for its answer."""
        if self._pending:
            self._cancel.set()

    def cancel(self, timeout: float = 10.0) -> None:
        """End the pending plan and drop its answer."""
        if self._pending:
            self._cancel.set()
            self.poll(timeout)
            self._pending = False

    def close(self, timeout: float = 5.0) -> None:
        """Stop the process (and kill it if it does not stop within `timeout`)."""
        self.cancel(timeout)
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout)
        self._conn.close()


class PlanWorker:
    """Plans off the control thread in real time (in a `PlanProcess` when given one, else a
    thread); inline, and reproducibly, off the clock."""

    def __init__(
        self,
        planner: JointPathPlanner | None,
        realtime: bool,
        step_s: float = 0.05,
        process: PlanProcess | None = None,
    ) -> None:
        if planner is None and process is None:
            raise ValueError("a PlanWorker needs a planner or a planner process")
        self.planner, self.realtime, self.step_s, self.process = planner, realtime, step_s, process
        self._thread: threading.Thread | None = None
        self._result: Plan | None = None
        self._cancel = threading.Event()
        self._due = 0  # off the clock: polls left before the plan is handed over
        self.abandoned = False  # the pending plan's answer is to be dropped when it comes

    @property
    def busy(self) -> bool:
        if self.realtime and self.process is not None:
            return self.process.busy
        return self._thread is not None and self._thread.is_alive()

    def submit(self, q0: np.ndarray, goal: np.ndarray, estimate) -> None:
        """Ask for a plan; the caller waits until `busy` is False (an abandoned search still
        running: poll until it is)."""
        self._result = None
        self.abandoned = False
        if self.realtime and self.process is not None:
            if not self.process.submit(q0, goal, estimate):
                why = self.process.error or "a plan is still pending"
                self._result = Plan(f"error: {why}", None, 0.0, 0.0, 0)
            return
        planner = self.planner
        if planner is None:  # only a planner process was given, and it runs in real time only
            self._result = Plan("error: no planner for an off-the-clock plan", None, 0.0, 0.0, 0)
            return
        if not self.realtime:
            self._result = planner.plan(q0, goal, estimate)
            cost = self._result.checks * planner.config.check_cost_s
            self._due = math.ceil(cost / self.step_s - 1e-9)
            return
        budget = planner.config.budget_s

        self._cancel.clear()

        def work() -> None:
            try:
                self._result = planner.plan(q0, goal, estimate, budget, self._cancel.is_set)
            except Exception as exc:  # a planner fault is a failed plan: the detour takes over
                self._result = Plan(f"error: {type(exc).__name__}: {exc}", None, 0.0, 0.0, 0)

        self._thread = threading.Thread(target=work, name="planner")
        self._thread.start()

    def abandon(self) -> None:
        """Cancel the pending plan without waiting (the loop never blocks on it): the search stops
        at its next check and its answer is dropped when it comes. Off the clock it ends at once,
        as a cancelled search does in real time."""
        if self.realtime and self.process is not None:
            self.process.abandon()
        elif self.realtime:
            self._cancel.set()
        else:
            self._result, self._due = None, 0
        self.abandoned = self.busy

    def close(self, timeout: float = 10.0) -> None:
        """Stop a plan in progress and wait for its thread: OMPL calls back into Python, so the
        thread must not outlive the episode (or the interpreter)."""
        if self.process is not None:
            self.process.cancel(timeout)
        self._cancel.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._result = None
        self._due = 0
        self.abandoned = False

    def poll(self) -> Plan | None:
        """The finished plan, once (None while planning, when nothing was asked, or for an
        abandoned plan's answer, which is dropped)."""
        got = self._poll()
        if got is not None and self.abandoned:
            self.abandoned = False
            return None
        return got

    def _poll(self) -> Plan | None:
        if self.realtime and self.process is not None and self._result is None:
            return self.process.poll()
        if self.busy:
            return None
        if self._due > 0:
            self._due -= 1
            return None
        result, self._result = self._result, None
        return result
