"""`skylane demo` end to end (about 70 s of real time, so marked slow: `make test-slow`)."""

import json
import subprocess
import sys

import psutil
import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_demo_flies_every_mission_and_leaves_no_process_behind(tmp_path):
    out = tmp_path / "demo.json"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--work-dir", str(tmp_path / "w"),
                           "--json", str(out), "--timeout-s", "400"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    summary = result["summary"]
    assert summary["mission_success"] is True and summary["successes"] == 3
    assert summary["collisions"] == 0 and summary["min_distance_m"] >= 5.0
    assert summary["separation_compliance"] == 1.0
    for name in ("Per drone:", "Overall:", "Services", "minimum inter-drone distance", "recording:"):
        assert name in proc.stdout
    services = result["services"]
    assert {"physics", "autopilot-0", "autopilot-1", "autopilot-2", "control"} <= set(services)
    # nothing left running from that work dir
    leftovers = [p for p in psutil.process_iter(["cmdline"])
                 if p.info["cmdline"] and str(tmp_path) in " ".join(p.info["cmdline"])]
    assert leftovers == []
