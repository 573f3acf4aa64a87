"""The transport ceiling of lockstep: how many physics -> N autopilots -> physics exchanges per
second Zenoh carries between separate Python processes when nobody computes anything.

A 'physics' loop puts one 200-byte payload per vehicle and waits until every 'autopilot' process
has echoed it (as the real lockstep does), for client (through the hub) and peer (direct) modes.
Lockstep RTF at 250 Hz can never exceed exchanges_per_s / 250.

    python bench/zenoh_lockstep_ceiling.py [--drones 3] [--seconds 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import threading
import time
from collections.abc import Iterator

import zenoh

from services.common import procs
from services.common.zenoh_settings import ZenohSettings

MODES = {"client": {}, "peer": {"mode": "peer", "gossip": True, "listen": ["tcp/127.0.0.1:0"]},
         "client-lowlatency": {"low_latency": True},
         "peer-lowlatency": {"mode": "peer", "gossip": True, "listen": ["tcp/127.0.0.1:0"], "low_latency": True}}


def _settings(hub: str, mode: str) -> ZenohSettings:
    return ZenohSettings.from_dict({"connect": [hub], **MODES[mode]})


def spin(us: float) -> None:
    """Spend ``us`` microseconds of this thread's CPU time."""
    end = time.thread_time() + us * 1e-6
    while time.thread_time() < end:
        pass


def _echo(hub: str, i: int, ready, mode: str, work_us: float = 0.0) -> None:
    """An 'autopilot': answers each sensor payload with it, after ``work_us`` of CPU (zenoh_lockstep_work)."""
    with _settings(hub, mode).open() as s:
        pub = s.declare_publisher(f"bench/act/{i}")

        def on(sample):
            if work_us:
                spin(work_us)
            pub.put(sample.payload)

        sub = s.declare_subscriber(f"bench/sensor/{i}", on)
        tok = s.liveliness().declare_token(f"bench/live/{i}")
        ready.set()
        threading.Event().wait(3600)  # killed by the parent
        tok.undeclare()
        sub.undeclare()


@contextlib.contextmanager
def echo_fleet(drones: int, target, args, hub_args: tuple = ()) -> Iterator[str]:
    """A hub on a free port and ``drones`` 'autopilot' processes ``target(hub_ep, i, ready, *args)``, each
    ready once it set its event; yields the hub endpoint, then kills them all."""
    hub_ep = f"tcp/127.0.0.1:{procs.free_port()}"
    hub = procs.ServiceProcess("hub", ["hub", "--listen", hub_ep, "--log-level", "WARNING", *hub_args])
    kids = []
    try:
        procs.wait_tcp(hub_ep)
        ctx = mp.get_context("spawn")
        readies = []
        for i in range(drones):
            ev = ctx.Event()
            p = ctx.Process(target=target, args=(hub_ep, i, ev, *args), daemon=True)
            p.start()
            kids.append(p)
            readies.append(ev)
        for ev in readies:
            ev.wait(30)
        yield hub_ep
    finally:
        for p in kids:
            p.kill()
        hub.stop()


def measure(drones: int, mode: str, seconds: float) -> float:
    low = ("--low-latency",) if MODES[mode].get("low_latency") else ()
    with echo_fleet(drones, _echo, (mode,), low) as hub_ep:
        with _settings(hub_ep, mode).open() as s:
            cond = threading.Condition()
            got = set()

            def on_act(smp):
                with cond:
                    got.add(str(smp.key_expr))
                    cond.notify()

            subs = s.declare_subscriber("bench/act/*", on_act)
            pubs = [s.declare_publisher(f"bench/sensor/{i}") for i in range(drones)]
            want = {f"bench/act/{i}" for i in range(drones)}
            payload = bytes(200)
            # warm-up until every echo answers
            for _ in range(200):
                with cond:
                    got.clear()
                for p in pubs:
                    p.put(payload)
                with cond:
                    if cond.wait_for(lambda: got >= want, 0.2):
                        break
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                with cond:
                    got.clear()
                for p in pubs:
                    p.put(payload)
                with cond:
                    cond.wait_for(lambda: got >= want, 1.0)
                n += 1
            rate = n / (time.perf_counter() - t0)
            subs.undeclare()
            for p in pubs:
                p.undeclare()
        return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    rows = {}
    for mode in MODES:
        rows[mode] = measure(a.drones, mode, a.seconds)
    print(f"{'zenoh mode':<10}  {'exchanges/s':>11}  {'max lockstep RTF @250 Hz':>24}")
    for mode, r in rows.items():
        print(f"{mode:<10}  {r:>11.0f}  {r / 250:>24.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"drones": a.drones, "exchanges_per_s": rows}, f, indent=2)


if __name__ == "__main__":
    main()
