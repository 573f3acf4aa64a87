"""The launcher with real processes: a service that fails at start is reported with its own words."""

import tempfile
import threading
import time
from pathlib import Path

import pytest

from services.common import keys, procs
from services.deploy.config import LaunchConfig
from services.deploy.launcher import LaunchCancelled, LaunchError, Launcher, plan, write_zenoh_file

pytestmark = pytest.mark.integration


def test_a_service_that_fails_at_start_is_named_with_the_end_of_its_log():
    """The error must carry the log's last lines: callers often run in a temporary work directory that is
    gone by the time anybody reads 'see <log>'."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = LaunchConfig(hub_listen=[f"tcp/127.0.0.1:{procs.free_port()}"], drones=1, services=["physics"],
                           work_dir=tmp, log_level="WARNING", control_port=procs.free_port())
        launcher = Launcher(cfg, plan(cfg, "/nonexistent/world.sdf", None, write_zenoh_file(cfg)),
                            Path(tmp) / "logs", ready_timeout_s=60.0)
        with pytest.raises(LaunchError) as err:
            launcher.start()
        msg = str(err.value)
        assert "physics not live" in msg and "exit code" in msg
        assert "its log ends:" in msg and "/nonexistent/world.sdf" in msg
        assert all(not c.alive() for c in launcher.children.values())  # start() stopped what it had started


def test_a_cancelled_start_stops_what_it_started_without_waiting_out_the_ready_timeout(tmp_path):
    """`skylane up` cancels its start on SIGINT/SIGTERM: no waiting minutes for services to come up first."""
    endpoint = f"tcp/127.0.0.1:{procs.free_port()}"
    cfg = LaunchConfig(hub_listen=[endpoint], drones=1, services=[], udp=False, work_dir=str(tmp_path),
                       log_level="WARNING", control_port=procs.free_port())
    specs = plan(cfg, "", None, write_zenoh_file(cfg))
    specs[0].ready_key = keys.liveliness_key("hub", "never")  # nobody declares it: the start waits for it
    cancel = threading.Event()
    launcher = Launcher(cfg, specs, tmp_path / "logs", ready_timeout_s=120.0, cancel=cancel)
    signaller = threading.Thread(target=lambda: procs.wait_tcp(endpoint, 60) and cancel.set())  # the signal
    signaller.start()
    t0 = time.monotonic()
    with pytest.raises(LaunchCancelled, match="hub"):
        launcher.start()
    signaller.join()
    assert time.monotonic() - t0 < 30
    assert list(launcher.children) == ["hub"] and not launcher.children["hub"].alive()


def test_supervise_goes_on_without_a_dead_autopilot_and_ends_when_an_essential_service_dies(tmp_path):
    from services.deploy.harness import local_stack
    with local_stack(drones=2, services=("physics", "autopilots"), work_dir=tmp_path) as stack:
        stop = threading.Event()
        done = threading.Event()
        t = threading.Thread(target=lambda: (stack.supervise(stop, poll_s=0.05), done.set()))
        t.start()
        try:
            stack.children["autopilot-1"].kill()
            deadline = time.monotonic() + 10
            while "autopilot-1" not in stack.failed and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "autopilot-1" in stack.failed and not done.is_set()  # the other vehicle flies on
            stack.children["physics"].kill()
            assert done.wait(10) and stack.ended_by == "physics"
        finally:
            stop.set()
            t.join(10)


def test_the_control_plane_is_ready_only_once_its_http_port_accepts_connections(tmp_path, monkeypatch):
    import socket
    from services.deploy.harness import local_stack
    monkeypatch.setenv("SKYLANE_API_TOKEN", "t" * 32)
    with local_stack(services=("control",), work_dir=tmp_path) as stack:
        port = stack.cfg.control_port
        assert [s.ready_tcp for s in stack.specs if s.name == "control"] == [f"tcp/127.0.0.1:{port}"]
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):  # at once: no retry
            pass


def test_a_second_signal_kills_a_child_that_does_not_stop_instead_of_waiting_out_its_grace(tmp_path):
    import subprocess
    import sys

    class Stubborn(procs.ServiceProcess):  # a service that ignores SIGINT
        def __init__(self):
            self.name, self._log_file = "stubborn", None
            self.proc = subprocess.Popen([sys.executable, "-c", "import signal, time; "
                                          "signal.signal(signal.SIGINT, signal.SIG_IGN); print('ready', flush=True); "
                                          "time.sleep(120)"], stdout=subprocess.PIPE)
            assert self.proc.stdout.readline().strip() == b"ready"

    cancel = threading.Event()
    cancel.count = 2  # Ctrl-C, then Ctrl-C again while stopping
    cfg = LaunchConfig(hub_listen=[], services=[], work_dir=str(tmp_path), control_port=procs.free_port(),
                       zenoh={"mode": "peer", "connect": [], "listen": []})
    launcher = Launcher(cfg, [], tmp_path / "logs", cancel=cancel)
    try:
        launcher.children["stubborn"] = child = Stubborn()
        t0 = time.monotonic()
        codes = launcher.stop()
        assert time.monotonic() - t0 < 3 and codes["stubborn"] == -9 and not child.alive()
        # a tier of stubborn autopilots is killed at once: each used to cost a 0.1 s wait first (25: >= 2.5 s)
        launcher.children.clear()
        for i in range(25):
            launcher.children[f"autopilot-{i}"] = Stubborn()
        t0 = time.monotonic()
        codes = launcher.stop()
        assert time.monotonic() - t0 < 2.0 and set(codes.values()) == {-9}
    finally:
        for c in launcher.children.values():
            c.kill()


def test_autopilots_stop_together_and_every_other_service_in_its_turn(tmp_path):
    """Each child notes when SIGINT came and when it exits (0.3 s later): the autopilots all get theirs
    before any of them is gone; the control plane is gone before the next service is signalled (it ends
    its run through physics), physics only after every autopilot, the hub last."""
    import subprocess
    import sys
    events = tmp_path / "events"

    class Noting(procs.ServiceProcess):
        def __init__(self, name):
            self.name, self._log_file = name, None
            code = ("import signal, sys, time, os\n"
                    "def on(*_):\n"
                    f"    open({str(events)!r}, 'a').write('int {name}\\n'); time.sleep(0.3)\n"
                    f"    open({str(events)!r}, 'a').write('exit {name}\\n'); os._exit(0)\n"
                    "signal.signal(signal.SIGINT, on); print('ready', flush=True)\n"
                    "while True: time.sleep(1)\n")
            self.proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
            assert self.proc.stdout.readline().strip() == b"ready"

    cfg = LaunchConfig(hub_listen=[], services=[], work_dir=str(tmp_path), control_port=procs.free_port(),
                       zenoh={"mode": "peer", "connect": [], "listen": []})
    launcher = Launcher(cfg, [], tmp_path / "logs")
    names = ["hub", "physics", "autopilot-0", "autopilot-1", "autopilot-2", "autopilot-3", "safety", "control"]
    try:
        for n in names:
            launcher.children[n] = Noting(n)
        assert launcher.stop_tiers() == [["control"], ["safety"], ["autopilot-3", "autopilot-2", "autopilot-1",
                                                                     "autopilot-0"], ["physics"], ["hub"]]
        codes = launcher.stop()
    finally:  # these children loop until signalled: never leave one behind when an assertion fails first
        for child in launcher.children.values():
            child.kill()
    assert codes == {n: 0 for n in names}
    log = events.read_text().split("\n")[:-1]
    at = {line: k for k, line in enumerate(log)}
    aps = [n for n in names if n.startswith("autopilot-")]
    assert max(at[f"int {a}"] for a in aps) < min(at[f"exit {a}"] for a in aps), log
    assert at["exit control"] < at["int safety"] < at["exit safety"] < min(at[f"int {a}"] for a in aps), log
    assert max(at[f"exit {a}"] for a in aps) < at["int physics"] < at["exit physics"] < at["int hub"], log
