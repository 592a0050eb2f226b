"""Where the benchmark's work units run: a local process pool, or a Ray cluster.

A work unit (`episodes.run_scene_condition`) is a pure function of its task tuple: every episode
runs off the clock, so the same task gives the same outcome in any process on any machine. Both
executors yield (task index, result) as units finish, in whatever order they finish; the caller
files each result under its task, so the report does not depend on the executor.

- `local`: a pool of `workers` processes on this machine, spawned (not forked): a fresh interpreter
  inherits no renderer, GL context or thread from the caller (a fork after an EGL context exists
  can hang in the child's first renderer).
- `ray`: one Ray task per unit (one CPU each). Without an address, a Ray instance of `workers`
  CPUs is started on this machine and stopped at the end; with `--address` (`ray://head:10001`
  for a remote cluster through Ray Client, or `auto` on a cluster node) the units go to that
  cluster, whose nodes must have edge-runtime installed at the same commit (docs/benchmark.md).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence

EXECUTORS = ("local", "ray")


def _indexed(fn: Callable, item: tuple[int, tuple]) -> tuple[int, object]:
    i, task = item
    return i, fn(task)


def run_local(fn: Callable, tasks: Sequence[tuple], workers: int) -> Iterator[tuple[int, object]]:
    from functools import partial

    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(partial(_indexed, fn), list(enumerate(tasks)))


def run_ray(
    fn: Callable, tasks: Sequence[tuple], workers: int, address: str | None = None
) -> Iterator[tuple[int, object]]:
    import ray  # a missing Ray is one line naming the cluster extra (edge_runtime.app.extras)

    # The renderer and OpenCV read these in every worker, as they do in the local pool's forks.
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    started = not ray.is_initialized()
    if started:
        kwargs: dict = {"include_dashboard": False, "log_to_driver": False, "runtime_env": {"env_vars": env}}
        if address is None:
            kwargs["num_cpus"] = workers
            # Ray nices its workers (15) below the driver: on a shared machine the episodes then
            # get a few per cent of a core. The local pool's workers run at the caller's priority.
            kwargs["_system_config"] = {"worker_niceness": 0}
        ray.init(address=address, **kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        pending = {remote.remote(task): i for i, task in enumerate(tasks)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            yield i, ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_units(
    fn: Callable, tasks: Sequence[tuple], executor: str, workers: int, address: str | None = None
) -> Iterator[tuple[int, object]]:
    """(task index, fn(task)) for every task, as each finishes, on the chosen executor."""
    if executor == "local":
        if address is not None:
            raise ValueError("--address is for --executor ray")
        return run_local(fn, tasks, workers)
    if executor == "ray":
        return run_ray(fn, tasks, workers, address)
    raise ValueError(f"--executor {executor!r} unknown; choose one of {', '.join(EXECUTORS)}")
