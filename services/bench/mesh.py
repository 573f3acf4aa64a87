"""Does a Zenoh peer mesh form? A hub, ``peers`` peer processes that find each other by gossip through it,
and this process's own peer session; each peer answers a ping on its key with the Zenoh ids of the peers it
is linked to. Used by tests/common/test_zenoh_peer_mesh.py and bench/zenoh_peer_mesh.py.

Real processes on free loopback ports; the peers are stopped with SIGINT, then killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from services.common import procs, zenoh_settings
from services.common.zenoh_settings import ZenohSettings

STRATEGY_ENV = "SKYLANE_BENCH_AUTOCONNECT"  # bench/zenoh_peer_mesh.py: another autoconnect strategy, to compare


def use_strategy_from_env() -> None:
    """This process's sessions dial with the strategy in STRATEGY_ENV, if set (bench/zenoh_peer_mesh.py)."""
    if os.environ.get(STRATEGY_ENV):
        zenoh_settings.AUTOCONNECT_STRATEGY = os.environ[STRATEGY_ENV]


PEER = r"""
import json, signal, sys, threading
from services.bench.mesh import _settings, use_strategy_from_env
use_strategy_from_env()
hub_ep, i, low = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *a: stop.set())
with _settings(hub_ep, low).open() as s:
    pong = s.declare_publisher(f"mesh/{i}/pong")
    sub = s.declare_subscriber(f"mesh/{i}/ping", lambda smp: pong.put(json.dumps(
        {"zid": str(s.info.zid()), "peers": sorted(str(z) for z in s.info.peers_zid())})))
    print("ready", flush=True)
    stop.wait(120)
    sub.undeclare()
"""


def _settings(hub_ep: str, low_latency: bool) -> ZenohSettings:
    return ZenohSettings(mode="peer", connect=[hub_ep], listen=["tcp/127.0.0.1:0"], gossip=True,
                         low_latency=low_latency)


def _peer_view(session, i: int, want: int, deadline: float) -> dict:
    """Ping peer ``i`` until it is linked to ``want`` peers or the deadline passes; its last answer ({} none)."""
    got: dict = {}
    sub = session.declare_subscriber(f"mesh/{i}/pong", lambda smp: got.update(json.loads(smp.payload.to_bytes())))
    try:
        while time.monotonic() < deadline:
            session.put(f"mesh/{i}/ping", b"")
            time.sleep(0.1)
            if len(got.get("peers", ())) >= want:
                break
        return dict(got)
    finally:
        sub.undeclare()


def one_mesh(peers: int = 5, low_latency: bool = False, timeout_s: float = 20.0) -> dict:
    """Form one mesh; returns {"unlinked": [(zid, [zids it is not linked to]), ...], "silent": [peer indices
    that never answered]} (both empty: every pair is linked)."""
    hub_ep = f"tcp/127.0.0.1:{procs.free_port()}"
    hub = procs.ServiceProcess("hub", ["hub", "--listen", hub_ep, "--log-level", "WARNING",
                                       *(["--low-latency"] if low_latency else [])])
    kids = []
    try:
        procs.wait_tcp(hub_ep)
        for i in range(peers):
            kids.append(subprocess.Popen([sys.executable, "-c", PEER, hub_ep, str(i), "1" if low_latency else "0"],
                                         stdout=subprocess.PIPE, text=True))
        for k in kids:
            if k.stdout.readline().strip() != "ready":
                raise RuntimeError(f"a peer process did not start (exit code {k.poll()})")
        with _settings(hub_ep, low_latency).open() as me:
            deadline = time.monotonic() + timeout_s
            views = [_peer_view(me, i, peers, deadline) for i in range(peers)]
            mine = str(me.info.zid())
            everyone = {mine} | {v["zid"] for v in views if v}
            unlinked = [(v["zid"], sorted(everyone - {v["zid"]} - set(v["peers"]))) for v in views if v]
            unlinked.append((mine, sorted(everyone - {mine} - {str(z) for z in me.info.peers_zid()})))
            return {"unlinked": [u for u in unlinked if u[1]], "silent": [i for i, v in enumerate(views) if not v]}
    finally:
        for k in kids:
            if k.poll() is None:
                k.send_signal(signal.SIGINT)
        for k in kids:
            try:
                k.wait(10)
            except subprocess.TimeoutExpired:
                k.kill()
                k.wait()
        hub.stop()
