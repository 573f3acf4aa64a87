"""Environment rules: moves, each collision kind, rewards, curriculum, layouts, observation."""

import numpy as np
import pytest

from services.grid import env as E

S = E.STAY
U, D, L, R = E.UP, E.DOWN, E.LEFT, E.RIGHT


def make_state(positions, obstacles=()):
    """Given drones at ``positions`` on an otherwise empty grid with ``obstacles``."""
    grid = np.zeros((1, E.GRID, E.GRID), dtype=bool)
    for cell in obstacles:
        grid[0][cell] = True
    state = E.initial_state(grid, E.distance_maps(grid))
    state.pos[0] = np.array(positions)
    state.best_d = E.goal_distance(state.pos)
    return state


FAR = [(0, 0), (0, 19), (19, 0), (19, 19)]  # the corners: nobody near anybody


def step(state, acts, **kw):
    return E.step_rules(state, np.array([acts]), **kw)


def test_each_action_moves_one_cell():
    for a, delta in zip((U, D, L, R, S), [(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)]):
        state = make_state([(5, 5), (0, 19), (19, 0), (19, 19)])
        out = step(state, [a, S, S, S])
        assert tuple(state.pos[0, 0]) == (5 + delta[0], 5 + delta[1])
        assert not out.collided.any()


def test_off_grid_is_a_collision_and_the_drone_stops():
    state = make_state(FAR)
    out = step(state, [U, S, S, S])
    assert out.wall[0, 0] and out.collided[0, 0]
    assert tuple(state.pos[0, 0]) == (0, 0)
    assert out.rewards[0, 0] == E.RewardConfig().collision
    assert not state.active[0, 0] and state.active[0, 1:].all()
    # a stopped drone ignores later actions and earns nothing
    out2 = step(state, [D, S, S, S])
    assert tuple(state.pos[0, 0]) == (0, 0) and out2.rewards[0, 0] == 0.0


def test_obstacle_is_a_collision():
    state = make_state(FAR, obstacles=[(1, 0)])
    out = step(state, [D, S, S, S])
    assert out.wall[0, 0] and not out.vertex[0, 0]
    assert tuple(state.pos[0, 0]) == (0, 0)


def test_two_drones_entering_one_cell_both_collide():
    state = make_state([(5, 5), (5, 7), (19, 0), (19, 19)])
    out = step(state, [R, L, S, S])
    assert out.vertex[0, :2].all() and not out.collided[0, 2:].any()
    assert tuple(state.pos[0, 0]) == (5, 5) and tuple(state.pos[0, 1]) == (5, 7)


def test_moving_into_a_drone_that_stays_is_a_collision_for_both():
    state = make_state([(5, 5), (5, 6), (19, 0), (19, 19)])
    out = step(state, [R, S, S, S])
    assert out.vertex[0, 0] and out.vertex[0, 1]


def test_following_a_drone_that_moves_away_is_allowed():
    state = make_state([(5, 5), (5, 6), (19, 0), (19, 19)])
    out = step(state, [R, R, S, S])
    assert not out.collided.any()
    assert tuple(state.pos[0, 0]) == (5, 6) and tuple(state.pos[0, 1]) == (5, 7)


def test_swapping_cells_is_a_collision():
    state = make_state([(5, 5), (5, 6), (19, 0), (19, 19)])
    out = step(state, [R, L, S, S])
    assert out.swap[0, :2].all() and not out.vertex[0, :2].any()
    assert not state.active[0, :2].any()


def test_stopped_drones_leave_the_airspace():
    state = make_state([(5, 5), (5, 6), (19, 0), (19, 19)])
    state.active[0, 1] = False  # drone 1 has already stopped at (5, 6)
    out = step(state, [R, S, S, S])
    assert not out.collided[0, 0] and tuple(state.pos[0, 0]) == (5, 6)


def test_goal_reward_and_stop():
    g = tuple(E.GOALS[0])
    state = make_state([(g[0], g[1] - 1), (0, 19), (19, 0), (19, 19)])
    out = step(state, [R, S, S, S])
    assert out.arrived[0, 0] and out.terminated[0, 0] and not state.active[0, 0]
    assert out.rewards[0, 0] == E.RewardConfig().goal


