"""`skylane bench latency`: a MAVLink setpoint sent by a client -> applied by the autopilot.

The client sends SET_POSITION_TARGET_LOCAL_NED (velocity) with a unique value at a fixed rate;
the autopilot applies it on receipt and echoes the active setpoint as POSITION_TARGET_LOCAL_NED.
Two numbers per sample:

* send -> applied, one way: the autopilot runs with --trace-setpoints and puts the CLOCK_MONOTONIC time
  at which its commander took each setpoint (SetpointTrace, after the echo); the client, on the same
  host, subtracts its own monotonic send stamp (taken before packing). This is what the target names.
* the round trip, client send -> echo received: an upper bound on send -> applied that needs no
  shared clock (the client's parsing of the echo is in it).

Over Zenoh (the bench's session is a peer of the stack, as every service: direct to the autopilot after
discovery through the hub) and over UDP (PX4 SITL's offboard port).
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time

from services.bench.common import percentile, write_json
from services.common import codec, keys
from services.common.messages import SetpointTrace
from services.common.mavclient import ZenohMavClient
from services.common.mavlink import mavlink
from services.deploy.harness import local_stack
from services.deploy.resources import table

TRACE_WAIT_S = 0.05  # how long a sample waits for its SetpointTrace after the echo
log = logging.getLogger("skylane.bench.latency")
VELOCITY_ONLY = 0b0000_1101_1100_0111  # PX4 type_mask: ignore position, acceleration, yaw, yaw rate


def _setpoint(target_system: int, k: int):
    vx = ((k % 1000) + 1) * 1e-3  # unique per sample, exact in float32
    return vx, mavlink.MAVLink_set_position_target_local_ned_message(
        k & 0xFFFFFFFF, target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY,
        0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)


def _run(send, samples: int, rate_hz: float, echoes: dict, traces: dict, cond: threading.Condition,
         timeout_s: float) -> tuple[list[float], list[float]]:
    """``samples`` setpoints at ``rate_hz``: (round trips, one-way send -> applied), in ms."""
    rtts, one_way = [], []
    period = 1.0 / rate_hz
    next_t = time.perf_counter()
    for k in range(samples):
        with cond:
            echoes.clear()
            traces.clear()
        t0_ns = time.monotonic_ns()  # before packing and sending: all of the client's share is in the sample
        t0 = time.perf_counter()
        vx = send(k)
        with cond:
            ok = cond.wait_for(lambda: vx in echoes, timeout_s)
            t1 = echoes.get(vx) if ok else None
            # the trace follows the echo from the same callback; a short wait for it
            got = ok and cond.wait_for(lambda: vx in traces, TRACE_WAIT_S)
            t_applied_ns = traces.get(vx) if got else None
        if t1 is not None:
            rtts.append((t1 - t0) * 1e3)
        if t_applied_ns is not None:
            one_way.append((t_applied_ns - t0_ns) * 1e-6)
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
    return rtts, one_way


def _summary(xs: list[float], prefix: str) -> dict[str, float]:
    """p50, p99, mean and max of ``xs`` (ms), NaN when empty, as ``<prefix>p50_ms`` etc."""
    nan = float("nan")
    return {f"{prefix}p50_ms": percentile(xs, 50), f"{prefix}p99_ms": percentile(xs, 99),
            f"{prefix}mean_ms": sum(xs) / len(xs) if xs else nan, f"{prefix}max_ms": max(xs, default=nan)}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane bench latency", description=__doc__)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--rate-hz", type=float, default=50.0, help="command rate (the paper: 50 Hz)")
    p.add_argument("--transport", choices=["zenoh", "udp", "both"], default="both")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    results = {}
    with local_stack(drones=1, clock="realtime", udp=args.transport != "zenoh",
                     extra={"autopilot": ["--trace-setpoints"]}) as stack:
        run = stack.cfg.run
        echoes: dict[float, float] = {}
        traces: dict[float, int] = {}
        bad_traces = [0]
        cond = threading.Condition()

        def on_trace(sample):
            try:
                msg = codec.decode(SetpointTrace, sample.payload.to_bytes())
            except codec.DecodeError as exc:
                with cond:
                    bad_traces[0] += 1
                log.warning("bad SetpointTrace: %s", exc)
                return
            with cond:
                traces[round(msg.vel_ned_mps[0], 6)] = msg.t_applied_mono_ns
                cond.notify_all()

        trace_sub = stack.session.declare_subscriber(keys.uav_key(run, 0, "setpoint_trace"), on_trace)

        def on_msg(m, t):
            if m.get_type() == "POSITION_TARGET_LOCAL_NED":
                with cond:
                    echoes[round(m.vx, 6)] = t
                    cond.notify_all()

        client = ZenohMavClient(stack.session, run, 0, on_message=on_msg)
        try:
            if not client.wait_for(lambda c: "HEARTBEAT" in c.last, 30):
                raise RuntimeError("no HEARTBEAT from the autopilot over Zenoh")
            if args.transport in ("zenoh", "both"):
                def send_z(k):
                    vx, msg = _setpoint(1, k)
                    client.send(msg)
                    return round(vx, 6)
                _run(send_z, 20, args.rate_hz, echoes, traces, cond, 1.0)  # warm-up
                results["zenoh"] = _run(send_z, args.samples, args.rate_hz, echoes, traces, cond, 1.0)
            # the UDP samples are UDP echoes only: the autopilot echoes on every link, so the Zenoh client
            # (and its parsing of all telemetry) goes away first
            client.close()
            if args.transport in ("udp", "both"):
                port = stack.cfg.udp_offboard_base
                conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                                  source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                                                  dialect="common")
                if conn.wait_heartbeat(timeout=30) is None:
                    raise RuntimeError(f"no HEARTBEAT on UDP {port}")
                stop = threading.Event()

                def rx():
                    while not stop.is_set():
                        m = conn.recv_match(type="POSITION_TARGET_LOCAL_NED", blocking=True, timeout=0.2)
                        if m is not None:
                            on_msg(m, time.perf_counter())

                th = threading.Thread(target=rx, daemon=True)
                th.start()

                def send_u(k):
                    vx, msg = _setpoint(1, k)
                    conn.mav.send(msg)
                    return round(vx, 6)
                try:
                    _run(send_u, 20, args.rate_hz, echoes, traces, cond, 1.0)
                    results["udp"] = _run(send_u, args.samples, args.rate_hz, echoes, traces, cond, 1.0)
                finally:
                    stop.set()
                    th.join(2)
                    conn.close()
        finally:
            client.close()  # (again: closing twice is harmless)
            trace_sub.undeclare()
    rows, out = [], {"bench": "latency", "samples": args.samples, "rate_hz": args.rate_hz, "results": {},
                     "bad_traces": bad_traces[0]}
    for name, (rtts, one_way) in results.items():
        stats = {"received": len(rtts), **_summary(rtts, ""), "applied": len(one_way), **_summary(one_way, "one_way_")}
        out["results"][name] = stats
        rows.append([name, f"{stats['applied']}/{args.samples}", f"{stats['one_way_p50_ms']:.3f}",
                     f"{stats['one_way_p99_ms']:.3f}", f"{stats['one_way_max_ms']:.3f}",
                     f"{stats['received']}/{args.samples}", f"{stats['p50_ms']:.3f}", f"{stats['p99_ms']:.3f}",
                     f"{stats['mean_ms']:.3f}", f"{stats['max_ms']:.3f}"])
    print(table(rows, ["transport", "applied", "p50 ms", "p99 ms", "max ms",
                       "echoed", "RTT p50", "RTT p99", "RTT mean", "RTT max"]))
    print(f"send -> applied (one way, the autopilot's monotonic apply stamp) and round trip client send -> "
          f"POSITION_TARGET_LOCAL_NED echo, {args.rate_hz:g} Hz commands (the paper: 2.1 ms mean over ROS 2 DDS "
          "at 50 Hz; target p99 <= 1 ms).")
    write_json(args.json, out)
    return 0
