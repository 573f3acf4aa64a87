"""What lockstep RTF Zenoh allows once the services compute: the transport ceiling of
`zenoh_lockstep_ceiling.py` with synthetic CPU work in the loop.

A 'physics' process spins ``--work-ph`` microseconds of CPU per step (thread CPU time, as the real
physics' Python), puts one 200-byte payload per vehicle and waits for every 'autopilot' process to
echo it after spinning ``--work-ap`` microseconds each. ``--pipeline`` puts each vehicle's payload
after its share of the work (40% before the loop, 20% per vehicle for 3), as the physics server's
lockstep does. Peers as the launcher runs them (discovery through a hub, then direct). Prints the
exchanges per second and the RTF they would give at 250 Hz, for each work point, alternating rounds.

    python bench/zenoh_lockstep_work.py [--drones 3] [--points 0,0 60,170 55,150 40,120] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from zenoh_lockstep_ceiling import _echo, _settings, echo_fleet, spin  # noqa: E402  (bench/ is on sys.path)


def measure(drones: int, work_ph: float, work_ap: float, pipeline: bool, seconds: float) -> float:
    with echo_fleet(drones, _echo, ("peer", work_ap)) as hub_ep:
        with _settings(hub_ep, "peer").open() as s:
            cond = threading.Condition()
            got: set[str] = set()
            want = {f"bench/act/{i}" for i in range(drones)}
            pubs = [s.declare_publisher(f"bench/sensor/{i}") for i in range(drones)]
            payload = bytes(200)
            state = {"run": False, "n": 0}

            def step():  # the physics step: work, then the sensor payloads
                if pipeline:
                    spin(work_ph * 0.4)
                    for p in pubs:
                        spin(work_ph * 0.6 / drones)
                        p.put(payload)
                else:
                    spin(work_ph)
                    for p in pubs:
                        p.put(payload)

            def on_act(sample):  # the last reply of a step steps, as the physics server's callback does
                with cond:
                    got.add(str(sample.key_expr))
                    last = got >= want
                    if last:
                        got.clear()
                        state["n"] += 1
                    cond.notify_all()
                if last and state["run"]:
                    step()

            sub = s.declare_subscriber("bench/act/*", on_act)
            deadline = time.monotonic() + 30
            while True:  # warm-up: until every echo answers one step
                with cond:
                    n0 = state["n"]
                for p in pubs:
                    p.put(payload)
                with cond:
                    if cond.wait_for(lambda: state["n"] > n0, 0.2):
                        break
                if time.monotonic() > deadline:
                    raise RuntimeError("the echo processes never answered")
            with cond:
                state["run"], n0 = True, state["n"]
            t0 = time.perf_counter()
            step()
            time.sleep(seconds)
            with cond:
                state["run"] = False
                n = state["n"] - n0
            rate = n / (time.perf_counter() - t0)
            time.sleep(0.05)
            sub.undeclare()
            for p in pubs:
                p.undeclare()
        return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--points", nargs="+", default=["0,0", "60,170", "55,150", "40,120"],
                    help="work points AP_US,PHYSICS_US (CPU microseconds per step)")
    ap.add_argument("--pipeline", choices=["both", "on", "off"], default="both")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    pipes = {"both": [False, True], "on": [True], "off": [False]}[a.pipeline]
    rows: dict[tuple, list[float]] = {}
    for _ in range(a.rounds):
        for pt in a.points:
            w_ap, w_ph = (float(x) for x in pt.split(","))
            for pipe in pipes:
                rows.setdefault((w_ap, w_ph, pipe), []).append(measure(a.drones, w_ph, w_ap, pipe, a.seconds))
    print(f"{'AP work us':>10}  {'physics work us':>15}  {'pipelined':>9}  {'exchanges/s':>24}  {'RTF @250 Hz':>18}")
    for (w_ap, w_ph, pipe), rates in rows.items():
        print(f"{w_ap:>10.0f}  {w_ph:>15.0f}  {str(pipe):>9}  {' / '.join(f'{r:.0f}' for r in rates):>24}  "
              f"{' / '.join(f'{r / 250:.1f}' for r in rates):>18}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"drones": a.drones, "rounds": a.rounds, "seconds": a.seconds,
                       "points": [{"work_ap_us": k[0], "work_physics_us": k[1], "pipelined": k[2],
                                   "exchanges_per_s": v} for k, v in rows.items()]}, f, indent=1)


if __name__ == "__main__":
    main()