def test_shaped_reward_values():
    cfg = E.RewardConfig()
    # far from the goal: 2 (d_old - d_new) - 0.1
    state = make_state([(0, 7), (0, 19), (19, 0), (19, 19)])
    out = step(state, [D, S, S, S])
    assert out.rewards[0, 0] == pytest.approx(2 * (7 - 6) - 0.1)
    # near the goal (d_new < 5): + 0.5
    state = make_state([(3, 7), (0, 19), (19, 0), (19, 19)])
    out = step(state, [D, S, S, S])
    assert out.rewards[0, 0] == pytest.approx(2 * (4 - 3) - 0.1 + cfg.near_goal_bonus)
    # moving away is penalised
    state = make_state([(1, 7), (0, 19), (19, 0), (19, 19)])
    out = step(state, [U, S, S, S])
    assert out.rewards[0, 0] == pytest.approx(2 * (6 - 7) - 0.1)


def test_no_progress_penalty_after_15_steps():
    state = make_state([(0, 7), (0, 19), (19, 0), (19, 19)])
    r = [float(step(state, [S, S, S, S]).rewards[0, 0]) for _ in range(16)]
    assert r[:14] == pytest.approx([-0.1] * 14)
    assert r[14] == pytest.approx(-0.1 - 1.5) and r[15] == pytest.approx(-0.1 - 1.5)
    out = step(state, [D, S, S, S])  # progress resets the counter
    assert out.rewards[0, 0] == pytest.approx(2.0 - 0.1)


def test_invalid_action_code_is_a_penalised_stay():
    state = make_state([(0, 7), (0, 19), (19, 0), (19, 19)])
    out = step(state, [7, S, S, S])
    assert out.invalid[0, 0] and not out.collided[0, 0]
    assert tuple(state.pos[0, 0]) == (0, 7)
    assert out.rewards[0, 0] == pytest.approx(-0.1 - 10.0)


def test_step_limit_truncates():
    state = make_state(FAR)
    for _ in range(9):
        out = step(state, [S, S, S, S], max_steps=10)
        assert not out.done[0]
    out = step(state, [S, S, S, S], max_steps=10)
    assert out.done[0] and out.truncated[0].all() and not out.terminated[0].any()


def test_curriculum():
    c = E.Curriculum()
    assert [c.n_obstacles(e) for e in (0, 99, 100, 250, 1499, 1500, 10**6)] == [5, 5, 6, 7, 19, 20, 20]


def test_layouts_are_reproducible_and_independent_of_batch():
    a, da = E.make_layouts(20, seed=3, stream=E.TRAIN_STREAM, indices=[0, 1, 2, 3])
    b, db = E.make_layouts(20, seed=3, stream=E.TRAIN_STREAM, indices=[2])
    assert (a[2] == b[0]).all() and (da[2] == db[0]).all()
    assert a.reshape(4, -1).sum(1).tolist() == [20] * 4
    assert not (a[0] == a[1]).all()


def test_layouts_never_cover_starts_or_goals_and_are_solvable():
    obstacles, dist = E.make_layouts(60, seed=0, stream=E.TRAIN_STREAM, indices=range(200))
    for cell in list(map(tuple, E.STARTS)) + list(map(tuple, E.GOALS)):
        assert not obstacles[:, cell[0], cell[1]].any()
    assert E.is_solvable(dist).all()


def test_bfs_and_solvability_detect_a_walled_start():
    grid = np.zeros((1, E.GRID, E.GRID), dtype=bool)
    grid[0, 0, 1] = grid[0, 1, 0] = True  # drone 0's corner is sealed
    dist = E.distance_maps(grid)
    assert not E.is_solvable(dist)[0]
    assert dist[0, 0, 0, 0] == E.UNREACHABLE
    assert dist[0, 1, 0, 19] == 13 + 6  # open grid: Manhattan distance


def test_eval_and_train_streams_are_disjoint():
    assert len(set(E.STREAMS)) == 3
    train, _ = E.make_layouts(20, seed=0, stream=E.TRAIN_STREAM, indices=range(300))
    held, _ = E.make_layouts(20, seed=0, stream=E.EVAL_STREAM, indices=range(300))
    train_set = {t.tobytes() for t in train}
    assert not any(h.tobytes() in train_set for h in held)
    with pytest.raises(ValueError):
        E.layout_rng(0, 7, 0)


