"""`skylane bench estop`: latency from the REST e-stop call to the last acknowledgement.

Starts a hub, the vehicles' side (the real `skylane physics` + one `skylane autopilot` per drone,
or, with ``--stack standin`` or when those are missing, services.control.standin in its own
process), and `skylane control`; starts a run, then times ``--trials`` e-stops:

- e2e:    the bench's REST call -> the last expected EstopAck, as seen by the bench's own Zenoh
          subscriber (one clock, no trust in the control plane's report);
- server: the control plane's own measure (request handler -> last ack), from the reply;
- http:   the bench's REST round trip (call -> reply with every ack).

Between trials physics is resumed (``@ctl/physics/resume``) so every e-stop hits a stepping world.
Prints a table; ``--json FILE`` writes every number. Target: e2e p99 <= 20 ms.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import msgpack
import zenoh

from services.bench.common import percentile, write_json
from services.common import codec, keys, runtime
from services.common.messages import EstopAck
from services.common.procs import LivelinessWatch, ServiceProcess, free_port, wait_tcp
from services.common.zenoh_settings import ZenohSettings

log = logging.getLogger("skylane.bench.estop")

TARGET_P99_MS = 20.0
READY_TIMEOUT_S = 60.0
BIND_TIMEOUT_S = 20.0
ACK_GRACE_S = 1.0


class _AckTimes:
    """Arrival time (perf_counter) of every EstopAck, by request id and source."""

    def __init__(self, session: zenoh.Session, run_id: str):
        self._cond = threading.Condition()
        self.times: dict[str, dict[str, float]] = {}
        self._sub = session.declare_subscriber(keys.run_key(run_id, "safety_estop_ack"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        try:
            ack = codec.decode(EstopAck, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        with self._cond:
            self.times.setdefault(ack.request_id, {}).setdefault(ack.source, t)
            self._cond.notify_all()

    def wait(self, request_id: str, expected: set[str], timeout_s: float) -> dict[str, float]:
        with self._cond:
            self._cond.wait_for(lambda: expected <= self.times.get(request_id, {}).keys(), timeout_s)
            return dict(self.times.get(request_id, {}))

    def close(self) -> None:
        self._sub.undeclare()


class _StandInProcess:
    """services.control.standin as a child process (stopped like ServiceProcess: SIGINT, then kill)."""

    def __init__(self, drones: int, hub: str, log_dir: Path):
        self._log = open(log_dir / "standin.log", "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "services.control.standin", "--drones", str(drones),
                                      "--connect", hub], stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def stop(self, grace_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()
        return self.proc.returncode


def _real_stack_available() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("services.physics.main", "services.autopilot.main"))


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    return {"n": len(values), "p50": percentile(values, 50), "p90": percentile(values, 90),
            "p99": percentile(values, 99), "max": max(values), "mean": sum(values) / len(values)}


def _table(rows: dict[str, dict]) -> str:
    out = [f"{'ms':<8} {'n':>5} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8} {'mean':>8}"]
    for name, s in rows.items():
        if s.get("n"):
            out.append(f"{name:<8} {s['n']:>5} {s['p50']:>8.2f} {s['p90']:>8.2f} {s['p99']:>8.2f} "
                       f"{s['max']:>8.2f} {s['mean']:>8.2f}")
        else:
            out.append(f"{name:<8} {0:>5}")
    return "\n".join(out)


def run_bench(args: argparse.Namespace, log_dir: Path) -> dict:
    stack = args.stack
    if stack == "auto":
        stack = "real" if _real_stack_available() else "standin"
    hub = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    token = secrets.token_urlsafe(24)
    procs: list = []
    result: dict = {"stack": stack, "trials": args.trials, "drones": args.drones, "scenario": args.scenario,
                    "behaviour": args.behaviour, "cpus": os.cpu_count(), "loadavg_before": os.getloadavg()}
    try:
        procs.append(ServiceProcess("hub", ["hub", "--listen", hub, "--log-level", "WARNING"], log_dir))
        if not wait_tcp(hub, READY_TIMEOUT_S):
            raise RuntimeError("hub did not start")
        with ZenohSettings(connect=[hub]).open() as session:
            watch = LivelinessWatch(session)
            try:
                wanted = {keys.liveliness_key("autopilot", str(i)) for i in range(args.drones)}
                if stack == "real":
                    procs.append(ServiceProcess("physics", ["physics", "--drones", str(args.drones), "--clock",
                                                            "realtime", "--idle", "--connect", hub,
                                                            "--log-level", "WARNING"], log_dir))
                    for i in range(args.drones):
                        procs.append(ServiceProcess(f"autopilot-{i}", ["autopilot", "--id", str(i), "--no-udp",
                                                                       "--connect", hub, "--log-level", "WARNING"],
                                                    log_dir))
                    wanted.add(keys.liveliness_key("physics", "main"))
                else:
                    procs.append(_StandInProcess(args.drones, hub, log_dir))
                    wanted.add(keys.liveliness_key("physics", "standin"))
                control = ServiceProcess("control", ["control", "--port", str(http_port), "--connect", hub,
                                                     f"--token={token}", "--estop-timeout", str(args.ack_timeout_s),
                                                     "--log-level", "WARNING"], log_dir)
                procs.append(control)
                wanted.add(keys.liveliness_key("control", str(control.pid)))
                if not watch.wait_for(wanted, READY_TIMEOUT_S):
                    raise RuntimeError(f"services not live: {sorted(wanted - watch.alive())} (logs in {log_dir})")
                if not wait_tcp(f"tcp/127.0.0.1:{http_port}", READY_TIMEOUT_S):
                    raise RuntimeError("control plane HTTP port did not open")
                result.update(_measure(args, session, f"http://127.0.0.1:{http_port}", token, stack))
            finally:
                watch.close()
    finally:
        for p in reversed(procs):
            p.stop()
    result["loadavg_after"] = os.getloadavg()
    return result


def _measure(args, session: zenoh.Session, base: str, token: str, stack: str) -> dict:
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=30.0) as http:
        r = http.post("/runs", json={"scenario": args.scenario})
        if r.status_code != 201:
            raise RuntimeError(f"POST /runs: {r.status_code} {r.text}")
        run_id = r.json()["run_id"]
        acks = _AckTimes(session, run_id)
        body = {"behaviour": args.behaviour} if args.behaviour else {}
        resume_key = keys.ctl_key("physics", "resume")

        def resume() -> None:
            if args.resume:
                list(session.get(resume_key, payload=msgpack.packb({"run_id": run_id}), timeout=2.0))

        try:
            # Services bind to the run when they see its announcement: wait until an e-stop is complete.
            deadline = time.monotonic() + BIND_TIMEOUT_S
            while True:
                res = http.post(f"/runs/{run_id}/estop", json=body).json()
                if res.get("complete"):
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"e-stops never complete; missing {res.get('missing')}")
            for _ in range(args.warmup):
                resume()
                http.post(f"/runs/{run_id}/estop", json=body)
            e2e, server, rtt, incomplete, missing = [], [], [], 0, {}
            for _ in range(args.trials):
                resume()
                time.sleep(args.interval_s)  # let the world step between trials (a bench pacing, not a wait)
                t0 = time.perf_counter()
                r = http.post(f"/runs/{run_id}/estop", json=body)
                t1 = time.perf_counter()
                res = r.json()
                rtt.append((t1 - t0) * 1e3)
                expected = set(res["expected"])
                seen = acks.wait(res["request_id"], expected, ACK_GRACE_S)
                if not res["complete"] or not expected <= seen.keys():
                    incomplete += 1
                    for s in expected - seen.keys():
                        missing[s] = missing.get(s, 0) + 1
                    continue
                e2e.append((max(seen[s] for s in expected) - t0) * 1e3)
                server.append(res["latency_ms"])
            http.post(f"/runs/{run_id}/stop")
        finally:
            acks.close()
    stats = {"e2e": _stats(e2e), "server": _stats(server), "http": _stats(rtt)}
    return {"run_id": run_id, "expected": sorted(expected), "incomplete": incomplete, "missing": missing,
            "stats_ms": stats, "samples_ms": {"e2e": e2e, "server": server, "http": rtt},
            "target_p99_ms": TARGET_P99_MS,
            "meets_target": bool(e2e) and incomplete == 0 and stats["e2e"]["p99"] <= TARGET_P99_MS}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="skylane bench estop", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100, help="timed e-stops (>= 1; default 100)")
    p.add_argument("--warmup", type=int, default=5, help="untimed e-stops first")
    p.add_argument("--drones", type=int, default=3)
    p.add_argument("--scenario", default="dense", help="built-in scenario to run")
    p.add_argument("--behaviour", choices=("hover", "land"), default=None,
                   help="e-stop behaviour (default: the scenario's)")
    p.add_argument("--stack", choices=("auto", "real", "standin"), default="auto",
                   help="real physics + autopilots, or the stand-in responders (auto: real if installed)")
    p.add_argument("--interval-s", type=float, default=0.05, help="pause between trials")
    p.add_argument("--ack-timeout-s", type=float, default=1.0, help="control plane's e-stop ack timeout")
    p.add_argument("--no-resume", dest="resume", action="store_false", help="leave physics paused between trials")
    p.add_argument("--log-dir", help="service logs (default: a temporary directory)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    runtime.setup_logging(args.log_level)
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise
    if args.trials < 1 or args.drones < 1 or args.warmup < 0 or args.interval_s < 0:
        log.error("--trials and --drones must be >= 1, --warmup and --interval-s >= 0")
        return 2
    from services.common.scenario import ScenarioError, load_scenario
    try:
        n = len(load_scenario(args.scenario).drones)
    except ScenarioError as exc:
        log.error("--scenario: %s", exc)
        return 2
    if n != args.drones:
        log.error("--drones %d: scenario %s has %d drones", args.drones, args.scenario, n)
        return 2
    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix="skylane-bench-estop-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    try:
        result = run_bench(args, log_dir)
    except RuntimeError as exc:
        log.error("%s", exc)
        return 1
    result["log_dir"] = str(log_dir)
    print(f"e-stop latency: {result['trials']} trials, stack={result['stack']}, {result['drones']} drones, "
          f"expected acks {result['expected']}, {result['cpus']} CPUs (load {result['loadavg_before'][0]:.1f})")
    print(_table(result["stats_ms"]))
    print(f"incomplete: {result['incomplete']} {result['missing'] or ''}; target e2e p99 <= {TARGET_P99_MS:g} ms: "
          f"{'met' if result['meets_target'] else 'NOT met'}")
    write_json(args.json, result)
    return 0
