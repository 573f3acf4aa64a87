"""``skylane status``: what every service of a running stack reports about itself, from the control plane's
``GET /services/status`` (physics, safety, recorder, policy, each autopilot: state, run, reject counters).

    skylane status [--url http://127.0.0.1:8080] [--json]

Exit code 0 when every service answered, 1 when one did not, 2 when the control plane cannot be reached.
"""

from __future__ import annotations

import argparse
import json
import sys

import httpx

DEFAULT_URL = "http://127.0.0.1:8080"


def _summary(name: str, status: dict) -> str:
    """A few words of a service's status (its message's fields, services.common.messages)."""
    if name == "physics":
        if status.get("state") == "idle":
            return "idle"
        return (f"{status.get('state')} {status.get('clock')}, t {status.get('t_sim_s', 0.0):.1f} s, RTF "
                f"{status.get('rtf', 0.0):.2f}, {sum(v.get('alive', False) for v in status.get('vehicles', []))}/"
                f"{len(status.get('vehicles', []))} vehicles live")
    if name == "recorder":
        return f"{status.get('state')}, queue {status.get('queue_depth')}/{status.get('queue_max')}"
    if name.startswith("autopilot/"):
        return (f"{status.get('mode')}{' armed' if status.get('armed') else ''}, {status.get('steps')} steps"
                + (f", failsafe {status['failsafe']}" if status.get("failsafe") else ""))
    if name == "policy":
        phases = [f"{m.get('uav_id')}:{m.get('phase')}" for m in status.get("progress", [])]
        return " ".join(phases) if status.get("run_id") else "no run"
    return ""


def rows(body: dict) -> list[tuple[str, str, str, str, str, str]]:
    """(service, live, answered, run, rejects, summary) per service of a ``GET /services/status`` body."""
    entries = [(name, e) for name, e in body.get("services", {}).items()]
    aps = sorted(body.get("autopilots", {}).items(), key=lambda kv: int(kv[0]))
    entries += [(f"autopilot/{vid}", e) for vid, e in aps]
    out = []
    for name, e in entries:
        st = e.get("status") or {}
        if e.get("answered"):
            out.append((name, "yes" if e.get("live") else "no", "yes", str(st.get("run_id", "")), str(e.get("rejects", 0)),
                        _summary(name, st)))
        else:
            out.append((name, "yes" if e.get("live") else "no", "no", "", "", str(e.get("error", ""))))
    return out


def format_table(body: dict) -> str:
    head = ("service", "live", "answered", "run", "rejects", "status")
    table = [head, *rows(body)]
    widths = [max(len(r[i]) for r in table) for i in range(len(head) - 1)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:-1], widths)) + "  " + r[-1] for r in table]
    lines.insert(1, "  ".join("-" * w for w in widths) + "  " + "-" * len(head[-1]))
    lines.append(f"rejected payloads, all services: {body.get('rejects_total', 0)}"
                 + (f"; not answered: {', '.join(body['not_answered'])}" if body.get("not_answered") else ""))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane status", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default=DEFAULT_URL, help=f"the control plane (default {DEFAULT_URL})")
    p.add_argument("--json", action="store_true", help="print the control plane's JSON as it is")
    a = p.parse_args(argv)
    try:
        r = httpx.get(f"{a.url.rstrip('/')}/services/status", timeout=10.0)
        r.raise_for_status()
        body = r.json()
    except (httpx.HTTPError, ValueError) as exc:
        print(f"skylane status: cannot get {a.url}/services/status: {exc} (is `skylane up` running, with the "
              "control plane?)", file=sys.stderr)
        return 2
    print(json.dumps(body, indent=2) if a.json else format_table(body))
    return 1 if body.get("not_answered") else 0
