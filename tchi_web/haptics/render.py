"""Haptic rendering: a virtual proxy (god-object) on triangle meshes, tissue, planes and corners.

`ProxyMesh` is the god-object of Zilles & Salisbury (1995) with the force shading of Ruspini et
al. (1997): the proxy follows the device point through free space, stops on the first face its
path enters, and is then held on the surface, constrained by up to three face planes at once,
as close to the device point as those planes allow. Because the proxy never crosses a face, a
thin part (a spinous process, a sheet) cannot be popped through however far the finger pushes.
The force is a spring from the device point to the proxy along the (shaded) normal, plus a
tangential spring limited by a Coulomb friction cone (static and dynamic), plus normal damping.

`Tissue` makes the normal force layered: soft and nonlinear near the skin, stiffening as the
remaining soft tissue over the bone thins, and bone-hard at the bone. `PlaneWall` and `Corner`
are the paper's virtual wall and corner with a polynomial force ramp up to a maximum force.

Every object's ``step(x, v)`` takes the device point x (m) and its velocity v (m/s) as floats and
returns a `Contact`; all of it runs on Python floats, for a servo loop at 1-10 kHz.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from tchi_web.core import ParameterError, Vec3, VecLike
from tchi_web.haptics.mesh import ON_FACE_M, MeshIndex

__all__ = [
    "DEFAULT_MATERIAL",
    "Contact",
    "Corner",
    "Friction",
    "Material",
    "PlaneWall",
    "ProxyMesh",
    "Ramp",
    "Region",
    "Tissue",
    "another_finger",
]

TOUCH_EPS_M = 1e-12
"""A goal closer than this to the device point (m) is a touch-down at rest, not a contact."""
ON_EDGE = 1e-9
"""A barycentric weight this small (dimensionless) puts the proxy on the opposite edge."""
LIFT_M = 1e-7
"""The proxy is kept this far (m) outside its faces, so a path never starts on a vertex."""
RELAXATION_S = 0.15
"""Boggy tissue's relaxation time τ (its Maxwell arm's damper over its spring), s."""


@dataclass(frozen=True, kw_only=True)
class Friction:
    """Coulomb friction at the proxy: ``static`` >= ``dynamic`` >= 0 (dimensionless)."""

    static: float = 0.0
    dynamic: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.dynamic <= self.static) or not math.isfinite(self.static):
            raise ParameterError(
                f"friction needs 0 <= dynamic <= static, got static={self.static}, "
                f"dynamic={self.dynamic}"
            )


@dataclass(frozen=True, kw_only=True)
class Material:
    """How a mesh object feels: the one set of defaults of `ProxyMesh` and of scene files.

    Attributes:
        stiffness: spring between device point and proxy, N/m.
        damping: normal damping in contact, N·s/m.
        friction: Coulomb friction at the proxy.
        shading: interpolate normals over each face for the force direction.
        crease_angle_deg: shading does not smooth across edges sharper than this, degrees.
        max_force: cap on the normal force, N.
    """

    stiffness: float = 800.0
    damping: float = 0.5
    friction: Friction = field(default_factory=Friction)
    shading: bool = True
    crease_angle_deg: float = 30.0
    max_force: float = 15.0

    def as_kwargs(self) -> dict:
        """The fields as keyword arguments of `ProxyMesh`."""
        return {
            f: getattr(self, f)
            for f in (
                "stiffness",
                "damping",
                "friction",
                "shading",
                "crease_angle_deg",
                "max_force",
            )
        }


DEFAULT_MATERIAL = Material()


@dataclass(frozen=True, kw_only=True)
class Ramp:
    """The paper's force ramp: F(d) = min(max_force, sum_i coefficients[i] d^(i+1)), N.

    ``coefficients`` are in N/m, N/m², N/m³...; d is the penetration depth, m.
    """

    coefficients: tuple[float, ...] = (300.0, 0.0, 2.0e6)
    max_force: float = 10.0

    def __post_init__(self) -> None:
        if not self.coefficients or any(not math.isfinite(c) or c < 0 for c in self.coefficients):
            raise ParameterError(
                f"ramp coefficients must be finite and >= 0, got {self.coefficients}"
            )
        if not (math.isfinite(self.max_force) and self.max_force > 0):
            raise ParameterError(f"ramp max_force must be > 0 N, got {self.max_force}")

    def __call__(self, depth: float) -> float:
        """Force magnitude, N, at penetration ``depth`` (m, >= 0)."""
        force, power = 0.0, depth
        for c in self.coefficients:
            force += c * power
            power *= depth
        return min(force, self.max_force)

    def slope(self, depth: float) -> float:
        """dF/dd at ``depth`` (m) below saturation, N/m: sum_i (i+1)·c_i·d^i (nondecreasing in
        d, the coefficients being >= 0)."""
        return sum((i + 1) * c * depth**i for i, c in enumerate(self.coefficients))

    def saturation_depth(self) -> float:
        """The depth at which the ramp reaches ``max_force``, m (bisection to 1e-15 m)."""
        lo, hi = 0.0, 1e-3
        while self(hi) < self.max_force and hi < 1.0:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self(mid) < self.max_force else (lo, mid)
        return lo


@dataclass(frozen=True, kw_only=True)
class Tissue:
    """Layered soft tissue over bone (normal force against penetration depth).

    F(d, h) = c·k_skin·d·(1 + nonlinearity·d / max(h - d, bone_margin))
              + k_bone·max(0, d - (h - bone_margin)),
    with d the depth under the skin (m), h the bone depth under the skin there (m) and c the
    local compliance factor (1 normally, see `Region`). The first term is soft near the skin and
    stiffens as the tissue left over the bone thins; the second is the bone. F is continuous and
    increasing in d, and continuous in h.

    Attributes:
        skin_stiffness: k_skin, N/m.
        nonlinearity: dimensionless gain of the thinning term.
        bone_stiffness: k_bone, N/m.
        bone_margin: tissue thickness at which bone takes over, m.
        skin_layer: depth reported as "skin" before "tissue", m.
    """

    skin_stiffness: float = 125.0
    nonlinearity: float = 2.0
    bone_stiffness: float = 3000.0
    bone_margin: float = 0.001
    skin_layer: float = 0.002

    def __post_init__(self) -> None:
        for name in (
            "skin_stiffness",
            "nonlinearity",
            "bone_stiffness",
            "bone_margin",
            "skin_layer",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0 or (name == "bone_margin" and value == 0):
                raise ParameterError(f"tissue {name} must be a finite number > 0, got {value}")

    def force(self, depth: float, bone_depth: float, factor: float) -> tuple[float, str]:
        """Normal force (N) and layer name at ``depth`` (m) with bone at ``bone_depth`` (m)."""
        onset = bone_depth - self.bone_margin
        remaining = max(bone_depth - depth, self.bone_margin)
        soft = factor * self.skin_stiffness * depth * (1.0 + self.nonlinearity * depth / remaining)
        if depth > onset:
            return soft + self.bone_stiffness * (depth - onset), "bone"
        return soft, "skin" if depth < self.skin_layer else "tissue"

    def forces(self, depth: ArrayLike, bone_depth: ArrayLike, factor: float = 1.0) -> np.ndarray:
        """`force` over arrays: the normal force (N) at ``depth`` with bone at ``bone_depth``
        (m, arrays of one shape)."""
        d = np.asarray(depth, dtype=float)
        h = np.asarray(bone_depth, dtype=float)
        rest = np.maximum(h - d, self.bone_margin)
        soft = factor * self.skin_stiffness * d * (1.0 + self.nonlinearity * d / rest)
        return soft + self.bone_stiffness * np.maximum(0.0, d - (h - self.bone_margin))

    def slope(self, depth: ArrayLike, bone_depth: ArrayLike, factor: float = 1.0) -> np.ndarray:
        """dF/dd, N/m, at ``depth`` with bone at ``bone_depth`` (m, arrays of one shape): over
        the tissue c·k_skin·(1 + a·d(2h - d)/(h - d)²), past the bone's onset
        c·k_skin·(1 + 2a·d/bone_margin) + k_bone (the left derivative at the onset). It
        increases with depth."""
        d = np.asarray(depth, dtype=float)
        h = np.asarray(bone_depth, dtype=float)
        k, a, m = factor * self.skin_stiffness, self.nonlinearity, self.bone_margin
        over = d > h - m
        rest = np.where(over, m, h - d)
        tissue = k * (1.0 + a * d * (2.0 * h - d) / rest**2)
        bone = k * (1.0 + 2.0 * a * d / m) + self.bone_stiffness
        return np.where(over, bone, tissue)

    def depth_at(self, force_n: float, bone_depth: ArrayLike, factor: float = 1.0) -> np.ndarray:
        """The depth (m) at which the normal force reaches ``force_n`` with bone at
        ``bone_depth`` (m, any shape), by bisection to 1e-12 m (F increases with depth)."""
        h = np.asarray(bone_depth, dtype=float)
        lo, hi = np.zeros_like(h), np.full_like(h, 1.0)
        for _ in range(42):
            mid = 0.5 * (lo + hi)
            below = self.forces(mid, h, factor) < force_n
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        return lo


@dataclass(frozen=True, kw_only=True)
class Region:
    """A region where the tissue differs (the training's abnormal compliance, or a finding of
    a diagnostic exam), by a weight w that blends smoothly (raised cosine) from 1 at ``centre``
    (m) to 0 at ``radius`` (m), so the force stays continuous across its edge:

    - ``factor``: the soft tissue's stiffness × (1 + (factor - 1)·w);
    - ``spring_factor``: the whole force, the soft tissue's and the bone's, × (1 + (spring_factor
      - 1)·w): a segment that yields less in its spring test;
    - ``maxwell_n_per_m``: boggy tissue, a standard linear solid (the Zener model, as
      Fung 1993, *Biomechanics: mechanical properties of living tissues*, ch. 2, uses it for
      soft tissue): beside the tissue's elastic force a Maxwell arm, a spring of
      maxwell·w N/m in series with a damper of relaxation time `RELAXATION_S`, F_arm =
      k_m·(d - s) with the damper's extension s relaxing towards the depth d
      (ds/dt = (d - s)/τ, integrated backward, which is dissipative). A press takes more force
      than its release gives back (hysteresis) and the tissue never returns more energy than it
      took; at the loop's high frequencies it is only a spring of k_m, so the wall's stability
      bound holds with the tissue's stiffness plus k_m (a damping term, as Hunt-Crossley's,
      would spend the mechanism's own damping b);
    - ``shift_m`` along the unit ``normal``: the skin and the tissue under it displaced by
      shift·w (a segment's transverse process more posterior); it must stay under 0.6 of the
      radius·2/π so that the displaced surface is the same surface, smoothly bent.
    """

    centre: Vec3
    radius: float
    factor: float = 1.0
    spring_factor: float = 1.0
    maxwell_n_per_m: float = 0.0
    shift_m: float = 0.0
    normal: Vec3 = (0.0, 0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ParameterError(f"region radius must be > 0 m, got {self.radius}")
        for name in ("factor", "spring_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"region {name} must be > 0, got {value}")
        if not (math.isfinite(self.maxwell_n_per_m) and self.maxwell_n_per_m >= 0):
            raise ParameterError(f"region maxwell must be >= 0 N/m, got {self.maxwell_n_per_m}")
        if not (
            math.isfinite(self.shift_m) and abs(self.shift_m) * math.pi / 2 < 0.6 * self.radius
        ):
            raise ParameterError(
                f"region shift must be under {0.6 * 2 / math.pi * self.radius:.4f} m for its "
                f"{self.radius} m radius, got {self.shift_m}"
            )
        if self.shift_m != 0.0 and abs(math.hypot(*self.normal) - 1.0) > 1e-6:
            raise ParameterError(f"a shifted region needs a unit normal, got {self.normal}")

    def weight(self, q: VecLike) -> float:
        """1 at the centre, 0 beyond the radius."""
        c = self.centre
        d = math.sqrt((q[0] - c[0]) ** 2 + (q[1] - c[1]) ** 2 + (q[2] - c[2]) ** 2) / self.radius
        return 0.0 if d >= 1.0 else 0.5 * (1.0 + math.cos(math.pi * d))

    def gradient(self, q: VecLike) -> Vec3:
        """The weight's gradient at ``q`` (1/m): -π/(2R)·sin(π d)·(q - c)/|q - c|, d = |q - c|/R."""
        c = self.centre
        dx, dy, dz = q[0] - c[0], q[1] - c[1], q[2] - c[2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        if r <= 0.0 or r >= self.radius:
            return (0.0, 0.0, 0.0)
        g = -math.pi / (2.0 * self.radius) * math.sin(math.pi * r / self.radius) / r
        return (g * dx, g * dy, g * dz)

    def displacement(self, points: ArrayLike) -> np.ndarray:
        """The shift of ``points`` (N, 3) (m): shift·w·normal, (N, 3) m (zeros without one)."""
        q = np.asarray(points, dtype=float).reshape(-1, 3)
        if self.shift_m == 0.0:
            return np.zeros_like(q)
        d = np.linalg.norm(q - np.asarray(self.centre), axis=1) / self.radius
        w = np.where(d < 1.0, 0.5 * (1.0 + np.cos(np.pi * np.minimum(d, 1.0))), 0.0)
        return self.shift_m * w[:, None] * np.asarray(self.normal)[None, :]


@dataclass(slots=True)
class Contact:
    """One object's answer for one servo step.

    Attributes:
        force: desired force on the fingertip, N (3 floats).
        proxy: the proxy position, m (the device point itself when free).
        in_contact: the device point is inside the object.
        depth: penetration depth, m (0 when free).
        layer: what is touched ("skin", "tissue", "bone", "surface", "" when free).
        face: the mesh face under the proxy, -1 for none or non-mesh objects.
    """

    force: Vec3
    proxy: Vec3
    in_contact: bool
    depth: float = 0.0
    layer: str = ""
    face: int = -1


def _free(x: Vec3) -> Contact:
    return Contact((0.0, 0.0, 0.0), x, False)


def _project_half_spaces(x: Vec3, planes: list[tuple[Vec3, float]]) -> Vec3:
    """Closest point to x in the intersection of the half-spaces n·q >= o (up to three).

    The set is convex, so the projection is unique. A single plane's projection that keeps
    the others is optimal (it is optimal for a larger set); otherwise the nearest feasible
    projection onto two planes' line or the three planes' point is.
    """
    tol = ON_FACE_M

    def feasible(q: Vec3) -> bool:
        return all(n[0] * q[0] + n[1] * q[1] + n[2] * q[2] >= o - tol for n, o in planes)

    if feasible(x):
        return x
    for plane in planes:
        n, o = plane
        r = o - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2])
        if r > 0.0:
            q = (x[0] + r * n[0], x[1] + r * n[1], x[2] + r * n[2])
            if feasible(q):
                return q
    best, best_d2 = x, math.inf
    k = len(planes)
    for subset in [(0, 1), (0, 2), (1, 2), (0, 1, 2)] if k == 3 else [(0, 1)] if k == 2 else []:
        q = _project_equalities(x, [planes[i] for i in subset])
        if q is not None and feasible(q):
            d2 = (q[0] - x[0]) ** 2 + (q[1] - x[1]) ** 2 + (q[2] - x[2]) ** 2
            if d2 < best_d2:
                best, best_d2 = q, d2
    return best


