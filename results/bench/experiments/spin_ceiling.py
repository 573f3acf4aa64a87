"""Experiment: ceiling with spin-polling (try_recv + sched_yield) vs callbacks, peer mode (spin_work.py adds CPU work)."""
import os, sys, time, threading, multiprocessing as mp
_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
sys.path.insert(0, _ROOT); sys.path.insert(0, os.path.join(_ROOT, "bench"))
import zenoh
from zenoh_lockstep_ceiling import _settings, echo_fleet, measure, spin

def _echo_spin(hub, i, ready, mode, yield_=True, work_ap=0.0):
    with _settings(hub, mode).open() as s:
        pub = s.declare_publisher(f"bench/act/{i}")
        sub = s.declare_subscriber(f"bench/sensor/{i}", zenoh.handlers.FifoChannel(64))
        tok = s.liveliness().declare_token(f"bench/live/{i}")
        ready.set()
        tr = sub.try_recv; y = os.sched_yield
        while True:
            smp = tr()
            if smp is None:
                if yield_: y()
                continue
            if work_ap: spin(work_ap)
            pub.put(smp.payload)

def measure_spin(drones, mode, seconds, yield_=True, work_ph=0.0, work_ap=0.0):
    with echo_fleet(drones, _echo_spin, (mode, yield_, work_ap)) as hub_ep:
        with _settings(hub_ep, mode).open() as s:
            sub = s.declare_subscriber("bench/act/*", zenoh.handlers.FifoChannel(256))
            pubs = [s.declare_publisher(f"bench/sensor/{i}") for i in range(drones)]
            payload = bytes(200)
            tr = sub.try_recv; y = os.sched_yield
            def exchange(timeout):
                if work_ph: spin(work_ph)
                for p in pubs: p.put(payload)
                got = 0; t = time.perf_counter() + timeout
                while got < drones:
                    smp = tr()
                    if smp is None:
                        if yield_: y()
                        if time.perf_counter() > t: return False
                        continue
                    got += 1
                return True
            for _ in range(200):
                if exchange(0.2): break
            while tr() is not None: pass
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                exchange(1.0); n += 1
            rate = n / (time.perf_counter() - t0)
            sub.undeclare()
            for p in pubs: p.undeclare()
        return rate

if __name__ == "__main__":
    secs = float(sys.argv[1]) if len(sys.argv) > 1 else 4
    for r in range(2):
        print("round", r, "callback peer", round(measure(3, "peer", secs)), flush=True)
        print("round", r, "spin+yield peer", round(measure_spin(3, "peer", secs, True)), flush=True)
        print("round", r, "spin noyield peer", round(measure_spin(3, "peer", secs, False)), flush=True)
