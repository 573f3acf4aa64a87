"""Cost of one autopilot control step in CPython (parse HIL_SENSOR, estimator, controller, mixer, pack reply).

Usage: python bench/autopilot_step.py [--steps N] [--scenario ground|flight] [--json FILE]
``ground`` (default): a synthetic hover stream on the ground (HIL_SENSOR every step, HIL_GPS every 25th)
to a force-armed vehicle in TAKEOFF (the whole cascade runs, the vehicle never lifts off).
``flight``: the vehicle flies the small rigid-body model of tests/autopilot (sensor noise, HIL_GPS every
25th step, HIL_STATE_QUATERNION every 10th): take-off to 10 m, hold, then offboard position setpoints at
~30 Hz (the model's step is not timed). Both go through the ``MavlinkInterface`` calls the process makes:
``sim_reply`` (the lockstep critical path, up to the reply frame) then ``sim_after`` (telemetry etc.,
after the reply is on the wire); each stage is timed separately. Prints mean / p50 / p99 microseconds.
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


class FlightSource:
    """Sensor payloads of the rigid-body model flown by the autopilot's own replies (closed loop)."""

    def __init__(self, iface, seed: int = 3):
        from tests.autopilot.sim6dof import Quad
        self.quad = Quad(noise=1.0, seed=seed)
        self.iface = iface
        self.ep = MavEndpoint(0, 0)
        self.gcs = MavEndpoint(255, 190)
        self.t = 1_000_000
        self.k = 0

    def payload(self) -> bytes:
        return self.quad.hil_payload(self.ep, self.t, self.k, mag_baro_every=5)

    def actuate(self, reply: bytes) -> None:
        m = self.ep.parse(reply)[0]
        self.quad.step(m.controls[:4], 0.004)
        self.t += 4000
        self.k += 1

    def command(self, msg) -> None:
        self.iface.handle_mavlink(self.gcs.pack(msg))

    def client(self, i: int) -> None:
        """The offboard client: position setpoints at ~30 Hz from 12 s on, OFFBOARD at 13 s."""
        if i >= 3000 and i % 8 == 0:
            x = 5.0 if (i // 2500) % 2 else -5.0
            self.command(mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111000, x, 3.0, -10.0, 0, 0, 0, 0, 0, 0, 0.5, 0))
        if i == 3250:
            self.command(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))