def _project_plane(x: Vec3, plane: tuple[Vec3, float]) -> Vec3:
    """Closest point to x on the plane n·q = o (n a unit vector)."""
    n, o = plane
    r = o - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2])
    return x[0] + r * n[0], x[1] + r * n[1], x[2] + r * n[2]


def _project_equalities(x: Vec3, planes: list[tuple[Vec3, float]]) -> Vec3 | None:
    """Closest point to x on the intersection of the planes n·q = o (1 to 3 planes); None when
    two of them are parallel."""
    if len(planes) == 1:
        return _project_plane(x, planes[0])
    r = [o - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2]) for n, o in planes]
    if len(planes) == 2:
        n1, n2 = planes[0][0], planes[1][0]
        c = n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2]
        det = 1.0 - c * c
        if det < 1e-10:
            return None
        a1 = (r[0] - c * r[1]) / det
        a2 = (r[1] - c * r[0]) / det
        return (
            x[0] + a1 * n1[0] + a2 * n2[0],
            x[1] + a1 * n1[1] + a2 * n2[1],
            x[2] + a1 * n1[2] + a2 * n2[2],
        )
    (a, oa), (b, ob), (c, oc) = planes
    # The point where three planes meet (Cramer's rule): q = (oa b×c + ob c×a + oc a×b) / det.
    bc = (b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0])
    det = a[0] * bc[0] + a[1] * bc[1] + a[2] * bc[2]
    if abs(det) < 1e-9:
        return None
    ca = (c[1] * a[2] - c[2] * a[1], c[2] * a[0] - c[0] * a[2], c[0] * a[1] - c[1] * a[0])
    ab = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    return (
        (oa * bc[0] + ob * ca[0] + oc * ab[0]) / det,
        (oa * bc[1] + ob * ca[1] + oc * ab[1]) / det,
        (oa * bc[2] + ob * ca[2] + oc * ab[2]) / det,
    )


