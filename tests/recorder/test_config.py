"""Bad configuration fails at start, naming the field (entry points called in-process)."""

from __future__ import annotations

import logging

import pytest

from services.recorder import main as recorder_main
from services.recorder import replay


@pytest.mark.parametrize("argv,field", [
    (["--run", "bad/run"], "run"),
    (["--compression", "lz4", "--chunk-bytes", "12"], "chunk_bytes"),
    (["--queue-messages", "0"], "queue_messages"),
    (["--scenario", "no_such_scenario"], "scenario"),
    (["--connect", "nonsense"], "zenoh.connect"),
])
def test_recorder_bad_config_exits_2_naming_the_field(tmp_path, caplog, argv, field):
    with caplog.at_level(logging.ERROR):
        assert recorder_main.main(["--out-dir", str(tmp_path), *argv]) == 2
    assert field in caplog.text


def test_recorder_out_dir_that_is_a_file(tmp_path, caplog):
    f = tmp_path / "file"
    f.write_text("x")
    with caplog.at_level(logging.ERROR):
        assert recorder_main.main(["--out-dir", str(f)]) == 2
    assert "out_dir" in caplog.text


@pytest.mark.parametrize("argv,field", [
    (["--speed", "0"], "speed"),
    (["--run", "a/b"], "run"),
])
def test_replay_bad_config(tmp_path, caplog, argv, field):
    f = tmp_path / "x.mcap"
    f.write_bytes(b"")
    with caplog.at_level(logging.ERROR):
        assert replay.main([str(f), *argv]) == 2
    assert field in caplog.text


def test_replay_missing_file(tmp_path, caplog):
    with caplog.at_level(logging.ERROR):
        assert replay.main([str(tmp_path / "none.mcap")]) == 2
    assert "file" in caplog.text
