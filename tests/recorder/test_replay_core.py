"""Replay core: stored MCAP -> original wire payloads, run remapping, pacing arithmetic."""

from __future__ import annotations

import pytest

from services.common import codec, keys
from services.common.messages import Clock, SafetyEvent, WorldState
from services.recorder import synthetic
from services.recorder.replay_core import (SPEED_MAX, ReplayStats, Transcoder, due_offset_s, iter_replay,
                                           parse_speed, remap_key)
from services.recorder.writer import McapRecording

from recorder_testlib import same_message

T0 = 1_700_000_000_000_000_000


def _record(path, run="r1"):
    k = synthetic.run_keys(run)
    rec = McapRecording(path, run, T0)
    originals = []
    for i in range(10):
        t = T0 + i * 10_000_000
        for key, payload in ((k["world"], codec.encode(synthetic.world_state(run, i))),
                             (k["act0"], synthetic.hil_actuator(0, i)),
                             (keys.run_key(run, "safety_event"), codec.encode(synthetic.safety_event_nan(run))),
                             (keys.policy_key(run, "ppo", "action"), b"\x00raw")):
            rec.write(key, payload, t)
            originals.append((key, payload, t))
    rec.write(k["clock"], b"garbage", T0 + 5)  # rejected -> @invalid channel
    rec.close()
    return originals


def test_given_recording_when_replayed_then_original_wire_payloads_in_log_time_order(tmp_path):
    originals = _record(tmp_path / "r1.mcap")
    stats = ReplayStats()
    with open(tmp_path / "r1.mcap", "rb") as f:
        items = list(iter_replay(f, Transcoder(), stats))
    assert [i.log_time_ns for i in items] == sorted(i.log_time_ns for i in items)
    assert len(items) == len(originals)
    assert stats.skipped == {"invalid (rejected when recorded)": 1}
    got = {(i.key, i.log_time_ns): i.payload for i in items}
    for key, payload, t in originals:
        if key.endswith("world/state"):
            assert codec.decode(WorldState, got[(key, t)]) == codec.decode(WorldState, payload)
        elif key.endswith("safety/event"):
            assert same_message(codec.decode(SafetyEvent, got[(key, t)]), codec.decode(SafetyEvent, payload))
        else:
            assert got[(key, t)] == payload  # MAVLink and raw: byte-identical


def test_given_new_run_then_keys_and_run_id_fields_are_remapped(tmp_path):
    _record(tmp_path / "r1.mcap")
    stats = ReplayStats()
    with open(tmp_path / "r1.mcap", "rb") as f:
        items = list(iter_replay(f, Transcoder("r9"), stats))
    assert {keys.parse_key(i.key).run for i in items} == {"r9"}
    world = [i for i in items if i.key == keys.run_key("r9", "world_state")]
    assert len(world) == 10 and codec.decode(WorldState, world[0].payload).run_id == "r9"
    assert keys.policy_key("r9", "ppo", "action") in {i.key for i in items}


def test_remap_key_uses_the_keyspace():
    assert remap_key(keys.uav_key("a", 3, "mavlink_in"), "b") == keys.uav_key("b", 3, "mavlink_in")
    assert remap_key(keys.run_key("a", "clock"), "b") == keys.run_key("b", "clock")
    with pytest.raises(keys.KeyError_):
        remap_key(keys.ctl_key("physics", "start"), "b")
    with pytest.raises(keys.KeyError_):
        Transcoder("bad/run")


def test_speed_parsing_and_pacing():
    assert parse_speed("max") == SPEED_MAX and parse_speed("2") == 2.0
    for bad in ("0", "-1", "fast", "inf"):
        with pytest.raises(ValueError, match="speed"):
            parse_speed(bad)
    assert due_offset_s(T0 + 2_000_000_000, T0, 1.0) == pytest.approx(2.0)
    assert due_offset_s(T0 + 2_000_000_000, T0, 10.0) == pytest.approx(0.2)
    assert due_offset_s(T0 + 2_000_000_000, T0, SPEED_MAX) == 0.0


def test_json_channel_that_does_not_validate_is_skipped_not_crashing():
    t = Transcoder()
    with pytest.raises(ValueError):
        t.payload_for("json", "Clock", b'{"run_id": 1}')
    with pytest.raises(ValueError):
        t.payload_for("json", "NoSuchMessage", b"{}")
    ok = t.payload_for("json", "Clock", b'{"run_id":"r","t_sim_s":1.0,"step":1,"t_wall_s":2.0,"rtf":1.0,'
                                        b'"mode":"lockstep","paused":false}')
    assert codec.decode(Clock, ok).step == 1
    # an integer msgpack cannot hold, or nesting past the recursion limit: a ValueError (a skipped record), not
    # an OverflowError or RecursionError that ended the whole replay
    with pytest.raises(ValueError, match="OverflowError"):
        t.payload_for("json", "Clock", b'{"run_id":"r","t_sim_s":1.0,"step":' + str(10**31).encode() + b',"t_wall_s":2.0,'
                                       b'"rtf":1.0,"mode":"lockstep","paused":false}')
    with pytest.raises(ValueError, match="RecursionError"):
        t.payload_for("json", "Clock", b"[" * 100_000 + b"]" * 100_000)


def test_unfinished_file_replays_its_complete_chunks(tmp_path):
    from services.recorder.writer import WriterSettings
    rec = McapRecording(tmp_path / "full.mcap", "r1", T0, settings=WriterSettings("zstd", 4096))
    second = synthetic.nominal_second("r1")
    for i, (offset, key, payload) in enumerate(second):
        rec.write(key, payload, T0 + int(offset * 1e9) + i)
    rec.close()
    data = (tmp_path / "full.mcap").read_bytes()
    (tmp_path / "cut.mcap.part").write_bytes(data[: len(data) * 6 // 10])  # as a crash would leave it
    stats = ReplayStats()
    with open(tmp_path / "cut.mcap.part", "rb") as f:
        items = list(iter_replay(f, Transcoder(), stats))
    assert 0 < len(items) < len(second)
    assert stats.truncated and stats.notes
    want = {(key, T0 + int(offset * 1e9) + i): payload for i, (offset, key, payload) in enumerate(second)}
    assert all(want[(it.key, it.log_time_ns)] == it.payload for it in items if "mavlink" in it.key or "sim" in it.key)