class ProxyMesh:
    """God-object rendering of a triangle mesh (see the module docstring).

    Args:
        name: object name, reported in contacts.
        index: the mesh, outward normals.
        stiffness: spring between device point and proxy, N/m (normal force of a rigid mesh
            and the tangential friction spring of every mesh).
        damping: normal damping in contact, N·s/m.
        friction: Coulomb friction.
        shading: interpolate normals over each face for the force direction (smooth facets).
        crease_angle_deg: edges sharper than this (degrees) split the shading normals, so flat
            faces feel flat up to a sharp edge (`MeshIndex.corner_normals`).
        max_force: cap on the normal force, N.
        tissue, bone_depth, regions: layered tissue: the normal force comes from ``tissue``
            with the per-vertex bone depth (V,) (m) interpolated under the proxy, and
            compliance regions scaling the tissue stiffness.
    """

    def __init__(
        self,
        name: str,
        index: MeshIndex,
        *,
        stiffness: float = DEFAULT_MATERIAL.stiffness,
        damping: float = DEFAULT_MATERIAL.damping,
        friction: Friction = DEFAULT_MATERIAL.friction,
        shading: bool = DEFAULT_MATERIAL.shading,
        crease_angle_deg: float = DEFAULT_MATERIAL.crease_angle_deg,
        max_force: float = DEFAULT_MATERIAL.max_force,
        tissue: Tissue | None = None,
        bone_depth: np.ndarray | None = None,
        regions: Sequence[Region] = (),
    ):
        self.name = name
        self.index = index
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        self.friction = friction
        self.shading = shading
        self.crease_angle_deg = float(crease_angle_deg)
        self._corner_normals: list[list[list[float]]] = []
        self._creased: list[list[bool]] = []
        if shading:
            self._corner_normals, self._creased = index.shading_lists(self.crease_angle_deg)
        self.max_force = float(max_force)
        self.tissue = tissue
        self.bone_depth = None if bone_depth is None else np.asarray(bone_depth, float).tolist()
        if tissue is not None and self.bone_depth is None:
            raise ParameterError(f"{name}: tissue rendering needs the bone depth of every vertex")
        self.regions = tuple(regions)
        self.proxy: Vec3 = (math.nan, math.nan, math.nan)
        self.faces: list[int] = []
        self.stuck = False
        self.arm_m = 0.0  # the Maxwell arm's damper extension (boggy tissue), m
        self._dt = 0.0

    @property
    def regions(self) -> tuple[Region, ...]:
        """The tissue's regions (`Region`): compliance, a Maxwell arm and shift."""
        return self._regions

    @regions.setter
    def regions(self, regions: Sequence[Region]) -> None:
        self._regions = tuple(regions)
        self._shifted = tuple(r for r in self._regions if r.shift_m != 0.0)
        self._viscous = tuple(r for r in self._regions if r.maxwell_n_per_m > 0.0)

    def reset(self, x: VecLike) -> None:
        """Put the proxy at x (m), out of contact (the start of a session)."""
        self.proxy = (float(x[0]), float(x[1]), float(x[2]))
        self.faces = []
        self.stuck = False
        self.arm_m = 0.0  # the Maxwell arm's damper extension (boggy tissue), m
        self._dt = 0.0

    def _constrain(self, x: Vec3) -> tuple[Vec3, list[int]]:
        """Move the proxy towards x (m) over the surface; returns the goal and its faces (0-3).

        One rule moves the proxy, in `MeshIndex`'s compiled kernel: it goes only along
        segments cast against every face of the mesh, and stops on the first face its path
        enters (a start on a face's plane, or up to `ON_FACE_M` below it, counts as outside, so
        a touch-down landing a rounding error inside is still caught). The target is then the
        point nearest x in the half-spaces of the faces met: up to three, and only faces that
        make an inner corner with each other (part of one lies outside the other's plane by
        more than `ON_FACE_M`), so concave edges and corners, and parts standing on or crossing
        each other, hold it between them, while a face met at once on a convex edge or vertex
        replaces the last. Leaving its faces' triangles, the proxy walks over a convex edge onto
        the next face, slides off an open border, or is held by a concave neighbour too. When a
        walk comes back to a face it has left, or turns on the spot, x is nearest an edge or
        vertex of the faces met, and the exact nearest point on them and the fan of the nearest
        vertex is the goal. After `MAX_CONSTRAINT_STEPS` casts the proxy stays where it got to.
        """
        return self.index.kernel.constrain(self.proxy, x)

    def step(self, x: Vec3, v: Vec3 = (0.0, 0.0, 0.0), dt_s: float = 0.0) -> Contact:
        """Advance the proxy to the device point x (m) with velocity v (m/s), ``dt_s`` s after
        the last step (0: unknown; boggy tissue's Maxwell arm then holds still). Where regions
        shift the surface (`Region.shift_m`), the proxy runs on the mesh as it is, with x
        brought back by the shift at x, and its contact is moved out by the shift at it."""
        self._dt = dt_s
        c = self._step_shifted(x, v) if self._shifted else self._step(x, v)
        if self._viscous and not c.in_contact:  # off the skin the arm relaxes to rest
            self.arm_m /= 1.0 + dt_s / RELAXATION_S
        return c

    def _step_shifted(self, x: Vec3, v: Vec3) -> Contact:
        d = self._shift(x)
        c = self._step((x[0] - d[0], x[1] - d[1], x[2] - d[2]), v)
        if not c.in_contact and c.face < 0:
            return _free(x)
        p = c.proxy
        e = self._shift(p)
        return Contact(
            c.force, (p[0] + e[0], p[1] + e[1], p[2] + e[2]), c.in_contact, c.depth, c.layer, c.face
        )

    def _shift(self, q: Vec3) -> Vec3:
        """Where the shifted regions move the surface at ``q``, m."""
        sx = sy = sz = 0.0
        for r in self._shifted:
            a = r.shift_m * r.weight(q)
            sx, sy, sz = sx + a * r.normal[0], sy + a * r.normal[1], sz + a * r.normal[2]
        return sx, sy, sz

    def _bent(self, n: Vec3, q: Vec3) -> Vec3:
        """The normal ``n`` of the surface at ``q`` as the shifted regions bend it: a surface
        raised by h along its normal has the normal n - ∇h's part across n (unit)."""
        nx, ny, nz = n
        for r in self._shifted:
            gx, gy, gz = r.gradient(q)
            along = gx * n[0] + gy * n[1] + gz * n[2]
            nx -= r.shift_m * (gx - along * n[0])
            ny -= r.shift_m * (gy - along * n[1])
            nz -= r.shift_m * (gz - along * n[2])
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        return nx / norm, ny / norm, nz / norm

    def _step(self, x: Vec3, v: Vec3) -> Contact:
        if self.proxy[0] != self.proxy[0]:  # NaN: first step
            self.reset(x)
        if self.stuck and self.faces and self.friction.static > 0.0:
            held = self._hold(x, v)
            if held is not None:
                return held
        was_free = not self.faces
        goal, faces = self._constrain(x)
        self.faces = faces
        dx, dy, dz = goal[0] - x[0], goal[1] - x[1], goal[2] - x[2]
        depth = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not faces or depth < TOUCH_EPS_M:
            self.proxy = goal
            self.stuck = bool(faces)  # a fingertip touches down at rest
            return _free(x) if not faces else Contact((0.0, 0.0, 0.0), goal, False, face=faces[-1])
        face = faces[-1]
        n = (dx / depth, dy / depth, dz / depth)
        weights = self._weights(face, goal)
        normal_force, layer = self._normal_force(depth, face, weights, goal)
        proxy = goal
        if was_free:
            self.stuck = True
        elif len(faces) == 1 and self.friction.static > 0.0:
            proxy = self._drag(goal, face, normal_force)
        else:
            self.stuck = False
        return self._contact(x, v, proxy, goal, n, depth, face, weights, normal_force, layer)

    def _weights(self, face: int, q: Vec3) -> Vec3:
        """Barycentric weights of q in ``face``, clipped to the triangle."""
        w0, w1, w2 = self.index.barycentric(face, q)
        w0, w1, w2 = max(w0, 0.0), max(w1, 0.0), max(w2, 0.0)
        total = w0 + w1 + w2 or 1.0
        return w0 / total, w1 / total, w2 / total

    def _contact(self, x, v, proxy, goal, n, depth, face, weights, normal_force, layer) -> Contact:
        """The force: normal force along the (shaded) normal, friction spring, damping."""
        ns = self._shaded_normal(face, weights, n) if self.shading else n
        if self._shifted:
            ns = self._bent(ns, goal)
        vn = v[0] * n[0] + v[1] * n[1] + v[2] * n[2]
        if self._viscous:  # the standard linear solid's Maxwell arm (see `Region`)
            k_arm = sum(r.maxwell_n_per_m * r.weight(goal) for r in self._viscous)
            a = self._dt / RELAXATION_S
            self.arm_m = (self.arm_m + a * depth) / (1.0 + a)
            arm = k_arm * (depth - self.arm_m)
            normal_force = min(max(normal_force + arm, 0.0), self.max_force)
        magnitude = max(normal_force - self.damping * vn, 0.0)
        k = self.stiffness
        tx, ty, tz = proxy[0] - goal[0], proxy[1] - goal[1], proxy[2] - goal[2]
        force = (magnitude * ns[0] + k * tx, magnitude * ns[1] + k * ty, magnitude * ns[2] + k * tz)
        self.proxy = (proxy[0] + LIFT_M * n[0], proxy[1] + LIFT_M * n[1], proxy[2] + LIFT_M * n[2])
        return Contact(force, proxy, True, depth, layer, face)

    def _shaded_normal(self, face: int, weights: Vec3, n: Vec3) -> Vec3:
        """The force direction with shading: the corner normals of ``face`` interpolated at
        barycentric ``weights`` (unit). On a crease (an edge sharper than the crease angle, or
        an open border), or held by more faces than one, the proxy is on a sharp edge or in a
        corner and the force goes straight out along ``n`` (x to the proxy), as unshaded."""
        if len(self.faces) != 1:
            return n
        creased = self._creased[face]
        for k in range(3):
            if weights[k] <= ON_EDGE and creased[k]:
                return n
        a, b, c = self._corner_normals[face]
        w0, w1, w2 = weights
        nx = w0 * a[0] + w1 * b[0] + w2 * c[0]
        ny = w0 * a[1] + w1 * b[1] + w2 * c[1]
        nz = w0 * a[2] + w1 * b[2] + w2 * c[2]
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm < 1e-12:
            f = self.index.face_data[face]
            return f[0], f[1], f[2]
        return nx / norm, ny / norm, nz / norm

    def _hold(self, x: Vec3, v: Vec3) -> Contact | None:
        """The stuck proxy, if x is still inside the static friction cone anchored at it."""
        face = self.faces[-1]
        f = self.index.face_data[face]
        n = (f[0], f[1], f[2])
        dist = n[0] * x[0] + n[1] * x[1] + n[2] * x[2] - f[3]
        if dist >= 0.0:
            return None
        p = self.proxy
        off = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - f[3]
        anchor = (p[0] - off * n[0], p[1] - off * n[1], p[2] - off * n[2])
        if not self.index.contains(face, anchor):
            self.stuck = False
            return None
        foot = (x[0] - dist * n[0], x[1] - dist * n[1], x[2] - dist * n[2])
        stretch = math.dist(anchor, foot)
        weights = self._weights(face, anchor)
        normal_force, layer = self._normal_force(-dist, face, weights, anchor)
        if self.stiffness * stretch > self.friction.static * normal_force:
            self.stuck = False
            return None
        return self._contact(x, v, anchor, foot, n, -dist, face, weights, normal_force, layer)

    def _drag(self, goal: Vec3, face: int, normal_force: float) -> Vec3:
        """Sliding: the proxy trails the goal on the dynamic friction cone, or sticks again.

        The trailing point stays on ``face``; where it would leave the triangle the proxy
        takes the goal (friction resumes on the next face).
        """
        f = self.index.face_data[face]
        p = self.proxy
        off = f[0] * p[0] + f[1] * p[1] + f[2] * p[2] - f[3]
        ps = (p[0] - off * f[0], p[1] - off * f[1], p[2] - off * f[2])  # old proxy on the face
        if not self.index.contains(face, ps):
            self.stuck = False
            return goal
        tx, ty, tz = ps[0] - goal[0], ps[1] - goal[1], ps[2] - goal[2]
        stretch = math.sqrt(tx * tx + ty * ty + tz * tz)
        reach = self.friction.dynamic * normal_force / self.stiffness
        if stretch <= reach:
            self.stuck = True
            return ps
        self.stuck = False
        scale = reach / stretch
        return goal[0] + scale * tx, goal[1] + scale * ty, goal[2] + scale * tz

    def _normal_force(self, depth, face, weights, goal) -> tuple[float, str]:
        if self.tissue is None:
            return min(self.stiffness * depth, self.max_force), "surface"
        i0, i1, i2 = self.index.face_vertices(face)
        bd = self.bone_depth
        assert bd is not None  # checked in __init__: tissue comes with the bone depth
        h = weights[0] * bd[i0] + weights[1] * bd[i1] + weights[2] * bd[i2]
        factor = spring = 1.0
        for region in self._regions:
            weight = region.weight(goal)
            if weight > 0.0:
                factor *= 1.0 + (region.factor - 1.0) * weight
                spring *= 1.0 + (region.spring_factor - 1.0) * weight
        force, layer = self.tissue.force(depth, h, factor)
        return min(spring * force, self.max_force), layer


