"""Kinematics, statics and force feasibility of the three-cable haptic interface.

Everything here follows the seed paper ("Three-cable haptic interface", eqs. 1-20) and is
pure numpy/math: no I/O, usable from a notebook.

Frame {0}: base points B1 = (-Lx, 0, 0), B2 = (0, 0, 0), B3 = (0, 0, -Lz); the fingertip
P = (x, y, z) with y > 0 in use. Units: metres (m) and newtons (N) throughout.

The single-pose functions (`cable_tensions`, `check_force`) run in a 1 kHz servo loop, so they
work on Python floats instead of tiny numpy arrays; the vectorised functions
(`inverse_kinematics`, `forward_kinematics`, `statics_jacobian`) take ``(..., 3)`` arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tchi_web.core.errors import ParameterError, TchiError

__all__ = [
    "SINGULAR_TOLERANCE_M",
    "ForceCheck",
    "ForceSet",
    "Geometry",
    "ParameterError",
    "SingularPoseError",
    "TchiError",
    "TensionLimits",
    "UnreachableError",
    "available_force_set",
    "cable_tensions",
    "check_force",
    "forward_kinematics",
    "inverse_kinematics",
    "jacobian_determinant",
    "statics_jacobian",
    "velocity_jacobian",
]

Vec3 = tuple[float, float, float]
"""A point or vector as three floats (the servo-rate functions work on these)."""
VecLike = Sequence[float] | np.ndarray
"""Anything that gives three numbers: a tuple, a list or a (3,) array."""

SINGULAR_TOLERANCE_M = 1e-6
"""|y| below this (m) counts as the base plane y = 0, where A is singular (eq. 10)."""

POSITION_LIMIT_M = 1e3
"""Fingertip coordinates beyond ±1 km are rejected as garbage rather than computed with."""

FK_ROUNDING = 1e-12
"""Relative slack on y² in forward kinematics, so rounding noise at y = 0 is not an error."""


class UnreachableError(TchiError):
    """Cable lengths whose three spheres do not meet (or are negative / non-finite)."""


class SingularPoseError(TchiError):
    """The fingertip is on the base plane y = 0 (or on a base point): A is not invertible."""


def _positive_finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ParameterError(f"{name} must be a finite number > 0, got {value!r}")
    return value


@dataclass(frozen=True)
class Geometry:
    """Base geometry of the TCHI: B1 = (-lx, 0, 0), B2 = origin, B3 = (0, 0, -lz).

    Attributes:
        lx: distance B2-B1 along -x, m (> 0, finite).
        lz: distance B2-B3 along -z, m (> 0, finite).
    """

    lx: float = 0.8
    lz: float = 0.9
    base_points: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "lx", _positive_finite("lx", self.lx))
        object.__setattr__(self, "lz", _positive_finite("lz", self.lz))
        points = np.array([[-self.lx, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -self.lz]])
        points.flags.writeable = False
        object.__setattr__(self, "base_points", points)


@dataclass(frozen=True)
class TensionLimits:
    """Allowed cable tension range, N: ``0 <= t_min < t_max``, both finite.

    ``t_min`` keeps the cables taut (0.22 N in the paper's experiment); ``t_max`` is what the
    motors allow (see `HardwareSpec.t_max`).
    """

    t_min: float = 0.22
    t_max: float = 16.0

    def __post_init__(self) -> None:
        t_min, t_max = float(self.t_min), float(self.t_max)
        if not math.isfinite(t_min) or t_min < 0.0:
            raise ParameterError(f"t_min must be a finite number >= 0 N, got {self.t_min!r}")
        if not math.isfinite(t_max) or t_max <= t_min:
            raise ParameterError(
                f"t_max must be a finite number > t_min = {t_min} N, got {self.t_max!r}"
            )
        object.__setattr__(self, "t_min", t_min)
        object.__setattr__(self, "t_max", t_max)


def vec3(name: str, value: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Three finite floats from a length-3 sequence, or a ValueError naming ``name``."""
    try:
        items = value.tolist() if isinstance(value, np.ndarray) else list(value)
    except TypeError:
        raise ParameterError(f"{name} must be 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ParameterError(f"{name} must be 3 numbers, got {len(items)}")
    try:
        a, b, c = float(items[0]), float(items[1]), float(items[2])
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be 3 numbers, got {items!r}") from None
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        raise ParameterError(f"{name} must be finite, got ({a}, {b}, {c})")
    return a, b, c


def position3(position: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Validate a fingertip position (m): finite and within ±`POSITION_LIMIT_M`."""
    x, y, z = vec3("position", position)
    if max(abs(x), abs(y), abs(z)) > POSITION_LIMIT_M:
        raise ParameterError(f"position ({x}, {y}, {z}) m is beyond ±{POSITION_LIMIT_M:g} m")
    return x, y, z


def pose_frame(geometry: Geometry, x: float, y: float, z: float) -> tuple[float, ...]:
    """Cable lengths and unit vectors at P as floats, for the servo-rate functions.

    Returns ``(L1, L2, L3, u1x, u1y, u1z, u2x, u2y, u2z, u3x, u3y, u3z)`` where ``u_i`` is the
    unit vector from P to B_i (the columns of A, eqs. 7-8). Raises `SingularPoseError` on the
    base plane (|y| < `SINGULAR_TOLERANCE_M`), where eq. (10) vanishes.
    """
    if abs(y) < SINGULAR_TOLERANCE_M:
        raise SingularPoseError(
            f"fingertip y = {y:.3g} m is on the base plane y = 0, where the statics Jacobian "
            "is singular (eq. 10)"
        )
    lx, lz = geometry.lx, geometry.lz
    d1x = -lx - x
    d3z = -lz - z
    r2 = y * y
    L1 = math.sqrt(d1x * d1x + r2 + z * z)
    L2 = math.sqrt(x * x + r2 + z * z)
    L3 = math.sqrt(x * x + r2 + d3z * d3z)
    return (
        L1,
        L2,
        L3,
        d1x / L1,
        -y / L1,
        -z / L1,
        -x / L2,
        -y / L2,
        -z / L2,
        -x / L3,
        -y / L3,
        d3z / L3,
    )


def tensions_closed_form(
    geometry: Geometry,
    x: Any,
    y: Any,
    z: Any,
    L1: Any,
    L2: Any,
    L3: Any,
    fx: Any,
    fy: Any,
    fz: Any,
) -> tuple[Any, Any, Any]:
    """Eq. (13): T = A^-1 F written out with eq. (12), N.

    The one implementation of eq. (13): on floats for the servo loop, or on numpy arrays of
    matching shape (every argument broadcast) for workspace maps.
    """
    lx, lz = geometry.lx, geometry.lz
    t1 = L1 * (-fx + x * fy / y) / lx
    t2 = L2 * (fx / lx - (lz * x + lx * z + lx * lz) * fy / (lx * lz * y) + fz / lz)
    t3 = L3 * (z * fy / y - fz) / lz
    return t1, t2, t3


def _as_points(position: np.ndarray | Sequence[float]) -> np.ndarray:
    p = np.asarray(position, dtype=float)
    if p.shape[-1:] != (3,):
        raise ParameterError(f"position must have shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ParameterError("position must be finite")
    return p


def inverse_kinematics(geometry: Geometry, position: np.ndarray | Sequence[float]) -> np.ndarray:
    """Cable lengths L_i = |B_i - P|, eqs. (1)-(2).

    Args:
        geometry: the base.
        position: fingertip P, shape (3,) or (N, 3), m.

    Returns:
        Lengths (L1, L2, L3), shape (3,) or (N, 3), m.
    """
    p = _as_points(position)
    return np.linalg.norm(geometry.base_points - p[..., None, :], axis=-1)


def forward_kinematics(geometry: Geometry, lengths: np.ndarray | Sequence[float]) -> np.ndarray:
    """Fingertip position from cable lengths, eq. (4), the +y branch.

    Args:
        geometry: the base.
        lengths: cable lengths (L1, L2, L3), shape (3,) or (N, 3), m.

    Returns:
        P = (x, y, z) with y >= 0, same shape, m.

    Raises:
        UnreachableError: a length is negative or non-finite, or the three spheres do not meet;
            the message says by how much they miss (m). Rounding noise within a relative
            1e-12 of L2² is accepted and gives y = 0.
    """
    if getattr(lengths, "ndim", None) == 1 or (
        isinstance(lengths, (tuple, list))
        and not any(isinstance(v, (tuple, list)) for v in lengths)
    ):
        return np.array(_forward_kinematics_1(geometry, lengths))
    L = np.asarray(lengths, dtype=float)
    if L.shape[-1:] != (3,):
        raise UnreachableError(f"lengths must have shape (..., 3), got {L.shape}")
    if not np.all(np.isfinite(L)):
        raise UnreachableError(f"cable lengths must be finite, got {L.tolist()}")
    if np.any(L < 0.0):
        raise UnreachableError(f"cable lengths must be >= 0 m, got {L.tolist()}")
    lx, lz = geometry.lx, geometry.lz
    sq = L * L
    x = (sq[..., 0] - sq[..., 1] - lx * lx) / (2.0 * lx)
    z = (sq[..., 2] - sq[..., 1] - lz * lz) / (2.0 * lz)
    y2 = sq[..., 1] - x * x - z * z
    bad = y2 < -FK_ROUNDING * np.maximum(sq[..., 1], 1.0)
    if np.any(bad):
        index = np.flatnonzero(np.atleast_1d(bad))[0]
        xi, zi = np.atleast_1d(x)[index], np.atleast_1d(z)[index]
        L2 = float(np.atleast_1d(L[..., 1])[index])
        miss = math.hypot(xi, zi) - L2
        raise UnreachableError(
            f"cable lengths {np.atleast_2d(L)[index].tolist()} m are unreachable: the three "
            f"spheres miss each other by {miss:.3g} m (L2 = {L2:.6g} m is shorter than the "
            f"{math.hypot(xi, zi):.6g} m that cables 1 and 3 require)"
        )
    y = np.sqrt(np.maximum(y2, 0.0))
    return np.stack([x, y, z], axis=-1)


def _forward_kinematics_1(
    geometry: Geometry, lengths: Sequence[float] | np.ndarray
) -> tuple[float, float, float]:
    """Eq. (4) for one set of lengths, on floats (the servo loop calls this every tick)."""
    try:
        L1, L2, L3 = vec3("cable lengths", lengths)
    except ValueError as exc:
        raise UnreachableError(str(exc)) from None
    if L1 < 0.0 or L2 < 0.0 or L3 < 0.0:
        raise UnreachableError(f"cable lengths must be >= 0 m, got {[L1, L2, L3]}")
    lx, lz = geometry.lx, geometry.lz
    sq2 = L2 * L2
    x = (L1 * L1 - sq2 - lx * lx) / (2.0 * lx)
    z = (L3 * L3 - sq2 - lz * lz) / (2.0 * lz)
    y2 = sq2 - x * x - z * z
    if y2 < 0.0:
        if y2 < -FK_ROUNDING * max(sq2, 1.0):
            reach = math.hypot(x, z)
            raise UnreachableError(
                f"cable lengths {[L1, L2, L3]} m are unreachable: the three spheres miss each "
                f"other by {reach - L2:.3g} m (L2 = {L2:.6g} m is shorter than the "
                f"{reach:.6g} m that cables 1 and 3 require)"
            )
        y2 = 0.0
    return x, math.sqrt(y2), z


def statics_jacobian(geometry: Geometry, position: np.ndarray | Sequence[float]) -> np.ndarray:
    """The statics Jacobian A of eqs. (7)-(8): F = A T (eq. 6).

    Args:
        position: fingertip P, shape (3,) or (N, 3), m.

    Returns:
        A, shape (3, 3) or (N, 3, 3); column i is the unit vector from P to B_i.

    Raises:
        SingularPoseError: P coincides with a base point (a cable of zero length).
    """
    p = _as_points(position)
    d = geometry.base_points - p[..., None, :]  # (..., cable, xyz)
    lengths = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(lengths < SINGULAR_TOLERANCE_M):
        raise SingularPoseError("fingertip coincides with a base point: a cable has no direction")
    return np.swapaxes(d / lengths, -1, -2)


def jacobian_determinant(geometry: Geometry, position: np.ndarray | Sequence[float]) -> np.ndarray:
    """det A = -Lx Lz y / (L1 L2 L3), eq. (10); zero exactly on the base plane y = 0.

    Args:
        position: shape (3,) or (N, 3), m. Returns a float or shape (N,) array.
    """
    p = _as_points(position)
    L = inverse_kinematics(geometry, p)
    return -geometry.lx * geometry.lz * p[..., 1] / np.prod(L, axis=-1)


def velocity_jacobian(geometry: Geometry, position: np.ndarray | Sequence[float]) -> np.ndarray:
    """J = -A^T, eq. (9), shape (3, 3) or (N, 3, 3).

    Since L_i = |B_i - P|, dL_i/dP = -u_i^T, so J maps the fingertip velocity to the cable
    length rates: dL/dt = J dP/dt (m/s). The paper prints the mapping the other way round
    (dX/dt = J dL/dt); the inverse, ``-inv(A).T``, is what maps cable rates to fingertip
    velocity (used for the encoder resolution in `HardwareSpec.position_resolution`).
    """
    return -np.swapaxes(statics_jacobian(geometry, position), -1, -2)


def cable_tensions(
    geometry: Geometry,
    position: Sequence[float] | np.ndarray,
    force: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Cable tensions T = A^-1 F for a desired fingertip force, the closed form of eq. (13).

    Args:
        position: fingertip P, (3,), m.
        force: desired force F_r on the fingertip, (3,), N.

    Returns:
        T = (t1, t2, t3), N. Negative entries mean the force cannot be rendered.

    Raises:
        SingularPoseError: P on the base plane y = 0 (within `SINGULAR_TOLERANCE_M`).
        ValueError: non-finite or malformed input.
    """
    x, y, z = position3(position)
    fx, fy, fz = vec3("force", force)
    L1, L2, L3 = pose_frame(geometry, x, y, z)[:3]
    return np.array(tensions_closed_form(geometry, x, y, z, L1, L2, L3, fx, fy, fz))


@dataclass(frozen=True, slots=True)
class ForceCheck:
    """Verdict of `check_force` on one desired force at one pose.

    Attributes:
        feasible: all tensions inside the limits (with no limits: all tensions > 0).
        tensions: T = A^-1 F, (3,), N (eq. 13).
        L: signed distance from P along the force direction to the plane y = 0, m (eq. 16);
            NaN when the force is parallel to that plane or zero.
        x0, z0: the intersection point P_int = (x0, 0, z0), m (eq. 17); NaN as for L.
        projection_feasible: the paper's verdict, eq. (20), with strict inequalities.
        below_min: cables (1-based) whose tension is below t_min (with no limits: <= 0).
        above_max: cables (1-based) whose tension is above t_max (never with no limits).
        limits: the limits checked against, or None for the paper's test.
    """

    feasible: bool
    tensions: np.ndarray
    L: float
    x0: float
    z0: float
    projection_feasible: bool
    below_min: tuple[int, ...]
    above_max: tuple[int, ...]
    limits: TensionLimits | None

    @property
    def projection_point(self) -> np.ndarray:
        """P_int = (x0, 0, z0), m."""
        return np.array([self.x0, 0.0, self.z0])

    @property
    def reason(self) -> str:
        """Why the force cannot be rendered, for people; empty when feasible."""
        if self.feasible:
            return ""
        t_min = self.limits.t_min if self.limits else 0.0
        parts = [
            f"cable {i} needs {self.tensions[i - 1]:.3f} N, below t_min = {t_min:.3f} N"
            for i in self.below_min
        ]
        parts += [
            f"cable {i} needs {self.tensions[i - 1]:.3f} N, above t_max = {self.limits.t_max:.3f} N"
            for i in self.above_max
            if self.limits is not None
        ]
        if not self.L > 0.0:
            parts.append("the force points away from the base (L <= 0, eq. 20)")
        elif not self.projection_feasible:
            parts.append("its line meets y = 0 outside the base triangle B1B2B3")
        return "; ".join(parts)


def check_force(
    geometry: Geometry,
    position: Sequence[float] | np.ndarray,
    force: Sequence[float] | np.ndarray,
    limits: TensionLimits | None = None,
) -> ForceCheck:
    """Can the TCHI render ``force`` at ``position``?

    Computes the tensions of eq. (13) and the paper's projection test, eqs. (14)-(20): the line
    from P along F must meet the plane y = 0 in front of P (L > 0) inside triangle B1B2B3.

    Args:
        position: fingertip P, (3,), m (y != 0).
        force: desired force, (3,), N.
        limits: with None, the paper's test (all tensions > 0, no upper bound); the two
            verdicts then agree away from the boundary. With limits, feasible means
            t_min <= t_i <= t_max for every cable.

    Raises:
        SingularPoseError: P on the base plane.
        ValueError: non-finite or malformed input.
    """
    x, y, z = position3(position)
    fx, fy, fz = vec3("force", force)
    L1, L2, L3 = pose_frame(geometry, x, y, z)[:3]
    t = tensions_closed_form(geometry, x, y, z, L1, L2, L3, fx, fy, fz)
    if limits is None:
        below = tuple(i + 1 for i in range(3) if not t[i] > 0.0)
        above: tuple[int, ...] = ()
    else:
        below = tuple(i + 1 for i in range(3) if t[i] < limits.t_min)
        above = tuple(i + 1 for i in range(3) if t[i] > limits.t_max)
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if norm > 0.0 and fy != 0.0:
        length = -y * norm / fy  # eq. (16) with the unit vector of eq. (14)
        x0 = x + length * fx / norm  # eq. (17)
        z0 = z + length * fz / norm
        lx, lz = geometry.lx, geometry.lz
        projection = length > 0.0 and x0 < 0.0 and -lz / lx * x0 - lz < z0 < 0.0  # eq. (20)
    else:
        length = x0 = z0 = math.nan
        projection = False
    return ForceCheck(
        feasible=not below and not above,
        tensions=np.array(t),
        L=length,
        x0=x0,
        z0=z0,
        projection_feasible=projection,
        below_min=below,
        above_max=above,
        limits=limits,
    )


@dataclass(frozen=True)
class ForceSet:
    """The available force set A·[t_min, t_max]^3 at one pose: a parallelepiped (N).

    Attributes:
        jacobian: A, (3, 3).
        limits: the tension box.
        vertices: (8, 3) forces A·v for v in {t_min, t_max}^3; row k has cable i at t_max
            when bit i of k is set (row 0 is the bias force, row 7 all cables at t_max).
        bias: A·(t_min, t_min, t_min), the force felt in free space when t_min > 0, (3,).
        facet_normals: (3, 3); row i is the unit normal n_i = u_j × u_k / |u_j × u_k| of the
            facet pair where cable i is at a bound.
        facet_scale: (3,) |det A| / |u_j × u_k|: newtons of distance per newton of t_i.
        inscribed_radius: radius of the largest ball of forces inside the set, N.
    """

    jacobian: np.ndarray
    limits: TensionLimits
    vertices: np.ndarray
    bias: np.ndarray
    facet_normals: np.ndarray
    facet_scale: np.ndarray
    inscribed_radius: float

    @property
    def centre(self) -> np.ndarray:
        """A·(t_min + t_max)/2·(1, 1, 1), the centre of the set (N)."""
        return self.vertices.mean(axis=0)

    def margin(self, force: np.ndarray | Sequence[float]) -> np.ndarray | float:
        """Capacity margin: signed distance (N) from ``force`` to the nearest facet plane.

        Positive inside the set (the exact distance to its boundary), negative outside.
        ``force`` has shape (3,) or (N, 3); returns a float or shape (N,).
        """
        f = np.asarray(force, dtype=float)
        t = np.linalg.solve(self.jacobian, f.reshape(-1, 3).T).T  # (N, 3)
        slack = np.minimum(t - self.limits.t_min, self.limits.t_max - t) * self.facet_scale
        m = slack.min(axis=-1)
        return float(m[0]) if f.ndim == 1 else m


def inscribed_radius(
    abs_det: float | np.ndarray, cross_norms: np.ndarray, limits: TensionLimits
) -> float | np.ndarray:
    """Radius (N) of the largest ball of forces inside the available force set.

    The set A·[t_min, t_max]^3 is a parallelepiped; its facet pair where cable i is at a bound
    lies |det A| / |u_j x u_k| newtons apart per newton of t_i, so the inscribed ball has radius
    (t_max - t_min)/2 · |det A| / max_i |u_j x u_k|.

    Args:
        abs_det: |det A| (eq. 10), scalar or (N,).
        cross_norms: |u_j x u_k| for the three facet pairs, (3,) or (N, 3).
    """
    span = limits.t_max - limits.t_min
    return 0.5 * span * abs_det / np.max(cross_norms, axis=-1)


_BOX_CORNERS = np.array([[(k >> i) & 1 for i in range(3)] for k in range(8)], dtype=float)


def available_force_set(
    geometry: Geometry, position: Sequence[float] | np.ndarray, limits: TensionLimits
) -> ForceSet:
    """The set of forces the TCHI can render at ``position`` within ``limits``.

    Args:
        position: fingertip P, (3,), m, off the base plane.
        limits: the tension box.

    Raises:
        SingularPoseError: P on the base plane y = 0, where the set is flat.
    """
    x, y, z = position3(position)
    pose_frame(geometry, x, y, z)  # raises on the base plane
    A = statics_jacobian(geometry, (x, y, z))
    span = limits.t_max - limits.t_min
    tensions = limits.t_min + span * _BOX_CORNERS
    vertices = tensions @ A.T
    u = A.T  # rows are u1, u2, u3
    cross = np.array([np.cross(u[1], u[2]), np.cross(u[2], u[0]), np.cross(u[0], u[1])])
    cross_norm = np.linalg.norm(cross, axis=1)
    abs_det = abs(float(np.linalg.det(A)))
    return ForceSet(
        jacobian=A,
        limits=limits,
        vertices=vertices,
        bias=vertices[0].copy(),
        facet_normals=cross / cross_norm[:, None],
        facet_scale=abs_det / cross_norm,
        inscribed_radius=float(inscribed_radius(abs_det, cross_norm, limits)),
    )
