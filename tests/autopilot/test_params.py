"""The parameters file: what a restart keeps, and a clear error naming what is wrong."""

import json

import pytest

from services.autopilot.params import Params, load_file, save_file


def test_saved_changes_load_back_and_only_changes_are_kept(tmp_path):
    p = Params()
    assert p.changed() == {}
    p.set("MPC_XY_CRUISE", 6.5)
    path = tmp_path / "sub" / "ap.json"
    save_file(path, p.changed())
    assert json.loads(path.read_text()) == {"MPC_XY_CRUISE": 6.5}
    assert not path.with_name("ap.json.tmp").exists()
    assert load_file(path) == {"MPC_XY_CRUISE": 6.5}


@pytest.mark.parametrize("text, words", [
    ("{not json", "Expecting"),
    ("[1, 2]", "expected a JSON object"),
    ('{"MPC_XY_CRUISE": "fast"}', "MPC_XY_CRUISE: expected a number"),
    ('{"MPC_XY_CRUISE": true}', "MPC_XY_CRUISE: expected a number"),
    ('{"NO_SUCH": 1}', "unknown parameter 'NO_SUCH'"),
    ('{"MPC_XY_CRUISE": 1e9}', "MPC_XY_CRUISE=1000000000.0 outside"),
])
def test_a_bad_file_names_the_file_and_what_is_wrong(tmp_path, text, words):
    path = tmp_path / "ap.json"
    path.write_text(text)
    with pytest.raises(ValueError, match="parameters file") as exc:
        load_file(path)
    assert words in str(exc.value) and str(path) in str(exc.value)