@dataclass(kw_only=True)
class PlaneWall:
    """An infinite plane wall: free space is where normal·(x - point) > 0.

    Attributes:
        name: object name.
        point: a point on the wall, m. normal: unit normal towards free space.
        ramp: force against depth (the paper's polynomial). damping: N·s/m.
    """

    name: str
    point: Vec3
    normal: Vec3
    ramp: Ramp = field(default_factory=Ramp)
    damping: float = 0.0

    def __post_init__(self) -> None:
        self.normal = _unit(self.normal, f"{self.name} normal")
        self.offset = sum(self.normal[i] * self.point[i] for i in range(3))

    def reset(self, x: VecLike) -> None:
        """Planes keep no state."""

    def step(self, x: Vec3, v: Vec3 = (0.0, 0.0, 0.0)) -> Contact:
        n = self.normal
        depth = self.offset - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2])
        if depth <= 0.0:
            return _free(x)
        vn = v[0] * n[0] + v[1] * n[1] + v[2] * n[2]
        magnitude = max(self.ramp(depth) - self.damping * vn, 0.0)
        proxy = (x[0] + depth * n[0], x[1] + depth * n[1], x[2] + depth * n[2])
        return Contact(
            (magnitude * n[0], magnitude * n[1], magnitude * n[2]), proxy, True, depth, "surface"
        )


