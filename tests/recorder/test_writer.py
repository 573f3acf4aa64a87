"""Writer core: (key, payload, t) -> MCAP that the mcap reader reads back as documented."""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time

import msgpack
import pytest
from mcap.reader import make_reader

from services.common import codec, keys
from services.common.messages import ALL_MESSAGES, Clock, SafetyEvent
from services.recorder import channels, synthetic
from services.recorder.pipeline import Pipeline, open_in_dir
from services.recorder.writer import McapRecording, RecordingFailed, WriterSettings, final_path_for

RUN = "r1"
T0 = 1_700_000_000_000_000_000


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(s, c, m) for s, c, m in reader.iter_messages(log_time_order=True)]
    with open(path, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return summary, msgs, meta


def _sample_stream(n: int):
    k = synthetic.run_keys(RUN)
    out = []
    for i in range(n):
        t = T0 + i * 1_000_000
        out.append((k["world"], codec.encode(synthetic.world_state(RUN, i)), t))
        out.append((k["clock"], codec.encode(synthetic.clock(RUN, i)), t + 1))
        out.append((k["act0"], synthetic.hil_actuator(0, i), t + 2))
        out.append((k["out1"], synthetic.heartbeat(1), t + 3))
    return out


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_given_a_stream_when_recorded_then_reader_sees_channels_schemas_encodings_counts(tmp_path, compression):
    path = tmp_path / f"{RUN}.mcap"
    rec = McapRecording(path, RUN, T0, scenario_json='{"name": "demo"}',
                        settings=WriterSettings(compression, chunk_bytes=4096))
    stream = _sample_stream(50)
    for key, payload, t in stream:
        assert rec.write(key, payload, t)
    assert not path.exists() and rec.part_path.exists()  # nothing complete-looking until close
    rec.close()
    assert path.exists() and not rec.part_path.exists()

    summary, msgs, meta = _read(path)
    k = synthetic.run_keys(RUN)
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert set(by_topic) == set(k.values())
    assert by_topic[k["world"]].message_encoding == "json"
    assert summary.schemas[by_topic[k["world"]].schema_id].name == "WorldState"
    assert summary.schemas[by_topic[k["world"]].schema_id].encoding == "jsonschema"
    assert summary.schemas[by_topic[k["clock"]].schema_id].name == "Clock"
    for mav in (k["act0"], k["out1"]):
        assert by_topic[mav].message_encoding == "mavlink2"
        assert by_topic[mav].schema_id == 0
        assert by_topic[mav].metadata == {"protocol": "mavlink2", "dialect": "common"}
    counts = summary.statistics.channel_message_counts
    assert {by_topic[t].topic: counts[by_topic[t].id] for t in by_topic} == {v: 50 for v in k.values()}
    assert all(ci.compression == compression for ci in summary.chunk_indexes)
    assert len(summary.chunk_indexes) > 1  # chunked (4 KiB chunks)

    # payloads: MAVLink byte-identical, JSON decodes to the same message, sim time as publish time
    originals = {(key, t): payload for key, payload, t in stream}
    for schema, channel, m in msgs:
        payload = originals[(channel.topic, m.log_time)]
        if channel.message_encoding == "mavlink2":
            assert m.data == payload
            assert m.publish_time == m.log_time
        else:
            cls = ALL_MESSAGES[schema.name]
            obj = json.loads(m.data)
            assert codec.decode(cls, msgpack.packb(obj)) == codec.decode(cls, payload)
            assert m.publish_time == int(obj["t_sim_s"] * 1e9)
            assert channel.metadata["publish_time"] == "t_sim_s"
    seqs = [m.sequence for _, c, m in msgs if c.topic == k["clock"]]
    assert seqs == list(range(50))

    assert meta["scenario"] == {"scenario_json": '{"name": "demo"}'}
    assert meta["skylane"]["run_id"] == RUN and meta["skylane"]["start_time_ns"] == str(T0)
    assert meta["counts"]["total_written"] == "200" and meta["counts"]["total_rejected"] == "0"
    assert json.loads(meta["counts"][k["world"]]) == {"received": 50, "written": 50, "rejected": 0, "dropped": 0}


def test_given_malformed_payloads_then_counted_rejected_and_kept_raw_on_invalid_channel(tmp_path):
    k = synthetic.run_keys(RUN)
    rec = McapRecording(tmp_path / "x.mcap", RUN, T0)
    bad = [
        (k["world"], b"\xc1not msgpack"),
        (k["world"], msgpack.packb({"run_id": RUN})),  # missing fields
        (k["clock"], codec.encode(synthetic.world_state(RUN, 1))),  # wrong message type
        (k["act0"], b"\xfe" * 20),  # MAVLink 1 start byte
        (k["act0"], b"\xfd\x00"),  # too short
    ]
    for i, (key, payload) in enumerate(bad):
        assert rec.write(key, payload, T0 + i) is False
    assert rec.write(k["clock"], codec.encode(synthetic.clock(RUN, 3)), T0 + 10)
    rec.close()
    summary, msgs, meta = _read(tmp_path / "x.mcap")
    invalid = {c.topic: c for c in summary.channels.values() if channels.is_invalid_topic(c.topic)}
    assert set(invalid) == {channels.invalid_topic(k["world"]), channels.invalid_topic(k["clock"]),
                            channels.invalid_topic(k["act0"])}
    assert invalid[channels.invalid_topic(k["world"])].metadata == {"invalid_of": k["world"], "expected": "WorldState"}
    stored = sorted(m.data for _, c, m in msgs if channels.is_invalid_topic(c.topic))
    assert stored == sorted(p for _, p in bad)
    assert json.loads(meta["counts"][k["world"]])["rejected"] == 2
    assert json.loads(meta["counts"][k["clock"]]) == {"received": 2, "written": 1, "rejected": 1, "dropped": 0}
    assert meta["counts"]["total_rejected"] == "5"


def test_nan_is_stored_as_null_and_schema_allows_it(tmp_path):
    key = keys.run_key(RUN, "safety_event")
    rec = McapRecording(tmp_path / "s.mcap", RUN, T0)
    assert rec.write(key, codec.encode(synthetic.safety_event_nan(RUN)), T0)
    rec.close()
    summary, msgs, _ = _read(tmp_path / "s.mcap")
    (schema, _, m), = msgs
    obj = json.loads(m.data)  # strict JSON: json.loads would accept NaN, so check the text too
    assert b"NaN" not in m.data and obj["distance_m"] is None
    assert json.loads(schema.data)["properties"]["distance_m"]["type"] == ["number", "null"]
    assert math.isnan(channels.from_json_obj(obj)["t_cpa_s"])


def test_every_keyspace_channel_has_a_storage_type():
    for ch in keys.UAV_CHANNELS:
        assert ("uav", ch) in channels.CHANNEL_TYPES, ch
    for ch in keys.RUN_CHANNELS:
        assert ("run", ch) in channels.CHANNEL_TYPES, ch
    assert channels.spec_for_key(keys.policy_key(RUN, "ppo", "action")).kind == "raw"
    assert channels.spec_for_key(keys.uav_key(RUN, 2, "sim_sensor")).kind == "mavlink"
    assert channels.spec_for_key(keys.run_key(RUN, "clock")).cls is Clock
    assert channels.spec_for_key("skylane/@v1/r1/something/else").kind == "raw"


def test_unknown_run_key_is_stored_raw(tmp_path):
    rec = McapRecording(tmp_path / "u.mcap", RUN, T0)
    key = keys.policy_key(RUN, "ppo", "action")
    assert rec.write(key, b"\x01\x02", T0)
    rec.close()
    summary, msgs, _ = _read(tmp_path / "u.mcap")
    (_, c, m), = msgs
    assert c.topic == key and c.message_encoding == "application/octet-stream" and m.data == b"\x01\x02"


def test_final_path_never_overwrites(tmp_path):
    assert final_path_for(tmp_path, "r") == tmp_path / "r.mcap"
    (tmp_path / "r.mcap").write_bytes(b"")
    assert final_path_for(tmp_path, "r") == tmp_path / "r.1.mcap"


def test_bad_writer_settings_name_the_field():
    with pytest.raises(ValueError, match="compression"):
        WriterSettings("bz2")
    with pytest.raises(ValueError, match="chunk_bytes"):
        WriterSettings("zstd", 10)


# -- pipeline (queue + writer thread) -----------------------------------------------------------

def test_pipeline_full_queue_drops_and_counts_without_blocking(tmp_path):
    entered, release = threading.Event(), threading.Event()
    real_open = open_in_dir(tmp_path, lambda: T0)

    def slow_open(run_id, scenario_json):  # freezes the writer thread inside its first job
        entered.set()
        release.wait(10)
        return real_open(run_id, scenario_json)

    pipeline = Pipeline(slow_open, max_messages=10)
    sink = pipeline.bind(RUN)
    assert entered.wait(10)
    key = keys.run_key(RUN, "clock")
    payload = codec.encode(synthetic.clock(RUN, 1))
    t = time.monotonic()
    results = [sink.offer(key, payload, T0 + i) for i in range(25)]
    assert time.monotonic() - t < 1.0  # offers never wait for the writer
    assert results == [True] * 10 + [False] * 15
    release.set()
    pipeline.stop()
    (closed,) = pipeline.closed_files
    assert closed.counts[key] == {"received": 25, "written": 10, "rejected": 0, "dropped": 15}
    _, msgs, meta = _read(closed.path)
    assert len(msgs) == 10
    assert json.loads(meta["counts"][key]) == closed.counts[key]
    assert meta["counts"]["total_dropped"] == "15"


def test_pipeline_rebind_puts_each_run_in_its_own_file(tmp_path):
    pipeline = Pipeline(open_in_dir(tmp_path, lambda: T0))
    s1 = pipeline.bind("a", '{"s": 1}')
    for i in range(5):
        s1.offer(keys.run_key("a", "clock"), codec.encode(synthetic.clock("a", i)), T0 + i)
    s2 = pipeline.bind("b")
    pipeline.set_scenario("b", '{"s": 2}')
    for i in range(7):
        s2.offer(keys.run_key("b", "clock"), codec.encode(synthetic.clock("b", i)), T0 + i)
    assert s1.offer(keys.run_key("a", "clock"), codec.encode(synthetic.clock("a", 9)), T0 + 9)  # late
    assert pipeline.wait_idle()
    st = pipeline.status()
    assert st.state == "recording" and st.run_id == "b" and st.totals["written"] == 7
    pipeline.stop()
    assert [c.run_id for c in pipeline.closed_files] == ["a", "b"]
    assert pipeline.late_total == 1
    for name, n, scen in (("a", 5, '{"s": 1}'), ("b", 7, '{"s": 2}')):
        _, msgs, meta = _read(tmp_path / f"{name}.mcap")
        assert len(msgs) == n and meta["scenario"]["scenario_json"] == scen
        assert all(json.loads(m.data)["run_id"] == name for _, _, m in msgs)
    assert not list(tmp_path.glob("*.part"))


def test_seq_tracker_counts_missing_frames_per_sender():
    from services.common.mavlink import MavEndpoint, mavlink
    a, b = MavEndpoint(system_id=1), MavEndpoint(system_id=2)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3)
    fa = [a.pack(hb) for _ in range(300)]  # wraps past 255
    fb = [b.pack(hb) for _ in range(10)]
    tracker = channels.SeqTracker()
    for i, f in enumerate(fa):
        if i not in (5, 6, 7, 260):
            tracker.feed(f)
        if i < 10 and i != 3:
            tracker.feed(fb[i])
    assert tracker.gaps == 5 and tracker.reordered == 0
    tracker.feed(fa[290])  # an older frame again: a duplicate, not 246 lost
    assert tracker.gaps == 5 and tracker.reordered == 1
    two = channels.SeqTracker()
    two.feed(fa[0] + fa[1])  # several frames in one payload
    two.feed(fa[3])
    assert two.gaps == 1


