"""The demo mission on the real stack: hub + physics (lockstep) + 3 autopilots + ``skylane policy``.

Slow (about a minute or two of wall time with three PyBullet/autopilot processes on 2 cores).
Also a tool: ``python -m tests.policy.test_real_stack [--clock lockstep|realtime] [--json FILE]``
prints how the flight went (phases, sim/wall time, separations, street deviation, collisions).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import psutil
import pytest

from services.common import codec, keys, procs
from services.common.mavlink import MavEndpoint
from services.common.messages import CollisionEvent, EstopCommand, WorldState
from services.common.scenario import load_scenario
from services.common.zenoh_settings import ZenohSettings
from tests.policy.zenoh_vehicles import ProgressWatch

STREETS_X = (-52.5, -17.5, 17.5, 52.5)
STREETS_Y = (-35.0, 0.0, 35.0)


class Flight:
    """Watches WorldState and CollisionEvent of a run."""

    def __init__(self, session, run: str):
        self.lock = threading.Lock()
        self.min_sep_m = math.inf
        self.min_sep_at: tuple = ()
        self.max_street_dev_m = 0.0
        self.max_alt_m = 0.0
        self.collisions: list[CollisionEvent] = []
        self.t_sim_s = 0.0
        self.n = 0
        self.speeds: list[float] = []
        self.alts: list[float] = []
        self.statustext: list[tuple[int, str]] = []  # (uav id, text) the autopilots sent
        self._parsers = {i: MavEndpoint(255, 190) for i in range(3)}
        self._subs = [session.declare_subscriber(keys.run_key(run, "world_state"), self._on_ws),
                      session.declare_subscriber(keys.run_key(run, "world_collision"), self._on_col)]
        self._subs += [session.declare_subscriber(keys.uav_key(run, i, "mavlink_out"), self._on_mav(i)) for i in range(3)]

    def _on_mav(self, i):
        def cb(sample):
            for m in self._parsers[i].parse(sample.payload.to_bytes()):
                if m.get_type() == "STATUSTEXT":
                    with self.lock:
                        self.statustext.append((i, m.text))
        return cb

    def _on_ws(self, sample):
        ws = codec.decode(WorldState, sample.payload.to_bytes())
        with self.lock:
            self.n += 1
            self.t_sim_s = ws.t_sim_s
            ps = [v.pos_enu_m for v in ws.vehicles]
            self.speeds = [math.sqrt(sum(c * c for c in v.vel_enu_mps)) for v in ws.vehicles]
            self.alts = [p[2] for p in ps]
            for a in range(len(ps)):
                p = ps[a]
                self.max_alt_m = max(self.max_alt_m, p[2])
                if p[2] > 9.0:  # above the trees: must be in a street
                    dev = min(min(abs(p[0] - x) for x in STREETS_X), min(abs(p[1] - y) for y in STREETS_Y))
                    inside_city = abs(p[0]) < 77.5 and abs(p[1]) < 60.0
                    if inside_city:
                        self.max_street_dev_m = max(self.max_street_dev_m, dev)
                for b in range(a + 1, len(ps)):
                    d = math.dist(p, ps[b])
                    if d < self.min_sep_m:
                        self.min_sep_m, self.min_sep_at = d, (ws.t_sim_s, a, b)

    def _on_col(self, sample):
        with self.lock:
            self.collisions.append(codec.decode(CollisionEvent, sample.payload.to_bytes()))

    def close(self):
        for s in self._subs:
            s.undeclare()


def fly_demo(log_dir: Path, clock: str = "lockstep", timeout_s: float = 400.0, estop_at_s: float | None = None,
             estop_watch_s: float = 15.0, exit_when_done: bool = True, stop_policy_after_estop: bool = False) -> dict:
    """Fly the demo; with ``estop_at_s`` publish an e-stop (hover, physics keeps running) at that sim time
    and watch ``estop_watch_s`` sim seconds more."""
    run = "demoflight"
    port = procs.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    z = ["--connect", ep]
    started: list[procs.ServiceProcess] = []
    sc = load_scenario("demo")
    result: dict = {"clock": clock}
    hub = procs.ServiceProcess("hub", ["hub", "--listen", ep], log_dir=log_dir)
    started.append(hub)
    session = ZenohSettings(connect=[ep], connect_timeout_ms=-1).open()
    watch = procs.LivelinessWatch(session)
    progress = ProgressWatch(session, run)
    flight = Flight(session, run)
    try:
        assert watch.wait_for({keys.liveliness_key("hub", "main")}, 30)
        started.append(procs.ServiceProcess("physics", ["physics", "--idle", "--clock", clock, "--run", run,
                                                        "--wait-for", "3", *z], log_dir=log_dir))
        for i in range(3):
            started.append(procs.ServiceProcess(f"autopilot-{i}", ["autopilot", "--id", str(i), "--run", run,
                                                                   "--no-udp", *z], log_dir=log_dir))
        want = {keys.liveliness_key("physics", "main")} | {keys.liveliness_key("autopilot", str(i)) for i in range(3)}
        assert watch.wait_for(want, 90), f"not up: {want - watch.alive()}"
        scen = sc.model_dump(mode="json")
        scen["clock"] = clock
        replies = list(session.get(keys.ctl_key("physics", "start"), timeout=30,
                                   payload=msgpack.packb({"run_id": run, "scenario": scen}, use_bin_type=True)))
        reply = msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
        assert reply.get("ok"), reply
        result["starts_enu_m"] = reply.get("starts_enu_m")
        t0 = time.monotonic()
        pol = procs.ServiceProcess("policy", ["policy", "--scenario", "demo", "--run", run, *z] +
                                   (["--exit-when-done"] if exit_when_done else []), log_dir=log_dir)
        started.append(pol)
        ps = psutil.Process(pol.pid)
        cpu_s = 0.0
        estop_sent = None
        while (pol.alive() or estop_sent is not None) and time.monotonic() - t0 < timeout_s:
            with contextlib.suppress(psutil.Error):
                c = ps.cpu_times()
                cpu_s = c.user + c.system
            if estop_at_s is not None and estop_sent is None and flight.t_sim_s >= estop_at_s:
                estop_sent = flight.t_sim_s
                session.put(keys.run_key(run, "safety_estop"), codec.encode(EstopCommand(
                    run_id=run, request_id="flight-estop", t_wall_s=time.time(), behaviour="hover",
                    pause_physics=False, reason="test e-stop")))
                if stop_policy_after_estop:
                    time.sleep(0.5)
                    result["policy_stop_code"] = pol.stop()
            if estop_sent is not None and flight.t_sim_s >= estop_sent + estop_watch_s:
                break
            time.sleep(0.2)
        code = pol.proc.poll()
        result["wall_s"] = round(time.monotonic() - t0, 1)
        result["policy_exit"] = code
        result["policy_cpu_s"] = round(cpu_s, 1)
        if estop_sent is not None:
            result["estop_at_s"] = round(estop_sent, 1)
            with flight.lock:
                result["speeds_after_estop_mps"] = [round(s, 2) for s in flight.speeds]
                result["alts_after_estop_m"] = [round(a, 1) for a in flight.alts]
        with flight.lock:
            result.update(t_sim_s=round(flight.t_sim_s, 1), min_separation_m=round(flight.min_sep_m, 2),
                          min_separation_at=flight.min_sep_at, max_street_deviation_m=round(flight.max_street_dev_m, 2),
                          max_alt_m=round(flight.max_alt_m, 1),
                          collisions=[(c.t_sim_s, c.uav_id, c.other) for c in flight.collisions],
                          autopilot_statustext=list(flight.statustext))
        result["rtf"] = round(result["t_sim_s"] / result["wall_s"], 2) if result["wall_s"] else None
        result["drones"] = {i: {"phases": progress.phases(i), "last": vars(progress.last[i]) if i in progress.last
                                else None} for i in range(3)}
    finally:
        flight.close()
        progress.close()
        watch.close()
        session.close()
        for p in reversed(started):
            p.stop()
    return result


@pytest.mark.slow
@pytest.mark.integration
def test_demo_on_the_real_stack(tmp_path):
    r = fly_demo(tmp_path)
    assert r["policy_exit"] == 0, json.dumps(r, indent=1, default=str)
    for i in range(3):
        assert r["drones"][i]["last"]["phase"] == "done" and r["drones"][i]["last"]["success"]
    assert not [c for c in r["collisions"] if c[2] != "ground"]
    assert r["min_separation_m"] > 5.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--log-dir", default=None)
    p.add_argument("--estop-at-s", type=float, default=None, help="e-stop (hover) at this sim time, watch 15 s more")
    p.add_argument("--policy-stays", action="store_true", help="run the policy without --exit-when-done")
    p.add_argument("--stop-policy-after-estop", action="store_true",
                   help="SIGINT the policy right after the e-stop (the GCS link goes away)")
    a = p.parse_args(argv)
    log_dir = Path(a.log_dir or tempfile.mkdtemp(prefix="skylane-demoflight-"))
    r = fly_demo(log_dir, a.clock, estop_at_s=a.estop_at_s, exit_when_done=not a.policy_stays,
                 stop_policy_after_estop=a.stop_policy_after_estop)
    r["log_dir"] = str(log_dir)
    rows = [("clock", r["clock"]), ("policy exit", r["policy_exit"]), ("sim s", r["t_sim_s"]), ("wall s", r["wall_s"]),
            ("RTF", r["rtf"]), ("policy CPU s", r["policy_cpu_s"]), ("min separation m", r["min_separation_m"]),
            ("max street deviation m", r["max_street_deviation_m"]), ("collisions", len(r["collisions"]))]
    for i, d in r["drones"].items():
        last = d["last"] or {}
        rows.append((f"uav {i}", f"{last.get('phase')} success={last.get('success')} "
                                 f"t={last.get('t_sim_s', 0):.1f} {last.get('detail', '')}"))
    if "estop_at_s" in r:
        rows += [("autopilot STATUSTEXT", r["autopilot_statustext"]), ("e-stop at sim s", r["estop_at_s"]), ("speeds 15 s later", r["speeds_after_estop_mps"]),
                 ("altitudes 15 s later", r["alts_after_estop_m"])]
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1, default=str))
    return 0 if r["policy_exit"] == 0 or "estop_at_s" in r else 1


if __name__ == "__main__":
    sys.exit(main())
