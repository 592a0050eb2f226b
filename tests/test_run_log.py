"""Episode logs: one folder a run, rotation by time, atomic writes, and no stop on a write error."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime.app.cli import main as cli_main
from edge_runtime.app.run_log import RunLog


def _old_run(root: Path, name: str, mtime: float) -> Path:
    d = root / name
    d.mkdir(parents=True)
    (d / "episode_0000.json").write_text("{}")
    os.utime(d, (mtime, mtime))
    return d


def test_rotation_keeps_the_newest_runs_by_time_and_never_the_new_one(tmp_path):
    # Names sort the other way round from time: a name-sorted rotation would keep the wrong ones.
    old = [_old_run(tmp_path, f"2026010{9 - i % 10}-00000{i % 10}-{100 + i}", 1e9 + i) for i in range(25)]
    log = RunLog(tmp_path, keep_runs=5, run_id="20000101-000000-1")  # sorts first by name
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert kept == sorted([log.run_id, *(p.name for p in old[-4:])])
    path = log.write_episode(0, {"episode": 0})
    assert json.loads(path.read_text()) == {"episode": 0}
    RunLog(tmp_path, keep_runs=5)  # the next run starts: the short run just written survives
    assert path.exists()


def test_a_long_run_keeps_its_newest_episodes(tmp_path):
    log = RunLog(tmp_path, keep_episodes=3)
    for k in range(7):
        log.write_episode(k, {"episode": k})
    assert [p.name for p in log.episodes()] == [f"episode_{k:04d}.json" for k in (4, 5, 6)]
    assert not list(log.dir.glob(".*.tmp"))  # no temporary file left behind


def test_a_full_disk_is_a_warning_and_leaves_no_partial_file(tmp_path, capsys):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    log = RunLog(tmp_path, run_id="20261214-000000-1")
    log.write_episode(0, {"episode": 0})
    # The next temporary file is the kernel's full device: every write fails with ENOSPC.
    (log.dir / f".episode_0001.json.{os.getpid()}.tmp").symlink_to("/dev/full")
    assert log.write_episode(1, {"episode": 1, "data": "x" * 100_000}) is None
    assert log.write_episode(2, {"episode": 2}) is not None  # and the next one is written again
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "No space left on device" in err
    assert [p.name for p in log.episodes()] == ["episode_0000.json", "episode_0002.json"]


@pytest.mark.slow
def test_a_log_dir_that_is_a_file_is_a_warning_and_the_run_goes_on(tmp_path, capsys):
    not_a_dir = tmp_path / "runs"
    not_a_dir.write_text("")
    code = cli_main(["run", "--episodes", "1", "--no-realtime", "--no-server", "--log-dir", str(not_a_dir)])
    err = capsys.readouterr().err
    assert code == 0
    assert "warning: cannot create the log folder" in err and "Traceback" not in err


def test_a_run_killed_between_write_and_rename_is_cleared_by_the_next_run(tmp_path, spawn):
    """SIGKILL after a log's bytes are on disk and before its rename: the next run in the same root
    completes the whole log and removes a partial one."""
    child_code = (
        "import os, sys, time\n"
        "from pathlib import Path\n"
        "from edge_runtime.app.run_log import RunLog\n"
        "log = RunLog(Path(sys.argv[1]))\n"
        "log.write_episode(0, {'episode': 0})\n"
        "os.replace = lambda *a: (print('written', flush=True), time.sleep(600))\n"
        "log.write_episode(1, {'episode': 1})\n"
    )
    child = spawn([sys.executable, "-c", child_code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "written"
    child.kill()
    child.wait(timeout=30)
    (killed_run,) = tmp_path.iterdir()
    assert [p.name for p in killed_run.glob(".*.tmp")] == [f".episode_0001.json.{child.pid}.tmp"]
    (killed_run / f".episode_0002.json.{child.pid}.tmp").write_text('{"episode": 2, "ste')  # cut short
    log = RunLog(tmp_path)
    assert sorted(p.name for p in killed_run.iterdir()) == ["episode_0000.json", "episode_0001.json"]
    assert json.loads((killed_run / "episode_0001.json").read_text()) == {"episode": 1}
    assert log.recover_killed_writes() == (0, 0)  # nothing left for the run after
