"""Lockstep RTF of the 3-drone stack with more or fewer of the operations services beside it (peers), from
the physics clock over 8 s of wall time. Needs SKYLANE_API_TOKEN (8+ characters) for the control plane.

    SKYLANE_API_TOKEN=xxxxxxxxxxxx .venv/bin/python results/bench/experiments/fullstack_lockstep.py
"""
import os, sys, time
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "..")))
from services.common import codec, keys
from services.common.messages import Clock
from services.deploy.harness import local_stack
from services.deploy.config import PEER_MODE

SETS = {"core": ("physics", "autopilots"),
        "+recorder": ("physics", "autopilots", "recorder"),
        "+safety": ("physics", "autopilots", "safety"),
        "+policy+control": ("physics", "autopilots", "policy", "control"),
        "all": ("physics", "autopilots", "safety", "recorder", "policy", "control")}

def measure(services, seconds=8.0):
    with local_stack(drones=3, clock="lockstep", services=services, zenoh=dict(PEER_MODE)) as st:
        clocks = []
        sub = st.session.declare_subscriber(keys.run_key(keys.DEFAULT_RUN, "clock"),
                                            lambda s: clocks.append((time.monotonic(), codec.decode(Clock, s.payload.to_bytes()).t_sim_s)))
        try:
            t = time.monotonic() + 60
            while time.monotonic() < t and (len(clocks) < 3 or clocks[-1][1] < 1.0):
                time.sleep(0.05)
            a = clocks[-1]; time.sleep(seconds); b = clocks[-1]
            return (b[1] - a[1]) / (b[0] - a[0])
        finally:
            sub.undeclare()

if __name__ == "__main__":
  for r in range(2):
    for name, sv in SETS.items():
        print(r, name, round(measure(sv), 2), flush=True)
