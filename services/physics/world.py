"""The urban world (paper §3.2.1): a pure generator, its description, and its SDF.

``generate(WorldParams(...))`` returns a ``WorldDescription`` (plain dataclasses: buildings,
trees, roads, pedestrians, wind, geofence, ceiling); ``to_sdf`` writes it as an SDF 1.6 world
that Gazebo accepts and that ``pybullet.loadSDF`` loads with every model fixed
(``<static>1</static>``; ``true`` is ignored by pybullet; the Gazebo side is checked with
libsdformat12 by ``make sdfcheck`` and tests/physics/test_sdf_sdformat.py). The SDF carries the description as
JSON in a leading ``<!-- skylane-world: ... -->`` comment, so ``load(path)`` needs only the
SDF file (a ``.json`` file written by ``write_json`` loads too).

Frame: world ENU (x east, y north, z up), metres, origin on the ground at the map centre.
Buildings stand on a ``cols`` x ``rows`` grid (columns along X, rows along Y) centred on the
origin; the streets between them are at least ``min_clearance_m`` wide and are where the
roads, trees (park columns), pedestrians and drone start positions go.
Everything is deterministic for a given seed.
"""

from __future__ import annotations

import json
import math
import random
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from services.common import mavlink as mav

FORMAT_VERSION = 1
_META_RE = re.compile(r"<!-- skylane-world: (.*?) -->", re.S)


MAX_LENGTH_M = 10_000.0  # any length or distance of the generator
MAX_WIND_MPS = 50.0  # the steady wind, randomized or not


class WorldError(ValueError):
    """Bad generator parameters or an unreadable world file; the message names the field."""


@dataclass(frozen=True)
class WorldParams:
    """Generator parameters (defaults: the paper's world). Lengths in metres."""

    rows: int = 4  # building rows along Y
    cols: int = 5  # building columns along X
    spacing_m: float = 35.0  # centre-to-centre building spacing (15 m + 20 m street)
    seed: int = 0
    randomize: bool = False  # domain randomization (paper §3.2.4) with the ranges below
    building_size_m: float = 15.0  # footprint side
    building_height_m: float = 40.0
    min_clearance_m: float = 20.0  # street width between buildings, at least
    tree_count: int = 10
    tree_radius_m: float = 1.0
    tree_height_m: float = 8.0
    road_length_m: float = 100.0
    road_width_m: float = 3.0
    pedestrian_count: int = 3
    wind_mps: float = 2.5  # steady, along +X
    geofence_xy_m: float = 100.0  # |x|, |y| limit
    ceiling_m: float = 120.0
    # domain-randomization ranges
    rand_building_height_m: float = 10.0  # +- around building_height_m
    rand_tree_position_m: float = 5.0 # +- jitter of each tree in x and y
    rand_tree_count: tuple[int, int] = (5, 15)
    rand_wind_mps: tuple[float, float] = (1.0, 4.0)

    def validate(self) -> None:
        def bad(name, why):
            raise WorldError(f"world.{name}: {why} (got {getattr(self, name)!r})")

        def integer(name, lo=None, hi=None):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and not lo <= v <= hi):
                bad(name, "must be an integer" + (f" in [{lo}, {hi}]" if lo is not None else ""))

        def number(name, lo, hi, above=False):  # finite: NaN and inf fail every comparison with the bounds
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo < v if above else lo <= v) or v > hi:
                bad(name, f"must be a number in {'(' if above else '['}{lo:g}, {hi:g}]")

        def pair(name, kind, lo, hi):
            v = getattr(self, name)
            if (not isinstance(v, tuple) or len(v) != 2
                    or any(isinstance(x, bool) or not isinstance(x, kind) for x in v) or not lo <= v[0] <= v[1] <= hi):
                bad(name, f"must be [low, high] with {lo:g} <= low <= high <= {hi:g}")

        for name in ("rows", "cols"):
            integer(name, 1, 20)
        integer("seed")
        if not isinstance(self.randomize, bool):
            bad("randomize", "must be true or false")
        for name in ("spacing_m", "building_size_m", "building_height_m", "tree_radius_m", "tree_height_m",
                     "geofence_xy_m", "ceiling_m"):
            number(name, 0, MAX_LENGTH_M, above=True)
        for name in ("min_clearance_m", "road_length_m", "road_width_m", "rand_building_height_m",
                     "rand_tree_position_m"):
            number(name, 0, MAX_LENGTH_M)
        number("wind_mps", 0, MAX_WIND_MPS)
        if self.spacing_m - self.building_size_m < self.min_clearance_m:
            bad("spacing_m", f"leaves less than {self.min_clearance_m} m between {self.building_size_m} m buildings")
        half = self.half_extent_m()
        if half > self.geofence_xy_m:
            bad("spacing_m", f"puts buildings {half:.1f} m from the centre, "
                             f"outside the {self.geofence_xy_m} m geofence")
        integer("tree_count", 0, 200)
        pair("rand_tree_count", int, 0, 200)
        pair("rand_wind_mps", (int, float), 0, MAX_WIND_MPS)
        if self.building_height_m - (self.rand_building_height_m if self.randomize else 0) <= 1.0:
            bad("rand_building_height_m", "would make buildings lower than 1 m")
        integer("pedestrian_count", 0, 50)

    def half_extent_m(self) -> float:
        """Largest |x| or |y| reached by a building."""
        return max(self.cols - 1, self.rows - 1) * self.spacing_m / 2 + self.building_size_m / 2

    @classmethod
    def from_dict(cls, data: dict) -> "WorldParams":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise WorldError(f"world.{sorted(unknown)[0]}: unknown parameter (known: {sorted(known)})")
        data = dict(data)
        for k in ("rand_tree_count", "rand_wind_mps"):
            if isinstance(data.get(k), list):  # anything else is refused by ``validate``, naming the field
                data[k] = tuple(data[k])
        return cls(**data)


