"""Pure rules of the Phase 1 grid world (paper §3.1.1 and §3.1.4).

Everything here is plain numpy over a batch of ``B`` episodes with ``N = 4`` drones each, so
that the single-episode PettingZoo env, the vectorised training env, the evaluator and the
tests all run the very same code. No I/O, no clock, no global random state.

Coordinates are ``(row, col)`` with row 0 at the top: ``up`` is row - 1, ``left`` is col - 1.

Rules decided here (the paper leaves them open; see docs/GRID.md):
- A collision is a move into an obstacle or off the grid, two active drones ending the step
  in the same cell (this includes moving into a drone that stays), or two active drones
  swapping cells. A drone that collides does not move, gets the collision reward and stops;
  so a drone following it into its cell ends the step in the cell of a drone that stayed and
  collides too (this cascades along a chain of followers).
- A drone that reaches its goal gets the goal reward and stops. Stopped drones (arrived or
  collided) leave the airspace: they no longer block or collide with anyone.
- An action code outside 0..4 is an "invalid move": it is executed as ``stay`` and costs the
  invalid-move penalty. (Under the collision rule above every physically impossible move is
  already a collision, so this is the only case left for the paper's -10 term.)
- Near-goal bonus: the paper's ``+0.5 * 1{d_new < 5}`` (not the public code's
  ``(5 - d_new) * 0.5``).
- No progress: a drone that has not improved on its closest approach to the goal for 15
  consecutive steps pays -1.5 on every further step until it improves again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID = 20
N_DRONES = 4
STARTS = np.array([(0, 0), (0, 19), (19, 0), (19, 19)], dtype=np.int64)
GOALS = np.array([(7, 7), (13, 13), (7, 13), (13, 7)], dtype=np.int64)
UP, DOWN, LEFT, RIGHT, STAY = range(5)
N_ACTIONS = 5
ACTION_NAMES = ("up", "down", "left", "right", "stay")
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)], dtype=np.int64)
MAX_STEPS = 500
UNREACHABLE = 10_000  # BFS distance of a cell that cannot reach the goal
PAD = 2  # the 5 x 5 neighbourhood reaches 2 cells each way

# Seed streams: a layout is named by (seed, stream, index). Training layouts come only from
# TRAIN_STREAM, model selection from VALID_STREAM, evaluation only from EVAL_STREAM, so no
# eval layout can be a training layout whatever seeds are chosen.
TRAIN_STREAM = 0
VALID_STREAM = 1
EVAL_STREAM = 2
STREAMS = (TRAIN_STREAM, VALID_STREAM, EVAL_STREAM)

_RESERVED = {tuple(p) for p in STARTS} | {tuple(p) for p in GOALS}
CANDIDATE_CELLS = np.array(
    [r * GRID + c for r in range(GRID) for c in range(GRID) if (r, c) not in _RESERVED],
    dtype=np.int64,
)


@dataclass(frozen=True)
class RewardConfig:
    """Reward terms of paper §3.1.4 (defaults are the paper's numbers)."""

    goal: float = 2000.0
    collision: float = -50.0
    progress_scale: float = 2.0  # times (d_old - d_new), Euclidean
    step_cost: float = -0.1
    near_goal_bonus: float = 0.5  # paid when d_new < near_goal_radius
    near_goal_radius: float = 5.0
    no_progress_steps: int = 15
    no_progress_penalty: float = -1.5
    invalid_move: float = -10.0


@dataclass(frozen=True)
class Curriculum:
    """Obstacle count per episode: start, plus one every ``every`` episodes, up to ``maximum``."""

    start: int = 5
    every: int = 100
    maximum: int = 20

    def n_obstacles(self, episode: int) -> int:
        return int(min(self.start + episode // self.every, self.maximum))


def layout_rng(seed: int, stream: int, index: int) -> np.random.Generator:
    """The generator of layout ``index`` of ``stream`` under ``seed`` (independent streams)."""
    if stream not in STREAMS:
        raise ValueError(f"unknown seed stream {stream!r}; expected one of {STREAMS}")
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be non-negative")
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(stream, index)))


def distance_maps(obstacles: np.ndarray) -> np.ndarray:
    """BFS shortest-path distance from every cell to each drone's goal.

    obstacles: (K, G, G) bool. Returns (K, N, G, G) int32, UNREACHABLE where no path exists
    (obstacle cells included). Drones are ignored. Batched frontier expansion in numpy.
    """
    k = obstacles.shape[0]
    frontier = np.zeros((k, N_DRONES, GRID, GRID), dtype=bool)
    frontier[:, np.arange(N_DRONES), GOALS[:, 0], GOALS[:, 1]] = True
    frontier &= ~obstacles[:, None]
    open_ = ~obstacles[:, None] & ~frontier  # free and not reached yet
    dist = np.zeros((k, N_DRONES, GRID, GRID), dtype=np.int32)
    padded = np.zeros((k, N_DRONES, GRID + 2, GRID + 2), dtype=bool)
    inner = padded[..., 1:-1, 1:-1]
    while frontier.any():
        inner[...] = frontier
        frontier = padded[..., :-2, 1:-1] | padded[..., 2:, 1:-1]
        frontier |= padded[..., 1:-1, :-2]
        frontier |= padded[..., 1:-1, 2:]
        frontier &= open_
        dist += open_  # a cell reached at iteration d was open for d iterations
        open_ &= ~frontier
    dist[open_ | obstacles[:, None]] = UNREACHABLE
    return dist


def is_solvable(dist: np.ndarray) -> np.ndarray:
    """(K, N, G, G) distance maps -> (K,) bool: every drone's start connects to its goal."""
    return (dist[:, np.arange(N_DRONES), STARTS[:, 0], STARTS[:, 1]] < UNREACHABLE).all(axis=1)


def _sample_obstacles(n: int, rng: np.random.Generator) -> np.ndarray:
    grid = np.zeros(GRID * GRID, dtype=bool)
    grid[rng.choice(CANDIDATE_CELLS, size=n, replace=False)] = True
    return grid.reshape(GRID, GRID)


def make_layouts(
    n_obstacles: int | np.ndarray, seed: int, stream: int, indices: np.ndarray | list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Solvable layouts ``indices`` of ``stream``: (K, G, G) obstacles and (K, N, G, G) BFS maps.

    Each layout depends only on (seed, stream, index, n_obstacles), not on the batch it is
    made in. Unsolvable draws are rejected and redrawn from the same generator.
    """
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    k = indices.size
    n = np.broadcast_to(np.asarray(n_obstacles, dtype=np.int64), (k,))
    if k and (n.min() < 0 or n.max() > CANDIDATE_CELLS.size):
        raise ValueError(f"n_obstacles must be in 0..{CANDIDATE_CELLS.size}")
    rngs = [layout_rng(seed, stream, int(i)) for i in indices]
    obstacles = np.zeros((k, GRID, GRID), dtype=bool)
    dist = np.zeros((k, N_DRONES, GRID, GRID), dtype=np.int32)
    todo = np.arange(k)
    for _ in range(10_000):
        if todo.size == 0:
            break
        for j in todo:
            obstacles[j] = _sample_obstacles(int(n[j]), rngs[j])
        d = distance_maps(obstacles[todo])
        ok = is_solvable(d)
        dist[todo[ok]] = d[ok]
        todo = todo[~ok]
    else:  # pragma: no cover - only with absurd obstacle counts
        raise RuntimeError("could not draw solvable layouts")
    return obstacles, dist


@dataclass
class GridState:
    """Mutable batched state of B episodes."""

    obstacles: np.ndarray  # (B, G, G) bool
    dist: np.ndarray  # (B, N, G, G) int32 BFS distance to each drone's goal
    pos: np.ndarray  # (B, N, 2) int64
    active: np.ndarray  # (B, N) bool: still flying
    arrived: np.ndarray  # (B, N) bool
    collided: np.ndarray  # (B, N) bool
    travel: np.ndarray  # (B, N) float32: cumulative cells moved
    best_d: np.ndarray  # (B, N) float64: closest Euclidean approach so far
    stall: np.ndarray  # (B, N) int64: steps since best_d last improved
    t: np.ndarray  # (B,) int64: steps taken
    obstacles_pad: np.ndarray  # (B, G+4, G+4) obstacles padded with True (off-grid), for sensing
    dist_pad: np.ndarray  # (B, N, G+4, G+4) BFS maps padded with UNREACHABLE

    @property
    def batch(self) -> int:
        return self.pos.shape[0]


def goal_distance(pos: np.ndarray) -> np.ndarray:
    """Euclidean distance of (..., N, 2) positions to each drone's goal."""
    return np.sqrt(((pos - GOALS) ** 2).sum(-1).astype(np.float64))


def initial_state(obstacles: np.ndarray, dist: np.ndarray) -> GridState:
    b = obstacles.shape[0]
    pos = np.broadcast_to(STARTS, (b, N_DRONES, 2)).copy()
    return GridState(
        obstacles=obstacles.copy(),
        dist=dist.copy(),
        pos=pos,
        active=np.ones((b, N_DRONES), dtype=bool),
        arrived=np.zeros((b, N_DRONES), dtype=bool),
        collided=np.zeros((b, N_DRONES), dtype=bool),
        travel=np.zeros((b, N_DRONES), dtype=np.float32),
        best_d=goal_distance(pos),
        stall=np.zeros((b, N_DRONES), dtype=np.int64),
        t=np.zeros(b, dtype=np.int64),
        obstacles_pad=np.pad(obstacles, ((0, 0), (PAD, PAD), (PAD, PAD)), constant_values=True),
        dist_pad=np.pad(dist, ((0, 0), (0, 0), (PAD, PAD), (PAD, PAD)), constant_values=UNREACHABLE),
    )


def reset_rows(state: GridState, rows: np.ndarray, obstacles: np.ndarray, dist: np.ndarray) -> None:
    """Start fresh episodes in batch rows ``rows`` on the given layouts (in place)."""
    fresh = initial_state(obstacles, dist)
    for name in GridState.__dataclass_fields__:
        getattr(state, name)[rows] = getattr(fresh, name)


@dataclass
class StepOutcome:
    rewards: np.ndarray  # (B, N) float64 (0 for drones that were already stopped)
    was_active: np.ndarray  # (B, N) drones that acted this step
    wall: np.ndarray  # (B, N) moved into an obstacle or off the grid
    vertex: np.ndarray  # (B, N) ended in the same cell as another drone
    swap: np.ndarray  # (B, N) swapped cells with another drone
    collided: np.ndarray  # (B, N) wall | vertex | swap
    arrived: np.ndarray  # (B, N) reached the goal this step
    invalid: np.ndarray  # (B, N) action code outside 0..4
    terminated: np.ndarray  # (B, N) collided | arrived (no bootstrap)
    truncated: np.ndarray  # (B, N) still flying at the step limit (bootstrap)
    done: np.ndarray  # (B,) episode over


def step_rules(
    state: GridState,
    actions: np.ndarray,
    reward: RewardConfig = RewardConfig(),
    max_steps: int = MAX_STEPS,
) -> StepOutcome:
    """Advance every episode of ``state`` by one joint action (B, N) in place."""
    b = state.batch
    act = np.asarray(actions).astype(np.int64).reshape(b, N_DRONES)
    was_active = state.active.copy()
    invalid = ((act < 0) | (act >= N_ACTIONS)) & was_active
    act = np.where(invalid | ~was_active, STAY, act)

    old = state.pos
    new = old + MOVES[act]
    off = ((new < 0) | (new >= GRID)).any(-1)
    clipped = np.clip(new, 0, GRID - 1)
    rows = np.arange(b)[:, None]
    into_obstacle = state.obstacles[rows, clipped[..., 0], clipped[..., 1]] & ~off
    wall = (off | into_obstacle) & was_active

    # Cell ids; off-grid targets get unique negative ids so they never match anything.
    drone_ids = np.arange(N_DRONES)
    new_id = np.where(off, -1 - drone_ids, new[..., 0] * GRID + new[..., 1])
    old_id = old[..., 0] * GRID + old[..., 1]
    pair = was_active[:, :, None] & was_active[:, None, :] & ~np.eye(N_DRONES, dtype=bool)
    vertex = ((new_id[:, :, None] == new_id[:, None, :]) & pair).any(-1)
    swap = (
        (new_id[:, :, None] == old_id[:, None, :]) & (old_id[:, :, None] == new_id[:, None, :]) & pair
    ).any(-1)
    collided = wall | vertex | swap
    # A colliding drone does not move, so a drone that follows it into its cell ends the step
    # in the same cell as a drone that stayed: that is a collision too (for both), and the
    # follower then does not move either, which can cascade along a chain of followers.
    for _ in range(N_DRONES):
        end_id = np.where(collided, old_id, new_id)
        clash = ((end_id[:, :, None] == end_id[:, None, :]) & pair).any(-1)
        if not (clash & ~collided).any():
            break
        vertex |= clash
        collided |= clash

    moves = was_active & ~collided
    d_old = goal_distance(old)
    state.pos = np.where(moves[..., None], new, old)
    d_new = goal_distance(state.pos)
    arrived = moves & (d_new == 0)
    state.travel += (moves & (act != STAY)).astype(np.float32)

    improved = d_new < state.best_d - 1e-9
    state.best_d = np.where(was_active & improved, d_new, state.best_d)
    state.stall = np.where(was_active, np.where(improved, 0, state.stall + 1), state.stall)

    shaped = (
        reward.progress_scale * (d_old - d_new)
        + reward.step_cost
        + reward.near_goal_bonus * (d_new < reward.near_goal_radius)
        + reward.no_progress_penalty * (state.stall >= reward.no_progress_steps)
    )
    r = np.where(collided, reward.collision, np.where(arrived, reward.goal, shaped))
    r = r + reward.invalid_move * invalid
    r = np.where(was_active, r, 0.0)

    state.arrived |= arrived
    state.collided |= collided
    state.active = was_active & ~collided & ~arrived
    state.t += 1
    timeout = state.t >= max_steps
    truncated = state.active & timeout[:, None]
    done = ~state.active.any(1) | timeout
    return StepOutcome(
        rewards=r,
        was_active=was_active,
        wall=wall,
        vertex=vertex,
        swap=swap,
        collided=collided,
        arrived=arrived,
        invalid=invalid,
        terminated=collided | arrived,
        truncated=truncated,
        done=done,
    )


# ----------------------------------------------------------------------------- observation
WINDOW = 2 * PAD + 1  # 5 x 5 neighbourhood
CELLS = WINDOW * WINDOW
SELF_DIM = 5  # position (2), goal (2), cumulative travel (1)
ACTION_FEATS = 5  # per action: blocked, BFS delta, occupied, wanted by a drone with / without right of way
OTHER_DIM = 5  # visible flag, relative row/col, other's goal direction (2)
_A0 = SELF_DIM + 3 * CELLS
OBS_DIM = _A0 + N_ACTIONS * ACTION_FEATS + (N_DRONES - 1) * OTHER_DIM  # 120
SLICE_SELF = slice(0, SELF_DIM)
SLICE_OBSTACLES = slice(SELF_DIM, SELF_DIM + CELLS)
SLICE_DRONES = slice(SELF_DIM + CELLS, SELF_DIM + 2 * CELLS)
SLICE_BFS = slice(SELF_DIM + 2 * CELLS, _A0)
SLICE_ACTIONS = slice(_A0, _A0 + N_ACTIONS * ACTION_FEATS)
SLICE_OTHERS = slice(SLICE_ACTIONS.stop, OBS_DIM)
TRAVEL_NORM = 2.0 * GRID
_DR, _DC = np.meshgrid(np.arange(-PAD, PAD + 1), np.arange(-PAD, PAD + 1), indexing="ij")
_OTHERS = np.array([[j for j in range(N_DRONES) if j != i] for i in range(N_DRONES)])


def observe(state: GridState, extra: bool = True, rows: np.ndarray | None = None) -> np.ndarray:
    """Observation (B', N, OBS_DIM) float32 of batch rows ``rows`` (all if None).

    The paper's part: normalised position and goal, cumulative travel, and the 5 x 5
    neighbourhood as two channels (obstacles incl. off-grid; other active drones).
    ``extra`` adds our documented deviations, zeros otherwise: a 5 x 5 channel of BFS
    distance-to-goal relative to the drone's own cell; per action, the target cell's
    [blocked, BFS delta, occupied by a flying drone, on a shortest step of a neighbour with
    right of way (lower index), ... of a neighbour without]; and one token per other drone
    inside the 5 x 5 neighbourhood (relative position and the direction to its goal).
    All of it is computed from the 5 x 5 neighbourhood and the neighbours' goals.
    """
    rows = np.arange(state.batch) if rows is None else np.asarray(rows)
    pos = state.pos[rows]
    active = state.active[rows]
    k = rows.size
    out = np.zeros((k, N_DRONES, OBS_DIM), dtype=np.float32)
    out[..., 0:2] = pos / (GRID - 1)
    out[..., 2:4] = GOALS / (GRID - 1)
    out[..., 4] = state.travel[rows] / TRAVEL_NORM

    rr = pos[..., 0, None, None] + PAD + _DR  # (k, N, 5, 5)
    cc = pos[..., 1, None, None] + PAD + _DC
    bi = np.arange(k)[:, None, None, None]
    br = rows[:, None, None, None]
    out[..., SLICE_OBSTACLES] = state.obstacles_pad[br, rr, cc].reshape(k, N_DRONES, CELLS)

    occ = np.zeros((k, GRID + 2 * PAD, GRID + 2 * PAD), dtype=np.float32)
    b_idx, d_idx = np.nonzero(active)
    occ[b_idx, pos[b_idx, d_idx, 0] + PAD, pos[b_idx, d_idx, 1] + PAD] = 1.0
    drones = occ[bi, rr, cc]
    drones[:, :, PAD, PAD] = 0.0  # not oneself
    out[..., SLICE_DRONES] = drones.reshape(k, N_DRONES, CELLS)

    if extra:
        di = np.arange(N_DRONES)[None, :, None, None]
        win = state.dist_pad[br, di, rr, cc].astype(np.float32)
        own = win[:, :, PAD, PAD][..., None, None]
        rel = np.clip(win - own, -2 * PAD, 2 * PAD) / (2 * PAD)
        rel = np.where(win >= UNREACHABLE, 1.0, rel)
        out[..., SLICE_BFS] = rel.reshape(k, N_DRONES, CELLS)

        # per-action features of the five target cells
        cand = pos[:, :, None, :] + MOVES + PAD  # (k, N, 5, 2), padded coordinates
        brr = rows[:, None, None]
        blocked = state.obstacles_pad[brr, cand[..., 0], cand[..., 1]]
        dn = np.arange(N_DRONES)[None, :, None]
        d_c = state.dist_pad[brr, dn, cand[..., 0], cand[..., 1]].astype(np.float32)
        d_own = d_c[..., STAY:STAY + 1]
        delta = np.where(blocked | (d_c >= UNREACHABLE), 1.0, np.clip(d_c - d_own, -1, 1))
        occupied = occ[np.arange(k)[:, None, None], cand[..., 0], cand[..., 1]] > 0
        occupied[..., STAY] = False
        # cells each flying drone would enter on a shortest step (its BFS drops by one)
        want = (d_c[..., :STAY] == d_own - 1) & active[..., None]  # (k, N, 4)
        wcell = cand[..., :STAY, :]  # (k, N, 4, 2)
        hit = (cand[:, :, :, None, None, :] == wcell[:, None, None, :, :, :]).all(-1) & want[:, None, None]
        hit = hit.any(-1)  # (k, N_i, 5, N_j): drone j wants the cell of i's action a
        hit &= ~np.eye(N_DRONES, dtype=bool)[None, :, None, :]
        prio = np.tril(np.ones((N_DRONES, N_DRONES), dtype=bool), -1)[None, :, None, :]  # j < i
        feats = np.stack([blocked, delta, occupied, (hit & prio).any(-1), (hit & ~prio).any(-1)], -1)
        out[..., SLICE_ACTIONS] = feats.reshape(k, N_DRONES, -1)

        opos = pos[:, _OTHERS]  # (k, N, N-1, 2)
        oact = active[:, _OTHERS]
        delta = opos - pos[:, :, None, :]
        visible = oact & (np.abs(delta).max(-1) <= PAD) & active[:, :, None]
        tok = np.zeros((k, N_DRONES, N_DRONES - 1, OTHER_DIM), dtype=np.float32)
        tok[..., 0] = visible
        tok[..., 1:3] = delta / PAD
        tok[..., 3:5] = (GOALS[_OTHERS][None] - opos) / (GRID - 1)
        tok *= visible[..., None]
        out[..., SLICE_OTHERS] = tok.reshape(k, N_DRONES, -1)
    return out