def test_observation_channels():
    state = make_state([(5, 5), (6, 6), (19, 0), (19, 19)], obstacles=[(4, 5)])
    obs = E.observe(state)[0, 0]
    assert obs.shape == (E.OBS_DIM,)
    assert obs[0:2] == pytest.approx([5 / 19, 5 / 19]) and obs[2:4] == pytest.approx([7 / 19, 7 / 19])
    obst = obs[E.SLICE_OBSTACLES].reshape(5, 5)
    drones = obs[E.SLICE_DRONES].reshape(5, 5)
    assert obst[1, 2] == 1 and obst.sum() == 1
    assert drones[3, 3] == 1 and drones.sum() == 1
    corner = E.observe(state)[0, 2][E.SLICE_OBSTACLES].reshape(5, 5)
    assert corner[3:, :].sum() == 10 and corner[:, :2].sum() == 10  # off-grid counts as obstacle
    bfs = obs[E.SLICE_BFS].reshape(5, 5)
    assert bfs[3, 2] < 0 and bfs[2, 3] < 0 and bfs[1, 2] == 1.0  # downhill towards (7,7); obstacle
    tokens = obs[E.SLICE_OTHERS].reshape(3, 5)
    assert tokens[0, 0] == 1 and tokens[0, 1:3] == pytest.approx([0.5, 0.5]) and tokens[1:].sum() == 0
    paper = E.observe(state, extra=False)[0, 0]
    assert (paper[E.SLICE_BFS] == 0).all() and (paper[E.SLICE_OTHERS] == 0).all()
    assert (paper[: E.SLICE_BFS.start] == obs[: E.SLICE_BFS.start]).all()


def test_action_features():
    # drone 0 at (5,5) heads for (7,7): down and right are shortest steps, up is an obstacle.
    # drone 1 at (5,7) heads for (13,13): down and right. Drone 0 has right of way over 1.
    state = make_state([(5, 5), (5, 7), (19, 0), (19, 19)], obstacles=[(4, 5)])
    obs = E.observe(state)[0]
    f0 = obs[0][E.SLICE_ACTIONS].reshape(E.N_ACTIONS, E.ACTION_FEATS)
    f1 = obs[1][E.SLICE_ACTIONS].reshape(E.N_ACTIONS, E.ACTION_FEATS)
    assert f0[:, 0].tolist() == [1, 0, 0, 0, 0]  # blocked
    assert f0[:, 1].tolist() == [1, -1, 1, -1, 0]  # BFS delta (blocked counts as +1)
    assert f0[:, 2:].sum() == 0  # nothing occupied, nobody wants drone 0's cells
    # drone 1 moving left would enter (5,6), a shortest step of drone 0 (right of way)
    assert f1[:, 3].tolist() == [0, 0, 1, 0, 0] and f1[:, 4].sum() == 0
    state.pos[0, 0] = (5, 6)  # now drone 0 sits next to drone 1
    f1 = E.observe(state)[0, 1][E.SLICE_ACTIONS].reshape(E.N_ACTIONS, E.ACTION_FEATS)
    assert f1[:, 2].tolist() == [0, 0, 1, 0, 0]  # occupied
    f0 = E.observe(state)[0, 0][E.SLICE_ACTIONS].reshape(E.N_ACTIONS, E.ACTION_FEATS)
    assert f0[E.STAY, 4] == 0 and f0[E.RIGHT, 2] == 1


def test_following_a_drone_that_hits_an_obstacle_is_a_collision():
    # drone 1 tries to enter an obstacle and stays; drone 0 follows it into its cell
    state = make_state([(5, 5), (5, 6), (19, 0), (19, 19)], obstacles=[(5, 7)])
    out = step(state, [R, R, S, S])
    assert out.wall[0, 1] and out.collided[0, :2].all() and out.vertex[0, 0]
    assert tuple(state.pos[0, 0]) == (5, 5) and tuple(state.pos[0, 1]) == (5, 6)
    assert out.rewards[0, 0] == E.RewardConfig().collision
    assert not state.active[0, :2].any() and state.active[0, 2:].all()


def test_following_a_drone_that_collides_cascades_along_the_chain():
    # drones 1 and 2 both enter (5, 7); drone 0 follows drone 1, drone 3 follows drone 0
    state = make_state([(5, 5), (5, 6), (5, 8), (5, 4)])
    out = step(state, [R, R, L, R])
    assert out.collided[0].all()
    assert state.pos[0].tolist() == [[5, 5], [5, 6], [5, 8], [5, 4]]
    # no two drones ever share a cell after a step
    assert len({tuple(p) for p in state.pos[0].tolist()}) == 4
