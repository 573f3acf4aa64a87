"""`skylane bench rtf`: real-time factor of the stack, each autopilot its own process.

Lockstep: how much faster than real time the whole loop (physics step -> every autopilot ->
actuators -> next step) runs. Real time: whether the stack keeps up with the wall clock for N
vehicles (RTF >= 0.99 and every autopilot still live). The vehicles are armed and take off so
that the estimator, controllers and mixer all run, as in a mission. Once the take-off is
commanded this process closes its MAVLink clients (``--keep-clients`` keeps them) and, for the
window itself, subscribes to nothing: RTF comes from two physics status queries, so the window
measures the stack and not this process decoding its telemetry.
"""

from __future__ import annotations

import argparse
import logging
import os
import time

from services.bench.common import ClockWatch, write_json
from services.common import codec, keys
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.common.messages import PhysicsStatus
from services.deploy.config import PEER_MODE
from services.deploy.harness import local_stack
from services.deploy.resources import ResourceMeter, table

log = logging.getLogger("skylane.bench.rtf")


def _take_off(clients: list[ZenohMavClient], alt_m: float, timeout_s: float) -> int:
    """Arm and take off every vehicle; returns how many acknowledged the arm."""
    armed = 0
    for c in clients:
        if c.arm(timeout_s):
            armed += 1
            c.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), alt_m)
    return armed


ZENOH_MODES = {
    "client": {"mode": "client"},  # every service a client of the hub: two hops per message
    "peer": PEER_MODE,  # the launcher's default: discovery through the hub, then direct
    # Zenoh's low-latency transport everywhere: 1-10% faster lockstep at 3 vehicles (5.27/5.50/5.74x vs
    # 5.21/5.36/5.19x alternating, 2026-12-14), but with 30 vehicles the stack never came up in 3 tries (an
    # autopilot's liveliness token never seen by the launcher), so it is not the launcher's default
    "peer-lowlatency": {**PEER_MODE, "low_latency": True},
    # Zenoh's own thread pools (rx 2 workers, tx, net, acc, app) in every service instead of the default
    # zenoh.runtime "compact" (rx, net, acc on the app thread, tx on its own): what the compact runtime gives.
    # The hub keeps Zenoh's pools in both; this process keeps the runtime of the first mode measured
    "peer-zenohrt": {**PEER_MODE, "runtime": "zenoh"},
    "client-zenohrt": {"mode": "client", "runtime": "zenoh"},
}


# threading variants of the services (extra arguments per service), measured side by side
VARIANTS = {
    "default": {},
    "main": {"physics": ["--step-in-main"]},  # the physics main thread steps lockstep (the design before)
    "per-vehicle": {"physics": ["--actuator-sub", "per-vehicle"]},  # one physics actuator subscriber per vehicle
    "rt-callbacks": {"physics": ["--realtime-callbacks"]},  # real time: a callback per reply instead of the FIFO
    "rt-batch2": {"physics": ["--realtime-batch", "2"]},  # real time: sensor frames of 2 steps per put
}


def measure(drones: int, clock: str, seconds: float, fly: bool, warmup_s: float, zenoh_mode: str = "client",
            variant: str = "default", keep_clients: bool = False) -> dict:
    with local_stack(drones=drones, clock=clock, zenoh=ZENOH_MODES[zenoh_mode],
                     extra=VARIANTS[variant]) as stack:
        session = stack.session
        watch = ClockWatch(session, stack.cfg.run)
        clients = [ZenohMavClient(session, stack.cfg.run, i) for i in range(drones)]
        try:
            if watch.wait_sim_time(0.0, 60.0) is None:
                raise RuntimeError("no clock from physics")
            armed = _take_off(clients, 10.0, 60.0) if fly else 0
            if not keep_clients:
                # the take-off is commanded: stop parsing every vehicle's telemetry here, so the window
                # measures the stack, not this process's pymavlink (30 vehicles: ~3k messages/s)
                for c in clients:
                    c.close()
                clients = []
            if watch.wait_sim_time(watch.last.t_sim_s + warmup_s, 120.0) is None:
                raise RuntimeError("sim time stopped during the warm-up")
            # the window itself: two status queries to physics, nothing subscribed in between (decoding
            # the clock and world state at 50 Hz of sim time costs this process ~15% of a core at 10x)
            watch.close()
            watch = None
            s0, w0 = _physics_status(session)
            meter = ResourceMeter({n: ch.pid for n, ch in stack.children.items()})
            meter.start()
            time.sleep(seconds)  # the measurement window itself (wall time is what we measure)
            usage = meter.stop()
            s1, w1 = _physics_status(session)
            sim_s, wall_s, steps = s1.t_sim_s - s0.t_sim_s, max(w1 - w0, 1e-9), s1.step - s0.step
            rtf = sim_s / wall_s
            rate_hz = steps / sim_s if sim_s > 0 else 0.0  # physics' own step rate, from its status
            cpu_us = {u.name: 1e4 * u.cpu_percent * wall_s / max(steps, 1) for u in usage}
            total_us = sum(cpu_us.values())
            cores = os.cpu_count() or 1
            return {
                "drones": drones, "clock": clock, "zenoh_mode": zenoh_mode, "variant": variant,
                "mavlink_clients_kept": keep_clients, "rtf": rtf, "sim_s": sim_s, "wall_s": wall_s,
                "steps": steps, "rate_hz": rate_hz, "armed": armed,
                "live_autopilots": sum(1 for v in s1.vehicles if v.alive),
                "cpu_percent_total": sum(u.cpu_percent for u in usage),
                "rss_mb_total": sum(u.rss_mb for u in usage),
                "per_process": {u.name: {"cpu_percent": u.cpu_percent, "rss_mb": u.rss_mb,
                                         "cpu_us_per_step": cpu_us[u.name]} for u in usage},
                # CPU time of the whole stack per physics step, and the RTF it would reach if it kept every
                # core of this machine busy all the time: lockstep can never run faster than that
                "cpu_us_per_step": total_us, "cores": cores,
                "cpu_bound_rtf": cores * 1e6 / (total_us * rate_hz) if total_us > 0 and rate_hz > 0 else float("inf"),
            }
        finally:
            for c in clients:
                c.close()
            if watch is not None:
                watch.close()


