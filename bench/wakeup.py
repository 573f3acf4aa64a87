"""What one wake-up of another process costs on this machine: a 200-byte ping-pong between two Python
processes over a Unix socketpair (SOCK_SEQPACKET), both on one CPU and on two different CPUs (sched_setaffinity), so a
round trip is two wake-ups and nothing else (no Zenoh, no work).

    .venv/bin/python bench/wakeup.py [--rounds 3] [--exchanges 20000] [--json FILE]

Lockstep is a chain of such wake-ups: physics puts, every autopilot wakes, answers, physics wakes
(and inside each process Zenoh's threads wake each other). On a virtual machine whose idle vCPUs halt
at once, waking a process on the other CPU costs a hypervisor round trip: the table shows it beside
the same-CPU figure. It also prints the guest's idle settings (cpuidle driver and governor, and
haltpoll's ``guest_halt_poll_ns``, the time an idle vCPU polls before it halts; 0 halts at once).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import time
from pathlib import Path

PAYLOAD = b"x" * 200


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def idle_settings() -> dict:
    return {"cpuidle_driver": _read("/sys/devices/system/cpu/cpuidle/current_driver"),
            "cpuidle_governor": _read("/sys/devices/system/cpu/cpuidle/current_governor_ro")
            or _read("/sys/devices/system/cpu/cpuidle/current_governor"),
            "guest_halt_poll_ns": _read("/sys/module/haltpoll/parameters/guest_halt_poll_ns")}


def ping_pong(cpu_a: int | None, cpu_b: int | None, exchanges: int) -> float:
    """Mean round trip in microseconds; ``None`` leaves a side to the scheduler."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)  # one recv is one whole message
    pid = os.fork()
    if pid == 0:  # the echo side
        try:
            a.close()
            if cpu_b is not None:
                os.sched_setaffinity(0, {cpu_b})
            while d := b.recv(512):
                b.sendall(d)
        finally:
            os._exit(0)
    b.close()
    mask = os.sched_getaffinity(0)
    try:
        if cpu_a is not None:
            os.sched_setaffinity(0, {cpu_a})
        for _ in range(200):  # warm up
            a.sendall(PAYLOAD)
            a.recv(512)
        t0 = time.perf_counter()
        for _ in range(exchanges):
            a.sendall(PAYLOAD)
            a.recv(512)
        return (time.perf_counter() - t0) / exchanges * 1e6
    finally:
        os.sched_setaffinity(0, mask)
        a.close()
        os.waitpid(pid, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--exchanges", type=int, default=20000)
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.rounds < 1 or args.exchanges < 1:
        ap.error("--rounds and --exchanges must be at least 1")
    cpus = sorted(os.sched_getaffinity(0))
    cases = {"same CPU": (cpus[0], cpus[0]), "unpinned": (None, None)}
    if len(cpus) > 1:
        cases["two CPUs"] = (cpus[0], cpus[1])
    rtt: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.rounds):  # interleaved: a noisy neighbour hits every case alike
        for name, (ca, cb) in cases.items():
            rtt[name].append(ping_pong(ca, cb, args.exchanges))
    idle = idle_settings()
    print(f"cpuidle driver {idle['cpuidle_driver']}, governor {idle['cpuidle_governor']}, "
          f"guest_halt_poll_ns {idle['guest_halt_poll_ns']}; load average {os.getloadavg()[0]:.1f}")
    print(f"{'case':<10}  {'RTT us (each round)':<26}  {'median':>7}  {'per wake-up us':>14}")
    for name, v in rtt.items():
        each = "/".join(f"{x:.1f}" for x in v)
        print(f"{name:<10}  {each:<26}  {statistics.median(v):7.1f}  {statistics.median(v) / 2:14.1f}")
    print("(a 200-byte ping-pong between two processes over a Unix socketpair; a round trip is two wake-ups)")
    if args.json:
        Path(args.json).write_text(json.dumps({"idle": idle, "exchanges": args.exchanges, "rtt_us": rtt,
                                               "load_1m": os.getloadavg()[0]}, indent=2))


if __name__ == "__main__":
    main()
