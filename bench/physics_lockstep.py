"""The physics server in a real lockstep loop: `skylane hub` + `skylane physics` processes, and this
process answering every sim_sensor at once with a fixed HIL_ACTUATOR_CONTROLS (a zero-cost autopilot),
so the numbers are the physics server's and Zenoh's share of a step.

    .venv/bin/python bench/physics_lockstep.py [--drones 1 3] [--seconds 8] [--json FILE] [-- physics args]

Prints steps/s, RTF and the CPU time per step of the physics and hub processes (from /proc).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from services.common import keys, procs  # noqa: E402
from services.common.zenoh_settings import ZenohSettings  # noqa: E402
from tests.physics.fake_autopilot import FakeAutopilots  # noqa: E402


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(n: int, seconds: float, extra: list[str], log_dir: Path) -> dict:
    ep = f"tcp/127.0.0.1:{procs.free_port()}"
    hub = procs.ServiceProcess("hub", ["hub", "--listen", ep, "--log-level", "WARNING"], log_dir=log_dir)
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = procs.LivelinessWatch(session)
    physics = ap = None
    try:
        if not watch.wait_for({keys.liveliness_key("hub", "main")}, 30):
            raise RuntimeError("hub did not come up")
        physics = procs.ServiceProcess(f"physics-{n}", ["physics", "--drones", str(n), "--connect", ep,
                                                        "--wait-for", str(n), "--log-level", "WARNING", *extra],
                                       log_dir=log_dir)
        if not watch.wait_for({keys.liveliness_key("physics", "main")}, 60):
            raise RuntimeError("physics did not come up")
        ap = FakeAutopilots(session, "default", list(range(n)))
        time.sleep(1.0)  # warm up
        s0, p0, h0, t0 = len(ap.sensors[0]), _cpu_s(physics.pid), _cpu_s(hub.pid), time.monotonic()
        time.sleep(seconds)
        steps = len(ap.sensors[0]) - s0
        wall = time.monotonic() - t0
        p_cpu, h_cpu = _cpu_s(physics.pid) - p0, _cpu_s(hub.pid) - h0
        return {"drones": n, "steps": steps, "steps_per_s": steps / wall, "rtf": steps / wall / 250,
                "physics_cpu_us_per_step": 1e6 * p_cpu / max(1, steps),
                "hub_cpu_us_per_step": 1e6 * h_cpu / max(1, steps), "load_avg": os.getloadavg()[0]}
    finally:
        if ap:
            ap.close()
        if physics:
            physics.stop()
        watch.close()
        session.close()
        hub.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, nargs="+", default=[1, 3])
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--json", metavar="FILE")
    p.add_argument("physics_args", nargs="*", help="extra `skylane physics` arguments (after --)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="skylane-bench-") as tmp:
        rows = [measure(n, args.seconds, args.physics_args, Path(tmp)) for n in args.drones]
    print(f"{'drones':>6} {'steps/s':>8} {'RTF':>6} {'physics CPU us/step':>20} {'hub CPU us/step':>16} {'load':>5}")
    for r in rows:
        print(f"{r['drones']:>6} {r['steps_per_s']:>8.0f} {r['rtf']:>6.2f} {r['physics_cpu_us_per_step']:>20.0f} "
              f"{r['hub_cpu_us_per_step']:>16.0f} {r['load_avg']:>5.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"bench": "physics_lockstep", "results": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
