"""The numeric core from a notebook: kinematics, statics, feasibility and force mapping.

Reproduces the paper's Example 2 at its pose (L = (0.4, 0.6, 1.0) m on a 0.8 x 0.9 m base):
the fingertip by forward kinematics (eq. 4), the tensions (eq. 13), the projection test
(eqs. 14-20), the nearest renderable force within the experiment's limits, and a small
workspace map. Needs only numpy (no viser, no trimesh).

Run: python examples/01_numeric_core.py
"""

import numpy as np

from tchi_web import (
    Geometry,
    TensionLimits,
    check_force,
    evaluate_workspace,
    forward_kinematics,
    grid_points,
    map_force,
)


def main() -> None:
    g = Geometry(lx=0.8, lz=0.9)  # m
    p = forward_kinematics(g, (0.4, 0.6, 1.0))  # m
    print("fingertip P =", np.round(p, 4), "m")
    force = (-0.5, -1.0, -0.5)  # the paper's Example 2, N
    check = check_force(g, p, force)
    print(
        "tensions T =",
        np.round(check.tensions, 3),
        "N; projection test:",
        check.projection_feasible,
    )
    print("why:", check.reason)
    limits = TensionLimits(0.22, 16.6)  # N, the experiment's t_min
    mapped = map_force(g, p, force, limits, "nearest")
    print(
        "nearest renderable force",
        np.round(mapped.force, 3),
        "N, error",
        round(mapped.error, 3),
        "N",
    )
    points = grid_points(np.linspace(-0.8, 0.0, 9), [0.3], np.linspace(-0.9, 0.0, 9))
    ws = evaluate_workspace(g, points, (0.0, -1.0, 0.0), limits)
    print(
        f"a push towards the base is renderable at {ws.feasible.mean():.0%} of a 9 x 9 slice "
        "at y = 0.3 m,"
    )
    print(f"up to {ws.max_force.max():.1f} N")


if __name__ == "__main__":
    main()
