"""Scenario files (YAML or JSON): what a run simulates and how it is flown.

Validated with pydantic; an invalid scenario raises ``ScenarioError`` whose message names the
field at fault (``drones.1.waypoints_enu_m.0``). Positions are world ENU metres.
A drone flies at most ``MAX_WAYPOINTS`` waypoints (1000); seeds are integers in [0, 2**64 - 1]
(what msgpack carries to physics). Drones start on the ground (z = 0), inside the geofence, at
least ``vehicle.MIN_START_SEPARATION_M`` apart; only the 'scripted' controller exists for now.
``parse_scenario`` (and so ``load_scenario``) also checks that the building grid fits inside the
geofence (physics' rule, services.physics.world): ``world_error``.
Built-in scenarios live in ``services/deploy/scenarios/<name>.yaml``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from services.common import vehicle
from services.physics import world as world_mod  # pure (no pybullet): the generator's own footprint rule
from services.physics.sensors import MAX_GPS_BIAS_M, MAX_GPS_TAU_S, NoiseParams  # the sensor model's own limits
from services.common.keys import MAX_DRONES, MAX_SEED

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"

Vec3 = tuple[float, float, float]

MAX_WAYPOINTS = 1000  # per drone; the whole scenario must also fit in one RunAnnounce (codec.MAX_PAYLOAD_BYTES)
# The controllers the policy service can build (services.policy.fleet.build_controller).
AVAILABLE_CONTROLLERS = ("scripted",)


class ScenarioError(ValueError):
    """An invalid scenario; ``errors`` lists (field path, message)."""

    def __init__(self, errors: list[tuple[str, str]]):
        self.errors = errors
        super().__init__("; ".join(f"{loc}: {msg}" for loc, msg in errors))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(v: Vec3) -> Vec3:
    if not all(math.isfinite(c) for c in v):
        raise ValueError("coordinates must be finite numbers")
    return v


class WorldSpec(_Strict):
    """Generator parameters of the urban world (see services.physics.world)."""

    rows: int = Field(4, ge=1, le=20, description="building rows along Y")
    cols: int = Field(5, ge=1, le=20, description="building columns along X")
    spacing_m: float = Field(35.0, ge=35.0, le=200.0,
                             description="centre-to-centre building spacing (>= 15 m buildings + 20 m streets)")
    seed: int | None = Field(None, ge=0, le=MAX_SEED, description="world seed (default: the scenario seed)")
    randomize: bool = Field(False, description="apply domain randomization (heights, trees, wind)")


class RandomizationSpec(_Strict):
    """Domain-randomization ranges (paper §3.2.4); every number finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    building_height_m: float = Field(10.0, ge=0, le=30, description="+- around the 40 m height")
    tree_position_m: float = Field(5.0, ge=0, le=20, description="+- jitter of tree positions")
    tree_count: tuple[int, int] = Field((5, 15), description="inclusive range of tree count (at most 200)")
    wind_mps: tuple[float, float] = Field((1.0, 4.0), description="range of the steady wind speed (at most 20 m/s)")

    @field_validator("tree_count", "wind_mps")
    @classmethod
    def _ordered(cls, v, info):
        high = 200 if info.field_name == "tree_count" else 20.0
        if not 0 <= v[0] <= v[1] <= high:
            raise ValueError(f"must be [low, high] with 0 <= low <= high <= {high:g}")
        return v