def _physics_status(session) -> tuple[PhysicsStatus, float]:
    """Physics' status (sim time, live vehicles) and the wall time its reply arrived."""
    for reply in session.get(keys.ctl_key("physics", "status"), timeout=5.0):
        if reply.ok is not None:
            st = codec.decode(PhysicsStatus, reply.ok.payload.to_bytes())
            if st.state in ("running", "paused"):
                return st, time.monotonic()
    raise RuntimeError("no status from physics")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane bench rtf", description=__doc__)
    p.add_argument("--drones", type=int, nargs="+", default=[3], help="vehicle counts to measure")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--seconds", type=float, default=15.0, help="wall-clock measurement window")
    p.add_argument("--warmup-s", type=float, default=3.0, help="sim seconds to skip after take-off")
    p.add_argument("--no-fly", action="store_true", help="leave the vehicles on the ground")
    p.add_argument("--zenoh-mode", nargs="+", choices=sorted(ZENOH_MODES), default=["peer"],
                   help="client: through the hub; peer: gossip discovery, then direct (measured side by side)")
    p.add_argument("--variant", nargs="+", choices=list(VARIANTS), default=["default"],
                   help="threading variants of physics and autopilots (measured side by side)")
    p.add_argument("--keep-clients", action="store_true",
                   help="keep this process's MAVLink client of every vehicle (parsing all telemetry) during the "
                        "window; by default they close once the take-off is commanded")
    p.add_argument("--repeat", type=int, default=1, help="measure every configuration this many times, interleaved")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error(f"--repeat: {args.repeat} must be >= 1")
    if args.seconds <= 0 or args.warmup_s < 0:
        p.error("--seconds must be > 0 and --warmup-s >= 0")
    if any(not 1 <= n <= 100 for n in args.drones):
        p.error(f"--drones: {args.drones}: each must be in [1, 100]")
    logging.basicConfig(level=logging.WARNING)
    rows, results = [], []
    configs = [(n, m, pa) for _ in range(args.repeat) for n in args.drones for m in args.zenoh_mode
               for pa in args.variant]
    head = ["drones", "clock", "zenoh", "variant", "RTF", "sim s", "wall s", "armed", "live", "CPU", "RSS MB",
            "CPU us/step", "CPU-bound RTF", "RTF>=1"]
    for n, mode, variant in configs:
        r = measure(n, args.clock, args.seconds, not args.no_fly, args.warmup_s, mode, variant, args.keep_clients)
        results.append(r)
        holds = r["rtf"] >= 0.99 and r["live_autopilots"] == n
        rows.append([n, r["clock"], mode, variant, f"{r['rtf']:.2f}", f"{r['sim_s']:.1f}", f"{r['wall_s']:.1f}",
                     f"{r['armed']}/{n}", f"{r['live_autopilots']}/{n}", f"{r['cpu_percent_total']:.0f}%",
                     f"{r['rss_mb_total']:.0f}", f"{r['cpu_us_per_step']:.0f}", f"{r['cpu_bound_rtf']:.1f}",
                     "yes" if holds else "no"])
        print(table(rows[-1:], head), flush=True)
    print()
    print(table(rows, head))
    print("CPU is percent of one core summed over every process of the stack (hub, physics, autopilots).")
    print(f"CPU us/step: that CPU time per physics step. CPU-bound RTF: the RTF at which that CPU time would fill "
          f"all {os.cpu_count()} cores, the ceiling of lockstep on this machine.")
    write_json(args.json, {"bench": "rtf", "results": results})
    return 0
