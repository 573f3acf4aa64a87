"""Recorder throughput: synthetic 3-drone load at 1x, 10x and max through a real hub + recorder.

Per mode the bench announces a fresh run (the recorder rebinds, one file per mode), publishes
the nominal load (per drone 250 Hz sim_sensor + 250 Hz sim_actuator + 100 Hz mavlink_out +
50 Hz state, plus 50 Hz world_state and clock: 2050 msg/s at 1x) paced at the mode's speed,
then waits until the recorder has accounted for every message (status queryable) and closes
the file. "seq gaps" are MAVLink frames missing in the sequence numbers the recorder saw (lost
between publisher and recorder); exit code 1 if anything was dropped or lost. A last row times the writer core alone (no Zenoh). Prints a table; ``--json FILE``.

    .venv/bin/python bench/recorder_throughput.py [--seconds 5] [--max-messages 100000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import msgpack  # noqa: E402
import psutil  # noqa: E402
import zenoh  # noqa: E402

from services.common import codec, keys  # noqa: E402
from services.common.messages import RunAnnounce  # noqa: E402
from services.common.procs import LivelinessWatch, ServiceProcess, free_port  # noqa: E402
from services.common.zenoh_settings import ZenohSettings  # noqa: E402
from services.recorder import synthetic  # noqa: E402
from services.recorder.writer import McapRecording  # noqa: E402

N_UAV = 3
POLL_S = 0.02


def status(session) -> dict:
    for reply in session.get(keys.ctl_key("recorder", "status"), timeout=2.0):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes())
    return {}


def wait_until(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(POLL_S)
    raise TimeoutError(f"timed out waiting for {what}")


def announce(pub, run: str, state: str) -> None:
    pub.put(codec.encode(RunAnnounce(run_id=run, state=state, scenario_json='{"bench": true}', t_wall_s=time.time())))


def publish_paced(pubs, seconds_of_traffic, speed: float | None, seconds: float,
                  max_messages: int) -> tuple[int, float]:
    """Publish consecutive nominal seconds at ``speed`` (None: as fast as possible). Returns (count, wall s)."""
    n = 0
    t0 = time.monotonic()
    for rep, second in enumerate(seconds_of_traffic):
        for offset, key, payload in second:
            if speed is not None:
                due = t0 + (rep + offset) / speed
                if due >= t0 + seconds:
                    return n, time.monotonic() - t0
                delay = due - time.monotonic()
                if delay > 0.0005:
                    time.sleep(delay)
            elif n >= max_messages:
                return n, time.monotonic() - t0
            pubs[key].put(payload)
            n += 1
    return n, time.monotonic() - t0


def bench_mode(session, ann_pub, rec_proc: psutil.Process, name: str, speed: float | None, seconds: float,
               max_messages: int) -> dict:
    run = f"bench-{name}"
    announce(ann_pub, run, "running")
    wait_until(lambda: status(session).get("run_id") == run, 20, f"recorder to bind {run}")
    n_seconds = math.ceil(max_messages / 2050) + 1 if speed is None else math.ceil(seconds * speed) + 1
    traffic = [synthetic.nominal_second(run, N_UAV) for _ in range(n_seconds)]  # sequence numbers continue
    pubs = {}
    for _, key, _ in traffic[0]:
        if key not in pubs:
            pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    for key, pub in pubs.items():
        wait_until(lambda: pub.matching_status.matching, 20, f"recorder subscriber on {key}")
    cpu0 = rec_proc.cpu_times()
    t_start = time.monotonic()
    published, pub_wall = publish_paced(pubs, traffic, speed, seconds, max_messages)

    def settled():
        st = status(session)
        t = st.get("totals", {})
        done = (t.get("received") == published and st.get("queue_depth") == 0
                and t["written"] + t["rejected"] + t["dropped"] == t["received"])
        return st if done else None

    try:
        st = wait_until(settled, 120, "recorder to account for every message")
    except TimeoutError:
        st = status(session)
    t_done = time.monotonic()
    cpu1 = rec_proc.cpu_times()
    announce(ann_pub, run, "stopped")
    wait_until(lambda: status(session).get("state") == "idle", 60, "file close")
    closed = [c for c in status(session)["closed_files"] if c["run_id"] == run][-1]
    path = Path(closed["path"])
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    for pub in pubs.values():
        pub.undeclare()
    t = st.get("totals", {})
    cpu_s = (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)
    return {
        "mode": name,
        "target_msgs_per_s": None if speed is None else round(2050 * speed),
        "published": published,
        "publish_msgs_per_s": round(published / pub_wall),
        "received": t.get("received", 0),
        "written": t.get("written", 0),
        "dropped": t.get("dropped", 0),
        "seq_gaps": t.get("seq_gaps", 0),
        "file_written": int(meta["counts"]["total_written"]),
        "recorder_msgs_per_s": round(t.get("written", 0) / max(t_done - t_start, 1e-9)),
        "lag_after_publish_s": round(t_done - t_start - pub_wall, 3),
        "recorder_cpu_pct": round(100 * cpu_s / max(t_done - t_start, 1e-9)),
        "file_mb": round(path.stat().st_size / 1e6, 2),
    }


def bench_core(n: int, out_dir: Path) -> dict:
    second = synthetic.nominal_second("core", N_UAV)
    rec = McapRecording(out_dir / "core.mcap", "core", 0)
    t0 = time.perf_counter()
    i = 0
    while i < n:
        for offset, key, payload in second:
            rec.write(key, payload, int((i / 2050) * 1e9))
            i += 1
            if i >= n:
                break
    rec.close()
    dt = time.perf_counter() - t0
    return {"mode": "core-only", "target_msgs_per_s": None, "published": n, "publish_msgs_per_s": None,
            "received": n, "written": n, "dropped": 0, "seq_gaps": None, "file_written": n, "recorder_msgs_per_s": round(n / dt),
            "lag_after_publish_s": None, "recorder_cpu_pct": None,
            "file_mb": round((out_dir / "core.mcap").stat().st_size / 1e6, 2)}


def print_table(rows: list[dict]) -> None:
    cols = ["mode", "target_msgs_per_s", "published", "publish_msgs_per_s", "received", "written", "dropped",
            "seq_gaps", "file_written", "recorder_msgs_per_s", "lag_after_publish_s", "recorder_cpu_pct", "file_mb"]
    heads = ["mode", "target/s", "published", "pub/s", "received", "written", "dropped", "seq gaps", "in file", "rec/s",
             "lag s", "cpu %", "MB"]
    widths = [max(len(h), *(len(str(r.get(c, "-") if r.get(c) is not None else "-")) for r in rows))
              for h, c in zip(heads, cols)]
    print("  ".join(h.rjust(w) for h, w in zip(heads, widths)))
    for r in rows:
        print("  ".join(str(r.get(c) if r.get(c) is not None else "-").rjust(w) for c, w in zip(cols, widths)))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=5.0, help="wall seconds of paced publishing per mode")
    p.add_argument("--max-messages", type=int, default=100_000, help="messages published in the max mode")
    p.add_argument("--modes", default="1x,10x,max", help="comma list of 1x, 10x, max (or Nx)")
    p.add_argument("--core-messages", type=int, default=100_000, help="messages for the core-only row (0: skip)")
    p.add_argument("--queue-messages", type=int, default=None, help="recorder queue bound (default: its default)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)

    rows = []
    with tempfile.TemporaryDirectory(prefix="recorder-bench-") as tmp:
        tmp_path = Path(tmp)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        hub = ServiceProcess("hub", ["hub", "--listen", endpoint], log_dir=tmp_path / "logs")
        extra = ["--queue-messages", str(args.queue_messages)] if args.queue_messages else []
        rec = ServiceProcess("recorder", ["recorder", "--run", "none", "--out-dir", str(tmp_path / "out"),
                                          "--connect", endpoint, "--log-level", "WARNING", *extra],
                             log_dir=tmp_path / "logs")
        try:
            settings = ZenohSettings(connect=[endpoint], connect_timeout_ms=-1)
            with settings.open() as session:
                watch = LivelinessWatch(session)
                if not watch.wait_for({keys.liveliness_key("recorder", "main")}, 30):
                    raise SystemExit("recorder did not come up")
                ann = session.declare_publisher(keys.run_announce_key(),
                                                congestion_control=zenoh.CongestionControl.BLOCK)
                wait_until(lambda: ann.matching_status.matching, 20, "announce subscriber")
                rproc = psutil.Process(rec.pid)
                for mode in args.modes.split(","):
                    mode = mode.strip()
                    speed = None if mode == "max" else float(mode.rstrip("x"))
                    rows.append(bench_mode(session, ann, rproc, mode, speed, args.seconds, args.max_messages))
                ann.undeclare()
                watch.close()
        finally:
            rec.stop()
            hub.stop()
        if args.core_messages:
            rows.append(bench_core(args.core_messages, tmp_path))
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"bench": "recorder_throughput", "n_uav": N_UAV, "rows": rows},
                                              indent=2) + "\n")
    return 0 if all(r["dropped"] == 0 and not r["seq_gaps"] and r["written"] == r["published"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