def test_pipeline_writer_is_woken_by_a_batch_sized_to_the_queue_and_by_stop(tmp_path, monkeypatch):
    """The writer sleeps WRITER_PERIOD_S between looks unless a batch (at most a quarter of the queue)
    or a control item wakes it: with the period made a minute, only those wake-ups can write."""
    from services.recorder import pipeline as pl

    monkeypatch.setattr(pl, "WRITER_PERIOD_S", 60.0)
    assert Pipeline(open_in_dir(tmp_path, lambda: T0)).wake_batch == pl.WAKE_BATCH
    pipeline = Pipeline(open_in_dir(tmp_path, lambda: T0), max_messages=8)
    assert pipeline.wake_batch == 2
    sink = pipeline.bind("a")
    assert pipeline.wait_idle(5.0)
    key = keys.run_key("a", "clock")
    for i in range(2):
        assert sink.offer(key, codec.encode(synthetic.clock("a", i)), T0 + i)
    assert pipeline.wait_idle(5.0), "a full batch did not wake the writer"
    assert pipeline.status().totals["written"] == 2
    assert sink.offer(key, codec.encode(synthetic.clock("a", 2)), T0 + 2)  # below a batch: waits
    pipeline.stop(10.0)
    (closed,) = pipeline.closed_files
    assert closed.counts[key]["written"] == 3 and closed.counts[key]["dropped"] == 0


