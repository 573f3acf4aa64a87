"""Pipeline edge cases: a file that cannot be opened, a burst of large payloads on a slow disk."""

from __future__ import annotations

import threading
import time

from mcap.reader import make_reader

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
