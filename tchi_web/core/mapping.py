"""Mapping a desired fingertip force onto one the cables can render.

The TCHI has no actuation redundancy (paper, eqs. 6-13): each force has exactly one tension
vector T = A^-1 F, and it is renderable only when t_min <= t_i <= t_max. When it is not, a
strategy picks a renderable force instead:

``"nearest"``
    The exact minimiser of |A t - f| over the tension box (a bounded least-squares problem in
    three unknowns). Solved by enumerating the active sets (free / at t_min / at t_max per
    cable), each on A's own columns; since A is invertible off the base plane, the problem is
    strictly convex and the set meeting the KKT conditions is the unique optimum. When A is
    badly conditioned (|det A| under `WELL_CONDITIONED_DET`) every set is solved and the
    smallest residual is taken, so the answer is exact at any condition number.
``"clamp"``
    t = clip(A^-1 f, t_min, t_max). Cheap, but it can turn the force's direction a lot.
``"scale"``
    The farthest renderable force on the segment from the bias force A·(t_min, t_min, t_min)
    towards f (keeps the direction as seen from the bias; gives the bias when a cable would
    have to go below t_min).

Whatever the input, the returned tensions lie inside the limits: the strategies end with a
final clip that only ever removes rounding noise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from tchi_web.core.errors import ParameterError
from tchi_web.core.model import (
    POSITION_LIMIT_M,
    Geometry,
    TensionLimits,
    pose_frame,
    position3,
    tensions_closed_form,
    vec3,
)

__all__ = [
    "FORCE_LIMIT_N",
    "STRATEGIES",
    "MappedForce",
    "Strategy",
    "map_force",
    "map_force_floats",
]

Strategy = Literal["nearest", "clamp", "scale"]
STRATEGIES: tuple[Strategy, ...] = get_args(Strategy)
Vec3f = tuple[float, float, float]

FORCE_LIMIT_N = 1e6
"""Desired forces longer than this (N) are first shortened to it along their direction, so
that no finite input can overflow; it is five orders beyond any cable device."""


@dataclass(frozen=True, slots=True)
class MappedForce:
    """A renderable force chosen for a desired one.

    Attributes:
        force: the rendered force A·tensions, (3,), N.
        tensions: cable tensions, (3,), N, always within the limits.
        strategy: the strategy that chose them.
        error: |force - desired|, N (0 when the desired force was renderable).
        saturated: cables (1-based) at t_min or t_max.
        feasible: the desired force itself was renderable.
    """

    force: np.ndarray
    tensions: np.ndarray
    strategy: Strategy
    error: float
    saturated: tuple[int, ...]
    feasible: bool


# Active-set patterns for the nearest strategy: per cable -1 (free), 0 (at t_min) or 1 (at
# t_max); faces first, then edges, then vertices.
ACTIVE_SETS = sorted(
    (p for p in itertools.product((-1, 0, 1), repeat=3) if p.count(-1) < 3),
    key=lambda p: -p.count(-1),
)
WELL_CONDITIONED_DET = 1e-3
"""|det A| (A's columns are unit vectors, so |det A| <= 1) above which the nearest strategy
trusts the first active set that meets the KKT conditions; below it (a pose within a few mm of
the base plane, or far out along a base edge: cond(A) over about 1e3) every active set is
solved and the smallest residual wins."""


def _candidate(u, f, pattern, lo, hi, tol):
    """Least-squares tensions with the cables of ``pattern`` at their bounds, or None if a free
    one leaves the box. Solved on A's columns (modified Gram-Schmidt), not on A^T A, so the
    answer keeps its accuracy when A is badly conditioned."""
    bounds = (lo, hi)
    t = [bounds[s] if s >= 0 else 0.0 for s in pattern]
    cols = ((u[0], u[1], u[2]), (u[3], u[4], u[5]), (u[6], u[7], u[8]))
    r = [f[0], f[1], f[2]]  # f minus the fixed cables' force
    for i in (0, 1, 2):
        if pattern[i] >= 0:
            c = cols[i]
            r[0] -= t[i] * c[0]
            r[1] -= t[i] * c[1]
            r[2] -= t[i] * c[2]
    free = [i for i in (0, 1, 2) if pattern[i] < 0]
    if len(free) == 1:
        a = cols[free[0]]  # a unit vector
        t[free[0]] = a[0] * r[0] + a[1] * r[1] + a[2] * r[2]
    elif len(free) == 2:
        i, j = free
        q = cols[i]
        c2 = cols[j]
        d = q[0] * c2[0] + q[1] * c2[1] + q[2] * c2[2]
        w = (c2[0] - d * q[0], c2[1] - d * q[1], c2[2] - d * q[2])  # c2 without its q part
        ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        if ww <= 1e-30:
            return None
        tj = (w[0] * r[0] + w[1] * r[1] + w[2] * r[2]) / ww
        ti = q[0] * (r[0] - tj * c2[0]) + q[1] * (r[1] - tj * c2[1]) + q[2] * (r[2] - tj * c2[2])
        t[i], t[j] = ti, tj
    for i in free:
        if not lo - tol <= t[i] <= hi + tol:
            return None
    return t


def _residual(u, f, t):
    """A t - f, N."""
    return (
        u[0] * t[0] + u[3] * t[1] + u[6] * t[2] - f[0],
        u[1] * t[0] + u[4] * t[1] + u[7] * t[2] - f[1],
        u[2] * t[0] + u[5] * t[1] + u[8] * t[2] - f[2],
    )


def _is_kkt(u, pattern, residual, tol):
    """KKT conditions of the fixed cables: the gradient a_i·(A t - f) must push each against its
    bound (>= 0 at t_min, <= 0 at t_max)."""
    r = residual
    for i in (0, 1, 2):
        side = pattern[i]
        if side < 0:
            continue
        grad = u[3 * i] * r[0] + u[3 * i + 1] * r[1] + u[3 * i + 2] * r[2]
        if (grad < -tol) if side == 0 else (grad > tol):
            return False
    return True


def _nearest(
    u: tuple[float, ...],
    t0: tuple[float, float, float],
    f: tuple[float, float, float],
    lo: float,
    hi: float,
) -> tuple[float, float, float]:
    """argmin |A t - f| over lo <= t_i <= hi; ``t0`` = A^-1 f lies outside the box.

    ``u`` holds the columns of A (u1, u2, u3) flattened. The problem is convex, and strictly
    so off the base plane; its minimiser is the active set whose least-squares tensions stay
    in the box and meet the KKT conditions. When A is well conditioned the first such set is
    it; otherwise rounding can let a wrong set pass, so every set is solved and, among those
    that pass (or, failing any, those in the box), the smallest residual wins.
    """
    tol = 1e-12 * (1.0 + abs(f[0]) + abs(f[1]) + abs(f[2]) + hi)
    a, b, c = (u[0], u[1], u[2]), (u[3], u[4], u[5]), (u[6], u[7], u[8])
    det = (
        a[0] * (b[1] * c[2] - b[2] * c[1])
        - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
    )
    if abs(det) > WELL_CONDITIONED_DET:
        # First guess: the violated cables held at the bound they cross.
        guess = tuple(0 if ti < lo else 1 if ti > hi else -1 for ti in t0)
        for pattern in (guess, *ACTIVE_SETS):
            t = _candidate(u, f, pattern, lo, hi, tol)
            if t is not None and _is_kkt(u, pattern, _residual(u, f, t), tol):
                return t[0], t[1], t[2]
    best, best_kkt, best_any = None, math.inf, math.inf
    fallback = None
    for pattern in ACTIVE_SETS:
        t = _candidate(u, f, pattern, lo, hi, tol)
        if t is None:
            continue
        r = _residual(u, f, t)
        phi = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        if _is_kkt(u, pattern, r, tol * (1.0 + 1.0 / max(abs(det), 1e-300))):
            if phi < best_kkt:
                best, best_kkt = t, phi
        elif phi < best_any:
            fallback, best_any = t, phi
    if best is None or (fallback is not None and best_any < best_kkt):
        best = fallback
    assert best is not None  # the eight vertices are always candidates
    return best[0], best[1], best[2]


def _scale(t0: tuple[float, float, float], lo: float, hi: float) -> tuple[float, float, float]:
    s = 1.0
    for ti in t0:
        d = ti - lo
        if d < 0.0:
            return lo, lo, lo
        if d > 0.0:
            s = min(s, (hi - lo) / d)
    return lo + s * (t0[0] - lo), lo + s * (t0[1] - lo), lo + s * (t0[2] - lo)


def map_force_floats(
    geometry: Geometry,
    x: float,
    y: float,
    z: float,
    fx: float,
    fy: float,
    fz: float,
    t_min: float,
    t_max: float,
    strategy: Strategy = "nearest",
) -> tuple[Vec3f, Vec3f, float, tuple[int, ...], bool]:
    """`map_force` on Python floats, for the servo loop: no arrays are made.

    Args:
        x, y, z: fingertip P, m. fx, fy, fz: desired force, N. t_min, t_max: tension box, N.

    Returns:
        ``(force, tensions, error, saturated, feasible)`` as `MappedForce` holds them, with the
        force (N) and tensions (N) as 3-tuples.

    Raises:
        SingularPoseError: P on the base plane.
        ParameterError: a non-finite input, P beyond `POSITION_LIMIT_M`, or an unknown
            strategy.
    """
    if not (-POSITION_LIMIT_M <= x <= POSITION_LIMIT_M) or not (
        -POSITION_LIMIT_M <= y <= POSITION_LIMIT_M and -POSITION_LIMIT_M <= z <= POSITION_LIMIT_M
    ):  # NaN fails every comparison
        raise ParameterError(
            f"position ({x}, {y}, {z}) m must be finite and within ±{POSITION_LIMIT_M:g} m"
        )
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        raise ParameterError(f"desired force must be finite, got ({fx}, {fy}, {fz})")
    frame = pose_frame(geometry, x, y, z)
    norm = math.hypot(fx, fy, fz)  # no overflow for a huge force
    shrink = 1.0 if norm <= FORCE_LIMIT_N else FORCE_LIMIT_N / norm
    f = (fx * shrink, fy * shrink, fz * shrink)
    t0 = tensions_closed_form(geometry, x, y, z, frame[0], frame[1], frame[2], *f)
    lo, hi = t_min, t_max
    feasible = lo <= t0[0] <= hi and lo <= t0[1] <= hi and lo <= t0[2] <= hi
    if feasible:
        t = t0
    else:
        if strategy == "nearest":
            t = _nearest(frame[3:], t0, f, lo, hi)
        elif strategy == "clamp":
            t = t0
        elif strategy == "scale":
            t = _scale(t0, lo, hi)
        else:
            raise ParameterError(
                f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}"
            )
        t = (min(max(t[0], lo), hi), min(max(t[1], lo), hi), min(max(t[2], lo), hi))
    u = frame[3:]
    force = (
        u[0] * t[0] + u[3] * t[1] + u[6] * t[2],
        u[1] * t[0] + u[4] * t[1] + u[7] * t[2],
        u[2] * t[0] + u[5] * t[1] + u[8] * t[2],
    )
    error = 0.0 if feasible else math.hypot(force[0] - fx, force[1] - fy, force[2] - fz)
    t1, t2, t3 = t
    saturated = (
        ((1,) if t1 <= lo or t1 >= hi else ())
        + ((2,) if t2 <= lo or t2 >= hi else ())
        + ((3,) if t3 <= lo or t3 >= hi else ())
    )
    return force, t, error, saturated, feasible


def map_force(
    geometry: Geometry,
    position: Sequence[float] | np.ndarray,
    desired: Sequence[float] | np.ndarray,
    limits: TensionLimits,
    strategy: Strategy = "nearest",
) -> MappedForce:
    """Choose a renderable force for ``desired`` at ``position``.

    Args:
        position: fingertip P, (3,), m, off the base plane y = 0.
        desired: desired force, (3,), N. Longer than `FORCE_LIMIT_N` it is first shortened.
        limits: the tension box.
        strategy: ``"nearest"``, ``"clamp"`` or ``"scale"`` (see the module docstring).

    Raises:
        SingularPoseError: P on the base plane (no force with f_y != 0 is renderable there).
        ValueError: a non-finite or malformed input, or an unknown strategy.
    """
    if strategy not in STRATEGIES:
        raise ParameterError(f"strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    x, y, z = position3(position)
    d = vec3("desired force", desired)
    force, t, error, saturated, feasible = map_force_floats(
        geometry, x, y, z, *d, limits.t_min, limits.t_max, strategy
    )
    return MappedForce(
        force=np.array(force),
        tensions=np.array(t),
        strategy=strategy,
        error=error,
        saturated=saturated,
        feasible=feasible,
    )