def test_a_message_without_a_valid_sim_time_keeps_its_channel_on_sim_time(tmp_path):
    rec = McapRecording(tmp_path / "p.mcap", RUN, T0)
    # (a VehicleState: Clock, WorldState, SafetyEvent and the other messages whose check needs a sim time refuse
    # a NaN one; a vehicle's state is taken as it is, NaN included)
    key = keys.uav_key(RUN, 0, "state")
    for i, t_sim in enumerate((0.5, math.nan, 0.75)):
        assert rec.write(key, codec.encode(dataclasses.replace(synthetic.vehicle(0, 1.0), t_sim_s=t_sim)), T0 + i)
    rec.close()
    _, msgs, _ = _read(tmp_path / "p.mcap")
    assert [m.publish_time for _, _, m in msgs] == [500_000_000, 500_000_000, 750_000_000]


class _Breaks:
    """A file that fails every write once ``broken`` (a full disk)."""

    def __init__(self, f):
        self._f, self.broken = f, False

    def write(self, data):
        if self.broken:
            raise OSError(28, "No space left on device")
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def _breakable_open(tmp_path, breaks: dict):
    opener = open_in_dir(tmp_path, lambda: T0, WriterSettings(chunk_bytes=1024))

    def open_recording(run_id, scenario_json):
        rec = opener(run_id, scenario_json)
        if run_id in breaks:
            rec._writer._Writer__stream = rec._file = breaks[run_id] = _Breaks(rec._file)
        return rec
    return open_recording


