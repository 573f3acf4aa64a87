"""Throughput of the grid world: the batched numpy env (training form) and the PettingZoo env.

    .venv/bin/python bench/grid_env.py [--seconds 3] [--json FILE]

Agent-steps/s counts every drone slot stepped (4 per env step, as a training batch sees
them); "active" counts only drones still flying. Policies: uniform random actions (short
episodes, so layout generation on reset weighs in) and a BFS-greedy scripted policy
(realistic episode lengths). Resets, layout generation and observations are all included.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.grid import env as E  # noqa: E402
from services.grid.pz_env import GridParallelEnv  # noqa: E402
from services.grid.vec_env import VecGridEnv  # noqa: E402


def bfs_greedy(env: VecGridEnv, rng: np.random.Generator) -> np.ndarray:
    """Each drone steps to a neighbour with the lowest BFS distance (ties random); 10% random."""
    s = env.state
    b = np.arange(env.num_envs)[:, None]
    d = np.arange(E.N_DRONES)[None]
    cand = s.pos[:, :, None, :] + E.MOVES[None, None]
    ok = ((cand >= 0) & (cand < E.GRID)).all(-1)
    c = np.clip(cand, 0, E.GRID - 1)
    dist = s.dist[b[..., None], d[..., None], c[..., 0], c[..., 1]].astype(float)
    dist = np.where(ok, dist, 1e9) + rng.random(dist.shape) * 0.1
    acts = dist.argmin(-1)
    return np.where(rng.random(acts.shape) < 0.1, rng.integers(0, 5, acts.shape), acts)


def bench_vec(num_envs: int, policy: str, seconds: float) -> dict:
    env = VecGridEnv(num_envs, seed=0, curriculum=E.Curriculum(20, 100, 20))
    env.reset()
    rng = np.random.default_rng(0)
    steps = active = episodes = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        acts = rng.integers(0, 5, (num_envs, E.N_DRONES)) if policy == "random" else bfs_greedy(env, rng)
        _, out, finished = env.step(acts)
        steps += 1
        active += int(out.was_active.sum())
        episodes += len(finished)
    dt = time.perf_counter() - t0
    return {"env": "VecGridEnv", "num_envs": num_envs, "policy": policy,
            "agent_steps_per_s": steps * num_envs * E.N_DRONES / dt,
            "active_agent_steps_per_s": active / dt, "env_steps_per_s": steps * num_envs / dt,
            "episodes_per_s": episodes / dt}


def bench_pz(seconds: float) -> dict:
    env = GridParallelEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps = active = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if not env.agents:
            env.reset()
        active += len(env.agents)
        env.step({a: int(rng.integers(0, 5)) for a in env.agents})
        steps += 1
    dt = time.perf_counter() - t0
    return {"env": "GridParallelEnv", "num_envs": 1, "policy": "random",
            "agent_steps_per_s": steps * E.N_DRONES / dt, "active_agent_steps_per_s": active / dt,
            "env_steps_per_s": steps / dt, "episodes_per_s": float("nan")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=3.0, help="duration of each measurement")
    p.add_argument("--json", default=None, help="also write the rows to this file")
    ns = p.parse_args(argv)
    rows = [bench_pz(ns.seconds)]
    for n in (64, 256, 1024):
        for pol in ("bfs_greedy", "random"):
            rows.append(bench_vec(n, pol, ns.seconds))
    print(f"{'env':<16} {'envs':>5} {'policy':<11} {'agent-steps/s':>14} {'active/s':>11} "
          f"{'env-steps/s':>12} {'episodes/s':>11}")
    for r in rows:
        print(f"{r['env']:<16} {r['num_envs']:>5} {r['policy']:<11} {r['agent_steps_per_s']:>14,.0f} "
              f"{r['active_agent_steps_per_s']:>11,.0f} {r['env_steps_per_s']:>12,.0f} {r['episodes_per_s']:>11,.1f}")
    if ns.json:
        Path(ns.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
