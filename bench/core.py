"""Benchmark of the numeric core: per-call latency of the servo-rate functions and grid throughput.

Prints median and p99 per call (µs) of forward kinematics, `check_force` and `map_force` with each
strategy on single random poses and forces, with `numpy.linalg.solve` on the same 3x3 systems as
the baseline (ratio = call / solve; every function warmed up alike), then `evaluate_workspace` on
a 100,000-point grid against the same four outputs computed with numpy's batched linear algebra
(both best of 5 after a warm-up, and checked to agree).

Run: python bench/core.py [--calls N]
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of, per_call_us

from tchi_web import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    check_force,
    evaluate_workspace,
    forward_kinematics,
    grid_points,
    inverse_kinematics,
    map_force,
    statics_jacobian,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000, help="single-pose calls per figure")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    geometry = Geometry(0.8, 0.9)
    limits = HardwareSpec().limits
    n = args.calls
    poses = rng.uniform([-0.8, 0.2, -0.8], [0.1, 0.6, 0.1], size=(n, 3))
    forces = rng.normal(scale=3.0, size=(n, 3)) + np.array([-1.0, -6.0, -1.0])  # toward the base
    lengths = inverse_kinematics(geometry, poses)
    jacobians = statics_jacobian(geometry, poses)
    poses_l, forces_l, lengths_l = list(poses), list(forces), list(lengths)

    baseline = per_call_us(np.linalg.solve, list(zip(jacobians, forces_l, strict=True)))
    rows = [("numpy.linalg.solve (baseline)", baseline)]
    rows.append(
        ("forward_kinematics", per_call_us(forward_kinematics, [(geometry, L) for L in lengths_l]))
    )
    check = per_call_us(
        check_force, [(geometry, p, f, limits) for p, f in zip(poses_l, forces_l, strict=True)]
    )
    rows.append(("check_force", check))
    mapped = {}
    for strategy in STRATEGIES:
        mapped[strategy] = per_call_us(
            map_force,
            [(geometry, p, f, limits, strategy) for p, f in zip(poses_l, forces_l, strict=True)],
        )
        rows.append((f"map_force {strategy}", mapped[strategy]))

    def both(p, f):
        check_force(geometry, p, f, limits)
        map_force(geometry, p, f, limits, "nearest")

    pipeline = per_call_us(both, list(zip(poses_l, forces_l, strict=True)))
    rows.append(("check_force + map_force nearest", pipeline))
    infeasible = sum(
        not check_force(geometry, p, f, limits).feasible
        for p, f in zip(poses_l[:2000], forces_l[:2000], strict=True)
    )

    base_median = float(np.median(baseline))
    print(f"numeric core, {n} random single poses ({infeasible / 20:.0f}% of forces infeasible)")
    print(f"{'function':34s} {'median µs':>10s} {'p99 µs':>9s} {'x solve':>8s}")
    for name, t in rows:
        med, p99 = np.median(t), np.percentile(t, 99)
        print(f"{name:34s} {med:10.2f} {p99:9.2f} {med / base_median:8.2f}")
    share = np.median(pipeline) / 1000.0 * 100
    print(f"check_force + map_force nearest: {share:.2f}% of a 1 ms servo period (target <= 2%)")

    points = grid_points(
        np.linspace(-0.9, 0.2, 50), np.linspace(0.05, 0.6, 40), np.linspace(-1.0, 0.2, 50)
    )
    direction = np.array([-0.3, -0.9, -0.2])
    ours = best_of(5, lambda: evaluate_workspace(geometry, points, direction, limits))
    generic = best_of(5, lambda: generic_workspace(geometry, points, direction, limits))
    ws = evaluate_workspace(geometry, points, direction, limits)
    ref = generic_workspace(geometry, points, direction, limits)
    agree = (
        np.array_equal(ws.feasible, ref["feasible"])
        and np.allclose(ws.max_force, ref["max_force"], rtol=1e-9)
        and np.allclose(ws.inscribed_radius, ref["inscribed_radius"], rtol=1e-9)
        and np.allclose(ws.condition, ref["condition"], rtol=1e-6)
    )
    print(
        f"evaluate_workspace {len(points)} points: {ours * 1e3:.1f} ms "
        f"({len(points) / ours / 1e6:.2f} M points/s; target < 200 ms); the same four outputs "
        f"with numpy's batched linalg (solve, det, cond, cross): {generic * 1e3:.1f} ms -> "
        f"{generic / ours:.1f}x faster; outputs agree: {agree} (both best of 5 after a warm-up)"
    )


def generic_workspace(geometry, points, direction, limits) -> dict:
    """`evaluate_workspace`'s outputs the generic way: A per point, numpy.linalg for the rest."""
    d = direction / np.linalg.norm(direction)
    A = statics_jacobian(geometry, points)
    w = np.linalg.solve(A, np.broadcast_to(d, points.shape)[..., None])[..., 0]
    positive = np.all(w > 0.0, axis=1)
    with np.errstate(divide="ignore"):
        upper = np.min(np.where(w > 0.0, limits.t_max / w, np.inf), axis=1)
        lower = np.max(np.where(w > 0.0, limits.t_min / w, 0.0), axis=1)
    feasible = positive & (lower <= upper)
    u = np.swapaxes(A, 1, 2)  # rows: the unit cable vectors
    cross = np.stack(
        [np.cross(u[:, 1], u[:, 2]), np.cross(u[:, 2], u[:, 0]), np.cross(u[:, 0], u[:, 1])],
        axis=1,
    )
    span = limits.t_max - limits.t_min
    radius = 0.5 * span * np.abs(np.linalg.det(A)) / np.linalg.norm(cross, axis=2).max(axis=1)
    return {
        "feasible": feasible,
        "max_force": np.where(feasible, upper, 0.0),
        "inscribed_radius": radius,
        "condition": np.linalg.cond(A),
    }


if __name__ == "__main__":
    main()
