"""``skylane world generate|info``: write the urban SDF world, or summarise one."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from services.common import runtime

from . import world as w

log = logging.getLogger("skylane.world")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skylane world", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    d = w.WorldParams()
    g = sub.add_parser("generate", help="write an SDF world (description JSON embedded)")
    g.add_argument("--out", required=True, help="output file: .sdf (or .json for the description only)")
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--randomize", action="store_true", help="domain randomization (heights, trees, wind)")
    g.add_argument("--rows", type=int, default=d.rows, help="building rows along Y")
    g.add_argument("--cols", type=int, default=d.cols, help="building columns along X")
    g.add_argument("--spacing", type=float, default=d.spacing_m, help="building centre spacing, m")
    g.add_argument("--trees", type=int, default=d.tree_count, help="tree count (without --randomize)")
    g.add_argument("--wind", type=float, default=d.wind_mps, help="steady wind along +X, m/s (without --randomize)")
    g.add_argument("--height-range", type=float, default=d.rand_building_height_m, help="+- building height, m")
    g.add_argument("--tree-jitter", type=float, default=d.rand_tree_position_m, help="+- tree position, m")
    g.add_argument("--tree-count-range", type=int, nargs=2, default=d.rand_tree_count, metavar=("LO", "HI"))
    g.add_argument("--wind-range", type=float, nargs=2, default=d.rand_wind_mps, metavar=("LO", "HI"))
    g.add_argument("--geofence", type=float, default=d.geofence_xy_m, help="|x|, |y| limit, m")
    g.add_argument("--ceiling", type=float, default=d.ceiling_m, help="altitude ceiling, m")
    i = sub.add_parser("info", help="print a summary of a world file")
    i.add_argument("file")
    i.add_argument("--starts", type=int, default=3, help="also list this many drone start positions")
    i.add_argument("--json", action="store_true", help="print the full description as JSON")
    for s in (g, i):
        s.add_argument("--log-level", default="INFO")
    return p


def summary(world: w.WorldDescription, n_starts: int = 3) -> str:
    hs = [b.size_m[2] for b in world.buildings]
    lines = [
        f"world {world.name} (seed {world.seed}, randomize {world.params.get('randomize')})",
        f"  buildings   {len(world.buildings)}  ({world.params.get('cols')}x{world.params.get('rows')}, "
        f"spacing {world.params.get('spacing_m')} m, height {min(hs):.1f}..{max(hs):.1f} m)" if hs else "  buildings 0",
        f"  trees       {len(world.trees)}",
        (f"  roads       {len(world.roads)}  crossing at {world.roads[0].center_enu_m[:2]}" if world.roads
         else "  roads 0"),
        f"  pedestrians {len(world.pedestrians)}",
        f"  wind        {world.wind_enu_mps} m/s (ENU)",
        f"  geofence    |x|,|y| <= {world.geofence_xy_m} m, ceiling {world.ceiling_m} m",
        f"  streets     x = {world.street_x_m}, y = {world.street_y_m}",
        f"  origin      {world.origin_lat_deg}, {world.origin_lon_deg}, {world.origin_alt_m} m AMSL",
        f"  scene       ambient {world.ambient}, background {world.background}, shadows {world.shadows}, "
        f"humidity {world.humidity}",
    ]
    if n_starts > 0:
        try:
            lines.append(f"  starts      {w.start_positions(world, n_starts)}")
        except w.WorldError as exc:
            lines.append(f"  starts      {exc}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    runtime.setup_logging(args.log_level)
    try:
        if args.cmd == "generate":
            params = w.WorldParams(
                rows=args.rows, cols=args.cols, spacing_m=args.spacing, seed=args.seed, randomize=args.randomize,
                tree_count=args.trees, wind_mps=args.wind, rand_building_height_m=args.height_range,
                rand_tree_position_m=args.tree_jitter, rand_tree_count=tuple(args.tree_count_range),
                rand_wind_mps=tuple(args.wind_range), geofence_xy_m=args.geofence, ceiling_m=args.ceiling)
            world = w.generate(params)
            path = w.write(world, args.out)
            log.info("wrote %s: %d buildings, %d trees, %d roads, %d pedestrians, wind %.2f m/s",
                     path, len(world.buildings), len(world.trees), len(world.roads), len(world.pedestrians),
                     world.wind_enu_mps[0])
            return 0
        world = w.load(args.file)
        sys.stdout.write((json.dumps(world.to_dict(), indent=1) if args.json else summary(world, args.starts)) + "\n")
        return 0
    except w.WorldError as exc:
        log.error("%s", exc)
        return 2