def test_a_recording_whose_disk_fails_is_given_up_and_the_next_run_is_recorded(tmp_path):
    breaks = {"a": None}
    pipeline = Pipeline(_breakable_open(tmp_path, breaks))
    key_a, key_b = keys.run_key("a", "clock"), keys.run_key("b", "clock")
    s1 = pipeline.bind("a")
    for i in range(20):
        s1.offer(key_a, codec.encode(synthetic.clock("a", i)), T0 + i)
    assert pipeline.wait_idle()
    breaks["a"].broken = True
    for i in range(20, 200):  # chunks of 1 KiB: the writes reach the failing file
        s1.offer(key_a, codec.encode(synthetic.clock("a", i)), T0 + i)
    assert pipeline.wait_idle()
    st = pipeline.status()
    assert st.state == "failed" and st.lost_total > 0 and any("No space left" in e for e in st.errors), st
    s2 = pipeline.bind("b")
    for i in range(7):
        s2.offer(key_b, codec.encode(synthetic.clock("b", i)), T0 + i)
    assert pipeline.wait_idle()
    st = pipeline.status()
    assert st.state == "recording" and st.run_id == "b" and st.totals["written"] == 7
    pipeline.stop()
    assert [c.run_id for c in pipeline.closed_files] == ["b"]
    _, msgs, _ = _read(tmp_path / "b.mcap")
    assert len(msgs) == 7
    assert (tmp_path / "a.mcap.part").exists() and not (tmp_path / "a.mcap").exists()  # kept as it was
    assert any("not finished" in e for e in pipeline.errors)


def test_a_recording_whose_close_fails_raises_and_keeps_the_part_file(tmp_path):
    rec = McapRecording(tmp_path / "c.mcap", RUN, T0)
    assert rec.write(keys.run_key(RUN, "clock"), codec.encode(synthetic.clock(RUN, 1)), T0)
    rec._writer._Writer__stream = rec._file = f = _Breaks(rec._file)
    f.broken = True
    with pytest.raises(RecordingFailed, match="No space left"):
        rec.close()
    assert rec.failed and not rec.closed and rec.part_path.exists() and not (tmp_path / "c.mcap").exists()
    with pytest.raises(RuntimeError, match="failed"):
        rec.write(keys.run_key(RUN, "clock"), codec.encode(synthetic.clock(RUN, 2)), T0 + 1)


