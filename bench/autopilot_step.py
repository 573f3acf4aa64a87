"""Cost of one autopilot control step in CPython (parse HIL_SENSOR, estimator, controller, mixer, pack reply).

Usage: python bench/autopilot_step.py [--steps N] [--json FILE]
Feeds a synthetic hover stream (HIL_SENSOR every step, HIL_GPS every 25th) to an armed vehicle
holding position, through the same ``MavlinkInterface.handle_sim`` the process runs, and times
each stage separately. Prints a table of mean / p50 / p99 microseconds.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.autopilot import fastmav  # noqa: E402
from services.autopilot.core import Autopilot  # noqa: E402
from services.autopilot.mavlink_iface import MavlinkInterface  # noqa: E402
from services.common import mavlink as mavdefs  # noqa: E402
from services.common.mavlink import MavEndpoint, mavlink  # noqa: E402
from services.common.vehicle import GRAVITY_MPS2  # noqa: E402


def payloads(n: int, seed: int = 1):
    rng = random.Random(seed)
    ep = MavEndpoint(0, 0)
    lat, lon = mavdefs.gps_from_ned(5.0, -3.0)
    mag = mavdefs.WORLD_MAG_NED_GAUSS
    out = []
    for k in range(n):
        t = 1_000_000 + 4000 * k
        g = rng.gauss
        data = ep.pack(mavlink.MAVLink_hil_sensor_message(
            t, g(0, 0.05), g(0, 0.05), -GRAVITY_MPS2 + g(0, 0.05), g(0, 0.003), g(0, 0.003), g(0, 0.003),
            mag[0] + g(0, 0.003), mag[1] + g(0, 0.003), mag[2] + g(0, 0.003), 955.0 + g(0, 0.01), 0.0, 500.0,
            15.0, 0x1FFF if k % 5 == 0 else 0x3F, 0))
        if k % 25 == 0:
            data += ep.pack(mavlink.MAVLink_hil_gps_message(
                t, 3, int(lat * 1e7), int(lon * 1e7), 498000, 30, 50, 0, 0, 0, 0, 65535, 12))
        out.append(data)
    return out


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def main() -> int:
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap_.add_argument("--steps", type=int, default=20000)
    ap_.add_argument("--outer-divider", type=int, default=None,
                     help="position/velocity loop divider (default: control.OUTER_LOOP_DIVIDER)")
    ap_.add_argument("--json", metavar="FILE")
    args = ap_.parse_args()
    data = payloads(args.steps + 500)
    ap = Autopilot()
    if args.outer_divider is not None:
        ap.ctl.outer_divider = args.outer_divider
    iface = MavlinkInterface(ap, 0)
    for d in data[:500]:  # converge, then arm and take off (the cascade runs from here on)
        iface.handle_sim(d)
    assert ap.est.converged, "bench stream did not converge the estimator"
    ap.arm(force=True)
    ap.takeoff(10.0)
    data = data[500:]
    clk = time.perf_counter_ns
    stages = {k: [] for k in ("split+decode", "estimator", "commander+control+mixer", "pack reply", "handle_sim total")}
    for d in data:
        t0 = clk()
        frames = fastmav.split_frames(d)
        s = fastmav.decode_hil_sensor(frames[0][3])
        t1 = clk()
        stages["split+decode"].append(t1 - t0)
        # estimator alone on a copy of the state would diverge from the real loop; time it inline:
    # full loop through the interface, instrumenting the core
    est_on_sensor = ap.est.on_sensor
    est_t = []

    def timed_on_sensor(*a):
        t = clk()
        est_on_sensor(*a)
        est_t.append(clk() - t)

    ap.est.on_sensor = timed_on_sensor
    step = ap.step
    step_t = []

    def timed_step(*a):
        t = clk()
        r = step(*a)
        step_t.append(clk() - t)
        return r

    ap.step = timed_step
    packer = iface.act
    pack = packer.hil_actuator_controls
    pack_t = []

    def timed_pack(*a):
        t = clk()
        r = pack(*a)
        pack_t.append(clk() - t)
        return r

    packer.hil_actuator_controls = timed_pack
    tele_bytes = 0
    for d in data:
        t0 = clk()
        rep, tele, err = iface.handle_sim(d)
        stages["handle_sim total"].append(clk() - t0)
        tele_bytes += sum(map(len, tele))
        assert err is None and len(rep) == 1
    stages["estimator"] = est_t
    stages["commander+control+mixer"] = [a - b for a, b in zip(step_t, est_t)]
    stages["pack reply"] = pack_t
    ap.est.on_sensor = est_on_sensor
    ap.step = step
    rows = {}
    print(f"autopilot step cost, {len(data)} steps, state {ap.cmd.state.value}, Python {sys.version.split()[0]}")
    print(f"{'stage':<26}{'mean us':>10}{'p50 us':>10}{'p99 us':>10}")
    for name, xs in stages.items():
        us = [x / 1000 for x in xs]
        rows[name] = {"mean_us": statistics.fmean(us), "p50_us": pct(us, 50), "p99_us": pct(us, 99)}
        r = rows[name]
        print(f"{name:<26}{r['mean_us']:>10.1f}{r['p50_us']:>10.1f}{r['p99_us']:>10.1f}")
    print(f"telemetry: {tele_bytes / len(data):.0f} bytes per step on average (packed with pymavlink)")
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": len(data), "stages": rows,
                                               "python": sys.version.split()[0]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
