"""The planner: reservation-table A* never collides and reaches every goal when it can."""

import numpy as np

from services.grid import env as E
from services.grid.evaluate import heldout_layouts, rollout
from services.grid.planner import plan_layout, planner_policy, space_time_astar


def test_astar_waits_for_a_reserved_cell():
    grid = np.zeros((E.GRID, E.GRID), dtype=bool)
    dist = E.distance_maps(grid[None])[0, 0]
    free = space_time_astar(dist, grid, (7, 5), (7, 7), set(), set(), 50)
    assert free == [(7, 5), (7, 6), (7, 7)]
    blocked = space_time_astar(dist, grid, (7, 5), (7, 7), {(1, (7, 6))}, set(), 50)
    assert len(blocked) == 4 and blocked[0] == (7, 5) and blocked[-1] == (7, 7)
    assert blocked[1] != (7, 6)


def test_plans_are_conflict_free_and_env_agrees():
    obstacles, dist = heldout_layouts(30, seed=5)
    for k in range(5):
        paths = plan_layout(obstacles[k], dist[k])
        assert paths is not None
        for i, p in enumerate(paths):
            assert p[0] == tuple(E.STARTS[i]) and p[-1] == tuple(E.GOALS[i])
            assert len(p) - 1 >= dist[k, i][tuple(E.STARTS[i])]
    res, _ = rollout(planner_policy(obstacles, dist), obstacles, dist)
    assert res.collisions_per_episode == 0.0 and res.success_all == 1.0
