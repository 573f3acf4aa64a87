"""One autopilot process in lockstep over Zenoh: HIL_SENSOR out, wait for its HIL_ACTUATOR_CONTROLS, repeat.

Usage: python bench/autopilot_lockstep.py [--steps N] [--udp] [--json FILE]
Starts `skylane hub` and `skylane autopilot` on free ports, converges the estimator on a synthetic
hover stream, force-arms and takes off (so the whole cascade runs), then times N lockstep round
trips (this process plays the physics server). Prints steps/s, round trip p50/p99 and the
autopilot process's CPU per step (psutil), i.e. what one vehicle costs the 2-core budget.
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from autopilot_step import payloads  # noqa: E402

from services.common import keys  # noqa: E402
from services.common.mavlink import MavEndpoint, mavlink  # noqa: E402
from services.common.procs import LivelinessWatch, ServiceProcess, free_port, free_udp_port  # noqa: E402
from services.common.zenoh_settings import ZenohSettings  # noqa: E402

RUN = "bench"


def main() -> int:
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap_.add_argument("--steps", type=int, default=10000)
    ap_.add_argument("--udp", action="store_true", help="also run the UDP links (telemetry to 3 ports)")
    ap_.add_argument("--json", metavar="FILE")
    args = ap_.parse_args()
    logs = Path(tempfile.mkdtemp(prefix="skylane-bench-ap-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = ServiceProcess("hub", ["hub", "--listen", ep], log_dir=logs)
    argv = ["autopilot", "--id", "0", "--run", RUN, "--connect", ep, "--log-level", "WARNING"]
    if args.udp:
        argv += ["--udp-offboard-port", str(free_udp_port()), "--udp-local-port", str(free_udp_port()),
                 "--udp-gcs-port", str(free_udp_port())]
    else:
        argv += ["--no-udp"]
    ap = None
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    try:
        watch = LivelinessWatch(session)
        ap = ServiceProcess("autopilot", argv, log_dir=logs)
        if not watch.wait_for({keys.liveliness_key("autopilot", "0")}, 60):
            raise SystemExit("autopilot never became live")
        watch.close()
        data = payloads(args.steps + 600)
        got: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(keys.uav_key(RUN, 0, "sim_actuator"), lambda s: got.put(None))
        pub = session.declare_publisher(keys.uav_key(RUN, 0, "sim_sensor"))
        cmd = session.declare_publisher(keys.uav_key(RUN, 0, "mavlink_in"))
        gcs = MavEndpoint(255, 190)
        while got.empty():  # routes settle
            pub.put(data[0])
            time.sleep(0.05)
        time.sleep(0.2)
        while not got.empty():
            got.get()
        for d in data[1:500]:
            pub.put(d)
            got.get(timeout=10)
        cmd.put(gcs.pack(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0)))
        cmd.put(gcs.pack(mavlink.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 10.0)))
        for d in data[500:600]:
            pub.put(d)
            got.get(timeout=10)
        proc = psutil.Process(ap.pid)
        c0 = sum(proc.cpu_times()[:2])
        rtt = []
        t0 = time.perf_counter()
        for d in data[600:]:
            t = time.perf_counter()
            pub.put(d)
            got.get(timeout=10)
            rtt.append(time.perf_counter() - t)
        wall = time.perf_counter() - t0
        cpu = sum(proc.cpu_times()[:2]) - c0
        for d in (sub, pub, cmd):
            d.undeclare()
    finally:
        rc = ap.stop() if ap is not None else None
        session.close()
        hub.stop()
    n = len(rtt)
    rtt.sort()
    res = {"steps": n, "udp": args.udp, "steps_per_s": n / wall, "rtf_one_vehicle": n / wall / 250.0,
           "rtt_p50_us": rtt[n // 2] * 1e6, "rtt_p99_us": rtt[int(n * 0.99)] * 1e6,
           "rtt_mean_us": statistics.fmean(rtt) * 1e6, "autopilot_cpu_us_per_step": cpu / n * 1e6,
           "autopilot_exit_code": rc, "load_avg_1m": psutil.getloadavg()[0]}
    print(f"autopilot lockstep over Zenoh (client -> hub -> autopilot), {n} steps, udp {'on' if args.udp else 'off'}")
    print(f"{'steps/s':>10}{'RTF(1)':>8}{'rtt p50 us':>12}{'rtt p99 us':>12}{'AP CPU us/step':>16}{'load 1m':>9}")
    print(f"{res['steps_per_s']:>10.0f}{res['rtf_one_vehicle']:>8.1f}{res['rtt_p50_us']:>12.0f}"
          f"{res['rtt_p99_us']:>12.0f}{res['autopilot_cpu_us_per_step']:>16.0f}{res['load_avg_1m']:>9.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
