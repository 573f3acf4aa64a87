"""`skylane bench estop` runs end to end (stand-in responders, few trials) and writes its JSON.

A smoke test of the script, not a timing assertion: the numbers come from running the bench.
"""

from __future__ import annotations

import json

import pytest

from services.bench import estop

pytestmark = pytest.mark.integration


def test_bench_estop_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "estop.json"
    rc = estop.main(["--stack", "standin", "--trials", "5", "--warmup", "1", "--interval-s", "0",
                     "--json", str(out), "--log-dir", str(tmp_path / "logs"), "--log-level", "WARNING"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["stack"] == "standin" and res["incomplete"] == 0
    assert res["expected"] == ["autopilot-0", "autopilot-1", "autopilot-2", "physics"]
    for name in ("e2e", "server", "http"):
        s = res["stats_ms"][name]
        assert s["n"] == 5 and 0 < s["p50"] <= s["p99"] <= s["max"]
    table = capsys.readouterr().out
    assert "e2e" in table and "p99" in table


def test_bench_estop_rejects_bad_arguments():
    assert estop.main(["--trials", "0"]) == 2
    assert estop.main(["--scenario", "no-such"]) == 2
    assert estop.main(["--drones", "2"]) == 2  # dense has 3
