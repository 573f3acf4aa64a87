"""`skylane up` and `skylane mission` on bad input: a clear message and exit 2, no traceback, nothing started."""

import pytest

from services.deploy import mission_cli, up


def _no_zenoh(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("a session was opened on bad input")
    monkeypatch.setattr("services.common.runtime.session_scope", refuse)


def test_skylane_up_with_a_work_dir_it_cannot_create_exits_2(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setattr(up.runtime, "shutdown_event", lambda: pytest.fail("got as far as starting"))
    for only in ("physics", "control", "recorder"):
        assert up.main(["--work-dir", str(blocker / "w"), "--only", only]) == 2
        assert "skylane up: cannot write the work directory" in capsys.readouterr().err


@pytest.mark.parametrize("content", [b"\xff\xfe\x00", b"[" * 100000 + b"]" * 100000])
def test_skylane_up_with_a_config_file_that_is_not_json_text_exits_2(tmp_path, capsys, content):
    path = tmp_path / "c.json"
    path.write_bytes(content)
    assert up.main(["--config", str(path)]) == 2
    assert str(path) in capsys.readouterr().err


@pytest.mark.parametrize("argv, words", [
    (["upload", "{binary}", "--uav", "0"], "not a text file"),
    (["upload", "{big}", "--uav", "0"], "command 70000"),
    (["download", "--uav", "0", "--out", "{missing}/x.wpl"], "--out"),
    (["start", "--uav", "0", "--wait-s", "nan"], "--wait-s"),
    (["start", "--uav", "0", "--zenoh-config", "{missing}/z.json"], "zenoh config"),
])
def test_skylane_mission_bad_input_exits_2_before_opening_a_session(tmp_path, capsys, monkeypatch, argv, words):
    _no_zenoh(monkeypatch)
    (tmp_path / "b.plan").write_bytes(b"\xff\xfe\x00")
    (tmp_path / "big.wpl").write_text("QGC WPL 110\n0\t0\t3\t70000\t0\t0\t0\t0\t47.1\t8.5\t10\t1\n")
    subst = {"binary": tmp_path / "b.plan", "big": tmp_path / "big.wpl", "missing": tmp_path / "nope"}
    argv = [a.format(**subst) for a in argv]
    try:
        code = mission_cli.main(argv)
    except SystemExit as exc:  # parser.error
        code = exc.code
    assert code == 2
    assert words in capsys.readouterr().err