@dataclass(kw_only=True)
class Corner:
    """A concave corner of two plane walls; free space is in front of both.

    Each wall pushes with its own ramp of its own depth, so along either wall alone the force is
    that wall's, and in the corner the two add; the proxy is the nearest point in free space.
    """

    name: str
    walls: tuple[PlaneWall, PlaneWall]

    def reset(self, x: VecLike) -> None:
        """Corners keep no state."""

    def step(self, x: Vec3, v: Vec3 = (0.0, 0.0, 0.0)) -> Contact:
        parts = [wall.step(x, v) for wall in self.walls]
        touching = [c for c in parts if c.in_contact]
        if not touching:
            return _free(x)
        force = tuple(sum(c.force[i] for c in parts) for i in range(3))
        planes = [(w.normal, w.offset) for w in self.walls]
        proxy = _project_half_spaces(x, planes)
        depth = math.sqrt(sum((proxy[i] - x[i]) ** 2 for i in range(3)))
        return Contact(force, proxy, True, depth, "surface")  # type: ignore[arg-type]


def _unit(v: VecLike, name: str) -> Vec3:
    norm = math.sqrt(sum(float(c) ** 2 for c in v))
    if len(v) != 3 or not math.isfinite(norm) or norm == 0.0:
        raise ParameterError(f"{name} must be a finite non-zero 3-vector, got {list(v)}")
    return float(v[0]) / norm, float(v[1]) / norm, float(v[2]) / norm


def another_finger(renderer):
    """A renderer for another finger on the same object: a shallow copy, which shares the
    read-only parts (the mesh index, the tissue, the bone depth) and starts its own proxy state
    at its next ``reset``. A renderer with per-finger state must keep it in attributes that
    ``reset`` and ``step`` assign (as `ProxyMesh` does), or define ``__copy__``."""
    return copy.copy(renderer)
