"""Safety monitor benchmarks: ``python -m services.safety.bench [--drones 3,10,30,100] [--e2e] [--json FILE]``.

* core: cost of one WorldState through the monitor core (``SafetyMonitor.world_state``: geofence,
  CPA of every airborne pair, hysteresis), through ``RunMetrics.add_world_state``, and the msgpack
  decode the adapter does first, for N drones in random traffic (all airborne, 40% in conflict).
* e2e (``--e2e``): real processes, hub + ``skylane safety``; time from publishing the first
  WorldState in which a pair is inside the separation to receiving its loss_of_separation
  SafetyEvent, and (last trial) to receiving the EstopCommand.

Prints a table; ``--json FILE`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import time

import numpy as np

from services.common import codec, keys
from services.common.messages import EstopCommand, SafetyEvent, VehicleState, WorldState
from services.safety.core import MonitorConfig, SafetyMonitor
from services.safety.metrics import RunMetrics


def _traffic(n: int, samples: int, seed: int = 1) -> list[WorldState]:
    rng = np.random.default_rng(seed)
    half = max(20.0, 6.0 * n ** 0.5)  # keep density (and so the conflict share) roughly constant
    pos = np.column_stack([rng.uniform(-half, half, (n, 2)), rng.uniform(10, 40, n)])
    vel = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-0.5, 0.5, n)])
    out = []
    for k in range(samples):
        t = k * 0.02
        p = pos + vel * t
        out.append(WorldState("bench", t, k, (0.0, 0.0, 0.0), [
            VehicleState(i, t, tuple(p[i]), tuple(vel[i]), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.5,) * 4, 0.0,
                         False, True) for i in range(n)]))
    return out


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def bench_core(n: int, samples: int) -> dict:
    frames = _traffic(n, samples)
    payloads = [codec.encode(f) for f in frames]
    mon = SafetyMonitor(MonitorConfig(require_heartbeat=False), "bench")
    met = RunMetrics("bench")
    t_core, t_met, t_dec, events = [], [], [], 0
    for f, p in zip(frames, payloads):
        a = time.perf_counter()
        codec.decode(WorldState, p)
        b = time.perf_counter()
        events += len(mon.world_state(f, b).events)
        c = time.perf_counter()
        met.add_world_state(f)
        d = time.perf_counter()
        t_dec.append(b - a)
        t_core.append(c - b)
        t_met.append(d - c)
    us = 1e6
    return {"drones": n, "pairs": n * (n - 1) // 2, "samples": samples, "events": events,
            "decode_us_p50": statistics.median(t_dec) * us, "core_us_p50": statistics.median(t_core) * us,
            "core_us_p99": _pct(t_core, 0.99) * us, "metrics_us_p50": statistics.median(t_met) * us,
            "cpu_share_at_50hz": (statistics.mean(t_dec) + statistics.mean(t_core) + statistics.mean(t_met)) * 50}


def bench_e2e(trials: int) -> dict:
    from services.common.procs import LivelinessWatch, ServiceProcess, free_port
    from services.common.zenoh_settings import ZenohSettings

    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep, "--log-level", "WARNING"])
    procs = [hub]
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(session)
    got: queue.Queue = queue.Queue()
    lat_ev, lat_estop = [], float("nan")
    try:
        if not watch.wait_for({keys.liveliness_key("hub", "main")}, 30):
            raise RuntimeError("hub did not start")
        procs.append(ServiceProcess("safety", ["safety", "--run", "bench", "--connect", ep, "--no-require-heartbeat",
                                               "--lookahead-s", "0", "--log-level", "WARNING"]))
        if not watch.wait_for({keys.liveliness_key("safety", "main")}, 30):
            raise RuntimeError("safety did not start")
        subs = [session.declare_subscriber(keys.run_key("bench", "safety_event"),
                                           lambda s: got.put((time.perf_counter(), codec.decode(SafetyEvent, s.payload.to_bytes())))),
                session.declare_subscriber(keys.run_key("bench", "safety_estop"),
                                           lambda s: got.put((time.perf_counter(), codec.decode(EstopCommand, s.payload.to_bytes()))))]
        pub = session.declare_publisher(keys.run_key("bench", "world_state"))
        step = 0

        def put(t, pairs):
            nonlocal step
            step += 1
            vs = [VehicleState(u, t, p, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.5,) * 4, 0.0,
                               False, True) for u, p in pairs]
            payload = codec.encode(WorldState("bench", t, step, (0.0, 0.0, 0.0), vs))
            t0 = time.perf_counter()
            pub.put(payload)
            return t0

        t = 0.0
        for k in range(trials):
            a, b = 2 * k, 2 * k + 1
            t += 0.02
            put(t, [(a, (0.0, 0.0, 20.0)), (b, (10.0, 0.0, 20.0))])
            t += 0.02
            t0 = put(t, [(a, (0.0, 0.0, 20.0)), (b, (3.0, 0.0, 20.0))])
            while True:
                when, msg = got.get(timeout=10)
                if isinstance(msg, SafetyEvent) and msg.kind == "loss_of_separation" and msg.phase == "start" \
                        and msg.uav_ids == [a, b]:
                    lat_ev.append(when - t0)
                    break
        # e-stop latency: turn the action on via a fresh run (RunAnnounce is not needed: CLI run + new process)
        procs[-1].stop()
        procs.append(ServiceProcess("safety", ["safety", "--run", "bench", "--connect", ep, "--no-require-heartbeat",
                                               "--lookahead-s", "0", "--on-loss-of-separation", "estop",
                                               "--log-level", "WARNING"]))
        watch.wait_gone(keys.liveliness_key("safety", "main"), 10)
        if not watch.wait_for({keys.liveliness_key("safety", "main")}, 30):
            raise RuntimeError("safety (estop) did not start")
        t += 0.02
        t0 = put(t, [(0, (0.0, 0.0, 20.0)), (1, (3.0, 0.0, 20.0))])
        while True:
            when, msg = got.get(timeout=10)
            if isinstance(msg, EstopCommand):
                lat_estop = when - t0
                break
        for s in subs:
            s.undeclare()
    finally:
        watch.close()
        session.close()
        for p in reversed(procs):
            p.stop()
    ms = 1e3
    return {"trials": trials, "los_event_ms_p50": statistics.median(lat_ev) * ms,
            "los_event_ms_p90": _pct(lat_ev, 0.9) * ms, "los_event_ms_max": max(lat_ev) * ms,
            "estop_ms": lat_estop * ms}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.safety.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--drones", default="3,10,30,100", help="comma-separated fleet sizes")
    p.add_argument("--samples", type=int, default=500, help="WorldStates per fleet size")
    p.add_argument("--e2e", action="store_true", help="also measure detection latency through real processes")
    p.add_argument("--trials", type=int, default=50, help="e2e trials")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = p.parse_args(argv)
    rows = [bench_core(int(n), args.samples) for n in args.drones.split(",")]
    print(f"{'drones':>6} {'pairs':>6} {'decode_us':>10} {'core_us_p50':>12} {'core_us_p99':>12} "
          f"{'metrics_us':>11} {'cpu@50Hz':>9} {'events':>7}")
    for r in rows:
        print(f"{r['drones']:>6} {r['pairs']:>6} {r['decode_us_p50']:>10.1f} {r['core_us_p50']:>12.1f} "
              f"{r['core_us_p99']:>12.1f} {r['metrics_us_p50']:>11.1f} {r['cpu_share_at_50hz']:>9.1%} {r['events']:>7}")
    result = {"core": rows}
    if args.e2e:
        e = bench_e2e(args.trials)
        result["e2e"] = e
        print(f"\ne2e WorldState -> loss_of_separation SafetyEvent over {e['trials']} trials: p50 "
              f"{e['los_event_ms_p50']:.2f} ms, p90 {e['los_event_ms_p90']:.2f} ms, max {e['los_event_ms_max']:.2f} ms; "
              f"-> EstopCommand {e['estop_ms']:.2f} ms")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
