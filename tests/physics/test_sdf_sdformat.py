""""Gazebo would accept it", checked by libsdformat12 (the SDFormat parser of Gazebo Fortress).

tools/sdfcheck/sdfcheck.cc is built from this module's fixture (tools/sdfcheck/build.sh, into the
git-ignored build/sdfcheck/) when libsdformat-dev is installed; otherwise these tests skip and
say so (`make sdfcheck` installs it as root). SDFCHECK=/path/to/sdfcheck uses a prebuilt binary.
The checker is the parser and `ign sdf -k`'s checks, not a Gazebo run: see services/physics/README.md.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from services.physics import world as w
from services.physics import world_cli

ROOT = Path(__file__).resolve().parents[2]
BUILD = ROOT / "tools" / "sdfcheck" / "build.sh"


def _missing() -> str | None:
    for tool in ("g++", "pkg-config"):
        if shutil.which(tool) is None:
            return f"{tool} not installed"
    if subprocess.run(["pkg-config", "--exists", "sdformat12"]).returncode != 0:
        return "pkg-config finds no sdformat12"
    return None


@pytest.fixture(scope="module")
def sdfcheck() -> str:
    env = os.environ.get("SDFCHECK")
    if env:
        assert os.access(env, os.X_OK), f"SDFCHECK={env} is not an executable"
        return env
    why = _missing()
    if why:
        pytest.skip(f"libsdformat12 checker unavailable ({why}): "
                    "apt-get install -y libsdformat-dev g++ pkg-config, or `make sdfcheck` as root")
    # the library is there: a build failure is a real failure, not a skip
    res = subprocess.run(["bash", str(BUILD)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"tools/sdfcheck/build.sh failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout.strip().splitlines()[-1]


def _check(sdfcheck: str, paths, tmp_path: Path, *extra: str):
    out = tmp_path / "sdfcheck.json"
    res = subprocess.run([sdfcheck, "--expect-static", "--json", str(out), *extra, *map(str, paths)],
                         capture_output=True, text=True, timeout=300)
    parsed = json.loads(out.read_text()) if out.exists() else None
    return res, parsed


def _worlds(tmp_path: Path) -> dict[str, Path]:
    """The default world and three randomized ones (the last with wider ranges, through the CLI)."""
    paths = {"default": w.write(w.generate(), tmp_path / "default.sdf")}
    for seed in (1, 2):
        paths[f"rand_{seed}"] = w.write(w.generate(w.WorldParams(seed=seed, randomize=True)),
                                        tmp_path / f"rand_{seed}.sdf")
    wide = tmp_path / "rand_3_wide.sdf"
    assert world_cli.main(["generate", "--out", str(wide), "--seed", "3", "--randomize", "--height-range", "20",
                           "--tree-jitter", "8", "--tree-count-range", "0", "40", "--wind-range", "0", "9",
                           "--log-level", "WARNING"]) == 0
    paths["rand_3_wide"] = wide
    return paths


def _expected_models(d: w.WorldDescription) -> dict[str, tuple]:
    """name -> (pose xyz, yaw, collision geometry or None, visual geometry), as to_sdf means them."""
    g = 2 * w.GROUND_HALF_M
    out = {"ground": ((0, 0, -0.5), 0.0, ("box", (g, g, 1.0)), ("box", (g, g, 1.0)))}
    for b in (*d.buildings, *d.pedestrians):
        geo = ("box", tuple(b.size_m))
        out[b.name] = (tuple(b.center_enu_m), 0.0, geo, geo)
    for t in d.trees:
        geo = ("cylinder", (t.radius_m, t.height_m))
        out[t.name] = (tuple(t.center_enu_m), 0.0, geo, geo)
    for r in d.roads:
        out[r.name] = ((r.center_enu_m[0], r.center_enu_m[1], 0.005), r.yaw_rad, None,
                       ("box", (r.length_m, r.width_m, 0.01)))
    return out


def _geo(j: dict) -> tuple:
    if j["type"] == "box":
        return "box", tuple(j["size"])
    if j["type"] == "cylinder":
        return "cylinder", (j["radius"], j["length"])
    return j["type"], ()


def test_generated_worlds_pass_libsdformat(sdfcheck, tmp_path):
    paths = _worlds(tmp_path)
    res, parsed = _check(sdfcheck, paths.values(), tmp_path)
    assert res.returncode == 0, f"sdfcheck rejected a generated world:\n{res.stdout}\n{res.stderr}"
    for p in paths.values():
        assert f"{p}: OK" in res.stdout
        assert f"{p}: ign sdf -k: Valid." in res.stdout  # libsdformat's own cmdCheck agrees
    assert " error(s)" in res.stdout and "warning:" not in res.stdout and ": error:" not in res.stdout

    # ... and the parser reads what the generator meant: names, <static>1</static>, poses, sizes, wind
    for entry, (name, path) in zip(parsed, paths.items()):
        assert entry["ok"] and entry["errors"] == 0 and entry["warnings"] == 0, name
        assert entry["sdf"]["version"] == "1.6"
        (world,) = entry["sdf"]["worlds"]
        d = w.load(path)
        assert world["name"] == d.name
        assert world["wind"] == pytest.approx(list(d.wind_enu_mps))
        assert world["gravity"] == pytest.approx([0, 0, -9.80665])
        expected = _expected_models(d)
        models = {m["name"]: m for m in world["models"]}
        assert len(models) == len(world["models"]) == len(expected) and set(models) == set(expected), name
        for mname, (xyz, yaw, coll, vis) in expected.items():
            m = models[mname]
            assert m["static"] is True, mname
            assert m["pose"][:3] == pytest.approx(list(xyz), abs=1e-9), mname
            assert m["pose"][3:5] == pytest.approx([0, 0], abs=1e-9)
            assert math.remainder(m["pose"][5] - yaw, 2 * math.pi) == pytest.approx(0, abs=1e-6), mname
            (link,) = m["links"]
            assert [_geo(v["geometry"]) for v in link["visuals"]] == [(vis[0], pytest.approx(vis[1]))]
            want = [] if coll is None else [(coll[0], pytest.approx(coll[1]))]
            assert [_geo(c["geometry"]) for c in link["collisions"]] == want, mname


MODEL = ('<model name="{name}"><static>1</static><pose>0 0 1 0 0 0</pose><link name="link">{inertial}'
         '<collision name="collision"><geometry><box><size>1 1 1</size></box></geometry></collision>'
         '<visual name="visual"><geometry><box><size>1 1 1</size></box></geometry></visual></link></model>')


def _sdf(*models: str) -> str:
    return f'<?xml version="1.0" ?>\n<sdf version="1.6"><world name="w">{"".join(models)}</world></sdf>\n'


BROKEN = {
    # SDFormat errors (Gazebo would refuse these)
    "duplicate_model_names": (_sdf(MODEL.format(name="a", inertial=""), MODEL.format(name="a", inertial="")),
                              "DUPLICATE_NAME"),
    "inertia_breaks_triangle_inequality": (
        _sdf(MODEL.format(name="a", inertial="<inertial><mass>1</mass><inertia><ixx>1</ixx><ixy>0</ixy><ixz>0</ixz>"
                                             "<iyy>1</iyy><iyz>0</iyz><izz>5</izz></inertia></inertial>")),
        "LINK_INERTIA_INVALID"),
    "negative_mass": (_sdf(MODEL.format(name="a", inertial="<inertial><mass>-2</mass><inertia><ixx>1</ixx><ixy>0</ixy>"
                                                     "<ixz>0</ixz><iyy>1</iyy><iyz>0</iyz><izz>1</izz></inertia>"
                                                     "</inertial>")), "invalid inertia (mass -2"),
    "not_xml": ('<sdf version="1.6"><world name="w">', "Error parsing XML"),
    "bad_boolean": (_sdf(MODEL.format(name="a", inertial="").replace("<static>1", "<static>yes")), "<static>"),
    "misspelt_element": (_sdf(MODEL.format(name="a", inertial="").replace("<pose>", "<pos>").replace("</pose>", "</pos>")),
                         "not defined in SDF"),
    "zero_box": (_sdf(MODEL.format(name="a", inertial="").replace("<size>1 1 1</size></box></geometry></visual>",
                                                                  "<size>0 1 1</size></box></geometry></visual>")),
                 "box size must be positive"),
    # valid SDFormat that pybullet.loadSDF refuses (the file) or gets wrong (a falling body)
    "inertial_without_inertia": (_sdf(MODEL.format(name="a", inertial="<inertial><mass>1</mass></inertial>")),
                                 "<inertial> without <inertia>"),
    "not_static": (_sdf(MODEL.format(name="a", inertial="").replace("<static>1</static>", "")),
                   "not static (--expect-static)"),
}


@pytest.fixture(scope="module")
def broken_results(sdfcheck, tmp_path_factory):
    """All broken files in one sdfcheck run (one process: libsdformat's start-up is the cost)."""
    d = tmp_path_factory.mktemp("broken")
    paths = {case: d / f"{case}.sdf" for case in BROKEN}
    for case, path in paths.items():
        path.write_text(BROKEN[case][0])
    res, parsed = _check(sdfcheck, paths.values(), d, "--quiet")
    assert res.returncode == 1, res.stdout
    assert [e["path"] for e in parsed] == [str(p) for p in paths.values()]
    return paths, res.stdout, {e["path"]: e for e in parsed}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_sdf_is_rejected(broken_results, case):
    paths, stdout, parsed = broken_results
    path = str(paths[case])
    mine = "\n".join(line for line in stdout.splitlines() if line.startswith(path + ":"))
    assert parsed[path]["ok"] is False, f"{case} was accepted:\n{mine}"
    assert f"{path}: OK" not in mine
    assert BROKEN[case][1] in mine, mine


def test_the_broken_cases_differ_from_a_good_file_only_by_the_defect(sdfcheck, tmp_path):
    """The same template, without its defect, passes: each negative case fails for its own reason."""
    path = tmp_path / "good.sdf"
    path.write_text(_sdf(MODEL.format(name="a", inertial=""), MODEL.format(name="b", inertial=(
        "<inertial><mass>2</mass><inertia><ixx>1</ixx><ixy>0</ixy><ixz>0</ixz><iyy>1</iyy><iyz>0</iyz><izz>1.5</izz>"
        "</inertia></inertial>"))))
    res, parsed = _check(sdfcheck, [path], tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    masses = {m["name"]: m["links"][0]["mass"] for m in parsed[0]["sdf"]["worlds"][0]["models"]}
    assert masses == {"a": 1, "b": 2}  # no <inertial>: SDFormat's default mass 1


def test_usage_errors(sdfcheck, tmp_path):
    assert subprocess.run([sdfcheck], capture_output=True).returncode == 2
    assert subprocess.run([sdfcheck, "--bogus", "x.sdf"], capture_output=True).returncode == 2
    res = subprocess.run([sdfcheck, str(tmp_path / "missing.sdf")], capture_output=True, text=True)
    assert res.returncode == 1 and "file not found" in res.stdout
