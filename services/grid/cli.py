"""``skylane grid {train,eval,view}``: thin argparse front ends over the grid modules."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import MISSING, fields
from pathlib import Path

log = logging.getLogger("services.grid")
DEFAULT_CHECKPOINT = "results/grid/attention_extraobs_s1/model.pt"
DEFAULT_ABLATIONS = (
    "results/grid/degenerate_extraobs_s1/model.pt",
    "results/grid/mlp_extraobs_s1/model.pt",
    "results/grid/attention_paperobs_s1/model.pt",
    "results/grid/attention_paperobs_25min_s1/model.pt",
)


class CliError(Exception):
    pass


def _bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"seed must be >= 0, got {v}")
    return v


def _parser() -> argparse.ArgumentParser:
    from services.grid.train import Args

    p = argparse.ArgumentParser(prog="skylane grid", description="Phase 1 grid world and attention DQN")
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train a DQN (artefacts under results/grid/<run_name>/)")
    for f in fields(Args):
        default = f.default if f.default is not MISSING else None
        typ = {bool: _bool, int: int, float: float, str: str}[type(default)]
        if f.name == "arch":
            t.add_argument("--arch", default=default, choices=("attention", "degenerate", "mlp"),
                           help=f.metadata["help"])
            continue
        t.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=typ, default=default,
                       help=f"{f.metadata['help']} (default: {default})")
    t.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    e = sub.add_parser("eval", help="greedy policies + planner on held-out layouts, one table")
    e.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="main checkpoint")
    e.add_argument("--ablation", action="append", default=None,
                   help="extra checkpoints for the table (repeatable; default: the committed ablations)")
    e.add_argument("--no-ablations", action="store_true", help="only the main checkpoint (and planner)")
    e.add_argument("--no-planner", action="store_true", help="skip the A* reservation-table planner")
    e.add_argument("--no-rule", action="store_true", help="skip the hand-written feature rule baseline")
    e.add_argument("--episodes", type=_positive_int, default=1000, help="held-out layouts (default 1000)")
    e.add_argument("--seed", type=_seed, default=0, help="seed of the held-out (eval) layout stream")
    e.add_argument("--json", dest="json_path", default=None, help="write the numbers to this file")

    v = sub.add_parser("view", help="watch an episode in the Pygame viewer, or write frames / a GIF")
    v.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="policy to show")
    v.add_argument("--planner", action="store_true", help="show the planner instead of a checkpoint")
    v.add_argument("--seed", type=_seed, default=0, help="eval-stream seed of the layout")
    v.add_argument("--index", type=_seed, default=0, help="layout index in that stream")
    v.add_argument("--headless", action="store_true", help="no window (SDL dummy video driver)")
    v.add_argument("--gif", default=None, help="write the episode as a GIF")
    v.add_argument("--frames", default=None, help="write one PNG per step into this directory")
    v.add_argument("--fps", type=_positive_int, default=8, help="playback / GIF frame rate")
    return p


def _train(ns: argparse.Namespace) -> int:
    from services.grid.train import Args, train

    kw = {f.name: getattr(ns, f.name) for f in fields(Args)}
    for name in ("minutes", "num_envs", "batch_size", "buffer_size", "max_steps", "torch_threads"):
        if kw[name] <= 0:
            raise CliError(f"--{name.replace('_', '-')} must be positive, got {kw[name]}")
    if kw["batch_size"] > kw["buffer_size"]:
        raise CliError("--batch-size cannot exceed --buffer-size")
    train(Args(**kw), progress=not ns.no_progress)
    return 0


def _eval(ns: argparse.Namespace) -> int:
    from services.grid.evaluate import (as_dicts, evaluate_checkpoint, format_table, heldout_layouts,
                                        rule_result)
    from services.grid.planner import planner_result

    paths = [ns.checkpoint]
    if not ns.no_ablations:
        extra = ns.ablation if ns.ablation is not None else [a for a in DEFAULT_ABLATIONS if Path(a).is_file()]
        paths += extra
    for pth in paths:
        if not Path(pth).is_file():
            raise CliError(f"checkpoint not found: {pth}")
    log.info("drawing %d held-out layouts (eval stream, seed %d)", ns.episodes, ns.seed)
    obstacles, dist = heldout_layouts(ns.episodes, ns.seed)
    results = []
    if not ns.no_planner:
        results.append(planner_result(obstacles, dist))
    if not ns.no_rule:
        results.append(rule_result(obstacles, dist))
    for pth in paths:
        log.info("evaluating %s", pth)
        results.append(evaluate_checkpoint(pth, obstacles, dist))
    print(format_table(results, ns.seed))
    if ns.json_path:
        Path(ns.json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(ns.json_path).write_text(json.dumps(
            {"episodes": ns.episodes, "seed": ns.seed, "stream": "eval", "n_obstacles": 20,
             "checkpoints": paths, "results": as_dicts(results)}, indent=2))
    return 0


def _view(ns: argparse.Namespace) -> int:
    from services.grid.viewer import view_episode

    if not ns.planner and not Path(ns.checkpoint).is_file():
        raise CliError(f"checkpoint not found: {ns.checkpoint}")
    res = view_episode(checkpoint=None if ns.planner else ns.checkpoint, seed=ns.seed, index=ns.index,
                       headless=ns.headless or bool(ns.gif or ns.frames), gif=ns.gif,
                       frames_dir=ns.frames, fps=ns.fps)
    print(f"steps={res.steps} at_goal={res.success_rate:.2f} collisions={res.collisions}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        ns = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse already printed a clear message
        return int(exc.code or 0)
    try:
        return {"train": _train, "eval": _eval, "view": _view}[ns.cmd](ns)
    except (CliError, FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"skylane grid {ns.cmd}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
