"""One autopilot process in lockstep over Zenoh: HIL_SENSOR out, wait for its HIL_ACTUATOR_CONTROLS, repeat.

Usage: python bench/autopilot_lockstep.py [--steps N] [--udp] [--critical-path] [--json FILE]
Starts `skylane hub` and `skylane autopilot` on free ports, converges the estimator on a synthetic
hover stream, force-arms and takes off (so the whole cascade runs), then times N lockstep round
trips (this process plays the physics server). Prints steps/s, round trip p50/p99 and the
autopilot process's CPU per step (psutil), i.e. what one vehicle costs the 2-core budget.

``--critical-path`` runs the autopilot under a timing wrapper (this file, ``--child-autopilot``) that
records, inside the autopilot process, the time from entering the sim_sensor callback to the return of
the HIL_ACTUATOR_CONTROLS put (the lockstep critical path) and to the end of the callback. It patches
the adapter class from outside, so it measures older trees the same way; the wrapper costs ~1 us a step,
so take the CPU figure from a run without it.
"""

from __future__ import annotations

import argparse
import json
import os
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
CP_ENV = "SKYLANE_BENCH_CRITICAL_PATH_FILE"


def child_autopilot(argv: list[str]) -> int:
    """``skylane autopilot ARGV`` with the sim_sensor callback timed (see --critical-path)."""
    from services.autopilot import adapter as mod
    from services.cli import main as cli_main

    clk = time.perf_counter_ns
    t_in = [0]
    to_put: list[int] = []
    to_end: list[int] = []
    cls = mod.AutopilotAdapter
    on_sensor, bind_run, close = cls._on_sensor, cls.bind_run, cls.close

    class TimedPub:
        def __init__(self, pub):
            self._pub = pub

        def put(self, *a, **kw):
            self._pub.put(*a, **kw)
            to_put.append(clk() - t_in[0])

        def __getattr__(self, name):
            return getattr(self._pub, name)

    def timed_on_sensor(self, sample):
        t_in[0] = clk()
        on_sensor(self, sample)
        to_end.append(clk() - t_in[0])

    def timed_bind_run(self, run):
        bind_run(self, run)
        self._act_pub = TimedPub(self._act_pub)

    def timed_close(self):
        close(self)
        Path(os.environ[CP_ENV]).write_text(json.dumps({"to_put_ns": to_put, "to_end_ns": to_end}))

    cls._on_sensor, cls.bind_run, cls.close = timed_on_sensor, timed_bind_run, timed_close
    return cli_main(argv)


class TimedAutopilot(ServiceProcess):
    """``ServiceProcess`` running ``child_autopilot`` instead of ``skylane autopilot``."""

    def __init__(self, argv: list[str], log_dir: Path, out_file: Path):
        super().__init__("autopilot", argv, log_dir=log_dir, env={CP_ENV: str(out_file)},
                         program=[sys.executable, str(Path(__file__).resolve()), "--child-autopilot"])


def _us(xs: list[int], p: float | None = None) -> float:
    if p is None:
        return statistics.fmean(xs) / 1000
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))] / 1000


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child-autopilot":
        return child_autopilot(sys.argv[2:])
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap_.add_argument("--steps", type=int, default=10000)
    ap_.add_argument("--udp", action="store_true", help="also run the UDP links (telemetry to 3 ports)")
    ap_.add_argument("--critical-path", action="store_true",
                     help="time sensor received -> reply put inside the autopilot (adds ~1 us per step)")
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
        cp_file = logs / "critical_path.json"
        if args.critical_path:
            ap = TimedAutopilot(["autopilot", *argv[1:]], logs, cp_file)
        else:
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
    if args.critical_path:
        cp = json.loads(cp_file.read_text())
        put, end = cp["to_put_ns"][-n:], cp["to_end_ns"][-n:]  # the timed steps are the last n
        res.update({"reply_put_mean_us": _us(put), "reply_put_p50_us": _us(put, 50), "reply_put_p99_us": _us(put, 99),
                    "callback_mean_us": _us(end), "callback_p50_us": _us(end, 50), "callback_p99_us": _us(end, 99)})
    print(f"autopilot lockstep over Zenoh (client -> hub -> autopilot), {n} steps, udp {'on' if args.udp else 'off'}")
    print(f"{'steps/s':>10}{'RTF(1)':>8}{'rtt p50 us':>12}{'rtt p99 us':>12}{'AP CPU us/step':>16}{'load 1m':>9}")
    print(f"{res['steps_per_s']:>10.0f}{res['rtf_one_vehicle']:>8.1f}{res['rtt_p50_us']:>12.0f}"
          f"{res['rtt_p99_us']:>12.0f}{res['autopilot_cpu_us_per_step']:>16.0f}{res['load_avg_1m']:>9.1f}")
    if args.critical_path:
        print(f"inside the autopilot: sensor received -> reply put mean {res['reply_put_mean_us']:.0f} us, "
              f"p50 {res['reply_put_p50_us']:.0f}, p99 {res['reply_put_p99_us']:.0f}; whole callback mean "
              f"{res['callback_mean_us']:.0f} us, p50 {res['callback_p50_us']:.0f}, p99 {res['callback_p99_us']:.0f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
