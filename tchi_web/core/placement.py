"""Where a device sits in a scene with several, and how close two devices' cables come.

A scene's coordinates are the **world** frame. Each device's frame {0} (base points
B1 = (-lx, 0, 0), B2 = origin, B3 = (0, 0, -lz), eq. 1) is placed in it by a `Placement`: a turn
``yaw_rad`` about the y axis (the base plane's normal, so every base stays parallel to the
others) and then a shift ``origin_m``. A proper rotation keeps feasibility: a force ``f`` (world)
is renderable at ``p`` (world) exactly when ``placement.to_device_vector(f)`` is renderable at
``placement.to_device(p)``, so each device's filter runs in its own frame unchanged.

Two cable devices in one workspace can touch: a cable of one rubbing a cable or the thimble of
the other. `closest_approach` is that clearance (CASPR's cable-cable interference): the least
distance between any of one device's three cable segments and the other's three segments and
fingertip (a ball of ``fingertip_radius_m``), from `segment_distances`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tchi_web.core.errors import ParameterError
from tchi_web.core.model import Geometry

__all__ = [
    "THIMBLE_RADIUS_M",
    "Approach",
    "Placement",
    "clearance_floats",
    "clearances",
    "closest_approach",
    "device_clearances",
    "segment_distances",
]

THIMBLE_RADIUS_M = 0.011
"""Radius of the thimble at the fingertip, m (a thimble is about 20 mm across)."""


@dataclass(frozen=True)
class Placement:
    """A device's frame {0} in the world: ``p_world = R_y(yaw_rad) p_device + origin_m``.

    Attributes:
        origin_m: where the device's B2 sits in the world, (3,) m.
        yaw_rad: turn of the device about the world's y axis (right-handed), rad.
    """

    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    rotation: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        origin = tuple(float(v) for v in self.origin_m)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ParameterError(f"origin_m must be 3 finite numbers (m), got {self.origin_m!r}")
        if not math.isfinite(float(self.yaw_rad)):
            raise ParameterError(f"yaw_rad must be finite, got {self.yaw_rad!r}")
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        rotation.flags.writeable = False
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "_cs", (c, s))

    # floats, not arrays: the servo tick's few products cost less than numpy's calls
    def vector_to_world(self, v) -> tuple[float, float, float]:
        """One free vector (3 floats) from the device frame to the world."""
        c, s = self._cs  # type: ignore[attr-defined]
        return (c * v[0] + s * v[2], float(v[1]), -s * v[0] + c * v[2])

    def vector_to_device(self, v) -> tuple[float, float, float]:
        """One free vector (3 floats) from the world to the device frame."""
        c, s = self._cs  # type: ignore[attr-defined]
        return (c * v[0] - s * v[2], float(v[1]), s * v[0] + c * v[2])

    def point_to_world(self, p) -> tuple[float, float, float]:
        """One point (3 floats, m) from the device frame to the world."""
        o = self.origin_m
        w = self.vector_to_world(p)
        return (w[0] + o[0], w[1] + o[1], w[2] + o[2])

    def point_to_device(self, p) -> tuple[float, float, float]:
        """One point (3 floats, m) from the world to the device frame."""
        o = self.origin_m
        return self.vector_to_device((p[0] - o[0], p[1] - o[1], p[2] - o[2]))

    @property
    def identity(self) -> bool:
        """The device frame is the world frame (a scene with one device)."""
        return self.yaw_rad == 0.0 and self.origin_m == (0.0, 0.0, 0.0)

    def to_world(self, p_m) -> np.ndarray:
        """Points (..., 3) in the device frame to the world, m."""
        return np.asarray(p_m, float) @ self.rotation.T + np.asarray(self.origin_m)

    def to_device(self, p_m) -> np.ndarray:
        """Points (..., 3) in the world to the device frame, m."""
        return (np.asarray(p_m, float) - np.asarray(self.origin_m)) @ self.rotation

    def to_world_vector(self, v) -> np.ndarray:
        """Free vectors (..., 3) (a force, N) from the device frame to the world."""
        return np.asarray(v, float) @ self.rotation.T

    def to_device_vector(self, v) -> np.ndarray:
        """Free vectors (..., 3) from the world to the device frame."""
        return np.asarray(v, float) @ self.rotation

    def base_points(self, geometry: Geometry) -> np.ndarray:
        """B1, B2, B3 in the world, (3, 3) m."""
        return self.to_world(geometry.base_points)


def segment_distances(p0, p1, q0, q1) -> np.ndarray:
    """Least distance between segments p0-p1 and q0-q1, broadcast over leading axes, m.

    The closest points minimise |p0 + s (p1 - p0) - q0 - t (q1 - q0)| over s, t in [0, 1]: the
    unconstrained stationary point, clamped to the square, with t solved again for the clamped
    s and s again for the clamped t (exact for segments; a zero-length segment is a point).

    Args:
        p0, p1, q0, q1: (..., 3) end points, m.
    Returns:
        (...) distances, m.
    """
    p0, p1, q0, q1 = (np.asarray(a, float) for a in (p0, p1, q0, q1))
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    b = np.einsum("...i,...i", d1, d2)
    c = np.einsum("...i,...i", d1, r)
    f = np.einsum("...i,...i", d2, r)
    tiny = 1e-18
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > tiny * np.maximum(a * e, tiny), (b * f - c * e) / denom, 0.0)
        s = np.clip(s, 0.0, 1.0)
        t = np.where(e > tiny, (b * s + f) / e, 0.0)
        s = np.where(
            t < 0.0,
            np.where(a > tiny, np.clip(-c / a, 0.0, 1.0), 0.0),
            np.where(t > 1.0, np.where(a > tiny, np.clip((b - c) / a, 0.0, 1.0), 0.0), s),
        )
    t = np.clip(t, 0.0, 1.0)
    gap = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.sqrt(np.einsum("...i,...i", gap, gap))


@dataclass(frozen=True)
class Approach:
    """How close two devices come (see `closest_approach`).

    Attributes:
        distance_m: the least distance between a cable of one and a cable of the other, or
            the other's fingertip surface, m (negative: the cable runs inside the thimble).
        between: what is closest, e.g. ``("cable 2", "cable 3")`` or ``("cable 1",
            "fingertip")``, the first of the pair on device A.
    """

    distance_m: float
    between: tuple[str, str]


def closest_approach(
    bases_a, tip_a, bases_b, tip_b, *, fingertip_radius_m: float = THIMBLE_RADIUS_M
) -> Approach:
    """The clearance between device A and device B at one pose, world frame (m).

    Every pair of one cable of A (segment B_i-P_a) and one cable of B, and every cable of each
    against the other's fingertip (a ball of ``fingertip_radius_m`` about P).

    Args:
        bases_a, bases_b: (3, 3) base points in the world, m; tip_a, tip_b: (3,) fingertips, m.
    """
    bases_a, bases_b = np.asarray(bases_a, float), np.asarray(bases_b, float)
    tip_a, tip_b = np.asarray(tip_a, float), np.asarray(tip_b, float)
    cables = segment_distances(
        bases_a[:, None, :], tip_a[None, None, :], bases_b[None, :, :], tip_b[None, None, :]
    )  # (3, 3): cable i of A against cable j of B
    a_on_b = segment_distances(bases_a, tip_a, tip_b, tip_b) - fingertip_radius_m  # (3,)
    b_on_a = segment_distances(bases_b, tip_b, tip_a, tip_a) - fingertip_radius_m
    i, j = np.unravel_index(int(np.argmin(cables)), cables.shape)
    best = Approach(float(cables[i, j]), (f"cable {i + 1}", f"cable {j + 1}"))
    k = int(np.argmin(a_on_b))
    if a_on_b[k] < best.distance_m:
        best = Approach(float(a_on_b[k]), (f"cable {k + 1}", "fingertip"))
    k = int(np.argmin(b_on_a))
    if b_on_a[k] < best.distance_m:
        best = Approach(float(b_on_a[k]), ("fingertip", f"cable {k + 1}"))
    return best


def clearances(
    bases_a, tips_a, bases_b, tips_b, *, fingertip_radius_m: float = THIMBLE_RADIUS_M
) -> np.ndarray:
    """`closest_approach`'s distance for many poses at once: device A's fingertip at each of
    ``tips_a`` with device B's at the matching row of ``tips_b``.

    Args:
        bases_a, bases_b: (3, 3) base points in the world, m.
        tips_a, tips_b: (N, 3) fingertips, m.
    Returns:
        (N,) least distances, m.
    """
    bases_a, bases_b = np.asarray(bases_a, float), np.asarray(bases_b, float)
    tips_a = np.asarray(tips_a, float).reshape(-1, 3)
    tips_b = np.asarray(tips_b, float).reshape(-1, 3)
    a0 = bases_a[None, :, None, :]  # (1, 3, 1, 3): cable i of A
    a1 = tips_a[:, None, None, :]
    b0 = bases_b[None, None, :, :]  # (1, 1, 3, 3): cable j of B
    b1 = tips_b[:, None, None, :]
    cables = segment_distances(a0, a1, b0, b1).reshape(len(tips_a), 9).min(axis=1)
    pa, pb = tips_a[:, None, :], tips_b[:, None, :]
    a_on_b = segment_distances(bases_a[None], pa, pb, pb).min(axis=1) - fingertip_radius_m
    b_on_a = segment_distances(bases_b[None], pb, pa, pa).min(axis=1) - fingertip_radius_m
    return np.minimum(cables, np.minimum(a_on_b, b_on_a))


def _segment_distance(p0, p1, q0, q1) -> float:
    """`segment_distances` for one pair, on floats (the servo tick's few: numpy's calls cost
    more than the arithmetic)."""
    d1 = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
    d2 = (q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2])
    r = (p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2])
    a = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    e = d2[0] * d2[0] + d2[1] * d2[1] + d2[2] * d2[2]
    b = d1[0] * d2[0] + d1[1] * d2[1] + d1[2] * d2[2]
    c = d1[0] * r[0] + d1[1] * r[1] + d1[2] * r[2]
    f = d2[0] * r[0] + d2[1] * r[1] + d2[2] * r[2]
    tiny = 1e-18
    denom = a * e - b * b
    s = (b * f - c * e) / denom if denom > tiny * max(a * e, tiny) else 0.0
    s = min(max(s, 0.0), 1.0)
    t = (b * s + f) / e if e > tiny else 0.0
    if t < 0.0:
        t, s = 0.0, (min(max(-c / a, 0.0), 1.0) if a > tiny else 0.0)
    elif t > 1.0:
        t, s = 1.0, (min(max((b - c) / a, 0.0), 1.0) if a > tiny else 0.0)
    gx = r[0] + s * d1[0] - t * d2[0]
    gy = r[1] + s * d1[1] - t * d2[1]
    gz = r[2] + s * d1[2] - t * d2[2]
    return math.sqrt(gx * gx + gy * gy + gz * gz)


def clearance_floats(
    bases_a, tip_a, bases_b, tip_b, fingertip_radius_m: float = THIMBLE_RADIUS_M
) -> tuple[float, int, int]:
    """`closest_approach` on floats, for the servo tick: (distance m, what on A, what on B),
    a part being a cable's number 1-3 or 0 for the fingertip.

    Args:
        bases_a, bases_b: three base points each (3 floats, world, m); tip_a, tip_b: 3 floats.
    """
    best, part_a, part_b = math.inf, 0, 0
    for i, ba in enumerate(bases_a):
        for j, bb in enumerate(bases_b):
            d = _segment_distance(ba, tip_a, bb, tip_b)
            if d < best:
                best, part_a, part_b = d, i + 1, j + 1
        d = _segment_distance(ba, tip_a, tip_b, tip_b) - fingertip_radius_m
        if d < best:
            best, part_a, part_b = d, i + 1, 0
    for j, bb in enumerate(bases_b):
        d = _segment_distance(bb, tip_b, tip_a, tip_a) - fingertip_radius_m
        if d < best:
            best, part_a, part_b = d, 0, j + 1
    return best, part_a, part_b


def device_clearances(
    bases, tips, fingertip_radius_m: float = THIMBLE_RADIUS_M
) -> tuple[list[float], float, tuple[int, int, int, int]]:
    """Every pair of several devices at one pose (`clearance_floats`), on floats (the servo
    loop runs its compiled twin, ``_servo.clearances``, tested against it).

    Args:
        bases: each device's three base points (floats, world, m); tips: each one's fingertip
            (3 floats, m), or None when it has none yet (it is left out).
    Returns:
        each device's least distance to another's cables and thimble (m, inf when alone),
        the least of all (m), and what was closest: (device i, its part, device j, its part),
        a part being a cable's number 1-3 or 0 for the fingertip.
    """
    each = [math.inf] * len(bases)
    worst, parts = math.inf, (0, 0, 0, 0)
    for i in range(len(bases)):
        for j in range(i + 1, len(bases)):
            if tips[i] is None or tips[j] is None:
                continue
            d, part_i, part_j = clearance_floats(
                bases[i], tips[i], bases[j], tips[j], fingertip_radius_m
            )
            each[i], each[j] = min(each[i], d), min(each[j], d)
            if d < worst:
                worst, parts = d, (i, part_i, j, part_j)
    return each, worst, parts
