"""A lerobot checkpoint on this machine, served by lerobot's own `PolicyServer` as a child process.

`kind: lerobot` in the device map: an ACT, diffusion, SmolVLA or pi0/pi0.5 checkpoint directory,
as lerobot saves it, run here with torch kept out of the loop process. The runtime starts
`python -m lerobot.async_inference.policy_server` on 127.0.0.1 at a free port (with the
interpreter `policy.options.python` names, for a lerobot that lives in another environment),
waits until it listens, and talks to it with the `lerobot-async` client: the same handshake,
chunk schedule, staleness checks and answer allowlist as a server on another machine.

Supervision: a thread polls the child every half second. A server that exits mid-run is started
again (at most `restarts` times, on the same port), and its exit code and the tail of its log
are kept for the summary; the client's calls fail fast meanwhile and it reconnects with a fresh
handshake, while the loop holds the arm on late chunks. `stop()` (the run's end, Ctrl-C) ends the
child: SIGTERM, then SIGKILL after a grace period. On Linux the child is also sent SIGTERM by the
kernel when the thread that started it ends (`PR_SET_PDEATHSIG`): a run killed outright, or a
benchmark worker its pool terminates, runs no exit handler, and its server would outlive it.
"""

from __future__ import annotations

import atexit
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import BinaryIO

from .lerobot_async import RemotePolicyUnavailable

_LIBC = ctypes.CDLL(None) if sys.platform.startswith("linux") else None  # loaded before any fork
_PR_SET_PDEATHSIG = 1


def _end_with_parent() -> None:
    """In the child, before exec: SIGTERM when the starting thread ends (Linux; else nothing).
    Nothing is imported or allocated here: the fork may have copied another thread's locks."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _listening(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


class LocalPolicyServer:
    """lerobot's PolicyServer as a supervised child process on loopback."""

    host = "127.0.0.1"

    def __init__(
        self,
        python: str | None = None,
        fps: int = 20,
        log_path: str | Path | None = None,
        start_timeout_s: float = 120.0,
        restarts: int = 3,
        port: int | None = None,
        threads: int | None = None,
    ) -> None:
        self.python = python or sys.executable
        self.fps, self.start_timeout_s, self.restarts_left = fps, start_timeout_s, restarts
        self.port = port or free_port(self.host)
        self.threads = threads  # torch's intra-op threads in the child (None: its own default)
        self.log_path = Path(log_path) if log_path is not None else None
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.exits: list[str] = []  # why each earlier child ended (exit code, log tail)
        self._stopping = threading.Event()
        self._watch: threading.Thread | None = None
        self._log: BinaryIO | None = None
        self._at_exit = False  # stop() is registered to run at interpreter exit

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def _spawn(self) -> None:
        cmd = [self.python, "-m", "lerobot.async_inference.policy_server", f"--host={self.host}"]
        cmd += [f"--port={self.port}", f"--fps={self.fps}"]
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            if self._log is not None:
                self._log.close()
            self._log = open(self.log_path, "ab")
        out = self._log if self._log is not None else subprocess.DEVNULL
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.threads is not None:  # a server on every core preempts the 20 Hz loop beside it
            env.update({k: str(self.threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")})
        self.proc = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_end_with_parent,
        )

    def log_tail(self, lines: int = 5) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        text = self.log_path.read_text(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])

    def start(self) -> LocalPolicyServer:
        """Start the child and wait until it listens; RemotePolicyUnavailable says why not."""
        try:
            self._spawn()
        except OSError as exc:
            raise RemotePolicyUnavailable(f"policy server: cannot start {self.python}: {exc}") from None
        deadline = time.monotonic() + self.start_timeout_s
        proc = self.proc
        while proc is not None and not _listening(self.host, self.port):
            code = proc.poll()
            if code is not None:
                tail = self.log_tail()
                self.stop()
                raise RemotePolicyUnavailable(
                    f"policy server ({self.python} -m lerobot.async_inference.policy_server) exited "
                    f"with code {code} at start" + (f": {tail}" if tail else "")
                )
            if time.monotonic() > deadline:
                self.stop()
                raise RemotePolicyUnavailable(
                    f"policy server did not listen on {self.address} within {self.start_timeout_s:.0f} s"
                )
            time.sleep(0.1)
        self._watch = threading.Thread(target=self._supervise, name="policy-server-watch", daemon=True)
        self._watch.start()
        if not self._at_exit:  # whatever path the run leaves by, the child goes with it (once)
            atexit.register(self.stop)
            self._at_exit = True
        return self

    def _supervise(self) -> None:
        while not self._stopping.wait(0.5):
            proc = self.proc
            if proc is None or proc.poll() is None:
                continue
            self.exits.append(f"exited with code {proc.returncode}: {self.log_tail(3)}")
            if self.restarts_left <= 0:
                return
            self.restarts_left -= 1
            self.restarts += 1
            try:
                self._spawn()
            except OSError as exc:
                self.exits.append(f"could not be started again: {exc}")
                return

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace_s: float = 5.0) -> None:
        """End the child (SIGTERM, SIGKILL after `grace_s`); safe to call more than once."""
        self._stopping.set()
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=grace_s)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> LocalPolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