@dataclass(frozen=True)
class Building:
    name: str
    center_enu_m: tuple[float, float, float]  # box centre (z = height / 2)
    size_m: tuple[float, float, float]  # x, y, z extents


@dataclass(frozen=True)
class Tree:
    name: str
    center_enu_m: tuple[float, float, float]  # cylinder centre (z = height / 2)
    radius_m: float
    height_m: float


@dataclass(frozen=True)
class Road:
    name: str
    center_enu_m: tuple[float, float, float]
    length_m: float
    width_m: float
    yaw_rad: float  # 0: along X; pi/2: along Y


@dataclass(frozen=True)
class Pedestrian:
    name: str
    center_enu_m: tuple[float, float, float]
    size_m: tuple[float, float, float]


@dataclass
class WorldDescription:
    """Everything other services need to know about the world (no physics engine required)."""

    name: str
    seed: int
    params: dict
    buildings: list[Building]
    trees: list[Tree]
    roads: list[Road]
    pedestrians: list[Pedestrian]
    wind_enu_mps: tuple[float, float, float]
    geofence_xy_m: float  # flight allowed where |x| <= this and |y| <= this
    ceiling_m: float  # and z <= this
    street_x_m: list[float] = field(default_factory=list)  # centre lines of streets along Y
    street_y_m: list[float] = field(default_factory=list)  # centre lines of streets along X
    origin_lat_deg: float = mav.WORLD_ORIGIN_LAT_DEG
    origin_lon_deg: float = mav.WORLD_ORIGIN_LON_DEG
    origin_alt_m: float = mav.WORLD_ORIGIN_ALT_M
    ambient: float = 0.8
    background: float = 0.7
    shadows: bool = True
    humidity: float = 0.5
    version: int = FORMAT_VERSION

    # -- geometry ------------------------------------------------------------------------------
    def obstacle_distance_xy(self, x: float, y: float) -> float:
        """Horizontal distance from (x, y) to the nearest building, tree or pedestrian (<= 0 inside)."""
        return self.nearest_obstacle_xy(x, y)[1]

    def nearest_obstacle_xy(self, x: float, y: float) -> tuple[str, float]:
        """The name of the building, tree or pedestrian nearest to (x, y) and its horizontal distance (<= 0
        inside); ("", inf) in an empty world."""
        best = ("", math.inf)
        for b in (*self.buildings, *self.pedestrians):
            d = _box_distance(x, y, b.center_enu_m, b.size_m)
            if d < best[1]:
                best = (b.name, d)
        for t in self.trees:
            d = math.hypot(x - t.center_enu_m[0], y - t.center_enu_m[1]) - t.radius_m
            if d < best[1]:
                best = (t.name, d)
        return best

    def inside_geofence(self, pos_enu_m) -> bool:
        x, y, z = pos_enu_m
        return abs(x) <= self.geofence_xy_m and abs(y) <= self.geofence_xy_m and z <= self.ceiling_m

    def model_names(self) -> list[str]:
        return ["ground"] + [m.name for m in (*self.buildings, *self.trees, *self.roads, *self.pedestrians)]

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "WorldDescription":
        try:
            d = dict(d)
            if d.get("version") != FORMAT_VERSION:
                raise WorldError(f"world.version: {d.get('version')!r} is not {FORMAT_VERSION}")
            where = _nonfinite(d, "world")
            if where is not None:
                raise WorldError(f"{where}: not a finite number")
            for name, ref in (("origin_lat_deg", mav.WORLD_ORIGIN_LAT_DEG), ("origin_lon_deg", mav.WORLD_ORIGIN_LON_DEG),
                              ("origin_alt_m", mav.WORLD_ORIGIN_ALT_M)):
                # the autopilots, the policy and the safety monitor place the world by this one reference
                v = d.get(name, ref)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or abs(v - ref) > 1e-9:
                    raise WorldError(f"world.{name}: {v!r}: every service takes the world origin to be {ref} "
                                     "(services.common.mavlink.WORLD_ORIGIN_*); another origin is not supported")
            d["buildings"] = [Building(b["name"], tuple(b["center_enu_m"]), tuple(b["size_m"])) for b in d["buildings"]]
            d["trees"] = [Tree(t["name"], tuple(t["center_enu_m"]), t["radius_m"], t["height_m"]) for t in d["trees"]]
            d["roads"] = [Road(r["name"], tuple(r["center_enu_m"]), r["length_m"], r["width_m"], r["yaw_rad"])
                          for r in d["roads"]]
            d["pedestrians"] = [Pedestrian(p["name"], tuple(p["center_enu_m"]), tuple(p["size_m"]))
                                for p in d["pedestrians"]]
            d["wind_enu_mps"] = tuple(d["wind_enu_mps"])
            return cls(**d)
        except WorldError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise WorldError(f"world: malformed description: {exc!r}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))


def _nonfinite(v, where: str) -> str | None:
    """The path of the first NaN or infinity in a JSON-like value (JSON files may hold them), or None."""
    if isinstance(v, float):
        return None if math.isfinite(v) else where
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, (list, tuple)) else ()
    for k, x in items:
        found = _nonfinite(x, f"{where}.{k}")
        if found is not None:
            return found
    return None


