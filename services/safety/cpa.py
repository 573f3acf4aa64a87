"""Separation and conflict prediction by closest point of approach (pure; no Zenoh, no clock).

Two protected-zone shapes, both state-based (straight-line extrapolation of the current
relative position ``r = p_j - p_i`` and velocity ``v = v_j - v_i``, as BlueSky's
``StateBased`` detector does):

* ``sphere`` (default): a vehicle pair is in **loss of separation** when the 3D distance
  ``|r| < separation_m``. The future path ``r(t) = r + v t`` is inside the sphere for
  ``t in (t_in, t_out)``, the roots of ``|r + v t|^2 = separation_m^2``.
* ``cylinder`` (BlueSky's form): loss of separation when the horizontal distance is
  ``< separation_m`` AND the vertical one ``< vertical_separation_m``; ``(t_in, t_out)`` is
  the intersection of the horizontal and the vertical in-conflict intervals.

A **conflict** is predicted when the pair loses separation within the look-ahead:
``t_in <= lookahead_s and t_out >= 0`` (already inside counts). This contains the textbook rule
"``d_cpa < separation`` and ``0 <= t_cpa <= lookahead``, or already inside", and also flags a
pair whose CPA lies beyond the look-ahead but that enters the protected zone before it
(BlueSky: ``tinconf <= dtlookahead and toutconf > 0``).

``t_cpa_s`` is the time of closest approach from now on (clamped at 0: a diverging pair's
closest approach is now) and ``d_cpa_m`` the 3D distance then.

``cpa_pair`` / ``conflict_pair`` work on one pair with plain floats (reference, tests);
``pairwise`` does every pair of N vehicles at once with numpy (the monitor's hot path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Vec3 = tuple[float, float, float]
_EPS = 1e-9  # (m/s)^2 below which a relative speed counts as zero
MODES = ("sphere", "cylinder")


@dataclass(frozen=True)
class PairGeometry:
    """Separation state of one pair, now and predicted."""

    distance_m: float  # 3D distance now
    t_cpa_s: float  # time to closest approach, >= 0
    d_cpa_m: float  # 3D distance at closest approach
    los: bool  # loss of separation now
    conflict: bool  # loss of separation now or within the look-ahead
    t_in_s: float  # time the pair enters the protected zone (<= 0 if inside, inf if never)


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cpa_pair(rel_pos: Vec3, rel_vel: Vec3) -> tuple[float, float]:
    """(t_cpa_s >= 0, d_cpa_m) for relative position and velocity (3D)."""
    a = _dot(rel_vel, rel_vel)
    t = 0.0 if a < _EPS else max(0.0, -_dot(rel_pos, rel_vel) / a)
    r = (rel_pos[0] + rel_vel[0] * t, rel_pos[1] + rel_vel[1] * t, rel_pos[2] + rel_vel[2] * t)
    return t, math.sqrt(_dot(r, r))


def _interval_1d(x: float, u: float, half: float) -> tuple[float, float] | None:
    """Times when |x + u t| < half (open interval), or None."""
    if abs(u) < math.sqrt(_EPS):
        return (-math.inf, math.inf) if abs(x) < half else None
    t1, t2 = (-half - x) / u, (half - x) / u
    return (min(t1, t2), max(t1, t2))


def _interval_disc(r: tuple[float, ...], v: tuple[float, ...], radius: float) -> tuple[float, float] | None:
    """Times when |r + v t| < radius (any dimension), or None."""
    a = sum(x * x for x in v)
    c = sum(x * x for x in r) - radius * radius
    if a < _EPS:
        return (-math.inf, math.inf) if c < 0 else None
    b = sum(x * y for x, y in zip(r, v))
    disc = b * b - a * c
    if disc <= 0:
        return None
    sq = math.sqrt(disc)
    return ((-b - sq) / a, (-b + sq) / a)


def conflict_pair(pos_i: Vec3, vel_i: Vec3, pos_j: Vec3, vel_j: Vec3, separation_m: float, lookahead_s: float,
                  mode: str = "sphere", vertical_separation_m: float | None = None) -> PairGeometry:
    """Separation state of vehicles i and j (world ENU metres, m/s)."""
    r, v = _sub(pos_j, pos_i), _sub(vel_j, vel_i)
    dist = math.sqrt(_dot(r, r))
    t_cpa, d_cpa = cpa_pair(r, v)
    if mode == "sphere":
        los = dist < separation_m
        window = _interval_disc(r, v, separation_m)
    elif mode == "cylinder":
        vsep = separation_m if vertical_separation_m is None else vertical_separation_m
        los = math.hypot(r[0], r[1]) < separation_m and abs(r[2]) < vsep
        h = _interval_disc(r[:2], v[:2], separation_m)
        z = _interval_1d(r[2], v[2], vsep)
        window = None
        if h is not None and z is not None:
            t_in, t_out = max(h[0], z[0]), min(h[1], z[1])
            window = (t_in, t_out) if t_in < t_out else None
    else:
        raise ValueError(f"mode {mode!r} is not one of {MODES}")
    if los:
        return PairGeometry(dist, t_cpa, d_cpa, True, True, min(0.0, window[0]) if window else 0.0)
    if window is None or window[1] < 0 or window[0] > lookahead_s:
        return PairGeometry(dist, t_cpa, d_cpa, False, False, window[0] if window and window[0] >= 0 else math.inf)
    return PairGeometry(dist, t_cpa, d_cpa, False, True, window[0])


@dataclass
class PairTable:
    """Every pair i < j of N vehicles (arrays of length N*(N-1)/2, indices into the inputs)."""

    i: np.ndarray
    j: np.ndarray
    distance_m: np.ndarray
    t_cpa_s: np.ndarray
    d_cpa_m: np.ndarray
    los: np.ndarray
    conflict: np.ndarray
    t_in_s: np.ndarray


def _window_disc_np(r: np.ndarray, v: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(t_in, t_out) arrays for |r + v t| < radius; empty windows are (inf, -inf)."""
    a = np.einsum("ij,ij->i", v, v)
    b = np.einsum("ij,ij->i", r, v)
    c = np.einsum("ij,ij->i", r, r) - radius * radius
    still = a < _EPS
    disc = b * b - a * c
    ok = ~still & (disc > 0)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(still, 1.0, a)
    t_in = np.where(ok, (-b - sq) / a_safe, np.inf)
    t_out = np.where(ok, (-b + sq) / a_safe, -np.inf)
    inside_still = still & (c < 0)
    t_in = np.where(inside_still, -np.inf, t_in)
    t_out = np.where(inside_still, np.inf, t_out)
    return t_in, t_out


