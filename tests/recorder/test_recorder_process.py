"""Real processes: hub + ``skylane recorder`` fed by this test's Zenoh publishers; ``skylane replay``."""

from __future__ import annotations

import json
import signal
import threading
import time

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from services.common import codec, keys
from services.common.messages import Clock, RecorderStatus, RunAnnounce, SafetyEvent, WorldState
from services.common.procs import LivelinessWatch, ServiceProcess, free_port
from services.common.zenoh_settings import ZenohSettings
from services.recorder import synthetic
from services.recorder.writer import McapRecording

from recorder_testlib import same_message

pytestmark = pytest.mark.integration

RECORDER_TOKEN = keys.liveliness_key("recorder", "main")
N = 200


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = ServiceProcess("hub", ["hub", "--listen", endpoint], log_dir=tmp_path_factory.mktemp("hublog"))
    yield endpoint
    assert proc.stop() == 0


@pytest.fixture
def session(hub):
    s = ZenohSettings(connect=[hub], connect_timeout_ms=-1).open()
    watch = LivelinessWatch(s)
    yield s, watch
    watch.close()
    s.close()


def _status(session) -> RecorderStatus:
    """The recorder's status, decoded (and so validated) as the typed reply; an empty one if none came."""
    for reply in session.get(keys.ctl_key("recorder", "status"), timeout=2.0):
        if reply.ok is not None:
            return codec.decode(RecorderStatus, reply.ok.payload.to_bytes())
    return RecorderStatus(state="idle", queue_depth=-1, queue_max=-1)


def _wait(pred, timeout_s=30.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)  # polling a real condition, not a fixed wait
    raise AssertionError(f"timed out waiting for {what}")


def _matched_publisher(session, key):
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
    if not pub.matching_status.matching:
        assert matched.wait(20), f"recorder never subscribed to {key}"
    listener.undeclare()
    return pub