def run_flight(iface, n: int, clk, timed) -> None:
    """Converge, arm, take off to 10 m (hold), then offboard; ``timed(payload)`` is the measured call."""
    src = FlightSource(iface)
    for i in range(1000):
        rep, _tele, _err = iface.handle_sim(src.payload())
        src.actuate(rep[0])
    assert iface.ap.est.converged, "flight did not converge the estimator"
    src.command(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    src.command(mavlink.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, float("nan")))
    for i in range(n):
        src.client(i)
        rep = timed(src.payload())
        src.actuate(rep[0])


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def main() -> int:
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap_.add_argument("--steps", type=int, default=20000)
    ap_.add_argument("--scenario", choices=("ground", "flight"), default="ground")
    ap_.add_argument("--outer-divider", type=int, default=None,
                     help="position/velocity loop divider (default: control.OUTER_LOOP_DIVIDER)")
    ap_.add_argument("--json", metavar="FILE")
    args = ap_.parse_args()
    ap = Autopilot()
    if args.outer_divider is not None:
        ap.ctl.outer_divider = args.outer_divider
    iface = MavlinkInterface(ap, 0)
    clk = time.perf_counter_ns
    control_stage = "control+mixer" if hasattr(ap, "control_step") else "commander+control+mixer"
    stages = {k: [] for k in ("split+decode", "estimator", control_stage, "pack reply",
                              "reply (critical path)", "after reply", "handle_sim total")}
    # instrument the core (estimator and step inline: a copy of the state would diverge from the loop)
    est_on_sensor = ap.est.on_sensor
    est_t = []

    def timed_on_sensor(*a):
        t = clk()
        est_on_sensor(*a)
        est_t.append(clk() - t)

    # the control step the interface calls: control_step (the supervision runs after the reply), or step
    # in older trees (commander, land detector and battery before the cascade, on the critical path)
    step_name = "control_step" if hasattr(ap, "control_step") else "step"
    step = getattr(ap, step_name)
    step_t = []

    def timed_step(*a):
        t = clk()
        r = step(*a)
        step_t.append(clk() - t)
        return r

    packer = iface.act
    pack_name = "motors" if hasattr(packer, "motors") else "hil_actuator_controls"
    pack = getattr(packer, pack_name)
    pack_t = []

    def timed_pack(*a):
        t = clk()
        r = pack(*a)
        pack_t.append(clk() - t)
        return r

    split_ok = hasattr(iface, "sim_reply")  # older trees: handle_sim only
    # the splitter the interface uses: split_payloads -> (msgid, payload), older split_frames -> (..., payload, raw)
    split = getattr(fastmav, "split_payloads", None) or (lambda d: [f[:4] for f in fastmav.split_frames(d)])
    tele_bytes = 0

    def timed(d: bytes) -> list:
        nonlocal tele_bytes
        t0 = clk()
        frames = split(d)
        fastmav.decode_hil_sensor(next(f[-1] for f in frames if f[0] == fastmav.HIL_SENSOR_ID))
        stages["split+decode"].append(clk() - t0)
        if split_ok:
            t0 = clk()
            rep, err = iface.sim_reply(d)
            t1 = clk()
            tele = iface.sim_after()
            t2 = clk()
            stages["reply (critical path)"].append(t1 - t0)
            stages["after reply"].append(t2 - t1)
            stages["handle_sim total"].append(t2 - t0)
        else:
            t0 = clk()
            rep, tele, err = iface.handle_sim(d)
            stages["handle_sim total"].append(clk() - t0)
        tele_bytes += sum(map(len, tele))
        assert err is None and len(rep) == 1
        return rep

    def instrument() -> None:
        ap.est.on_sensor = timed_on_sensor
        setattr(ap, step_name, timed_step)
        setattr(packer, pack_name, timed_pack)

    if args.scenario == "ground":
        data = payloads(args.steps + 500)
        for d in data[:500]:  # converge, then arm and take off (the cascade runs from here on)
            iface.handle_sim(d)
        assert ap.est.converged, "bench stream did not converge the estimator"
        ap.arm(force=True)
        ap.takeoff(10.0)
        instrument()
        for d in data[500:]:
            timed(d)
    else:
        states = {}

        def timed_flight(d):
            if not est_t and iface.ap.cmd.state.value != "disarmed":
                instrument()  # from the take-off on
            rep = timed(d) if est_t or ap.est.on_sensor is timed_on_sensor else iface.handle_sim(d)[0]
            states[ap.cmd.state.value] = states.get(ap.cmd.state.value, 0) + 1
            return rep

        run_flight(iface, args.steps, clk, timed_flight)
        print("steps per state:", states)
    n = len(stages["handle_sim total"])
    stages["estimator"] = est_t
    stages[control_stage] = [a - b for a, b in zip(step_t, est_t)]
    stages["pack reply"] = pack_t
    ap.est.on_sensor = est_on_sensor
    setattr(ap, step_name, step)
    rows = {}
    print(f"autopilot step cost, {n} steps ({args.scenario}), state {ap.cmd.state.value}, "
          f"Python {sys.version.split()[0]}")
    print(f"{'stage':<26}{'mean us':>10}{'p50 us':>10}{'p99 us':>10}")
    for name, xs in stages.items():
        if not xs:
            continue
        us = [x / 1000 for x in xs]
        rows[name] = {"mean_us": statistics.fmean(us), "p50_us": pct(us, 50), "p99_us": pct(us, 99)}
        r = rows[name]
        print(f"{name:<26}{r['mean_us']:>10.1f}{r['p50_us']:>10.1f}{r['p99_us']:>10.1f}")
    print(f"telemetry: {tele_bytes / n:.0f} bytes per step on average")
    if args.json:
        Path(args.json).write_text(json.dumps({"steps": n, "scenario": args.scenario, "stages": rows,
                                               "python": sys.version.split()[0]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
