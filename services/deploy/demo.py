"""`skylane demo`: the whole system end to end, as a user drives it.

Generates the world, starts the stack (hub, physics, one autopilot process per drone, policy,
safety, recorder, control plane) on free local ports, starts the `demo` scenario through the
REST control plane, and watches the run while the policy service flies every drone over MAVLink
(arm, take off, waypoints whose paths cross in the city under a 2.5 m/s wind, land). Then it
prints the run summary per drone and overall, and the CPU and memory of every service, stops
everything, and exits 0 if every mission succeeded (1 otherwise). Ctrl-C (exit 130) or SIGTERM
(exit 143) stops the run and the whole stack first.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import sys
import threading
import time
from pathlib import Path

import httpx

from services.common import procs, runtime
from services.common.scenario import ScenarioError, load_scenario
from services.deploy.config import SERVICES, ConfigError
from services.deploy.harness import local_stack
from services.deploy.launcher import LaunchCancelled, LaunchError
from services.deploy.resources import ResourceMeter, table

log = logging.getLogger("skylane.demo")
FINAL_STATES = ("stopped", "failed")


def _fmt(v, spec=".2f", none="-"):
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(v, spec) if isinstance(v, (int, float)) else str(v)


def report(view: dict, summary: dict, usage: list, wall_s: float) -> str:
    per = summary.get("per_drone", [])
    rows = [[d["uav_id"], _fmt(d["success"]), d.get("phase") or "-",
             f"{_fmt(d.get('waypoints_reached'), 'd')}/{_fmt(d.get('waypoint_count'), 'd')}",
             _fmt(d.get("mission_time_s"), ".1f"), _fmt(d.get("min_distance_m"), ".1f"),
             _fmt(None if d.get("separation_compliance") is None else 100 * d["separation_compliance"], ".1f"),
             d.get("collisions", 0), _fmt(d.get("path_length_m"), ".0f")] for d in per]
    out = ["Per drone:", table(rows, ["drone", "success", "phase", "waypoints", "mission s", "min dist m",
                                      "sep. compliance %", "collisions", "path m"])]
    comp = summary.get("separation_compliance")
    sim_s = summary.get("sim_time_s") or view.get("t_sim_s") or 0.0
    overall = [
        ["mission success (all drones)", _fmt(summary.get("mission_success"))],
        ["drones succeeded", f"{summary.get('successes', 0)}/{summary.get('drones', 0)}"],
        ["minimum inter-drone distance", f"{_fmt(summary.get('min_distance_m'), '.2f')} m "
                                         f"(pair {summary.get('min_distance_pair')})"],
        [f"separation compliance (>= {summary.get('separation_m')} m)",
         "-" if comp is None else f"{100 * comp:.1f}% of {summary.get('counted_samples')} samples"],
        ["collisions", str(summary.get("collisions", 0))],
        ["mission time", f"{_fmt(summary.get('mission_time_s'), '.1f')} s sim"],
        ["run", f"{sim_s:.1f} s sim in {wall_s:.1f} s wall: RTF {sim_s / wall_s if wall_s else 0:.2f} "
                f"(physics reports {_fmt(view.get('rtf'), '.2f')})"],
        ["end", f"{view.get('state')} ({view.get('end_reason')})"],
    ]
    out += ["", "Overall:", table(overall, ["metric", "value"])]
    rows = [[u.name, f"{u.cpu_percent:.1f}", f"{u.rss_mb:.0f}"] for u in usage]
    rows.append(["total", f"{sum(u.cpu_percent for u in usage):.1f}", f"{sum(u.rss_mb for u in usage):.0f}"])
    out += ["", "Services (CPU in % of one core over the run, resident memory at the end):",
            table(rows, ["service", "CPU %", "RSS MB"])]
    return "\n".join(out)


class Interrupted(Exception):
    """A signal stopped the demo; the stack is stopped."""


def run_demo(scenario_name: str, work_dir: Path, timeout_s: float, log_level: str,
             stop: threading.Event | None = None) -> tuple[int, dict]:
    """``stop`` (set by a signal) ends it at the next safe point, the stack stopped: Interrupted."""
    stop = stop or threading.Event()
    scenario = load_scenario(scenario_name)
    token = secrets.token_urlsafe(16)
    os.environ["SKYLANE_API_TOKEN"] = token  # inherited by the control plane process
    port = procs.free_port()
    base = f"http://127.0.0.1:{port}"
    auth = {"Authorization": f"Bearer {token}"}
    print(f"skylane demo: scenario {scenario.name!r}, {len(scenario.drones)} drones, {scenario.clock} clock, "
          f"wind {scenario.wind_mps} m/s; logs in {work_dir / 'logs'}", flush=True)
    with local_stack(drones=len(scenario.drones), clock=scenario.clock, services=SERVICES, udp=True,
                     work_dir=work_dir, log_level=log_level, seed=scenario.seed, control_port=port,
                     cancel=stop) as stack:
        print(f"stack up: {', '.join(stack.children)}; control plane {base}/docs", flush=True)
        meter = ResourceMeter({n: c.pid for n, c in stack.children.items()})
        with httpx.Client(base_url=base, timeout=30.0) as http:
            r = http.post("/runs", json={"scenario": scenario.model_dump(mode="json")}, headers=auth)
            if r.status_code != 201:
                raise RuntimeError(f"POST /runs failed: {r.status_code} {r.text}")
            run_id = r.json()["run_id"]
            meter.start()
            t0 = time.monotonic()
            last_line = ""
            view = {}
            while time.monotonic() - t0 < timeout_s:
                view = http.get(f"/runs/{run_id}").json()
                phases = " ".join(f"{i}:{p['phase']}({p['waypoint_index']}/{p['waypoint_count']})"
                                  for i, p in view.get("progress", {}).items())
                line = f"  t_sim {view.get('t_sim_s') or 0:6.1f} s  {view.get('state')}  {phases}"
                if line != last_line:
                    print(line, flush=True)
                    last_line = line
                if view.get("state") in FINAL_STATES:
                    break
                dead = stack.check_children()
                if dead is not None:  # physics, the hub, control...: the run cannot go on
                    raise RuntimeError(f"{dead} died during the run; see {work_dir / 'logs' / (dead + '.log')}")
                if stop.wait(1.0):  # the polling cadence of the status display, or a signal
                    print("demo: interrupted; stopping the run and the stack", flush=True)
                    http.post(f"/runs/{run_id}/stop", headers=auth)
                    break
            else:
                print(f"demo: timeout after {timeout_s:.0f} s; stopping the run", flush=True)
                http.post(f"/runs/{run_id}/stop", headers=auth)
                view = http.get(f"/runs/{run_id}").json()
            wall_s = time.monotonic() - t0
            usage = meter.stop()
            if stop.is_set():
                raise Interrupted("interrupted")
            summary = http.get(f"/runs/{run_id}/metrics").json().get("summary", {})
            rec = http.get(f"/runs/{run_id}/recording")
            rec_note = (f"{len(rec.content) / 1e6:.1f} MB MCAP" if rec.status_code == 200
                        else f"none ({rec.status_code})")
    print()
    print(report(view, summary, usage, wall_s))
    print(f"\nrecording: {rec_note} ({work_dir / 'recordings' / (run_id + '.mcap')})")
    ok = bool(summary.get("mission_success"))
    result = {"run_id": run_id, "view": view, "summary": summary, "wall_s": wall_s,
              "services": {u.name: {"cpu_percent": u.cpu_percent, "rss_mb": u.rss_mb} for u in usage}}
    return (0 if ok else 1), result


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="demo", help="built-in scenario name or file (default: demo)")
    p.add_argument("--work-dir", default="runs/demo", help="logs, world and recordings")
    p.add_argument("--timeout-s", type=float, default=600.0, help="wall-clock limit of the run")
    p.add_argument("--json", metavar="FILE", help="write the summary as JSON")
    p.add_argument("--log-level", default="WARNING", help="log level of the services")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname).1s %(name)s: %(message)s")
    stop = runtime.shutdown_event()  # nothing raised from a handler: a service just started is never left behind
    try:
        code, result = run_demo(args.scenario, Path(args.work_dir), args.timeout_s, args.log_level, stop)
    except (Interrupted, LaunchCancelled):
        print("skylane demo: interrupted; the stack is stopped", file=sys.stderr)
        return 128 + stop.signum
    except (ScenarioError, ConfigError, LaunchError, RuntimeError, httpx.HTTPError) as exc:
        print(f"skylane demo: {exc}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return code
