"""``skylane control`` as a real process: starts on a hub, serves HTTP, exits 0 on SIGINT; bad config fails."""

from __future__ import annotations

import httpx
import pytest

from services.common import keys
from services.common.procs import LivelinessWatch, ServiceProcess, free_port, wait_tcp
from services.common.zenoh_settings import ZenohSettings

from .conftest import TOKEN

pytestmark = pytest.mark.integration


def test_control_process_serves_and_exits_cleanly_on_sigint(hub, tmp_path):
    port = free_port()
    with ZenohSettings(connect=[hub]).open() as session:
        watch = LivelinessWatch(session, keys.liveliness_wildcard("control"))
        proc = ServiceProcess("control", ["control", "--port", str(port), "--connect", hub,
                                          "--recordings-dir", str(tmp_path)],
                              log_dir=tmp_path, env={"SKYLANE_API_TOKEN": TOKEN})
        try:
            assert watch.wait_for({keys.liveliness_key("control", str(proc.pid))}, 30), "no liveliness token"
            assert wait_tcp(f"tcp/127.0.0.1:{port}", 30), "HTTP port not open"
            base = f"http://127.0.0.1:{port}"
            assert httpx.get(f"{base}/healthz").json()["status"] == "ok"
            assert httpx.post(f"{base}/runs", json={"scenario": "dense"}).status_code == 401
            r = httpx.post(f"{base}/estop", headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 200 and r.json()["run_id"] == keys.DEFAULT_RUN  # no run yet: whoever is alive
            assert proc.stop(grace_s=15) == 0
            assert watch.wait_gone(keys.liveliness_key("control", str(proc.pid)), 10)
        finally:
            proc.kill()
            watch.close()
    log = (tmp_path / "control.log").read_text()
    assert "control plane stopped" in log and "Traceback" not in log
    assert f"control plane on http://127.0.0.1:{port}" in log  # once it served


@pytest.mark.parametrize("args,env,field", [
    ([], {}, "control.token"),
    (["--token", "short"], {}, "control.token"),
    (["--port", "70000"], {"SKYLANE_API_TOKEN": TOKEN}, "control.port"),
    (["--estop-timeout", "0"], {"SKYLANE_API_TOKEN": TOKEN}, "control.estop_timeout_s"),
    (["--connect", "nonsense"], {"SKYLANE_API_TOKEN": TOKEN}, "zenoh.connect"),
    # a token no HTTP client can send (every POST was a 401)
    ([], {"SKYLANE_API_TOKEN": TOKEN + "\n"}, "control.token"),
    (["--token", "secret token 123"], {}, "control.token"),
    (["--token", "t\u00f6kenvalue123"], {}, "control.token"),
    # a host that cannot be bound (it served, then failed blaming the port or the hub)
    (["--host", "999.1.1.1"], {"SKYLANE_API_TOKEN": TOKEN}, "control.host"),
    (["--host", "no-such-host.invalid"], {"SKYLANE_API_TOKEN": TOKEN}, "control.host"),
])
def test_bad_settings_fail_at_start_naming_the_field(monkeypatch, caplog, args, env, field):
    from services.control.main import main  # the entry point itself, in-process: it fails before any I/O

    monkeypatch.delenv("SKYLANE_API_TOKEN", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert main(args) == 2
    assert field in caplog.text
    assert TOKEN not in caplog.text  # the secret is never echoed


def test_a_host_it_cannot_bind_fails_without_claiming_to_serve(hub, tmp_path):
    """192.0.2.1 (TEST-NET-1) is a valid address but not this machine's: the bind fails after the settings
    were accepted. It used to log "control plane on http://..." first."""
    proc = ServiceProcess("control", ["control", "--host", "192.0.2.1", "--port", str(free_port()), "--connect", hub,
                                      "--recordings-dir", str(tmp_path)],
                          log_dir=tmp_path, env={"SKYLANE_API_TOKEN": TOKEN})
    try:
        assert proc.proc.wait(timeout=60) == 1
    finally:
        proc.stop()
    log = (tmp_path / "control.log").read_text()
    assert "control plane did not start" in log and "192.0.2.1" in log
    assert "control plane on" not in log
