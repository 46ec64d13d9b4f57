"""Mapping a desired fingertip force onto one the cables can render.

The TCHI has no actuation redundancy (paper, eqs. 6-13): each force has exactly one tension
vector T = A^-1 F, and it is renderable only when t_min <= t_i <= t_max. When it is not, a
strategy picks a renderable force instead:

``"nearest"``
    The exact minimiser of |A t - f| over the tension box (a bounded least-squares problem in
    three unknowns). Solved by enumerating the active sets (free / at t_min / at t_max per
    cable) and accepting the one that satisfies the KKT conditions; since A is invertible off
    the base plane, the problem is strictly convex and that point is the unique optimum.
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
_PATTERNS = sorted(
    (p for p in itertools.product((-1, 0, 1), repeat=3) if p.count(-1) < 3),
    key=lambda p: -p.count(-1),
)
_OTHERS = ((1, 2), (0, 2), (0, 1))


def _candidate(G, b, pattern, lo, hi, tol):
    """Minimiser of phi over the face ``pattern`` of the box, or None if it leaves the box."""
    bounds = (lo, hi)
    t = [bounds[s] if s >= 0 else 0.0 for s in pattern]
    free = [i for i in (0, 1, 2) if pattern[i] < 0]
    if len(free) == 2:
        i, j = free
        k = 3 - i - j
        ri = b[i] - G[i][k] * t[k]
        rj = b[j] - G[j][k] * t[k]
        gij = G[i][j]
        det = 1.0 - gij * gij
        if det <= 1e-15:
            return None
        t[i] = (ri - gij * rj) / det
        t[j] = (rj - gij * ri) / det
    elif free:
        i = free[0]
        j, k = _OTHERS[i]
        t[i] = b[i] - G[i][j] * t[j] - G[i][k] * t[k]
    for i in free:
        if not lo - tol <= t[i] <= hi + tol:
            return None
    return t


def _is_kkt(G, b, pattern, t, tol):
    """KKT conditions of the fixed cables: the gradient must push them against their bound."""
    for i in (0, 1, 2):
        side = pattern[i]
        if side < 0:
            continue
        grad = G[i][0] * t[0] + G[i][1] * t[1] + G[i][2] * t[2] - b[i]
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

    ``u`` holds the columns of A (u1, u2, u3) flattened. The objective is
    phi(t) = 1/2 t^T G t - b^T t with G = A^T A (unit diagonal) and b = A^T f.
    """
    u1x, u1y, u1z, u2x, u2y, u2z, u3x, u3y, u3z = u
    g12 = u1x * u2x + u1y * u2y + u1z * u2z
    g13 = u1x * u3x + u1y * u3y + u1z * u3z
    g23 = u2x * u3x + u2y * u3y + u2z * u3z
    G = ((1.0, g12, g13), (g12, 1.0, g23), (g13, g23, 1.0))
    fx, fy, fz = f
    b = (
        u1x * fx + u1y * fy + u1z * fz,
        u2x * fx + u2y * fy + u2z * fz,
        u3x * fx + u3y * fy + u3z * fz,
    )
    tol = 1e-12 * (1.0 + abs(b[0]) + abs(b[1]) + abs(b[2]) + hi)

    # First guess: the violated cables held at the bound they cross.
    guess = tuple(0 if ti < lo else 1 if ti > hi else -1 for ti in t0)
    t = _candidate(G, b, guess, lo, hi, tol)
    if t is not None and _is_kkt(G, b, guess, t, tol):
        return t[0], t[1], t[2]
    best, best_phi = None, math.inf
    for pattern in _PATTERNS:
        t = _candidate(G, b, pattern, lo, hi, tol)
        if t is None:
            continue
        if _is_kkt(G, b, pattern, t, tol):
            return t[0], t[1], t[2]
        gt = [G[i][0] * t[0] + G[i][1] * t[1] + G[i][2] * t[2] for i in (0, 1, 2)]
        phi = 0.5 * (gt[0] * t[0] + gt[1] * t[1] + gt[2] * t[2]) - (
            b[0] * t[0] + b[1] * t[1] + b[2] * t[2]
        )
        if phi < best_phi:
            best, best_phi = t, phi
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