def test_the_writer_flushes_a_quiet_run_so_a_crash_loses_little(tmp_path):
    from services.recorder import replay_core
    pipeline = Pipeline(open_in_dir(tmp_path, lambda: T0), flush_period_s=0.1)
    sink = pipeline.bind("q")
    for i in range(30):  # far less than a chunk
        sink.offer(keys.run_key("q", "clock"), codec.encode(synthetic.clock("q", i)), T0 + i)
    part = tmp_path / "q.mcap.part"
    deadline = time.monotonic() + 10
    got = []
    while time.monotonic() < deadline and len(got) < 30:
        time.sleep(0.05)
        with open(part, "rb") as f:
            got = list(replay_core.iter_replay(f, replay_core.Transcoder(), replay_core.ReplayStats()))
    assert len(got) == 30  # on disk, readable, although the file is not finished
    pipeline.stop()


def _vs(uav_id: int):
    return synthetic.vehicle(uav_id, 1.0)


def test_a_well_formed_message_that_contradicts_its_key_is_rejected_with_the_reason(tmp_path, caplog):
    """A message of run B on a key of run A, a vehicle's message on another vehicle's key: kept on
    ``@invalid/<key>``, counted per channel, the reason logged. What a run-wide key does not name (the vehicles
    of a SafetyEvent or an EstopAck) is not held against it."""
    from services.common.messages import EstopAck, MissionProgress, SetpointTrace, VehicleFence

    state2 = keys.uav_key(RUN, 2, "state")
    fence1 = keys.uav_key(RUN, 1, "fence")
    trace0 = keys.uav_key(RUN, 0, "setpoint_trace")
    clock = keys.run_key(RUN, "clock")
    event = keys.run_key(RUN, "safety_event")
    progress = keys.run_key(RUN, "mission_progress")
    ack = keys.run_key(RUN, "safety_estop_ack")
    world = keys.run_key(RUN, "world_state")
    trace = dict(t_applied_mono_ns=1, setpoints_applied=1, vel_ned_mps=(0.0, 0.0, 0.0))
    bad = [
        (state2, codec.encode(_vs(5)), "VehicleState: uav_id 5 on a key of uav 2"),
        (fence1, codec.encode(VehicleFence(run_id=RUN, uav_id=0, shapes=[])), "uav_id 0 on a key of uav 1"),
        (fence1, codec.encode(VehicleFence(run_id="other", uav_id=1, shapes=[])), "run_id 'other' on a key of run"),
        (trace0, codec.encode(SetpointTrace(run_id="other", uav_id=0, **trace)), "run_id 'other'"),
        (trace0, codec.encode(SetpointTrace(run_id=RUN, uav_id=3, **trace)), "uav_id 3 on a key of uav 0"),
        (clock, codec.encode(synthetic.clock("other", 1)), f"Clock: run_id 'other' on a key of run {RUN!r}"),
        (event, codec.encode(synthetic.safety_event_nan("other")), "SafetyEvent: run_id 'other'"),
        (progress, codec.encode(MissionProgress("other", 1.0, 0, "enroute", 0, 1, False)), "run_id 'other'"),
        (ack, codec.encode(EstopAck(run_id="other", request_id="q", source="physics", t_wall_s=1.0)), "run_id"),
        (world, codec.encode(synthetic.world_state("other", 1)), "WorldState: run_id 'other'"),
    ]
    good = [
        (state2, codec.encode(_vs(2))),
        (fence1, codec.encode(VehicleFence(run_id=RUN, uav_id=1, shapes=[]))),
        (trace0, codec.encode(SetpointTrace(run_id=RUN, uav_id=0, **trace))),
        (clock, codec.encode(synthetic.clock(RUN, 1))),
        (event, codec.encode(dataclasses.replace(synthetic.safety_event_nan(RUN), uav_ids=[7, 9]))),
        (progress, codec.encode(MissionProgress(RUN, 1.0, 7, "enroute", 0, 1, False))),
        (ack, codec.encode(EstopAck(run_id=RUN, request_id="q", source="physics", t_wall_s=1.0))),
        (world, codec.encode(synthetic.world_state(RUN, 1))),
    ]
    rec = McapRecording(tmp_path / "k.mcap", RUN, T0)
    with caplog.at_level("WARNING", logger="skylane.recorder.writer"):
        for i, (key, payload, why) in enumerate(bad):
            assert rec.write(key, payload, T0 + i) is False, why
            assert why in rec.counts[key].last_reason, rec.counts[key].last_reason
    for i, (key, payload) in enumerate(good):
        assert rec.write(key, payload, T0 + 100 + i), key
    rec.close()
    assert "rejected payload on " + state2 in caplog.text and "uav_id 5 on a key of uav 2" in caplog.text
    summary, msgs, meta = _read(tmp_path / "k.mcap")
    stored = {}
    for _, c, m in msgs:
        stored.setdefault(c.topic, []).append(m.data)
    for key in {k for k, _, _ in bad}:
        assert sorted(stored[channels.invalid_topic(key)]) == sorted(p for k, p, _ in bad if k == key), key
        n_bad, n_good = sum(k == key for k, _, _ in bad), sum(k == key for k, _ in good)
        assert json.loads(meta["counts"][key]) == {"received": n_bad + n_good, "written": n_good,
                                                   "rejected": n_bad, "dropped": 0}, key
        assert len(stored[key]) == n_good
    assert meta["counts"]["total_rejected"] == str(len(bad))


