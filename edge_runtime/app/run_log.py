"""Per-run episode logs: `<root>/<run-id>/episode_NNNN.json`, written off the control path.

A run id is the start time and the process id, so runs sort by when they started and never share
a folder. Rotation keeps the newest `keep_runs` run folders by modification time (never the
current one) and, inside a long run, the newest `keep_episodes` episode files. Every file is
written to a temporary name and renamed, so a reader never sees half a log. A log that cannot be
written (full disk, read-only or missing folder, a file where the folder should be) is a warning
on stderr, once per kind of failure, and the run goes on: a log is never worth stopping the arm.
A run killed between the write and the rename leaves its temporary file behind; the next run in
the same root completes it where it holds a whole log and removes it where it does not.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import psutil

RUN_ID = re.compile(r"^\d{8}-\d{6}-\d+$")
TEMP_FILE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file in the same folder and a rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class RunLog:
    def __init__(
        self, root: Path, keep_runs: int = 20, keep_episodes: int = 50, run_id: str | None = None
    ) -> None:
        self.root = Path(root)
        self.keep_runs, self.keep_episodes = keep_runs, keep_episodes
        self.run_id = run_id or f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        folder = self.root / self.run_id
        self.dir: Path | None = folder
        self.warnings: list[str] = []
        self._warned: set[str] = set()
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._warn("folder", f"cannot create the log folder {folder}: {exc}; episodes are not logged")
            self.dir = None
        else:
            self.recover_killed_writes()
            self.rotate_runs()

    @property
    def enabled(self) -> bool:
        return self.dir is not None

    def _warn(self, kind: str, text: str) -> None:
        self.warnings.append(text)
        if kind not in self._warned:
            self._warned.add(kind)
            print(f"edge-runtime run: warning: {text}", file=sys.stderr)

    def write_episode(self, index: int, doc: dict) -> Path | None:
        """The episode's log, then rotation; None (and a warning) where it could not be written."""
        if self.dir is None:
            return None
        path = self.dir / f"episode_{index:04d}.json"
        try:
            write_atomic(path, json.dumps(doc))
        except OSError as exc:
            self._warn("write", f"episode {index} log not written ({path}): {exc}")
            return None
        self.rotate_episodes()
        return path

    def episodes(self) -> list[Path]:
        return [] if self.dir is None else sorted(self.dir.glob("episode_*.json"))

    def rotate_episodes(self) -> None:
        for old in self.episodes()[: -self.keep_episodes]:
            old.unlink(missing_ok=True)

    def recover_killed_writes(self) -> tuple[int, int]:
        """Temporary files of writers no longer alive: a whole JSON log is renamed to the name it
        was written for (where that name is free), anything else is removed. Returns (completed,
        removed)."""
        completed = removed = 0
        try:
            candidates = [p for run in self.root.iterdir() if run.is_dir() for p in run.glob(".*.tmp")]
        except OSError as exc:
            self._warn("recover", f"cannot look for partial logs in {self.root}: {exc}")
            return 0, 0
        for tmp in candidates:
            m = TEMP_FILE.match(tmp.name)
            if m is None or psutil.pid_exists(int(m["pid"])):
                continue  # not ours, or its writer is still at work
            target = tmp.with_name(m["name"])
            try:
                json.loads(tmp.read_text(encoding="utf-8"))
                whole = True
            except (OSError, ValueError):
                whole = False
            try:
                if whole and not target.exists():
                    os.replace(tmp, target)
                    completed += 1
                else:
                    tmp.unlink()
                    removed += 1
            except OSError as exc:
                self._warn("recover", f"cannot clear the partial log {tmp}: {exc}")
        if completed or removed:
            print(
                f"edge-runtime run: a killed run left {completed + removed} unfinished log file(s) in "
                f"{self.root}: {completed} completed, {removed} removed",
                file=sys.stderr,
            )
        return completed, removed

    def rotate_runs(self) -> None:
        """Delete all but the newest `keep_runs` run folders (by modification time)."""
        try:
            runs = [p for p in self.root.iterdir() if p.is_dir() and RUN_ID.match(p.name) and p != self.dir]
            runs.sort(key=lambda p: p.stat().st_mtime)
        except OSError as exc:
            self._warn("rotate", f"cannot list old runs in {self.root}: {exc}")
            return
        for old in runs[: max(0, len(runs) - (self.keep_runs - 1))]:
            shutil.rmtree(old, ignore_errors=True)
