"""Physics core + HIL packing throughput (no Zenoh): steps/s for N drones hovering in the city.

    .venv/bin/python bench/physics_core.py [--drones 1 3 10 30] [--seconds 3] [--json FILE]

Each step: motor lag, forces, stepSimulation, contacts, sensors due, and per vehicle the sim_sensor
payload as the adapter builds it (HIL_SENSOR + HIL_GPS/HIL_STATE_QUATERNION/OBSTACLE_DISTANCE when
due) plus parsing one HIL_ACTUATOR_CONTROLS reply. RTF = steps/s / 250.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from services.common import mavlink as mav  # noqa: E402
from services.common import vehicle  # noqa: E402
from services.physics import hil, world  # noqa: E402
from services.physics.core import CoreConfig, PhysicsCore  # noqa: E402


BLOCK = 50  # steps per block; the fastest block estimates the uncontended cost on a shared machine


def start_grid(n: int) -> list[tuple[float, float, float]]:
    """N start positions in the open (streets and outside the city), 6 m apart."""
    w = world.generate()
    try:
        return world.start_positions(w, n)
    except world.WorldError:
        return [(-95.0 + 6.0 * (i % 30), -95.0 + 6.0 * (i // 30), 0.0) for i in range(n)]


def bench(n: int, seconds: float, rate_hz: int = 250) -> dict:
    w = world.generate()
    core = PhysicsCore(w, start_grid(n), CoreConfig(rate_hz=rate_hz))
    packers = [hil.HilPacker(i + 1, 1) for i in range(n)]
    ap = [hil.HilPacker(i + 1, 1) for i in range(n)]
    parser = hil.ActuatorParser()
    hover = min(1.0, vehicle.HOVER_THROTTLE * 1.02)
    every_gps, every_state = rate_hz // 10, rate_hz // 50
    replies = [hil.pack_actuator(ap[i], 0, (hover, hover, hover, hover)) for i in range(n)]
    steps = 0
    t_phys = t_hil = 0.0
    t_end = time.perf_counter() + seconds
    cpu0, wall0 = time.process_time(), time.perf_counter()
    best, block_t0, block = float("inf"), time.perf_counter(), 0
    while True:
        t0 = time.perf_counter()
        if block == BLOCK:
            best = min(best, (t0 - block_t0) / BLOCK)
            block_t0, block = t0, 0
        if t0 >= t_end:
            break
        block += 1
        k = core.step_count
        t_usec = core.time_usec
        for i, d in enumerate(core.drones):
            pk = packers[i]
            parts = [pk.sensor(t_usec, d)]
            if k % every_gps == 0:
                parts.append(pk.gps(t_usec, d))
            if k % every_state == 0:
                lat, lon = mav.gps_from_ned(d.pos[1], d.pos[0])
                parts.append(pk.state(t_usec, d, lat, lon, w.origin_alt_m + d.pos[2]))
            if d.updated & 8:
                parts.append(pk.obstacles(t_usec, d.ranges, 30.0))
            b"".join(parts)
            cmd, _ = parser.parse(replies[i])
            core.set_motor_commands(i, cmd.motors)
        t1 = time.perf_counter()
        core.step()
        t2 = time.perf_counter()
        t_hil += t1 - t0
        t_phys += t2 - t1
        steps += 1
    cpu = time.process_time() - cpu0
    wall_total = time.perf_counter() - wall0
    core.close()
    wall = t_phys + t_hil
    return {"drones": n, "steps": steps, "steps_per_s": steps / wall, "rtf": steps / wall / rate_hz,
            "cpu_us_per_step": 1e6 * cpu / steps, "best_block_us_per_step": 1e6 * best,
            "best_block_rtf": 1.0 / best / rate_hz, "cpu_share": cpu / wall_total,
            "steps_per_cpu_s": steps / cpu,
            "us_per_step": 1e6 * wall / steps, "us_physics": 1e6 * t_phys / steps, "us_hil": 1e6 * t_hil / steps}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drones", type=int, nargs="+", default=[1, 3, 10, 30])
    p.add_argument("--seconds", type=float, default=3.0, help="wall seconds per N")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = p.parse_args()
    rows = [bench(n, args.seconds) for n in args.drones]
    print(f"{'drones':>6} {'steps/s':>9} {'RTF':>7} {'us/step':>8} {'physics':>8} {'HIL':>7} {'CPU us':>7} "
          f"{'best us':>8} {'best RTF':>8}")
    for r in rows:
        print(f"{r['drones']:>6} {r['steps_per_s']:>9.0f} {r['rtf']:>7.1f} {r['us_per_step']:>8.1f} "
              f"{r['us_physics']:>8.1f} {r['us_hil']:>7.1f} {r['cpu_us_per_step']:>7.1f} "
              f"{r['best_block_us_per_step']:>8.1f} {r['best_block_rtf']:>8.1f}")
    print("(wall time; HIL = sim_sensor payload packing + one HIL_ACTUATOR_CONTROLS parse per vehicle; RTF at 250 Hz;")
    print(f" CPU us = process CPU per step; best = fastest {BLOCK}-step block, the uncontended cost; "
          f"load average {os.getloadavg()[0]:.1f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"bench": "physics_core", "python": platform.python_version(),
                       "load_avg": os.getloadavg(), "results": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