def _window_1d_np(x: np.ndarray, u: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    still = np.abs(u) < math.sqrt(_EPS)
    u_safe = np.where(still, 1.0, u)
    t1, t2 = (-half - x) / u_safe, (half - x) / u_safe
    t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
    inside = np.abs(x) < half
    t_in = np.where(still, np.where(inside, -np.inf, np.inf), t_in)
    t_out = np.where(still, np.where(inside, np.inf, -np.inf), t_out)
    return t_in, t_out


def pairwise(pos_m: np.ndarray, vel_mps: np.ndarray, separation_m: float, lookahead_s: float,
             mode: str = "sphere", vertical_separation_m: float | None = None) -> PairTable:
    """``conflict_pair`` for every pair i < j of the (N, 3) position and velocity arrays."""
    n = len(pos_m)
    i, j = np.triu_indices(n, k=1)
    r = pos_m[j] - pos_m[i]
    v = vel_mps[j] - vel_mps[i]
    dist = np.sqrt(np.einsum("ij,ij->i", r, r))
    a = np.einsum("ij,ij->i", v, v)
    still = a < _EPS
    t_cpa = np.where(still, 0.0, np.maximum(0.0, -np.einsum("ij,ij->i", r, v) / np.where(still, 1.0, a)))
    rc = r + v * t_cpa[:, None]
    d_cpa = np.sqrt(np.einsum("ij,ij->i", rc, rc))
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} is not one of {MODES}")
    vsep = separation_m if vertical_separation_m is None else vertical_separation_m
    # A pair farther apart than the zone's outer radius plus what it can close within the
    # look-ahead cannot conflict (|r + v t| >= |r| - |v| t): only the rest gets the window maths.
    outer = separation_m if mode == "sphere" else math.hypot(separation_m, vsep)
    near = np.flatnonzero(dist <= outer + np.sqrt(a) * lookahead_s + 1e-6)
    los = np.zeros(len(i), dtype=bool)
    t_in = np.full(len(i), np.inf)
    t_out = np.full(len(i), -np.inf)
    if len(near):
        rn, vn = r[near], v[near]
        if mode == "sphere":
            los[near] = dist[near] < separation_m
            t_in[near], t_out[near] = _window_disc_np(rn, vn, separation_m)
        else:
            los[near] = (np.hypot(rn[:, 0], rn[:, 1]) < separation_m) & (np.abs(rn[:, 2]) < vsep)
            h_in, h_out = _window_disc_np(rn[:, :2], vn[:, :2], separation_m)
            z_in, z_out = _window_1d_np(rn[:, 2], vn[:, 2], vsep)
            w_in, w_out = np.maximum(h_in, z_in), np.minimum(h_out, z_out)
            empty = w_in >= w_out
            t_in[near] = np.where(empty, np.inf, w_in)
            t_out[near] = np.where(empty, -np.inf, w_out)
    conflict = los | ((t_out >= 0) & (t_in <= lookahead_s))
    t_in_rep = np.where(los, np.minimum(0.0, t_in), np.where(t_out >= 0, t_in, np.inf))
    return PairTable(i, j, dist, t_cpa, d_cpa, los, conflict, t_in_rep)