def _signed(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[2] |= 1  # MAVLINK_IFLAG_SIGNED: a 13-byte signature follows the CRC (not verified)
    from services.common.mavframe import crc_mcrf4xx
    from services.common.mavlink import mavlink
    crc = crc_mcrf4xx(bytes(b[1:-2]), mavlink.mavlink_map[frame[7] | frame[8] << 8 | frame[9] << 16].crc_extra)
    return bytes(b[:-2]) + bytes((crc & 0xFF, crc >> 8)) + bytes(13)


def test_a_mavlink_payload_with_a_bad_crc_or_a_cut_or_garbage_frame_is_rejected(tmp_path):
    """Every frame of a MAVLink payload is checked (length, message id, CRC), not only its first byte."""
    k = synthetic.run_keys(RUN)
    act, out = k["act0"], k["out1"]
    good = synthetic.hil_actuator(0, 1)
    hb, att = synthetic.heartbeat(1), synthetic.attitude(1, 2)

    def flip(frame: bytes, i: int) -> bytes:
        b = bytearray(frame)
        b[i] ^= 0x55
        return bytes(b)

    unknown = bytearray(hb)
    unknown[7:10] = (0xF7, 0xF7, 0x00)  # message id 63479: not in the common dialect, its CRC cannot be checked
    bad = [
        (act, flip(good, -1), "bad CRC"),  # the checksum
        (act, flip(good, 14), "bad CRC"),  # a payload byte
        (act, good[:-1], "truncated"),
        (act, good[:len(good) // 2], "truncated"),
        (out, hb + att[:20], "truncated"),  # a whole frame, then a cut one
        (out, hb + b"\x00garbage!!!!", "is not a MAVLink 2 start marker"),
        (out, att + flip(hb, -2), "bad CRC"),  # the second frame's
        (out, bytes(unknown), "unknown msgid"),
    ]
    rec = McapRecording(tmp_path / "m.mcap", RUN, T0)
    for i, (key, payload, why) in enumerate(bad):
        assert rec.write(key, payload, T0 + i) is False, why
        assert why in rec.counts[key].last_reason, (why, rec.counts[key].last_reason)
    valid = [(act, good), (out, hb), (out, hb + att + synthetic.attitude(1, 3)), (out, _signed(att))]
    for i, (key, payload) in enumerate(valid):
        assert rec.write(key, payload, T0 + 100 + i), payload.hex()
    rec.close()
    summary, msgs, meta = _read(tmp_path / "m.mcap")
    invalid = sorted(m.data for _, c, m in msgs if c.topic in (channels.invalid_topic(act), channels.invalid_topic(out)))
    assert invalid == sorted(p for _, p, _ in bad)
    assert sorted(m.data for _, c, m in msgs if c.topic in (act, out)) == sorted(p for _, p in valid)
    assert json.loads(meta["counts"][act]) == {"received": 5, "written": 1, "rejected": 4, "dropped": 0}
    assert json.loads(meta["counts"][out]) == {"received": 7, "written": 3, "rejected": 4, "dropped": 0}
