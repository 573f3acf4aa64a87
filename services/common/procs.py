"""Child processes and readiness: used by the launcher, the benchmarks and integration tests.

Processes are stopped with SIGINT, then SIGKILL after a grace period. Readiness is waited on
through liveliness tokens, never fixed sleeps.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from services.common import keys


def free_port() -> int:
    """A free TCP port on loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PARENT_PID_ENV = "SKYLANE_PARENT_PID"  # read (and removed) by services/cli.py in the child


class ServiceProcess:
    """One service as a child process: ``skylane <argv...>`` run by this interpreter."""

    _interrupted_at: float | None = None  # when ``interrupt`` sent SIGINT

    def __init__(self, name: str, argv: list[str], log_dir: Path | None = None, env: dict | None = None,
                 program: list[str] | None = None):
        """``program``: what runs ``argv`` instead of ``python -m services.cli`` (a bench's own wrapper
        around the CLI); it gets the same environment, log file and parent-death signal."""
        self.name = name
        self.argv = [*(program or [sys.executable, "-m", "services.cli"]), *argv]
        self._log_file = None
        stdout = None
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            self._log_file = open(log_dir / f"{name}.log", "wb")
            stdout = self._log_file
        full_env = dict(os.environ)
        full_env.update(env or {})
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        full_env.pop(PARENT_PID_ENV, None)
        if threading.current_thread() is threading.main_thread():
            # the child dies with this process (services/cli.py: PR_SET_PDEATHSIG), even when this one is
            # SIGKILLed and cannot stop it. Linux sends that signal when the forking *thread* ends: only
            # the main thread's children ask for it
            full_env[PARENT_PID_ENV] = str(os.getpid())
        self.proc = subprocess.Popen(self.argv, stdout=stdout, stderr=subprocess.STDOUT if stdout else None,
                                     env=full_env, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def interrupt(self) -> None:
        """SIGINT once (a second one means "now" to our services); ``stop`` then only waits for it."""
        if self._interrupted_at is None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self._interrupted_at = time.monotonic()

    def stop(self, grace_s: float = 10.0, force=None) -> int:
        """SIGINT (unless ``interrupt`` sent it), wait up to ``grace_s`` from that signal (or until ``force()``
        is true, e.g. a second Ctrl-C), then SIGKILL. Returns the exit code."""
        if self.proc.poll() is None:
            try:
                self.interrupt()
                deadline = (self._interrupted_at or time.monotonic()) + grace_s
                while True:
                    if force is not None and force():  # before any wait: a forced tier is killed at once
                        raise subprocess.TimeoutExpired(self.proc.args, 0)
                    try:
                        self.proc.wait(timeout=min(0.1, max(0.0, deadline - time.monotonic())))
                        break
                    except subprocess.TimeoutExpired:
                        if time.monotonic() >= deadline:
                            raise
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log_file:
            self._log_file.close()
            self._log_file = None
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)


class LivelinessWatch:
    """Tracks which liveliness tokens under a key expression are alive."""

    def __init__(self, session: zenoh.Session, key_expr: str | None = None):
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            key_expr or keys.liveliness_wildcard(), self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._cond:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self._cond.notify_all()

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def _has(self, key: str) -> bool:
        if key in self._alive:
            return True
        if "*" not in key:
            return False
        ke = zenoh.KeyExpr(key)
        return any(ke.intersects(zenoh.KeyExpr(k)) for k in self._alive)

    def wait_for(self, wanted: set[str], timeout_s: float = 30.0) -> bool:
        """Wait until every key in ``wanted`` is alive (a wanted key may be a wildcard)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not all(self._has(k) for k in wanted):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def wait_gone(self, key: str, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while key in self._alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


def wait_tcp(endpoint: str, timeout_s: float = 30.0) -> bool:
    """Wait until a ``tcp/HOST:PORT`` endpoint accepts connections (the hub is listening)."""
    proto, _, addr = endpoint.partition("/")
    if proto != "tcp":
        return True  # only TCP can be probed this way; others are left to Zenoh's own retry
    host, _, port = addr.rpartition(":")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.02)
    return False
