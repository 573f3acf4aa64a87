"""Several hosts on one machine: Linux network namespaces joined by a virtual switch, each running
`skylane up` with one of ``deploy/multihost``'s configs, verbatim, at the addresses those configs name
(router host A at 10.0.0.1). The distributed stack then talks over a real IP network between hosts
(veth pairs and a bridge), with each host's own loopback and ports, exactly as it would across machines.

Nothing is changed in the machine's own network namespace: the switch is a bridge inside a namespace of
its own, and the probe (an operator on host A) runs inside host A. Needs root (CAP_NET_ADMIN); see
``available()``. Every `skylane up` stops with the process that made it, even a SIGKILLed one
(SKYLANE_PARENT_PID); only then are the empty namespaces left (``ip netns list``: ``skl-*``).

    python -m services.bench.netns [--seconds 10] [--json FILE]       # the bench (bench/multihost_netns.py)
    python -m services.bench.netns probe --seconds 5                  # the probe alone (run inside host A)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MULTIHOST = ROOT / "deploy" / "multihost"
SUBNET = "10.0.0.{}/24"
# host -> (address, config of deploy/multihost); the configs name the router host A as 10.0.0.1
HOSTS = {"a": ("10.0.0.1", "hub.json"), "b": ("10.0.0.2", "sim.json"), "c": ("10.0.0.3", "vehicles-0.json"),
         "d": ("10.0.0.4", "vehicles-1.json")}
ROUTER = "tcp/10.0.0.1:7447"
PEER_ZENOH = {"mode": "peer", "gossip": True, "connect": [ROUTER], "listen": ["tcp/0.0.0.0:0"]}


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + ["ip", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr.strip()}")


def available() -> str | None:
    """Why virtual hosts cannot be made here (not root, no `ip`, namespaces refused), or None."""
    if os.geteuid() != 0:
        return "needs root (CAP_NET_ADMIN) for network namespaces"
    name = f"skl-probe-{uuid.uuid4().hex[:6]}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, text=True)
    except FileNotFoundError:
        return "no `ip` command (iproute2)"
    except subprocess.CalledProcessError as exc:
        return f"`ip netns add` refused: {exc.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@dataclass
class VirtualHosts:
    """Namespaces ``skl-<tag>-<host>`` joined by a bridge in ``skl-<tag>-sw``."""

    tag: str
    hosts: dict[str, str]  # host -> its address
    returncodes: dict[str, int | None] | None = None  # multihost_stack: each host's `skylane up`, once stopped

    def ns(self, host: str) -> str:
        return f"skl-{self.tag}-{host}"

    def exec_argv(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]


@contextlib.contextmanager
def virtual_hosts(hosts: dict[str, str]) -> Iterator[VirtualHosts]:
    """Make the namespaces, the switch and a veth pair per host (each host's end is its eth0, up, with its
    address; loopback up); delete them all on exit, whatever happened."""
    vh = VirtualHosts(uuid.uuid4().hex[:4], hosts)
    sw = vh.ns("sw")
    made: list[str] = []
    try:
        for name in [sw, *(vh.ns(h) for h in hosts)]:
            subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, text=True)
            made.append(name)
            _ip("link", "set", "lo", "up", ns=name)
        _ip("link", "add", "br0", "type", "bridge", ns=sw)
        _ip("link", "set", "br0", "up", ns=sw)
        for h, addr in hosts.items():
            port = f"p-{h}"
            # both ends are made in the switch's namespace, then the host's end moves to the host
            _ip("link", "add", port, "type", "veth", "peer", "name", f"h-{h}", ns=sw)
            _ip("link", "set", f"h-{h}", "netns", vh.ns(h), ns=sw)
            _ip("link", "set", port, "master", "br0", ns=sw)
            _ip("link", "set", port, "up", ns=sw)
            _ip("link", "set", f"h-{h}", "name", "eth0", ns=vh.ns(h))
            _ip("addr", "add", SUBNET.format(addr.rsplit(".", 1)[1]), "dev", "eth0", ns=vh.ns(h))
            _ip("link", "set", "eth0", "up", ns=vh.ns(h))
        yield vh
    finally:
        for name in reversed(made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


def host_config(config: str, peers: bool) -> dict:
    """A ``deploy/multihost`` config as it is, or with the services as gossiping peers (its README's variant)."""
    cfg = json.loads((MULTIHOST / config).read_text())
    if peers:
        cfg["zenoh"] = dict(PEER_ZENOH)
    return cfg


def _stop(p: subprocess.Popen, grace_s: float = 20.0) -> int | None:
    """SIGINT (`skylane up` stops its services cleanly), then SIGKILL; None if even that did not end it."""
    try:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode
    except Exception:  # noqa: BLE001  (the next hosts are stopped all the same)
        return None


def _env() -> dict[str, str]:
    """The children's environment: the repository importable, and SKYLANE_PARENT_PID so that each `skylane up`
    (``ip netns exec`` execs straight into it) stops with this process, however it dies (services.cli)."""
    return {**os.environ, "PYTHONPATH": str(ROOT), "SKYLANE_PARENT_PID": str(os.getpid())}


@contextlib.contextmanager
def multihost_stack(work: Path, peers: bool = False, log_level: str = "WARNING",
                    one_host: bool = False) -> Iterator[VirtualHosts]:
    """The four hosts of ``deploy/multihost``, each running ``skylane up --config`` (A first: the router),
    each in its own working folder under ``work``; stopped with SIGINT, then killed. ``one_host``: the same
    four ``skylane up`` on host A alone (the comparison: the same processes without the network between them)."""
    skylane = [sys.executable, "-m", "services.cli"]
    hosts = {"a": HOSTS["a"][0]} if one_host else {h: addr for h, (addr, _) in HOSTS.items()}
    with virtual_hosts(hosts) as vh:
        procs: dict[str, subprocess.Popen] = {}
        try:
            for h, (_addr, config) in HOSTS.items():
                d = work / f"host-{h}"
                d.mkdir(parents=True, exist_ok=True)
                cfg = d / config
                cfg.write_text(json.dumps(host_config(config, peers)))
                with open(d / "up.log", "w") as log:
                    procs[h] = subprocess.Popen(
                        vh.exec_argv("a" if one_host else h, [*skylane, "up", "--config", str(cfg), "--work-dir",
                                                              str(d / "runs"), "--log-level", log_level]),
                        cwd=d, env=_env(), stdout=log, stderr=subprocess.STDOUT)
            yield vh
        finally:
            vh.returncodes = {h: _stop(procs[h]) for h in reversed(list(procs))}


# -- the probe: an operator on host A --------------------------------------------------------------------

PROBE_DEADLINE_S = 180.0  # the whole probe; run_probe waits a minute more


def probe(seconds: float, takeoff_m: float = 5.0, deadline_s: float = PROBE_DEADLINE_S) -> dict:
    """From host A: every service of every host live; the lockstep clock's RTF over ``seconds``; vehicle 2
    (on host D) armed over MAVLink-on-Zenoh and taken off to ``takeoff_m``; every service's status through
    the control plane (on A's loopback). All within ``deadline_s``; what failed is in ``why``."""
    import httpx

    from services.common import codec, keys
    from services.common.mavlink import mavlink
    from services.common.mavclient import ZenohMavClient
    from services.common.messages import Clock, WorldState
    from services.common.procs import LivelinessWatch
    from services.common.zenoh_settings import ZenohSettings
    from services.deploy import status_cli

    out: dict = {"ok": False, "why": ""}
    end = time.monotonic() + deadline_s

    def left() -> float:
        return max(0.0, end - time.monotonic())

    wanted = {keys.liveliness_key("hub", "main"), keys.liveliness_key("physics", "main"),
              *(keys.liveliness_key("autopilot", str(i)) for i in range(3)),
              keys.liveliness_key("safety", "main"), keys.liveliness_key("recorder", "main"),
              keys.liveliness_key("policy", "main"), keys.liveliness_wildcard("control")}
    run = keys.DEFAULT_RUN
    with ZenohSettings.from_dict({"connect": [ROUTER]}).open() as s:
        live = LivelinessWatch(s)
        clocks: list[tuple[float, float]] = []
        states: list[WorldState] = []

        def on_clock(smp):
            c = codec.decode(Clock, smp.payload.to_bytes())
            clocks.append((time.monotonic(), c.t_sim_s))

        def on_world(smp):
            states.append(codec.decode(WorldState, smp.payload.to_bytes()))

        subs = [s.declare_subscriber(keys.run_key(run, "clock"), on_clock),
                s.declare_subscriber(keys.run_key(run, "world_state"), on_world)]
        client = None
        try:
            t0 = time.monotonic()
            out["all_live"] = live.wait_for(wanted, left())
            out["live"] = sorted(live.alive())
            out["live_s"] = round(time.monotonic() - t0, 1)
            if not out["all_live"]:
                out["why"] = f"not live: {sorted(wanted - set(out['live']))}"
                return out
            while left() > 0 and (len(clocks) < 2 or clocks[-1][1] <= clocks[0][1]):
                time.sleep(0.05)  # until the lockstep run steps (physics waits for the three autopilots)
            if len(clocks) < 2 or clocks[-1][1] <= clocks[0][1]:
                out["why"] = f"the lockstep clock did not advance ({len(clocks)} clock messages)"
                return out
            a = clocks[-1]
            time.sleep(min(seconds, left()))
            b = clocks[-1]
            out["rtf"] = (b[1] - a[1]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
            if not states or len(states[-1].vehicles) < 3:
                out["why"] = "no world state with three vehicles"
                return out
            client = ZenohMavClient(s, run, 2)
            out["armed"] = client.arm(timeout_s=min(60.0, left()))
            client.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, takeoff_m)
            z0 = states[-1].vehicles[2].pos_enu_m[2]
            while left() > 0 and states[-1].vehicles[2].pos_enu_m[2] - z0 < takeoff_m - 0.5:
                time.sleep(0.05)
            out["vehicle2_climb_m"] = round(states[-1].vehicles[2].pos_enu_m[2] - z0, 2)
            body = httpx.get("http://127.0.0.1:8080/services/status", timeout=10.0).json()  # as `skylane status`
            table = status_cli.rows(body)
            out["status_answered"] = sorted(r[0] for r in table if r[2] == "yes")
            out["status_not_answered"] = sorted(r[0] for r in table if r[2] != "yes")
            out["ok"] = True
            return out
        finally:
            if client is not None:
                client.close()
            for sub in subs:
                sub.undeclare()
            live.close()


def run_probe(vh: VirtualHosts, seconds: float) -> dict:
    """``probe`` in a process on host A; its JSON result."""
    p = subprocess.run(vh.exec_argv("a", [sys.executable, "-m", "services.bench.netns", "probe", "--seconds",
                                          str(seconds)]),
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=PROBE_DEADLINE_S + seconds + 60)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"probe failed ({p.returncode}): {p.stderr[-2000:]}")
    return json.loads(lines[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", choices=["bench", "probe"], default="bench")
    ap.add_argument("--seconds", type=float, default=10.0, help="how long the lockstep RTF is measured")
    ap.add_argument("--modes", nargs="+", choices=["client", "peer"], default=["client", "peer"],
                    help="the configs as they are (clients of the router) and/or with gossiping peers")
    ap.add_argument("--rounds", type=int, default=1, help="each (mode, hosts) this many times, alternating")
    ap.add_argument("--work-dir", default="runs/multihost")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if a.what == "probe":
        print(json.dumps(probe(a.seconds)), flush=True)
        return 0
    why = available()
    if why:
        print(f"multi-host bench: {why}", file=sys.stderr)
        return 2
    rows = []
    for rnd in range(a.rounds):
        for mode in a.modes:
            for one in (False, True):
                where = "1 host" if one else "4 hosts"
                made: list[VirtualHosts] = []
                try:
                    with multihost_stack(Path(a.work_dir).resolve() / f"{mode}-{len(rows)}", peers=mode == "peer",
                                         one_host=one) as vh:
                        made.append(vh)
                        r = run_probe(vh, a.seconds)
                except (RuntimeError, subprocess.SubprocessError, OSError) as exc:  # the other rows still run
                    r = {"ok": False, "why": str(exc)[-500:]}
                r.update(mode=mode, hosts=where, round=rnd, stopped=(made[0].returncodes if made else None) or {})
                rows.append(r)
    print(f"{'zenoh':<7} {'hosts':<7} {'all live':>8} {'live s':>6} {'lockstep RTF':>12} {'vehicle 2 climb m':>17} "
          f"{'status answered':>15} {'clean stops':>11}")
    for r in rows:
        clean = sum(rc == 0 for rc in (r["stopped"] or {}).values())
        print(f"{r['mode']:<7} {r['hosts']:<7} {str(r.get('all_live')):>8} {r.get('live_s', 0):>6} "
              f"{r.get('rtf', 0):>12.2f} {r.get('vehicle2_climb_m', 0):>17} {len(r.get('status_answered', [])):>15} "
              f"{clean:>7}/{len(r['stopped'] or {})}" + (f"  FAILED: {r['why']}" if r.get("why") else ""))
    print("Every host's services: deploy/multihost (A: hub, control, safety, recorder; B: physics, policy; C: autopilots "
          "0-1; D: autopilot 2). '1 host': the same four `skylane up` in one namespace.")
    if a.json:
        Path(a.json).write_text(json.dumps({"hosts": HOSTS, "seconds": a.seconds, "rows": rows}, indent=2))
    return 0 if all(r.get("ok") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
