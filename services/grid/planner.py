"""The ceiling: prioritised planning, space-time A* per drone with a reservation table.

Drones are planned one after another; each plan reserves its (cell, time) pairs and its
moves (to forbid swaps) for the drones planned after it. As in the env, a drone leaves the
airspace when it reaches its goal, so its reservations end there. The heuristic is the exact
BFS distance, so A* expands few nodes. If an order fails, the other orders are tried.
The plans are then executed by the same env rules as the learned policies.
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np

from services.grid import env as E
from services.grid.evaluate import EvalResult, rollout
from services.grid.vec_env import VecGridEnv

Cell = tuple[int, int]


def space_time_astar(dist: np.ndarray, obstacles: np.ndarray, start: Cell, goal: Cell,
                     vertex: set, edges: set, max_t: int) -> list[Cell] | None:
    """Cells at t = 0..T from start to goal avoiding reserved (t, cell) and swaps, or None."""
    if dist[start] >= E.UNREACHABLE:
        return None
    tie = itertools.count()
    open_ = [(int(dist[start]), next(tie), 0, start)]
    parent: dict = {(start, 0): None}
    while open_:
        _, _, t, cell = heapq.heappop(open_)
        if cell == goal:
            path = [cell]
            key = (cell, t)
            while parent[key] is not None:
                key = parent[key]
                path.append(key[0])
            return path[::-1]
        if t >= max_t:
            continue
        for dr, dc in E.MOVES:
            nxt = (cell[0] + dr, cell[1] + dc)
            if not (0 <= nxt[0] < E.GRID and 0 <= nxt[1] < E.GRID) or obstacles[nxt]:
                continue
            if (t + 1, nxt) in vertex or (t, nxt, cell) in edges or (nxt, t + 1) in parent:
                continue
            parent[(nxt, t + 1)] = (cell, t)
            heapq.heappush(open_, (t + 1 + int(dist[nxt]), next(tie), t + 1, nxt))
    return None


def plan_layout(obstacles: np.ndarray, dist: np.ndarray, max_t: int = E.MAX_STEPS - 1):
    """Collision-free paths for the four drones (list of cell lists), or None if no order works."""
    for order in itertools.permutations(range(E.N_DRONES)):
        vertex: set = set()
        edges: set = set()
        paths: list = [None] * E.N_DRONES
        for i in order:
            path = space_time_astar(dist[i], obstacles, tuple(E.STARTS[i]), tuple(E.GOALS[i]),
                                    vertex, edges, max_t)
            if path is None:
                break
            paths[i] = path
            for t, cell in enumerate(path):
                vertex.add((t, cell))
                if t:
                    edges.add((t - 1, path[t - 1], cell))
        else:
            return paths
    return None


def path_actions(path: list[Cell], horizon: int) -> np.ndarray:
    acts = np.full(horizon, E.STAY, dtype=np.int64)
    for t in range(min(len(path) - 1, horizon)):
        d = (path[t + 1][0] - path[t][0], path[t + 1][1] - path[t][1])
        acts[t] = int(np.nonzero((E.MOVES == d).all(1))[0][0])
    return acts


def planner_policy(obstacles: np.ndarray, dist: np.ndarray, max_steps: int = E.MAX_STEPS):
    """A policy (env -> actions) that replays the precomputed plans; STAY where none was found."""
    plans = np.full((obstacles.shape[0], E.N_DRONES, max_steps), E.STAY, dtype=np.int64)
    for k in range(obstacles.shape[0]):
        paths = plan_layout(obstacles[k], dist[k], max_steps - 1)
        if paths is not None:
            for i, p in enumerate(paths):
                plans[k, i] = path_actions(p, max_steps)

    def act(env: VecGridEnv) -> np.ndarray:
        t = np.minimum(env.state.t, max_steps - 1)
        return plans[np.arange(env.num_envs), :, t]
    return act


def planner_result(obstacles: np.ndarray, dist: np.ndarray) -> EvalResult:
    res, _ = rollout(planner_policy(obstacles, dist), obstacles, dist, "planner (A* + reservations)")
    return res
