"""Experiment: the spin-polling ceiling of spin_ceiling.py with synthetic CPU work (physics, autopilot us per step),
against zenoh_lockstep_work.py's callbacks."""
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from spin_ceiling import measure_spin  # noqa: E402  (puts the repository and bench/ on sys.path)
from zenoh_lockstep_work import measure as measure_cb  # noqa: E402

if __name__ == "__main__":
    secs = 4
    for r in range(2):
        for ph, ap in [(100, 40), (170, 70)]:
            print(r, ph, ap, "callback", round(measure_cb(3, ph, ap, False, secs) / 250, 2), "x", flush=True)
            print(r, ph, ap, "spin", round(measure_spin(3, "peer", secs, True, ph, ap) / 250, 2), "x", flush=True)
