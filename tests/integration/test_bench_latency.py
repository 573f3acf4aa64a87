"""`skylane bench latency` runs end to end on a real 1-drone stack (few samples) and writes its JSON.

A smoke test of the script and of the autopilot's setpoint trace, not a latency assertion: the numbers
come from running the bench.
"""

from __future__ import annotations

import json

import pytest

from services.bench import latency

pytestmark = pytest.mark.integration


def test_bench_latency_reports_one_way_and_round_trip(tmp_path, capsys):
    out = tmp_path / "latency.json"
    assert latency.main(["--samples", "25", "--rate-hz", "100", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["results"]) == {"zenoh", "udp"} and doc["bad_traces"] == 0
    for name, r in doc["results"].items():
        # every setpoint was applied (traced) and echoed, over each transport
        assert r["received"] == 25 and r["applied"] == 25, name
        # each sample is applied before its echo is received (one host, one monotonic clock), so every
        # order statistic of the one-way times is below the round trips'
        assert 0 < r["one_way_p50_ms"] <= r["p50_ms"], name
        assert r["one_way_p99_ms"] <= r["p99_ms"] and r["one_way_max_ms"] <= r["max_ms"], name
    assert "send -> applied" in capsys.readouterr().out
