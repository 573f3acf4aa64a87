"""`skylane bench rtf` runs end to end on a real 1-drone stack (short window) and writes its JSON.

A smoke test of the script, not a speed assertion: the numbers come from running the bench.
"""

from __future__ import annotations

import json

import pytest

from services.bench import rtf

pytestmark = pytest.mark.integration


def test_bench_rtf_lockstep_flies_and_reports(tmp_path, capsys):
    out = tmp_path / "rtf.json"
    assert rtf.main(["--drones", "1", "--seconds", "1.5", "--warmup-s", "0.2", "--json", str(out)]) == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["clock"] == "lockstep" and r["zenoh_mode"] == "peer" and r["variant"] == "default"
    assert r["armed"] == 1 and r["live_autopilots"] == 1
    assert r["sim_s"] > 0 and r["wall_s"] >= 1.5 and r["rtf"] == pytest.approx(r["sim_s"] / r["wall_s"])
    assert {"hub", "physics", "autopilot-0"} <= set(r["per_process"]) and r["cpu_percent_total"] > 0
    # CPU per step adds up over the processes and bounds the RTF: RTF * CPU-per-step = CPU used <= all cores
    per = [p["cpu_us_per_step"] for p in r["per_process"].values()]
    assert r["cpu_us_per_step"] == pytest.approx(sum(per)) and r["cpu_us_per_step"] > 0
    assert r["rate_hz"] == pytest.approx(250, rel=1e-3)  # physics' step rate, from its own status
    assert r["cpu_us_per_step"] * r["steps"] / r["wall_s"] / 1e4 == pytest.approx(r["cpu_percent_total"], rel=1e-6)
    assert r["rtf"] <= r["cpu_bound_rtf"] * 1.05  # the meter's window and the status window differ slightly
    assert "lockstep" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--repeat", "0"], ["--seconds", "0"], ["--drones", "0"], ["--variant", "x"]])
def test_bench_rtf_rejects_bad_arguments(argv):
    with pytest.raises(SystemExit) as e:
        rtf.main(argv)
    assert e.value.code == 2