def _start_recorder(hub, tmp_path, run, *extra):
    return ServiceProcess("recorder", ["recorder", "--run", run, "--out-dir", str(tmp_path / "out"),
                                       "--connect", hub, *extra], log_dir=tmp_path / "logs")


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # finished: summary and footer
        msgs = [(s, c, m) for s, c, m in reader.iter_messages()]
    with open(path, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return msgs, meta


def _payloads(run):
    k = synthetic.run_keys(run)
    k["sensor2"] = keys.uav_key(run, 2, "sim_sensor")
    return {
        k["world"]: [codec.encode(synthetic.world_state(run, i)) for i in range(N)],
        k["clock"]: [codec.encode(synthetic.clock(run, i)) for i in range(N)],
        k["act0"]: [synthetic.hil_actuator(0, i) for i in range(N)],
        k["out1"]: [synthetic.heartbeat(1) for _ in range(N)],
        k["sensor2"]: [synthetic.hil_actuator(2, i) for i in range(N)],
    }


def test_recorder_writes_exactly_what_was_published(hub, session, tmp_path):
    s, watch = session
    run = "rec1"
    proc = _start_recorder(hub, tmp_path, run, "--compression", "lz4")
    try:
        assert watch.wait_for({RECORDER_TOKEN}, 30), "recorder never came up"
        sent = _payloads(run)
        gappy = keys.uav_key(run, 2, "mavlink_in")  # 5 frames never published: seq_gaps 5
        frames = [synthetic.hil_actuator(2, i) for i in range(N + 5)]
        sent[gappy] = frames[:10] + frames[15:]
        pubs = {key: _matched_publisher(s, key) for key in sent}
        for i in range(N):
            for key, payloads in sent.items():
                pubs[key].put(payloads[i])
        _wait(lambda: _status(s).totals.get("written") == 6 * N, what="recorder to write all")
        st = _status(s)
        assert st.state == "recording" and st.run_id == run and st.totals["dropped"] == 0
        assert st.channels[gappy]["seq_gaps"] == 5 and st.totals["seq_gaps"] == 5
        assert st.subscribed_run == run and st.file != "" and st.queue_max > 0
    finally:
        rc = proc.stop()
    assert rc == 0
    path = tmp_path / "out" / f"{run}.mcap"
    assert path.exists() and not list((tmp_path / "out").glob("*.part"))
    msgs, meta = _messages(path)
    by_topic: dict[str, list] = {}
    for schema, channel, m in msgs:
        by_topic.setdefault(channel.topic, []).append((schema, channel, m))
    assert {t: len(v) for t, v in by_topic.items()} == {key: N for key in sent}
    for key, payloads in sent.items():
        rows = sorted(by_topic[key], key=lambda r: r[2].sequence)
        if rows[0][1].message_encoding == "mavlink2":
            assert [r[2].data for r in rows] == payloads
        else:
            cls = {"WorldState": WorldState, "Clock": Clock}[rows[0][0].name]
            assert [codec.decode(cls, msgpack.packb(json.loads(r[2].data))) for r in rows] == \
                   [codec.decode(cls, p) for p in payloads]
    counts = meta["counts"]
    for key in sent:
        want = {"received": N, "written": N, "rejected": 0, "dropped": 0}
        if keys.parse_key(key).channel not in ("world_state", "clock"):
            want["seq_gaps"] = 5 if key == gappy else 0
        assert json.loads(counts[key]) == want
    assert counts["total_seq_gaps"] == "5"
    assert meta["skylane"]["run_id"] == run


def test_recorder_follows_run_announcements(hub, session, tmp_path):
    s, watch = session
    proc = _start_recorder(hub, tmp_path, "first")
    try:
        assert watch.wait_for({RECORDER_TOKEN}, 30)
        ann = s.declare_publisher(keys.run_announce_key(), congestion_control=zenoh.CongestionControl.BLOCK)
        _wait(lambda: ann.matching_status.matching, what="recorder announce subscriber")
        scenario = '{"name": "crossing"}'
        ann.put(codec.encode(RunAnnounce(run_id="second", state="running", scenario_json=scenario, t_wall_s=1.0)))
        _wait(lambda: _status(s).run_id == "second", what="rebind to run 'second'")
        pub = _matched_publisher(s, keys.run_key("second", "clock"))
        for i in range(20):
            pub.put(codec.encode(synthetic.clock("second", i)))
        _wait(lambda: _status(s).totals.get("written") == 20, what="20 clock messages")
        ann.put(codec.encode(RunAnnounce(run_id="second", state="stopped", scenario_json="", t_wall_s=2.0)))
        _wait(lambda: _status(s).state == "idle", what="recorder idle after stop")
        ann.put(b"\x00junk")  # rejected and counted, not a crash
        _wait(lambda: _status(s).rejected_announces == 1, what="junk announce counted")
    finally:
        assert proc.stop() == 0
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["first.mcap", "second.mcap"]
    msgs, meta = _messages(out / "second.mcap")
    assert len(msgs) == 20 and meta["scenario"]["scenario_json"] == scenario
    msgs, meta = _messages(out / "first.mcap")
    assert msgs == [] and meta["counts"]["total_received"] == "0"


def _recording(path, run):
    k = synthetic.run_keys(run)
    rec = McapRecording(path, run, 0)
    sent = []
    t = 1_700_000_000_000_000_000
    for i in range(50):
        for key, payload in ((k["world"], codec.encode(synthetic.world_state(run, i))),
                             (k["act0"], synthetic.hil_actuator(0, i)),
                             (k["out1"], synthetic.heartbeat(1)),
                             (keys.run_key(run, "safety_event"), codec.encode(synthetic.safety_event_nan(run)))):
            rec.write(key, payload, t)
            sent.append((key, payload))
            t += 5_000_000  # 200 messages over 0.995 s
    rec.close()
    return sent


class _Collector:
    def __init__(self, session, key_expr):
        self.got: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample):
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))


