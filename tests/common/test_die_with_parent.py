"""A service dies with the process that started it, even when that process is SIGKILLed (it cannot stop
its children then): a killed test run or launcher left its hub and services running before."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from services.common import keys
from services.common.procs import LivelinessWatch, free_port
from services.common.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")]

PARENT = r"""
import sys, threading, time
from services.common.procs import ServiceProcess
ep, where = sys.argv[1], sys.argv[2]
box = []
start = lambda: box.append(ServiceProcess("hub", ["hub", "--listen", ep, "--log-level", "WARNING"]))
if where == "main":
    start()
    print(box[0].pid, flush=True)
else:  # a helper thread starts the child and ends when told to (the child is up by then)
    t = threading.Thread(target=lambda: (start(), print(box[0].pid, flush=True), sys.stdin.readline()))
    t.start(); t.join()
    print("ended", flush=True)
time.sleep(600)
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"  # a zombie nobody reaped yet is dead
    except FileNotFoundError:
        return True


def _start_parent(where: str) -> tuple[subprocess.Popen, int, str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, ep, where], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    return parent, int(parent.stdout.readline()), ep


def _wait_hub_up(ep: str) -> None:
    with ZenohSettings(connect=[ep], connect_timeout_ms=-1).open() as s:
        watch = LivelinessWatch(s)
        try:
            assert watch.wait_for({keys.liveliness_key("hub", "main")}, 30), "hub never came up"
        finally:
            watch.close()


def test_a_child_of_the_main_thread_stops_when_its_parent_is_killed():
    parent, hub_pid, ep = _start_parent("main")
    try:
        _wait_hub_up(ep)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 15
        while not _gone(hub_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(hub_pid), "the hub outlived its killed parent"
    finally:
        if not _gone(hub_pid):
            os.kill(hub_pid, signal.SIGKILL)
        parent.kill()


def test_a_child_of_another_thread_is_not_tied_to_that_thread():
    """Linux signals a child when the thread that forked it ends: a child started from a helper thread
    (which then ended) must keep running while its parent lives."""
    parent, hub_pid, ep = _start_parent("thread")
    try:
        _wait_hub_up(ep)  # the child has asked for its parent-death signal by now
        parent.stdin.write("end\n")
        parent.stdin.flush()
        assert parent.stdout.readline().strip() == "ended"
        deadline = time.monotonic() + 2.0  # tied to the thread, it would be gone within milliseconds
        while not _gone(hub_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _gone(hub_pid), "the child died with the thread that started it"
    finally:
        os.kill(hub_pid, signal.SIGKILL)
        parent.kill()
        parent.wait(10)
