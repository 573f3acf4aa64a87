"""CPA conflict prediction: head-on, crossing, parallel, diverging, already inside; batch == scalar."""

import itertools
import math

import numpy as np
import pytest

from services.safety.cpa import conflict_pair, cpa_pair, pairwise

SEP, LA = 5.0, 10.0


def test_head_on_pair_is_predicted_with_the_right_time_and_distance():
    # given two drones 100 m apart flying at each other at 5 m/s each (closing 10 m/s)
    g = conflict_pair((0, 0, 10), (5, 0, 0), (100, 0, 10), (-5, 0, 0), SEP, 20.0)
    # then CPA is in 10 s at 0 m and they enter the 5 m sphere after 9.5 s
    assert g.t_cpa_s == pytest.approx(10.0)
    assert g.d_cpa_m == pytest.approx(0.0, abs=1e-9)
    assert g.t_in_s == pytest.approx(9.5)
    assert g.conflict and not g.los


def test_head_on_beyond_the_lookahead_is_not_a_conflict_yet():
    g = conflict_pair((0, 0, 10), (5, 0, 0), (200, 0, 10), (-5, 0, 0), SEP, LA)
    assert g.t_cpa_s == pytest.approx(20.0) and not g.conflict


def test_entering_before_the_lookahead_counts_even_if_cpa_is_later():
    # CPA at 10.25 s (beyond LA=10) but the sphere is entered at 9.75 s
    g = conflict_pair((0, 0, 10), (5, 0, 0), (102.5, 0, 10), (-5, 0, 0), SEP, LA)
    assert g.t_cpa_s > LA and g.t_in_s < LA and g.conflict


def test_crossing_at_right_angles_with_a_miss_distance():
    # drone i flies +x through origin at t=5 s; drone j flies +y and passes (0, 0) at t=5 s too
    g = conflict_pair((-25, 0, 10), (5, 0, 0), (0, -25, 10), (0, 5, 0), SEP, LA)
    assert g.t_cpa_s == pytest.approx(5.0) and g.d_cpa_m == pytest.approx(0.0, abs=1e-9) and g.conflict
    # j 50 m further back: at CPA (t=10 s) they are 25*sqrt(2) m apart, no conflict
    g = conflict_pair((-25, 0, 10), (5, 0, 0), (0, -75, 10), (0, 5, 0), SEP, 30.0)
    assert g.d_cpa_m == pytest.approx(math.sqrt(2) * 25.0) and not g.conflict


def test_parallel_same_velocity_keeps_distance_and_never_conflicts_outside():
    g = conflict_pair((0, 0, 10), (5, 0, 0), (0, 6, 10), (5, 0, 0), SEP, LA)
    assert g.t_cpa_s == 0.0 and g.d_cpa_m == pytest.approx(6.0) and not g.conflict
    g = conflict_pair((0, 0, 10), (5, 0, 0), (0, 4, 10), (5, 0, 0), SEP, LA)
    assert g.los and g.conflict


def test_diverging_pair_has_cpa_now_and_no_conflict():
    g = conflict_pair((0, 0, 10), (-5, 0, 0), (10, 0, 10), (5, 0, 0), SEP, LA)
    assert g.t_cpa_s == 0.0 and g.d_cpa_m == pytest.approx(10.0) and not g.conflict and not g.los


def test_already_inside_is_loss_of_separation_and_conflict_even_when_diverging():
    g = conflict_pair((0, 0, 10), (-1, 0, 0), (3, 0, 10), (1, 0, 0), SEP, LA)
    assert g.los and g.conflict and g.t_in_s <= 0


def test_vertical_separation_counts_in_the_sphere_but_not_in_a_tall_cylinder():
    # stacked 4 m apart vertically, no horizontal offset
    assert conflict_pair((0, 0, 10), (0, 0, 0), (0, 0, 14), (0, 0, 0), SEP, LA).los
    assert not conflict_pair((0, 0, 10), (0, 0, 0), (0, 0, 14), (0, 0, 0), SEP, LA, "cylinder", 3.0).los
    # cylinder: horizontally converging but 4 m vertical offset with vertical limit 3 m -> no conflict
    g = conflict_pair((0, 0, 10), (5, 0, 0), (50, 0, 14), (-5, 0, 0), SEP, LA, "cylinder", 3.0)
    assert not g.conflict
    # ... unless one climbs into the other's level: dz closes at 1 m/s, inside |dz|<3 after 1 s
    g = conflict_pair((0, 0, 10), (5, 0, 0), (50, 0, 14), (-5, 0, -1), SEP, LA, "cylinder", 3.0)
    assert g.conflict and g.t_in_s == pytest.approx(4.5)


def test_cpa_pair_of_zero_relative_velocity():
    assert cpa_pair((3.0, 4.0, 0.0), (0.0, 0.0, 0.0)) == (0.0, 5.0)


@pytest.mark.parametrize("mode", ["sphere", "cylinder"])
def test_batch_agrees_with_scalar_on_random_traffic(mode):
    rng = np.random.default_rng(7)
    for trial in range(40):
        n = int(rng.integers(2, 9))
        box = 40 if trial % 2 else 300  # a wide box: most pairs are skipped by the reach prefilter
        pos = rng.uniform(-box, box, (n, 3))
        vel = rng.uniform(-8, 8, (n, 3))
        if trial % 4 == 0:
            vel[1] = vel[0]  # a parallel pair
        tab = pairwise(pos, vel, SEP * 3, LA, mode, 6.0)
        for k, (i, j) in enumerate(itertools.combinations(range(n), 2)):
            assert (tab.i[k], tab.j[k]) == (i, j)
            g = conflict_pair(tuple(pos[i]), tuple(vel[i]), tuple(pos[j]), tuple(vel[j]), SEP * 3, LA, mode, 6.0)
            assert tab.distance_m[k] == pytest.approx(g.distance_m)
            assert tab.t_cpa_s[k] == pytest.approx(g.t_cpa_s, abs=1e-9)
            assert tab.d_cpa_m[k] == pytest.approx(g.d_cpa_m, abs=1e-9)
            assert bool(tab.los[k]) == g.los
            assert bool(tab.conflict[k]) == g.conflict
            if g.conflict:
                assert tab.t_in_s[k] == pytest.approx(g.t_in_s, abs=1e-9)


def test_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="mode"):
        conflict_pair((0, 0, 0), (0, 0, 0), (1, 0, 0), (0, 0, 0), SEP, LA, "cube")
