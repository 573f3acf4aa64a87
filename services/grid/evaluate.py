"""Evaluation on held-out layouts: greedy DQN policies, the planner, one table.

Held-out layouts come from ``EVAL_STREAM`` (training uses ``TRAIN_STREAM``, checkpoint
selection ``VALID_STREAM``), with the full 20 obstacles.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from services.grid import env as E
from services.grid.model import make_qnet
from services.grid.vec_env import VecGridEnv

log = logging.getLogger(__name__)
Policy = Callable[[VecGridEnv], np.ndarray]


@dataclass
class EvalResult:
    name: str
    episodes: int
    success_all: float  # fraction of episodes with all four drones at their goals
    drones_at_goal: float  # fraction of drones at their goals
    collisions_per_episode: float
    timeout_rate: float
    mean_steps: float  # episode length, all episodes
    mean_return: float


def heldout_layouts(n: int, seed: int, n_obstacles: int = 20, stream: int = E.EVAL_STREAM):
    if n < 1:
        raise ValueError("need at least one episode")
    return E.make_layouts(n_obstacles, seed, stream, np.arange(n))


def rollout(policy: Policy, obstacles: np.ndarray, dist: np.ndarray, name: str = "policy",
            extra_obs: bool = True, max_steps: int = E.MAX_STEPS) -> tuple[EvalResult, list]:
    """Play every layout once with ``policy``; all episodes run side by side."""
    env = VecGridEnv(obstacles.shape[0], extra_obs=extra_obs, max_steps=max_steps, autoreset=False)
    env.load_layouts(obstacles, dist)
    episodes = []
    while not env.all_finished:
        _, _, finished = env.step(policy(env))
        episodes += finished
    episodes.sort(key=lambda e: e.layout_index)
    return summarise(name, episodes), episodes


def summarise(name: str, episodes: list) -> EvalResult:
    return EvalResult(
        name=name,
        episodes=len(episodes),
        success_all=float(np.mean([e.all_arrived for e in episodes])),
        drones_at_goal=float(np.mean([e.success_rate for e in episodes])),
        collisions_per_episode=float(np.mean([e.collisions for e in episodes])),
        timeout_rate=float(np.mean([e.timeout for e in episodes])),
        mean_steps=float(np.mean([e.steps for e in episodes])),
        mean_return=float(np.mean([e.total_reward for e in episodes])),
    )


def greedy_policy(qnet: torch.nn.Module) -> Policy:
    @torch.no_grad()
    def act(env: VecGridEnv) -> np.ndarray:
        obs = torch.from_numpy(env.obs.reshape(-1, E.OBS_DIM))
        return qnet(obs).argmax(1).numpy().reshape(env.num_envs, E.N_DRONES)
    return act


def load_checkpoint(path: str | Path) -> tuple[torch.nn.Module, dict]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    qnet = make_qnet(ckpt["arch"])
    qnet.load_state_dict(ckpt["state_dict"])
    qnet.eval()
    return qnet, ckpt


def evaluate_checkpoint(path, obstacles, dist, name: str | None = None) -> EvalResult:
    qnet, ckpt = load_checkpoint(path)
    res, _ = rollout(greedy_policy(qnet), obstacles, dist, name or Path(path).parent.name,
                     extra_obs=ckpt["extra_obs"])
    return res


def format_table(results: list[EvalResult], seed: int) -> str:
    head = (f"{'policy':<34} {'all 4 at goal':>13} {'drones@goal':>11} {'coll/ep':>8} "
            f"{'timeout':>8} {'steps':>7} {'return':>9}")
    lines = [f"held-out layouts: {results[0].episodes} (eval stream, seed {seed}, 20 obstacles)",
             head, "-" * len(head)]
    for r in results:
        lines.append(f"{r.name:<34} {100 * r.success_all:>12.1f}% {100 * r.drones_at_goal:>10.1f}% "
                     f"{r.collisions_per_episode:>8.3f} {100 * r.timeout_rate:>7.1f}% "
                     f"{r.mean_steps:>7.1f} {r.mean_return:>9.1f}")
    return "\n".join(lines)


def as_dicts(results: list[EvalResult]) -> list[dict]:
    return [asdict(r) for r in results]


def rule_policy(env: VecGridEnv) -> np.ndarray:
    """Hand-written rule on the extra per-action features (a baseline, no learning): take the
    action whose target cell is free, not wanted by a neighbour with right of way, and lowest
    in BFS distance; prefer moving over staying on ties. Shows how much those features give away."""
    f = env.obs[..., E.SLICE_ACTIONS].reshape(env.num_envs, E.N_DRONES, E.N_ACTIONS, E.ACTION_FEATS)
    cost = f[..., 1] + 10 * f[..., 0] + 10 * f[..., 2] + 5 * f[..., 3] + 0.01 * np.arange(E.N_ACTIONS)
    return cost.argmin(-1)


def rule_result(obstacles: np.ndarray, dist: np.ndarray) -> EvalResult:
    res, _ = rollout(rule_policy, obstacles, dist, "hand rule on extra features")
    return res
