"""runtime.shutdown_event's signal handling, in a child interpreter (pytest's own handlers stay untouched)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import os, signal, sys
if sys.argv[1] == "nohup":
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as nohup leaves it
from services.common import runtime
stop = runtime.shutdown_event()
os.kill(os.getpid(), signal.SIGHUP)
print("set" if stop.is_set() else "ignored", stop.count)
"""


def _probe(mode: str) -> str:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_sighup_stops_a_service_like_sigterm():
    assert _probe("terminal") == "set 1"


def test_under_nohup_sighup_stays_ignored():
    assert _probe("nohup") == "ignored 0"
