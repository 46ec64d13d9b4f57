"""Benchmark of the numeric core: per-call latency of the servo-rate functions and grid throughput.

Prints median and p99 per call (µs) of forward kinematics, `check_force` and `map_force` with each
strategy on single random poses and forces, with `numpy.linalg.solve` on the same 3x3 systems as
the baseline (ratio = call / solve), then the points per second of `evaluate_workspace` on a
100,000-point grid.

Run: python bench/core.py [--calls N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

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


def per_call_us(fn, args_list) -> np.ndarray:
    """Time one call per argument tuple (µs each), after a warm-up pass."""
    for args in args_list[:200]:
        fn(*args)
    out = np.empty(len(args_list))
    clock = time.perf_counter_ns
    for i, args in enumerate(args_list):
        t0 = clock()
        fn(*args)
        out[i] = clock() - t0
    return out / 1e3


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
    evaluate_workspace(geometry, points[:1000], (0, -1, 0), limits)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        evaluate_workspace(geometry, points, (-0.3, -0.9, -0.2), limits)
        times.append(time.perf_counter() - t0)
    best = min(times)
    solve_t0 = time.perf_counter()
    np.linalg.solve(
        statics_jacobian(geometry, points), np.tile([-0.3, -0.9, -0.2], (len(points), 1))[..., None]
    )
    solve_s = time.perf_counter() - solve_t0
    print(
        f"evaluate_workspace {len(points)} points: {best * 1e3:.1f} ms "
        f"({len(points) / best / 1e6:.2f} M points/s; target < 200 ms); "
        f"batched jacobian + numpy.linalg.solve on the same grid: {solve_s * 1e3:.1f} ms "
        f"(ratio {best / solve_s:.2f})"
    )


if __name__ == "__main__":
    main()