class GpsSpec(_Strict):
    """The GPS error that wanders (physics ``sensors.NoiseParams``: a first-order Gauss-Markov bias per
    axis, zero at the start, on top of the white noise). Off (0) by default; about 1 m and 2 m in PX4 SITL."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    bias_xy_m: float = Field(0.0, ge=0, le=MAX_GPS_BIAS_M, description="stationary spread of the horizontal bias")
    bias_z_m: float = Field(0.0, ge=0, le=MAX_GPS_BIAS_M, description="stationary spread of the vertical bias")
    bias_tau_s: float = Field(NoiseParams.gps_bias_tau_s, gt=0, le=MAX_GPS_TAU_S, description="correlation time of the bias")


class DroneSpec(_Strict):
    start_enu_m: Vec3 = Field(description="start position on the ground, world ENU")
    waypoints_enu_m: list[Vec3] = Field(min_length=1, max_length=MAX_WAYPOINTS,
                                        description=f"waypoint sequence, world ENU (at most {MAX_WAYPOINTS})")
    speed_mps: float = Field(5.0, gt=0, le=15.0, description="cruise ground speed")
    acceptance_radius_m: float = Field(2.0, gt=0, le=20.0)

    _chk_start = field_validator("start_enu_m")(lambda cls, v: _finite(v))

    @field_validator("waypoints_enu_m")
    @classmethod
    def _wps(cls, v):
        for w in v:
            _finite(w)
            if w[2] <= 0:
                raise ValueError("waypoint altitude (z) must be above ground")
        return v


class SafetySpec(_Strict):
    separation_m: float = Field(5.0, gt=0, le=100)
    lookahead_s: float = Field(10.0, ge=0, le=120, description="conflict-detection look-ahead")
    stale_timeout_s: float = Field(2.0, gt=0, le=60)
    on_conflict: Literal["none", "hold", "land", "estop"] = "none"
    on_loss_of_separation: Literal["none", "hold", "land", "estop"] = "none"
    on_geofence: Literal["none", "hold", "land", "estop"] = "hold"
    on_collision: Literal["none", "hold", "land", "estop"] = "estop"
    estop_behaviour: Literal["hover", "land"] = "hover"


class Scenario(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    description: str = ""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    world: WorldSpec = WorldSpec()
    wind_mps: float = Field(2.5, ge=0, le=20, description="steady wind along +X (east)")
    gusts: bool = False
    gps: GpsSpec | None = None  # None: physics' own setting (its --gps-bias-* flags; off by default)
    clock: Literal["realtime", "lockstep"] = "realtime"
    duration_s: float = Field(120.0, gt=0, le=3600, description="sim-time limit of the run")
    controller: Literal["scripted", "policy"] = "scripted"
    policy_checkpoint: str | None = None
    randomization: RandomizationSpec | None = None
    safety: SafetySpec = SafetySpec()
    geofence_xy_m: float = Field(100.0, gt=0, le=10_000)
    ceiling_m: float = Field(120.0, gt=0, le=10_000)
    drones: list[DroneSpec] = Field(min_length=1, max_length=MAX_DRONES)

    @model_validator(mode="after")
    def _inside_geofence(self):
        for i, d in enumerate(self.drones):
            for j, w in enumerate([d.start_enu_m, *d.waypoints_enu_m]):
                if abs(w[0]) > self.geofence_xy_m or abs(w[1]) > self.geofence_xy_m or w[2] > self.ceiling_m:
                    where = "start_enu_m" if j == 0 else f"waypoints_enu_m.{j - 1}"
                    raise ValueError(f"drones.{i}.{where}: {list(w)} is outside the geofence")
        if (bad := vehicle.start_problem([d.start_enu_m for d in self.drones])) is not None:
            raise ValueError(f"drones.{bad[0]}.start_enu_m: {bad[1]}")
        if self.controller == "policy" and not self.policy_checkpoint:
            raise ValueError("policy_checkpoint: required when controller is 'policy'")
        if self.controller not in AVAILABLE_CONTROLLERS:
            raise ValueError(f"controller: {self.controller!r} is not available yet (the policy service builds only "
                             f"{', '.join(map(repr, AVAILABLE_CONTROLLERS))}); use controller: scripted")
        return self

    def to_json(self) -> str:
        return self.model_dump_json()


def world_error(sc: Scenario) -> str | None:
    """Why physics would refuse to generate the scenario's world, or None. Physics' rule
    (services.physics.world.WorldParams.validate), randomized world or not (the randomization
    changes heights, trees and wind, never the footprints): every building inside the geofence."""
    w = sc.world
    half = world_mod.WorldParams(rows=w.rows, cols=w.cols, spacing_m=w.spacing_m).half_extent_m()
    if half > sc.geofence_xy_m:
        return (f"{w.cols} x {w.rows} buildings {w.spacing_m:g} m apart reach {half:g} m from the centre, outside "
                f"the {sc.geofence_xy_m:g} m geofence_xy_m (fewer rows or cols, a smaller spacing_m, "
                f"or a larger geofence_xy_m)")
    return None


def _loc(err: dict) -> str:
    return ".".join(str(p) for p in err.get("loc", ())) or "scenario"


_MODEL_ERROR = re.compile(r"^Value error, ([A-Za-z0-9_.]+): (.*)$", re.S)


def _located(err: dict) -> tuple[str, str]:
    """(field path, message); a whole-scenario check names its field in the message: move it to the path."""
    loc, msg = _loc(err), err["msg"]
    m = _MODEL_ERROR.match(msg) if loc == "scenario" else None
    return (m.group(1), m.group(2)) if m else (loc, msg)


def scenario_from_json(text: str) -> Scenario:
    """A scenario from its JSON text (``Scenario.to_json``, e.g. RunAnnounce.scenario_json); ScenarioError for
    text that is not JSON, or nested too deep to parse, as for a bad field."""
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise ScenarioError([("scenario", f"not JSON: {type(exc).__name__}: {exc}")]) from None
    # an announced scenario: the control plane checked its world when it was given (and physics,
    # which generates it, is the judge); a service following the run does not refuse it for that
    return parse_scenario(data, check_world=False)


def parse_scenario(data: dict, *, check_world: bool = True) -> Scenario:
    """Validate a scenario given as a dict; raises ScenarioError naming the fields at fault. With
    ``check_world``, also that physics can generate its world (``world_error``)."""
    if not isinstance(data, dict):
        raise ScenarioError([("scenario", "must be a mapping")])
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError([_located(e) for e in exc.errors()]) from None
    why = world_error(sc) if check_world else None
    if why is not None:
        raise ScenarioError([("world", why)])
    return sc


def builtin_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name, or a YAML/JSON file by path."""
    path = Path(name_or_path)
    if not path.exists():
        path = SCENARIO_DIR / f"{name_or_path}.yaml"
        if not path.exists():
            raise ScenarioError([("scenario", f"no file {name_or_path!r} and no built-in of that name "
                                               f"(built-ins: {builtin_names()})")])
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ScenarioError([("scenario", f"{path}: cannot parse: {exc}")]) from None
    return parse_scenario(data)