def _box_distance(x, y, center, size) -> float:
    dx = abs(x - center[0]) - size[0] / 2
    dy = abs(y - center[1]) - size[1] / 2
    if dx <= 0 and dy <= 0:
        return max(dx, dy)
    return math.hypot(max(dx, 0.0), max(dy, 0.0))


def _r(v: float) -> float:
    return round(v, 3)


def grid_axes(p: WorldParams) -> tuple[list[float], list[float]]:
    """Building centre coordinates: columns (x) and rows (y)."""
    xs = [(j - (p.cols - 1) / 2) * p.spacing_m for j in range(p.cols)]
    ys = [(i - (p.rows - 1) / 2) * p.spacing_m for i in range(p.rows)]
    return xs, ys


def _streets(centres: list[float], spacing: float) -> list[float]:
    """Street centre lines: between neighbouring building lines and one outside each end."""
    inner = [(a + b) / 2 for a, b in zip(centres, centres[1:])]
    return [centres[0] - spacing / 2] + inner + [centres[-1] + spacing / 2]


def generate(params: WorldParams | None = None) -> WorldDescription:
    """Build the world for ``params`` (deterministic for a given ``params.seed``)."""
    p = params or WorldParams()
    p.validate()
    rng = random.Random(p.seed)
    xs, ys = grid_axes(p)
    street_x, street_y = _streets(xs, p.spacing_m), _streets(ys, p.spacing_m)
    street_half = (p.spacing_m - p.building_size_m) / 2

    # Buildings
    buildings = []
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            h = p.building_height_m
            if p.randomize:
                h += rng.uniform(-p.rand_building_height_m, p.rand_building_height_m)
            buildings.append(Building(f"building_{len(buildings)}", (_r(x), _r(y), _r(h / 2)),
                                      (p.building_size_m, p.building_size_m, _r(h))))

    # Roads: one along X in the street nearest y = 0, one along Y (rotated 90 deg) in the street nearest x = 0
    road_y = min(street_y, key=lambda c: (abs(c), -c))
    road_x = min(street_x, key=lambda c: (abs(c), -c))
    roads = [Road("road_0", (_r(road_x), _r(road_y), 0.0), p.road_length_m, p.road_width_m, 0.0),
             Road("road_1", (_r(road_x), _r(road_y), 0.0), p.road_length_m, p.road_width_m, _r(math.pi / 2))]

    # Pedestrians: on the corner of the intersections nearest the road crossing
    inner_x = street_x[1:-1] or street_x
    inner_y = street_y[1:-1] or street_y
    crossings = sorted(((x, y) for x in inner_x for y in inner_y),
                       key=lambda c: (math.hypot(c[0] - road_x, c[1] - road_y), c[0], c[1]))
    pedestrians = []
    corner = p.road_width_m / 2 + 2.5
    for k in range(p.pedestrian_count):
        cx, cy = crossings[k % len(crossings)]
        sx, sy = ((1, 1), (-1, -1), (1, -1), (-1, 1))[(k // len(crossings)) % 4]
        px, py = cx + sx * corner, cy + sy * corner
        if p.randomize:
            px += rng.uniform(-1.0, 1.0)
            py += rng.uniform(-1.0, 1.0)
        pedestrians.append(Pedestrian(f"pedestrian_{k}", (_r(px), _r(py), 0.9), (0.5, 0.4, 1.8)))

    # Trees: park columns aligned with the building columns, in the streets along X (the road's
    # street last, offset to the side of the road), so they never block a street
    n_trees = rng.randint(*p.rand_tree_count) if p.randomize else p.tree_count
    inner_streets = [y for y in (street_y[1:-1] or street_y)]
    non_road = [y for y in inner_streets if abs(y - road_y) > 1e-6] or inner_streets
    offset_side = p.road_width_m / 2 + street_half / 2
    lanes = non_road + [road_y + offset_side] + [y for y in (street_y[0], street_y[-1])] + [road_y - offset_side]
    slots = [(x, y) for y in lanes for x in xs]
    trees = []
    placed: list[tuple[float, float]] = []
    for k in range(n_trees):
        sx, sy = slots[k % len(slots)]
        if k >= len(slots):  # more trees than slots: pair them up along the column
            sx += 4.0 * (k // len(slots))
        tx, ty = sx, sy
        if p.randomize:
            for _ in range(30):  # rejection sampling: keep 2 m from buildings, road and trees
                cx = sx + rng.uniform(-p.rand_tree_position_m, p.rand_tree_position_m)
                cy = sy + rng.uniform(-p.rand_tree_position_m, p.rand_tree_position_m)
                if _tree_ok(cx, cy, p, buildings, road_x, road_y, placed):
                    tx, ty = cx, cy
                    break
        placed.append((tx, ty))
        trees.append(Tree(f"tree_{k}", (_r(tx), _r(ty), p.tree_height_m / 2), p.tree_radius_m, p.tree_height_m))

    wind = rng.uniform(*p.rand_wind_mps) if p.randomize else p.wind_mps
    return WorldDescription(
        name="skylane_city", seed=p.seed, params=_params_dict(p), buildings=buildings, trees=trees, roads=roads,
        pedestrians=pedestrians, wind_enu_mps=(_r(wind), 0.0, 0.0), geofence_xy_m=p.geofence_xy_m,
        ceiling_m=p.ceiling_m, street_x_m=[_r(v) for v in street_x], street_y_m=[_r(v) for v in street_y])


def _params_dict(p: WorldParams) -> dict:
    d = asdict(p)
    d["rand_tree_count"] = list(p.rand_tree_count)
    d["rand_wind_mps"] = list(p.rand_wind_mps)
    return d


def _tree_ok(x, y, p: WorldParams, buildings, road_x, road_y, placed) -> bool:
    r = p.tree_radius_m + 2.0
    for b in buildings:
        if _box_distance(x, y, b.center_enu_m, b.size_m) < r:
            return False
    if abs(x - road_x) < p.road_width_m / 2 + r or abs(y - road_y) < p.road_width_m / 2 + r:
        return False
    return all(math.hypot(x - a, y - b) >= 2 * p.tree_radius_m + 1.0 for a, b in placed)


# -- drone start positions ---------------------------------------------------------------------
def start_positions(world: WorldDescription, n: int, clearance_m: float = 4.0,
                    separation_m: float = 6.0) -> list[tuple[float, float, float]]:
    """``n`` ground start positions (ENU, z = 0) clear of obstacles and roads, at least
    ``separation_m`` apart, chosen deterministically along the streets nearest the centre.
    Raises ``WorldError`` if the world has no room for ``n``."""
    if n < 0:
        raise WorldError(f"start_positions: n must be >= 0 (got {n})")
    limit = world.geofence_xy_m - 5.0
    cands = []
    step = 2.0
    for sy in world.street_y_m:
        k = -limit
        while k <= limit:
            cands.append((k, sy + 5.0))
            k += step
    for sx in world.street_x_m:
        k = -limit
        while k <= limit:
            cands.append((sx + 5.0, k))
            k += step
    cands.sort(key=lambda c: (round(math.hypot(*c), 6), c))
    chosen: list[tuple[float, float, float]] = []
    for x, y in cands:
        if len(chosen) == n:
            break
        if abs(x) > limit or abs(y) > limit:
            continue
        if world.obstacle_distance_xy(x, y) < clearance_m:
            continue
        if any(_on_road(x, y, r, margin=1.0) for r in world.roads):
            continue
        if any(math.hypot(x - a, y - b) < separation_m for a, b, _ in chosen):
            continue
        chosen.append((_r(x), _r(y), 0.0))
    if len(chosen) < n:
        raise WorldError(f"start_positions: room for only {len(chosen)} of {n} drones")
    return chosen


def _on_road(x, y, road: Road, margin: float) -> bool:
    c, s = math.cos(road.yaw_rad), math.sin(road.yaw_rad)
    dx, dy = x - road.center_enu_m[0], y - road.center_enu_m[1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    return abs(u) <= road.length_m / 2 + margin and abs(v) <= road.width_m / 2 + margin


# -- SDF ---------------------------------------------------------------------------------------
def _f(v: float) -> str:
    return f"{v:.6g}"


def _vec(*v: float) -> str:
    return " ".join(_f(x) for x in v)


def _material(rgb: tuple[float, float, float]) -> str:
    c = _vec(*rgb, 1.0)
    return f"<material><ambient>{c}</ambient><diffuse>{c}</diffuse><specular>0.1 0.1 0.1 1</specular></material>"


def _model(name: str, pose: tuple, geometry: str, rgb: tuple, collide: bool = True) -> str:
    coll = f"<collision name=\"collision\"><geometry>{geometry}</geometry></collision>" if collide else ""
    return (f"  <model name=\"{name}\">\n    <static>1</static>\n    <pose>{_vec(*pose)}</pose>\n"
            f"    <link name=\"link\">\n      {coll}\n"
            f"      <visual name=\"visual\"><geometry>{geometry}</geometry>{_material(rgb)}</visual>\n"
            f"    </link>\n  </model>\n")


GROUND_HALF_M = 200.0


def to_sdf(world: WorldDescription) -> str:
    """The world as SDF 1.6 text (static models only; drones are spawned by the physics server)."""
    meta = world.to_json()
    if "--" in meta:  # not allowed inside an XML comment
        raise WorldError("world: description JSON contains '--'")
    amb, bg = _vec(world.ambient, world.ambient, world.ambient, 1.0), _vec(world.background, world.background,
                                                                        world.background, 1.0)
    out = [
        '<?xml version="1.0" ?>\n',
        f"<!-- skylane-world: {meta} -->\n",
        '<sdf version="1.6">\n',
        f'<world name="{world.name}">\n',
        "  <gravity>0 0 -9.80665</gravity>\n",
        "  <physics name=\"default\" type=\"ode\"><max_step_size>0.004</max_step_size>"
        "<real_time_factor>1</real_time_factor><real_time_update_rate>250</real_time_update_rate></physics>\n",
        f"  <wind><linear_velocity>{_vec(*world.wind_enu_mps)}</linear_velocity></wind>\n",
        f"  <scene><ambient>{amb}</ambient><background>{bg}</background>"
        f"<shadows>{int(world.shadows)}</shadows></scene>\n",
        "  <spherical_coordinates><surface_model>EARTH_WGS84</surface_model>"
        f"<latitude_deg>{world.origin_lat_deg}</latitude_deg><longitude_deg>{world.origin_lon_deg}</longitude_deg>"
        f"<elevation>{_f(world.origin_alt_m)}</elevation><heading_deg>0</heading_deg></spherical_coordinates>\n",
        "  <light type=\"directional\" name=\"sun\"><cast_shadows>1</cast_shadows><pose>0 0 100 0 0 0</pose>"
        "<diffuse>0.8 0.8 0.8 1</diffuse><specular>0.2 0.2 0.2 1</specular>"
        "<direction>-0.5 0.1 -0.9</direction></light>\n",
    ]
    g = 2 * GROUND_HALF_M
    out.append(_model("ground", (0, 0, -0.5, 0, 0, 0), f"<box><size>{_vec(g, g, 1.0)}</size></box>", (0.35, 0.5, 0.3)))
    for b in world.buildings:
        out.append(_model(b.name, (*b.center_enu_m, 0, 0, 0), f"<box><size>{_vec(*b.size_m)}</size></box>",
                          (0.6, 0.6, 0.65)))
    for t in world.trees:
        out.append(_model(t.name, (*t.center_enu_m, 0, 0, 0),
                          f"<cylinder><radius>{_f(t.radius_m)}</radius><length>{_f(t.height_m)}</length></cylinder>",
                          (0.1, 0.5, 0.1)))
    for r in world.roads:  # visual only: a drone on a road touches the ground, not the road
        out.append(_model(r.name, (r.center_enu_m[0], r.center_enu_m[1], 0.005, 0, 0, r.yaw_rad),
                          f"<box><size>{_vec(r.length_m, r.width_m, 0.01)}</size></box>", (0.15, 0.15, 0.15),
                          collide=False))
    for p in world.pedestrians:
        out.append(_model(p.name, (*p.center_enu_m, 0, 0, 0), f"<box><size>{_vec(*p.size_m)}</size></box>",
                          (0.8, 0.5, 0.3)))
    out.append("</world>\n</sdf>\n")
    return "".join(out)


def write(world: WorldDescription, path: str | Path) -> Path:
    """Write the SDF (``.sdf``) or the bare description (``.json``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(world.to_json() + "\n" if path.suffix == ".json" else to_sdf(world))
    return path


def load(path: str | Path) -> WorldDescription:
    """Load a description from an SDF written by ``to_sdf`` or from its ``.json``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise WorldError(f"world file {str(path)!r}: {exc.strerror}") from None
    if path.suffix == ".json":
        raw = text
    else:
        m = _META_RE.search(text[:1_000_000])
        if not m:
            raise WorldError(f"world file {str(path)!r}: no skylane-world description (not written by skylane world?)")
        raw = m.group(1)
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise WorldError(f"world file {str(path)!r}: bad description JSON: {exc}") from None
    return WorldDescription.from_dict(data)


def default_world() -> WorldDescription:
    return generate(WorldParams())
