"""Physical constants of the simulated quadrotor, in one place (physics and autopilot both use them).

An X500-like quadrotor in PX4's quad-x geometry. Body frame FRD (x forward, y right, z down),
as in PX4. Rotor order and numbering follow PX4's quad_x airframe:
motor 1 front-right (CCW), motor 2 rear-left (CCW), motor 3 front-left (CW), motor 4 rear-right (CW).
Arrays here are 0-based: index 0 is PX4's motor 1.

Motor model: normalised command u in [0, 1] -> steady thrust ``u * MAX_THRUST_N`` (linear,
PX4 THR_MDL_FAC = 0), first-order lag ``MOTOR_TAU_S``; each rotor's reaction torque about body
z (FRD, down) is ``SPIN[i] * YAW_MOMENT_M * thrust_i`` (a CCW rotor, seen from above, pushes
the body clockwise, i.e. positive yaw in FRD).

The physics server applies ``allocation_matrix() @ thrusts`` (thrust, roll, pitch, yaw torque);
the autopilot's mixer inverts the same matrix, so the two always agree.
"""

from __future__ import annotations

import math

MASS_KG = 2.0
INERTIA_KGM2 = (0.0217, 0.0217, 0.040)  # diagonal, body axes
ARM_M = 0.25  # rotor distance from centre
GRAVITY_MPS2 = 9.80665
MAX_THRUST_N = 12.0  # per rotor at u = 1 (thrust-to-weight 2.45)
YAW_MOMENT_M = 0.016  # rotor torque / thrust
MOTOR_TAU_S = 0.02  # motor first-order lag
ROTOR_RADIUS_M = 0.127  # 10-inch propellers (X500)
AIR_DENSITY_KGM3 = 1.225
# Aerodynamic drag on airspeed (body-agnostic, quadratic + linear), N per (m/s)^2 and N per m/s.
DRAG_QUAD_XY = 0.10
DRAG_QUAD_Z = 0.15
DRAG_LIN_XY = 0.25
DRAG_LIN_Z = 0.30
COLLISION_RADIUS_M = 0.35  # sphere used for collision and the pybullet body
# Where a vehicle may start (services.common.scenario and services.physics.runspec apply these): on the
# ground, as physics puts the collision sphere on the ground under the start (z = 0 in the generated
# world; the tolerance only absorbs rounding), and two starts at least 0.7 m (two spheres touching)
# plus 0.3 m apart, which keeps the rotor tips (ARM_M + ROTOR_RADIUS_M, 0.38 m out) of two grounded
# vehicles apart.
START_Z_TOLERANCE_M = 0.01
MIN_START_SEPARATION_M = 2 * COLLISION_RADIUS_M + 0.3
BATTERY_CAPACITY_WH = 80.0
HOVER_THROTTLE = MASS_KG * GRAVITY_MPS2 / (4 * MAX_THRUST_N)

_D = ARM_M / math.sqrt(2.0)
# (x_frd_m, y_frd_m, spin): spin +1 for CCW seen from above, -1 for CW.
ROTORS = (
    (+_D, +_D, +1),  # motor 1 front-right CCW
    (-_D, -_D, +1),  # motor 2 rear-left CCW
    (+_D, -_D, -1),  # motor 3 front-left CW
    (-_D, +_D, -1),  # motor 4 rear-right CW
)


def allocation_matrix() -> list[list[float]]:
    """4x4 map from rotor thrusts (N) to [total thrust N (along -z FRD), roll, pitch, yaw torque N m (FRD)].

    Thrust acts along -z (up). Torque of thrust T at (x, y) about FRD axes: r x F with F = (0, 0, -T):
    roll (x) = -y * T ... written out: tau_x = y*(-T) - 0 = -y T, tau_y = -(x*(-T)) = x T.
    """
    rows = [[1.0] * 4, [], [], []]
    for x, y, spin in ROTORS:
        rows[1].append(-y)
        rows[2].append(x)
        rows[3].append(spin * YAW_MOMENT_M)
    return rows


def start_problem(starts) -> tuple[int, str] | None:
    """The first of ``starts`` (world ENU metres) a vehicle cannot start from, as (its index, why): off the
    ground, or closer than MIN_START_SEPARATION_M to an earlier start; None if every one is fine. The one rule
    of the scenario (services.common.scenario) and of physics (services.physics.runspec, which also knows the
    obstacles)."""
    for j, b in enumerate(starts):
        if abs(b[2]) > START_Z_TOLERANCE_M:
            return j, f"a drone starts on the ground: z must be 0 (within {START_Z_TOLERANCE_M:g} m), got {b[2]:g}"
        for i, a in enumerate(starts[:j]):
            gap = math.dist(a, b)
            if gap < MIN_START_SEPARATION_M:
                return j, (f"{gap:.2f} m from the start of drone {i}; starts must be at least "
                           f"{MIN_START_SEPARATION_M:g} m apart")
    return None
