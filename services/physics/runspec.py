"""What a physics run simulates (pure): built from the command line or from a control-plane "start".

``spec_from_start(payload, defaults)`` accepts the control plane's scenario (see
``services.common.scenario``) or the minimal form ``{"world": {...generator params... | "file": PATH},
"drones": [{"start_enu_m": [x, y, z]}, ...], "clock": "lockstep"|"realtime", "wind_mps": float,
"seed": int}`` and raises ``SpecError`` naming the field at fault. ``wind_mps`` overrides the
world's wind unless the world is randomized (then the randomized wind is used). Given starts must
be on the ground, inside the geofence, clear of every building, tree and pedestrian footprint, and
``vehicle.MIN_START_SEPARATION_M`` apart (the scenario's rules, plus the obstacles only physics knows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.common import keys, vehicle

from . import sensors, world as world_mod

CLOCKS = ("lockstep", "realtime")


class SpecError(ValueError):
    """A bad start request; the message names the field."""


@dataclass
class RunSpec:
    run_id: str
    world: world_mod.WorldDescription
    starts: list[tuple[float, float, float]]
    clock: str
    seed: int
    wind_enu_mps: tuple[float, float, float]
    gusts: bool = False
    gps_noise: sensors.NoiseParams | None = None  # the scenario's GPS bias on the default noise; None: the process's


def default_spec(run_id: str, world: world_mod.WorldDescription, drones: int, clock: str, seed: int,
                 gusts: bool = False) -> RunSpec:
    return RunSpec(run_id, world, world_mod.start_positions(world, drones), clock, seed, world.wind_enu_mps, gusts)


_WORLD_KEYS = {"rows": "rows", "cols": "cols", "spacing_m": "spacing_m", "seed": "seed", "randomize": "randomize"}
_RAND_KEYS = {"building_height_m": "rand_building_height_m", "tree_position_m": "rand_tree_position_m",
              "tree_count": "rand_tree_count", "wind_mps": "rand_wind_mps"}


# a generator parameter that the scenario names elsewhere than ``world.<name>``
_SCENARIO_FIELD = {**{v: f"randomization.{k}" for k, v in _RAND_KEYS.items()},
                   "geofence_xy_m": "geofence_xy_m", "ceiling_m": "ceiling_m", "wind_mps": "wind_mps"}


def _num(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SpecError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _seed(v, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise SpecError(f"{where}: expected an integer, got {v!r}")
    if not 0 <= v <= keys.MAX_SEED:  # as the scenario's own rule (before, -5 gave seed 5's noise or world)
        raise SpecError(f"{where}: {v} is not in [0, {keys.MAX_SEED}]")
    return v


def _check_starts(world: world_mod.WorldDescription, starts: list[tuple[float, float, float]]) -> None:
    """A vehicle starts on the ground and apart from the others (``vehicle.start_problem``, the scenario's
    rule), inside the geofence, and with its collision sphere clear of every obstacle footprint."""
    if (bad := vehicle.start_problem(starts)) is not None:
        raise SpecError(f"scenario.drones.{bad[0]}.start_enu_m: {bad[1]}")
    r = vehicle.COLLISION_RADIUS_M
    for i, s in enumerate(starts):
        where = f"scenario.drones.{i}.start_enu_m"
        if abs(s[0]) > world.geofence_xy_m or abs(s[1]) > world.geofence_xy_m:
            raise SpecError(f"{where}: {list(s)} is outside the {world.geofence_xy_m:g} m geofence")
        name, dist = world.nearest_obstacle_xy(s[0], s[1])
        if dist <= r:
            raise SpecError(f"{where}: {list(s)} is inside or touching {name} (the vehicle, a {r:g} m sphere, "
                            f"needs {r:g} m of clearance; it has {max(dist, 0.0):.2f} m)")


def _world_error(exc: world_mod.WorldError) -> SpecError:
    """A generator error ("world.<param>: ...") as the scenario field at fault."""
    msg = str(exc)
    name = msg[len("world."):].split(":", 1)[0] if msg.startswith("world.") else ""
    if name in _SCENARIO_FIELD:
        msg = _SCENARIO_FIELD[name] + msg[len("world.") + len(name):]
    return SpecError(f"scenario.{msg}")


def spec_from_start(payload, default_drones: int = 3) -> RunSpec:
    if not isinstance(payload, dict):
        raise SpecError("start: payload must be a map {run_id, scenario}")
    run_id = payload.get("run_id")
    try:
        keys.check_chunk(run_id, "run_id")
    except keys.KeyError_ as exc:
        raise SpecError(str(exc)) from None
    sc = payload.get("scenario", {})
    if not isinstance(sc, dict):
        raise SpecError("scenario: must be a map")
    seed = _seed(sc.get("seed", 0), "scenario.seed")
    clock = sc.get("clock", "lockstep")
    if clock not in CLOCKS:
        raise SpecError(f"scenario.clock: {clock!r} is not one of {CLOCKS}")
    wspec = sc.get("world") or {}
    if not isinstance(wspec, dict):
        raise SpecError("scenario.world: must be a map")
    if "file" in wspec:
        if not isinstance(wspec["file"], str) or not wspec["file"]:
            raise SpecError(f"scenario.world.file: expected the path of a world file, got {wspec['file']!r}")
        try:
            world = world_mod.load(wspec["file"])
        except world_mod.WorldError as exc:
            raise SpecError(f"scenario.world.file: {exc}") from None
    else:
        params = {}
        for k, v in wspec.items():
            if k not in _WORLD_KEYS:
                raise SpecError(f"scenario.world.{k}: unknown world parameter (known: {sorted(_WORLD_KEYS)} or 'file')")
            if v is not None:
                params[_WORLD_KEYS[k]] = _seed(v, "scenario.world.seed") if k == "seed" else v
        params.setdefault("seed", seed)
        rand = sc.get("randomization") or {}
        if not isinstance(rand, dict):
            raise SpecError("scenario.randomization: must be a map")
        for k, v in rand.items():
            if k not in _RAND_KEYS:
                raise SpecError(f"scenario.randomization.{k}: unknown (known: {sorted(_RAND_KEYS)})")
            params[_RAND_KEYS[k]] = tuple(v) if isinstance(v, (list, tuple)) else v
        for k in ("geofence_xy_m", "ceiling_m"):
            if k in sc:
                params[k] = _num(sc[k], f"scenario.{k}")
        if not params.get("randomize") and "wind_mps" in sc:
            params["wind_mps"] = _num(sc["wind_mps"], "scenario.wind_mps")
        try:
            world = world_mod.generate(world_mod.WorldParams.from_dict(params))
        except world_mod.WorldError as exc:
            raise _world_error(exc) from None
        except TypeError as exc:
            raise SpecError(f"scenario.world: {exc}") from None
    wind = world.wind_enu_mps
    if "file" in wspec and "wind_mps" in sc:
        wind_mps = _num(sc["wind_mps"], "scenario.wind_mps")
        if not 0.0 <= wind_mps <= world_mod.MAX_WIND_MPS:
            raise SpecError(f"scenario.wind_mps: {wind_mps} is not in [0, {world_mod.MAX_WIND_MPS:g}] m/s")
        wind = (wind_mps, 0.0, 0.0)
    drones = sc.get("drones")
    if drones is None:
        try:
            starts = world_mod.start_positions(world, default_drones)
        except world_mod.WorldError as exc:
            raise SpecError(f"scenario.drones: {exc}") from None
    else:
        if not isinstance(drones, list) or not 1 <= len(drones) <= keys.MAX_DRONES:
            raise SpecError(f"scenario.drones: must be a list of 1..{keys.MAX_DRONES} drones")
        starts = []
        for i, d in enumerate(drones):
            s = d.get("start_enu_m") if isinstance(d, dict) else None
            if not isinstance(s, (list, tuple)) or len(s) != 3:
                raise SpecError(f"scenario.drones.{i}.start_enu_m: expected [x, y, z]")
            starts.append(tuple(_num(c, f"scenario.drones.{i}.start_enu_m") for c in s))
        _check_starts(world, starts)
    gusts = sc.get("gusts", False)
    if not isinstance(gusts, bool):
        raise SpecError(f"scenario.gusts: expected a boolean, got {gusts!r}")
    return RunSpec(run_id, world, starts, clock, seed, wind, gusts, _gps_noise(sc.get("gps")))


GPS_KEYS = ("bias_xy_m", "bias_z_m", "bias_tau_s")  # scenario.gps (services.common.scenario.GpsSpec): NoiseParams' gps_*


def _gps_noise(g) -> sensors.NoiseParams | None:
    """``scenario.gps`` as the run's sensor noise (NoiseParams checks the values), or None when there is none."""
    if g is None:
        return None
    if not isinstance(g, dict):
        raise SpecError("scenario.gps: must be a map")
    for k in g:
        if k not in GPS_KEYS:
            raise SpecError(f"scenario.gps.{k}: unknown (known: {list(GPS_KEYS)})")
    try:
        return sensors.NoiseParams(**{f"gps_{k}": _num(v, f"scenario.gps.{k}") for k, v in g.items()})
    except ValueError as exc:  # "gps_bias_xy_m: ..." names NoiseParams' field: name the scenario's
        if isinstance(exc, SpecError):
            raise
        raise SpecError(f"scenario.gps.{str(exc).removeprefix('gps_')}") from None
