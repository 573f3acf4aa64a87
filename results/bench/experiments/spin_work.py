import os, sys, time, threading
_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
sys.path.insert(0, _ROOT); sys.path.insert(0, os.path.join(_ROOT, "bench"))
import zenoh
from zenoh_lockstep_ceiling import _settings, echo_fleet, spin
from zenoh_lockstep_work import measure as measure_cb

def _echo_spin(hub, i, ready, mode, work_ap):
    with _settings(hub, mode).open() as s:
        pub = s.declare_publisher(f"bench/act/{i}")
        sub = s.declare_subscriber(f"bench/sensor/{i}", zenoh.handlers.FifoChannel(64))
        tok = s.liveliness().declare_token(f"bench/live/{i}")
        ready.set()
        tr = sub.try_recv; y = os.sched_yield
        while True:
            smp = tr()
            if smp is None:
                y(); continue
            if work_ap: spin(work_ap)
            pub.put(smp.payload)

def measure_spin(drones, work_ph, work_ap, seconds):
    with echo_fleet(drones, _echo_spin, ("peer", work_ap)) as hub_ep:
        with _settings(hub_ep, "peer").open() as s:
            sub = s.declare_subscriber("bench/act/*", zenoh.handlers.FifoChannel(256))
            pubs = [s.declare_publisher(f"bench/sensor/{i}") for i in range(drones)]
            payload = bytes(200)
            tr = sub.try_recv; y = os.sched_yield
            def exchange(timeout):
                spin(work_ph)
                for p in pubs: p.put(payload)
                got = 0; t = time.perf_counter() + timeout
                while got < drones:
                    smp = tr()
                    if smp is None:
                        y()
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
    secs = 4
    for r in range(2):
        for ph, ap in [(100, 40), (170, 70)]:
            print(r, ph, ap, "callback", round(measure_cb(3, ph, ap, False, secs)/250, 2), "x", flush=True)
            print(r, ph, ap, "spin", round(measure_spin(3, ph, ap, secs)/250, 2), "x", flush=True)
