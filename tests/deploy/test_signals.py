"""`skylane demo` and `skylane up` as real processes: SIGTERM stops every service they started.

The services run in their own sessions (no signal to the launcher reaches them), so only the
launcher's cleanup stops them; a launcher killed without it leaves them all behind.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from services.common import keys, procs
from services.common.zenoh_settings import ZenohSettings

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


def _launch(argv: list[str], log: Path) -> subprocess.Popen:
    with open(log, "wb") as out:
        return subprocess.Popen([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, stdout=out,
                                stderr=subprocess.STDOUT)


def _hub_endpoint(work_dir: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    """The hub's endpoint, from the Zenoh settings file the launcher writes before it starts the hub."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"exited with {proc.returncode} before starting the hub"
        try:
            return json.loads((work_dir / "zenoh.json").read_text())["zenoh"]["connect"][0]
        except (OSError, ValueError, KeyError, IndexError):  # not written (completely) yet
            time.sleep(0.05)
    raise AssertionError(f"no {work_dir / 'zenoh.json'} after {timeout_s} s")


def _running(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE  # a zombie is dead (nobody reaped it yet)
    except psutil.NoSuchProcess:
        return False


def _describe(p: psutil.Process) -> str:
    try:
        return f"{p.pid}: {' '.join(p.cmdline())}"
    except psutil.Error:
        return str(p.pid)


def _sigterm_once_live(argv: list[str], work_dir: Path, live: list[str], log: Path) -> tuple[int, list]:
    """Start the launcher, wait for these services' liveliness tokens, SIGTERM it; (exit code, the
    children it had that still run)."""
    proc = _launch(argv, log)
    children: list[psutil.Process] = []
    try:
        endpoint = _hub_endpoint(work_dir, proc)
        assert procs.wait_tcp(endpoint, 30), "the hub never listened"
        with ZenohSettings(connect=[endpoint]).open() as session:
            watch = procs.LivelinessWatch(session)
            try:
                wanted = {keys.liveliness_key(name, "main") for name in live}
                assert watch.wait_for(wanted, timeout_s=40), f"not live: {wanted - watch.alive()}"
            finally:
                watch.close()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= len(live)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=40)
        _, alive = psutil.wait_procs(children, timeout=5)
        return code, [_describe(p) for p in alive if _running(p)]
    finally:
        for p in [proc, *children]:  # whatever the outcome, leave nothing behind
            try:
                p.kill()
            except (ProcessLookupError, psutil.NoSuchProcess):
                pass
        proc.wait(timeout=10)


def test_sigterm_stops_the_demo_and_every_service_it_started(tmp_path):
    work = tmp_path / "demo"
    code, alive = _sigterm_once_live(["demo", "--work-dir", str(work)], work, ["hub", "physics"],
                                     tmp_path / "demo.log")
    assert alive == [], f"left behind: {alive}; log: {(tmp_path / 'demo.log').read_text()}"
    assert code == 128 + signal.SIGTERM


def test_sigterm_stops_skylane_up_and_every_service_it_started(tmp_path):
    work = tmp_path / "up"
    config = tmp_path / "up.json"
    config.write_text(json.dumps({"hub_listen": [f"tcp/127.0.0.1:{procs.free_port()}"], "services": ["physics"],
                                  "drones": 1, "udp": False, "work_dir": str(work), "log_level": "WARNING"}))
    code, alive = _sigterm_once_live(["up", "--config", str(config)], work, ["hub", "physics"], tmp_path / "up.log")
    assert alive == [], f"left behind: {alive}"
    assert code == 0, (tmp_path / "up.log").read_text()


def test_sigint_stops_skylane_up_that_waits_for_an_unreachable_router(tmp_path):
    """A multi-host config whose router is down: Zenoh retries forever, yet Ctrl-C still stops everything."""
    work = tmp_path / "up"
    config = tmp_path / "up.json"
    config.write_text(json.dumps({"hub_listen": [], "zenoh": {"connect": [f"tcp/127.0.0.1:{procs.free_port()}"]},
                                  "services": ["autopilots"], "drones": 1, "udp": False, "work_dir": str(work),
                                  "log_level": "INFO"}))
    log = tmp_path / "up.log"
    proc = _launch(["up", "--config", str(config)], log)
    children: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 30
        while not children and time.monotonic() < deadline:  # the autopilot started, both now wait for Zenoh
            assert proc.poll() is None, log.read_text()
            children = psutil.Process(proc.pid).children(recursive=True)
            time.sleep(0.1)
        assert children, "the autopilot never started"
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=30)
        _, alive = psutil.wait_procs(children, timeout=10)
        assert [_describe(p) for p in alive if _running(p)] == [], log.read_text()
        assert code == 0, log.read_text()
        assert "cancelled while connecting" in log.read_text()
    finally:
        for p in [proc, *children]:
            try:
                p.kill()
            except (ProcessLookupError, psutil.NoSuchProcess):
                pass
        proc.wait(timeout=10)
