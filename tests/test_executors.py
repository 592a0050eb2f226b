"""The benchmark's executors: a local Ray runs the same work units as the process pool, with the
same per-episode outcomes."""

import os

import pytest

from profiling.episodes import run_scene_condition
from profiling.evaluate import main as evaluate_main
from profiling.executors import run_units

TIMINGS = {"chunk_pass_ms", "plan_ms"}  # measured durations: the only fields that may differ


def _outcomes(executor: str, tasks) -> dict:
    out = {}
    for i, (flags, outcomes) in run_units(run_scene_condition, tasks, executor, 2):
        out[i] = (flags, [{k: v for k, v in o.to_dict().items() if k not in TIMINGS} for o in outcomes])
    return out


def test_ray_gives_the_pools_outcomes_for_the_same_seed():
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[cluster]')")
    tasks = [(2005, k, "orbit25", 0.15, ("unshielded", "deployed"), None, None, None, 1) for k in range(2)]
    local = _outcomes("local", tasks)
    ray = _outcomes("ray", tasks)
    assert sorted(local) == sorted(ray) == [0, 1]
    assert local == ray
    assert any(o["recoveries"] or o["steps_corrected"] for _, os in local.values() for o in os)  # not trivial


def test_local_ray_workers_run_at_the_callers_priority():
    """Ray nices its workers to 15 by default: beside two busy loops an episode then got about 4 %
    of a core and the benchmark (and this file's other test) starved."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[cluster]')")
    niceness = lambda _task: os.nice(0)  # noqa: E731 (pickled by value: workers cannot import tests)
    assert dict(run_units(niceness, [()], "ray", 1)) == {0: os.nice(0)}


def test_an_address_without_ray_is_refused_in_one_line(capsys):
    assert evaluate_main(["--address", "ray://head:10001", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["edge-runtime evaluate: --address is for --executor ray"]