@pytest.mark.parametrize("speed,new_run", [("max", "replayed"), ("1.0", None)])
def test_replay_publishes_the_recording(hub, session, tmp_path, speed, new_run):
    s, _ = session
    run = "orig" if new_run else "orig1x"
    path = tmp_path / "rec.mcap"
    sent = _recording(path, run)
    target = new_run or run
    col = _Collector(s, keys.run_wildcard(target))
    argv = ["replay", str(path), "--speed", speed, "--connect", hub] + (["--run", new_run] if new_run else [])
    proc = ServiceProcess("replay", argv, log_dir=tmp_path / "logs")
    assert proc.proc.wait(timeout=60) == 0
    proc.stop()
    summary = (tmp_path / "logs" / "replay.log").read_text()
    assert "total" in summary and str(len(sent)) in summary
    _wait(lambda: len(col.got) >= len(sent), 10, "replayed messages")
    col.sub.undeclare()
    assert len(col.got) == len(sent)
    for (key, payload), (got_key, got_payload, _) in zip(sent, col.got):
        p = keys.parse_key(key)
        assert keys.parse_key(got_key).channel == p.channel and keys.parse_key(got_key).run == target
        if p.channel in ("sim_actuator", "mavlink_out"):
            assert got_payload == payload
        elif p.channel == "world_state":
            want = codec.decode(WorldState, payload)
            want.run_id = target
            assert codec.decode(WorldState, got_payload) == want
        else:
            want = codec.decode(SafetyEvent, payload)
            want.run_id = target
            assert same_message(codec.decode(SafetyEvent, got_payload), want)
    if speed == "1.0":
        span = col.got[-1][2] - col.got[0][2]
        assert 0.8 <= span < 5.0, span  # recorded span 0.995 s; at max speed this takes ~0.05 s


def test_recorder_adopts_the_control_planes_current_run_at_start(hub, session, tmp_path):
    s, watch = session
    current = codec.encode(RunAnnounce(run_id="current", state="running", scenario_json='{"n": 1}', t_wall_s=1.0))
    queryable = s.declare_queryable(keys.ctl_key("control", "run"),
                                    lambda q: q.reply(keys.ctl_key("control", "run"), current))
    proc = _start_recorder(hub, tmp_path, "stale")
    try:
        assert watch.wait_for({RECORDER_TOKEN}, 30)
        _wait(lambda: _status(s).run_id == "current", what="recorder to adopt the current run")
    finally:
        queryable.undeclare()
        assert proc.stop() == 0
    _, meta = _messages(tmp_path / "out" / "current.mcap")
    assert meta["scenario"]["scenario_json"] == '{"n": 1}'


def test_recorder_with_a_tiny_queue_drops_counts_and_still_closes_a_valid_file(hub, session, tmp_path):
    s, watch = session
    run = "tiny"
    proc = _start_recorder(hub, tmp_path, run, "--queue-messages", "1")
    n = 3000
    try:
        assert watch.wait_for({RECORDER_TOKEN}, 30)
        key = keys.uav_key(run, 0, "sim_actuator")
        pub = _matched_publisher(s, key)
        frame = synthetic.hil_actuator(0, 1)
        for _ in range(n):
            pub.put(frame)
        _wait(lambda: _status(s).totals.get("received") == n, what="all counted as received")
    finally:
        assert proc.stop() == 0
    msgs, meta = _messages(tmp_path / "out" / f"{run}.mcap")
    row = json.loads(meta["counts"][key])
    assert row["received"] == n and row["written"] + row["dropped"] == n and row["rejected"] == 0
    assert row["dropped"] > 0  # a burst into a 1-slot queue
    assert len(msgs) == row["written"]


def test_sighup_closes_the_recording_cleanly(hub, session, tmp_path):
    """A closed terminal or ssh session (SIGHUP) ends the recorder as SIGINT does: the file is finished."""
    s, watch = session
    run = "hup1"
    proc = _start_recorder(hub, tmp_path, run)
    try:
        assert watch.wait_for({RECORDER_TOKEN}, 30), "recorder never came up"
        key = keys.run_key(run, "clock")
        pub = _matched_publisher(s, key)
        for i in range(20):
            pub.put(codec.encode(synthetic.clock(run, i)))
        _wait(lambda: _status(s).totals.get("written") == 20, what="recorder to write all")
        proc.proc.send_signal(signal.SIGHUP)
        rc = proc.proc.wait(30)
    finally:
        proc.stop()
    assert rc == 0
    msgs, meta = _messages(tmp_path / "out" / f"{run}.mcap")
    assert len(msgs) == 20 and meta["counts"]["total_written"] == "20"
