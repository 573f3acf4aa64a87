"""Pipeline edge cases: a file that cannot be opened, a burst of large payloads on a slow disk, corrupted
MAVLink frames in the sequence-gap count."""

from __future__ import annotations

import threading
import time

from mcap.reader import make_reader

from services.common import keys
from services.recorder import channels
from services.recorder import pipeline as pipeline_mod
from services.recorder import writer as writer_mod
from services.recorder.pipeline import Pipeline, open_in_dir

KEY = "skylane/run/r1/policy/ppo/action"  # a raw channel: any payload is written as is


def test_a_run_whose_file_cannot_be_opened_is_failed_and_its_messages_counted_lost(tmp_path):
    out = tmp_path / "out"
    out.write_text("a file where the directory should be")  # the directory is gone
    p = Pipeline(open_in_dir(out, time.time_ns))
    try:
        sink = p.bind("r1")
        for i in range(10):
            assert sink.offer(KEY, b"x", i)
        assert p.wait_idle()
        s = p.status()
        assert s.state == "failed" and s.run_id == "r1"
        assert s.lost_total == 10 and s.late_total == 0
        assert s.totals["received"] == 10
        assert any("could not be opened" in e for e in s.errors)
        p.unbind()
        assert p.wait_idle() and p.status().state == "idle"
    finally:
        p.stop()


def test_the_queue_bounds_payload_bytes_and_counts_what_it_drops(tmp_path):
    release = threading.Event()
    real_open = open_in_dir(tmp_path, time.time_ns)

    def slow_open(run_id, scenario_json):  # a slow disk: the writer is stuck while a burst arrives
        release.wait(10)
        return real_open(run_id, scenario_json)

    p = Pipeline(slow_open, max_messages=1000, max_bytes=10_000)
    try:
        sink = p.bind("r1")
        time.sleep(0.2)  # the writer took the "open" and is blocked in it
        accepted = sum(sink.offer(KEY, bytes(1000), i) for i in range(100))
        assert accepted == 10 and sink.dropped[KEY] == 90 and p.dropped_total == 90
        release.set()
        assert p.wait_idle()
        assert sink.offer(KEY, bytes(1000), 100)  # drained: room again
    finally:
        release.set()
        p.stop()
    (closed,) = p.closed_files
    assert closed.counts[KEY] == {"received": 101, "written": 11, "rejected": 0, "dropped": 90}
    with open(closed.path, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == 11


def test_seq_gaps_count_only_the_mavlink_payloads_the_writer_accepts(tmp_path, monkeypatch):
    """A corrupted frame (bad CRC) is rejected by the writer: its header bytes (seq, sysid) must not count as
    lost frames either. Each payload's CRCs are checked once (the pipeline hands its verdict to the writer)."""
    from services.common.mavlink import MavEndpoint, mavlink

    calls = []

    def counting(payload, real=channels.mavlink2_problem):
        calls.append(len(payload))
        return real(payload)

    monkeypatch.setattr(pipeline_mod, "mavlink2_problem", counting, raising=False)
    monkeypatch.setattr(writer_mod, "mavlink2_problem", counting)
    ep = MavEndpoint(system_id=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3)
    frames = [ep.pack(hb) for _ in range(20)]  # seq 0..19
    bad_seq = bytearray(frames[5])
    bad_seq[4] = 60  # garbage seq byte, CRC now wrong: would count 54 lost, then 6.. as reordered
    bad_sysid = bytearray(frames[7])
    bad_sysid[5], bad_sysid[4] = 9, 200  # another "sender" whose next frame would be 201
    bad_sysid2 = bytearray(frames[8])
    bad_sysid2[5], bad_sysid2[4] = 9, 250  # ... and a 48-frame gap of that sender
    bad_crc = bytearray(frames[12])
    bad_crc[-1] ^= 0xFF  # a bad CRC, header intact: seq 12 would not be counted lost
    stream = [*frames[:6], bytes(bad_seq), *frames[6:8], bytes(bad_sysid), frames[8], bytes(bad_sysid2),
              *frames[9:10], *frames[12:13], bytes(bad_crc), *frames[13:]]  # 10, 11 never arrive: 2 lost
    key = keys.uav_key("r1", 1, "mavlink_in")
    p = Pipeline(open_in_dir(tmp_path, time.time_ns))
    try:
        sink = p.bind("r1")
        for i, payload in enumerate(stream):
            assert sink.offer(key, payload, i)
        assert p.wait_idle()
        row = p.status().channels[key]
        assert row == {"received": 22, "written": 18, "rejected": 4, "dropped": 0, "seq_gaps": 2}, row
        assert sink._seq[key].reordered == 0
    finally:
        p.stop()
    assert len(calls) == len(stream)  # one verdict per payload, not one in offer and another in the writer
    (closed,) = p.closed_files
    assert closed.counts[key]["seq_gaps"] == 2 and closed.counts[key]["rejected"] == 4


def test_mavlink_frames_the_full_queue_drops_are_not_seq_gaps(tmp_path):
    """Frames dropped by the recorder's own queue are counted ``dropped``, not lost before the recorder."""
    from services.common.mavlink import MavEndpoint, mavlink

    release = threading.Event()
    real_open = open_in_dir(tmp_path, time.time_ns)

    def slow_open(run_id, scenario_json):
        release.wait(10)
        return real_open(run_id, scenario_json)

    ep = MavEndpoint(system_id=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3)
    key = keys.uav_key("r1", 1, "mavlink_out")
    p = Pipeline(slow_open, max_messages=4)
    try:
        sink = p.bind("r1")
        time.sleep(0.2)  # the writer is blocked in the open
        assert sum(sink.offer(key, ep.pack(hb), i) for i in range(10)) == 4
        release.set()
        assert p.wait_idle()
        assert sink.offer(key, ep.pack(hb), 10)
        assert p.wait_idle()
        row = p.status().channels[key]
        assert row == {"received": 11, "written": 5, "rejected": 0, "dropped": 6, "seq_gaps": 0}, row
    finally:
        release.set()
        p.stop()
