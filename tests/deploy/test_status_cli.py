"""``skylane status``: the table of a GET /services/status body, and its exit codes (the real control plane
and stack: tests/integration/test_operations.py)."""

from __future__ import annotations

import subprocess
import sys

from services.common import procs
from services.deploy.status_cli import format_table, rows

BODY = {
    "services": {
        "physics": {"answered": True, "live": True, "key": "k", "rejects": 2,
                    "status": {"ok": True, "state": "running", "run_id": "r1", "clock": "lockstep", "t_sim_s": 12.5,
                               "rtf": 5.1, "vehicles": [{"uav_id": 0, "alive": True}, {"uav_id": 1, "alive": False}]}},
        "recorder": {"answered": False, "live": False, "key": "k2", "error": "no answer within 1 s"},
    },
    "autopilots": {"10": {"answered": True, "live": True, "key": "k3", "rejects": 1,
                          "status": {"uav_id": 10, "run_id": "r1", "mode": "hold", "armed": True, "steps": 99,
                                     "failsafe": "offboard_loss"}},
                   "2": {"answered": True, "live": True, "key": "k4", "rejects": 0,
                         "status": {"uav_id": 2, "run_id": "r1", "mode": "disarmed", "armed": False, "steps": 0}}},
    "rejects_total": 3, "not_answered": ["recorder"],
}


def test_a_row_per_service_autopilots_by_id_and_what_did_not_answer():
    got = rows(BODY)
    assert [r[0] for r in got] == ["physics", "recorder", "autopilot/2", "autopilot/10"]
    assert got[0] == ("physics", "yes", "yes", "r1", "2", "running lockstep, t 12.5 s, RTF 5.10, 1/2 vehicles live")
    assert got[1] == ("recorder", "no", "no", "", "", "no answer within 1 s")
    assert got[3][5] == "hold armed, 99 steps, failsafe offboard_loss"
    text = format_table(BODY)
    assert text.splitlines()[0].split() == ["service", "live", "answered", "run", "rejects", "status"]
    assert text.splitlines()[-1] == "rejected payloads, all services: 3; not answered: recorder"


def test_no_control_plane_is_exit_code_2_with_the_reason():
    url = f"http://127.0.0.1:{procs.free_port()}"  # nothing listens there
    out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--url", url], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2, out
    assert url in out.stderr and "skylane up" in out.stderr
