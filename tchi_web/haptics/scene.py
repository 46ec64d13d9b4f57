"""Scenes: what the fingertip can touch, read from TOML files, and the haptic pipeline.

A scene file (``scenes/*.toml``) gives the device geometry and limits, the hardware, the objects
(the bundled back, user meshes, plane walls, corners), tissue parameters, compliance regions, the
force-mapping strategy and the fingertip start. `load_scene` validates every key: an unknown
key, a missing file, a wrong type or an out-of-range value raises `SceneError` naming the file,
the key and the problem.

`HapticPipeline.step` is one servo tick of rendering: every object's contact force, summed into
the desired force, then `map_force` with the scene's strategy, giving the rendered force and the
cable tensions (always inside the limits) that a device would get.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np

from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    SingularPoseError,
    Strategy,
    TchiError,
    TensionLimits,
    Vec3,
    VecLike,
    clearances,
    feasible_forces,
    forward_kinematics,
    map_force_floats,
)
from tchi_web.core.extensions import load_entry_points
from tchi_web.core.placement import Placement
from tchi_web.haptics.anatomy import Anatomy
from tchi_web.haptics.findings import KINDS as FINDING_KINDS
from tchi_web.haptics.findings import SEGMENTS, Finding, FindingKind, TenderPoint, placed
from tchi_web.haptics.findings import SIDES as FINDING_SIDES
from tchi_web.haptics.findings import Side as FindingSide
from tchi_web.haptics.objects import (
    OBJECT_TYPES,
    REQUIRED,
    BackObject,
    LoadContext,
    SceneError,
    SceneObject,
    SceneTable,
    checked,
    parse_friction,
)
from tchi_web.haptics.render import (
    DEFAULT_MATERIAL,
    Contact,
    Material,
    ProxyMesh,
    Region,
    Tissue,
    another_finger,
)

__all__ = [
    "CLEARANCE_M",
    "FORCE_BINS",
    "FORCE_BIN_N",
    "SCENES",
    "TOUCH_RADIUS_M",
    "ContactMetrics",
    "ContactTotals",
    "DeviceSlot",
    "HapticPipeline",
    "HapticStep",
    "Scene",
    "SceneError",
    "SceneObject",
    "contact_totals",
    "devices_report",
    "load_scene",
    "pairs_report",
    "render_force",
    "scene_report",
]

SCENES = Path(__file__).resolve().parents[1] / "scenes"
"""The folder of the bundled scene files: package data (in a checkout, a link to ``scenes/``)."""
DEFAULT_START_M = (-0.3, 0.25, -0.3)
"""The fingertip's start when a scene gives none, m."""
DEVICE_NAME = "tchi"
"""The name of a scene's one device when it lists none."""
Side = Literal["all", "left", "right"]
SIDES: tuple[Side, ...] = ("all", "left", "right")
CLEARANCE_M = 0.01
"""The clearance two devices' cables and fingertips keep by default, m ([interference])."""


@dataclass(frozen=True, kw_only=True)
class DeviceSlot:
    """One device of a scene, and every setting it is driven with: its name, where its frame
    {0} sits in the world, its base, hardware, tension limits and force-mapping strategy, and
    its fingertip's start (world, m). A scene without ``[[devices]]`` has one, named
    `DEVICE_NAME`, placed at the world's origin. The one record of a device's settings: a
    scene's own ``geometry``, ``limits``... are its first slot's (`Scene`), and a servo
    process answers an edit with the slot it drives (`tchi_web.devices.process.Effective`)."""

    name: str
    placement: Placement
    geometry: Geometry
    hardware: HardwareSpec
    limits: TensionLimits
    start: np.ndarray
    strategy: Strategy = "nearest"
    explicit: frozenset[str] = frozenset()
    """The ``hardware.*`` and ``limits.*`` keys the scene file sets for it: a live device's own
    record (protocol v1.1's DEVICE_INFO) must match them, and fills in the rest."""
    side: Side = "all"
    """Which of the back's candidate sites this finger palpates: those of the "left" or the
    "right" of the spine, or "all"."""

    def sites(self, anatomy: Anatomy) -> list[str]:
        """The names of the candidate sites this finger palpates."""
        if self.side == "all":
            return list(anatomy.sites)
        return [n for n in anatomy.sites if n.endswith(f" {self.side}")]


@dataclass(kw_only=True)
class Scene:
    """A loaded, validated scene (SI units): what can be touched, and the devices that touch it.

    ``devices`` holds every device's settings (`DeviceSlot`); ``geometry``, ``hardware``,
    ``limits``, ``strategy``, ``start``, ``placement`` and ``explicit`` read its first device's
    (the one device of most scenes, and of a scene's view for one device, `for_device`), and
    `update_device` is the one way to change them. The geometry, the cable lengths and the
    tensions are the device's frame {0}; positions and forces are the world's.
    """

    path: Path | None
    title: str
    objects: list[SceneObject]
    regions: list[Region]
    show_regions: bool
    devices: tuple[DeviceSlot, ...]
    """Every device, in the file's order (one, named `DEVICE_NAME`, when it lists none)."""
    anatomy: Anatomy | None = None
    findings: tuple[Finding, ...] = ()
    """A patient's findings (a case's ``[[findings]]``, `set_findings`), rendered through the
    back's regions beside ``regions``; their tender points are ``tender``."""
    tender: tuple[TenderPoint, ...] = ()
    demo_force: np.ndarray | None = None
    caption: str = ""
    clearance_m: float = CLEARANCE_M
    """The least distance two devices' cables (and fingertips) keep, m; closer is marked."""

    @property
    def device_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.devices)

    @property
    def geometry(self) -> Geometry:
        return self.devices[0].geometry

    @property
    def hardware(self) -> HardwareSpec:
        return self.devices[0].hardware

    @property
    def limits(self) -> TensionLimits:
        return self.devices[0].limits

    @property
    def strategy(self) -> Strategy:
        return self.devices[0].strategy

    @property
    def start(self) -> np.ndarray:
        return self.devices[0].start

    @property
    def placement(self) -> Placement:
        return self.devices[0].placement

    @property
    def explicit(self) -> frozenset[str]:
        return self.devices[0].explicit

    def update_device(self, k: int, **changes: Any) -> DeviceSlot:
        """Device number ``k``'s slot with ``changes`` (`DeviceSlot` fields), in the scene from
        now on; returns it."""
        slot = dataclasses.replace(self.devices[k], **changes)
        self.devices = (*self.devices[:k], slot, *self.devices[k + 1 :])
        return slot

    def for_device(self, name: str) -> Scene:
        """The scene as device ``name`` renders it: that device alone (its settings are the
        view's own), and every object with a renderer of its own (its own proxy on the same
        tissue), so that several fingers touch one scene at once.

        Raises:
            SceneError: no device of that name.
        """
        slots = {d.name: d for d in self.devices}
        if name not in slots:
            raise SceneError(f"no device {name!r} in the scene (its devices: {', '.join(slots)})")
        objects = [copy.copy(o) for o in self.objects]
        for obj in objects:
            obj.renderer = another_finger(obj.renderer)
        return dataclasses.replace(self, devices=(slots[name],), objects=objects)

    def views(self) -> list[Scene]:
        """Every device's `for_device` view, in the scene's order."""
        return [self.for_device(name) for name in self.device_names]

    def set_regions(self, regions) -> None:
        """Replace the compliance regions (`Region`) of every object that takes them (the
        findings' regions stay)."""
        if regions and not any(o.takes_regions for o in self.objects):
            raise SceneError("compliance regions need a back object")
        self.regions = list(regions)
        self._render_regions()

    def set_findings(self, findings: Sequence[Finding]) -> None:
        """Replace the patient's findings: placed on the back (`placed`), their regions join
        the compliance regions of every object that takes them, their tender points are
        ``tender``.

        Raises:
            SceneError: findings without the back.
        """
        if findings and (self.anatomy is None or not any(o.takes_regions for o in self.objects)):
            raise SceneError("findings need a scene with the back")
        self.findings = tuple(findings)
        self.tender = () if self.anatomy is None else placed(self.findings, self.anatomy).tender
        self._render_regions()

    def finding_regions(self) -> tuple[Region, ...]:
        """The findings' regions on the back."""
        if self.anatomy is None or not self.findings:
            return ()
        return placed(self.findings, self.anatomy).regions

    def _render_regions(self) -> None:
        every = (*self.regions, *self.finding_regions())
        for obj in self.objects:
            if obj.takes_regions:
                obj.renderer.regions = every  # type: ignore[attr-defined]

    @property
    def triangles(self) -> int:
        """Triangles of all drawn meshes."""
        return sum(sum(o.triangles().values()) for o in self.objects)

    def contact_feasibility(self, force: float = 2.0) -> dict[str, np.ndarray]:
        """Per mesh vertex: can a contact force of ``force`` N along its outward normal be
        rendered by some device of the scene (each in its own frame, within its limits)?

        Shows a scene author where a student's pushing would be filtered. Returns name -> (V,)
        bool for every mesh object.
        """
        out = {}
        for obj in self.objects:
            index = obj.mesh_index
            if index is None:
                continue
            ok = np.zeros(len(index.vertices), dtype=bool)
            for slot in self.devices:
                pl = slot.placement
                at, forces = (
                    pl.to_device(index.vertices),
                    pl.to_device_vector(index.vertex_normals * force),
                )
                ok |= feasible_forces(slot.geometry, at, forces, slot.limits)
            out[obj.name] = ok
        return out


@dataclass(slots=True, kw_only=True)
class HapticStep:
    """One tick of the pipeline (SI units). Not frozen: a frozen dataclass costs the servo
    tick a microsecond to build; treat it as read-only.

    Attributes:
        t: time, s. position: the fingertip, m.
        proxy: proxy of the deepest contact (the fingertip when free), m.
        desired: the scene's contact force, N. rendered: what the cables render, N.
        tensions: cable tensions, N, inside the limits.
        feasible: the desired force was renderable as it was.
        in_contact: any object touched. depth: deepest penetration, m.
        object, layer: what is touched ("" when free).
        saturated: the cables (1-3) at a limit.
    """

    t: float
    position: Vec3
    proxy: Vec3
    desired: Vec3
    rendered: Vec3
    tensions: Vec3
    feasible: bool
    in_contact: bool
    depth: float = 0.0
    object: str = ""
    layer: str = ""
    saturated: tuple[int, ...] = ()


class HapticPipeline:
    """Contact rendering of a scene followed by the feasibility filter (`map_force`)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._previous: tuple[float, tuple[float, float, float]] | None = None

    def reset(self, position: VecLike) -> None:
        """Start a new session with the fingertip at ``position`` (m)."""
        for obj in self.scene.objects:
            obj.renderer.reset(position)
        self._previous = None

    def contact(self, t: float, x: tuple[float, float, float]) -> tuple[Vec3, Contact | None, str]:
        """Every object's contact at time ``t`` (s), fingertip x (m): (desired force N, deepest
        contact or None, its object's name)."""
        if self._previous is None or t <= self._previous[0]:
            v, dt = (0.0, 0.0, 0.0), 0.0
        else:
            t0, x0 = self._previous
            dt = t - t0
            v = ((x[0] - x0[0]) / dt, (x[1] - x0[1]) / dt, (x[2] - x0[2]) / dt)
        self._previous = (t, x)
        fx = fy = fz = 0.0
        deepest: Contact | None = None
        name = ""
        for obj in self.scene.objects:
            r = obj.renderer  # the tissue keeps a state in time (boggy tissue's arm)
            c = r.step(x, v, dt) if isinstance(r, ProxyMesh) else r.step(x, v)
            if c.in_contact:
                fx += c.force[0]
                fy += c.force[1]
                fz += c.force[2]
                if deepest is None or c.depth > deepest.depth:
                    deepest, name = c, obj.name
        return (fx, fy, fz), deepest, name

    def step(self, t: float, position: VecLike) -> HapticStep:
        """Render one tick at time ``t`` (s) with the fingertip at ``position`` (m)."""
        x = (float(position[0]), float(position[1]), float(position[2]))
        desired, deepest, name = self.contact(t, x)
        return self.map(t, x, desired, deepest, name)

    def map(
        self, t: float, x: Vec3, desired: Vec3, deepest: Contact | None, name: str
    ) -> HapticStep:
        """The feasibility filter of ``desired`` (`render_force`); on the base plane nothing
        can be rendered, and the cables are kept taut at t_min."""
        step = render_force(self.scene, t, x, desired, desired, deepest, name)
        if step is not None:
            return step
        t_min = self.scene.limits.t_min
        return HapticStep(
            t=t,
            position=x,
            proxy=x,
            desired=desired,
            rendered=(0.0, 0.0, 0.0),
            tensions=(t_min, t_min, t_min),
            feasible=False,
            in_contact=deepest is not None,
            saturated=(1, 2, 3),
        )


def render_force(
    scene: Scene,
    t: float,
    x: Vec3,
    desired: Vec3,
    commanded: Vec3,
    deepest: Contact | None,
    name: str,
) -> HapticStep | None:
    """The one feasibility filter of the pipeline and the servo loop: `map_force` (on floats,
    `map_force_floats`, eqs. 9-20) of the force ``commanded`` (N; the servo loop's ramped
    ``desired``) at the fingertip ``x`` (m) with the scene's limits and strategy, tensions
    clamped to the limits; ``desired`` is the scene's force, as recorded. None on the base plane
    y = 0, where no force can be rendered. Positions and forces are the world's; with a
    `Placement` other than the identity (a scene with several devices) the filter runs in the
    device's frame."""
    lim, placement = scene.limits, scene.placement
    at, asked = x, commanded
    if not placement.identity:  # the filter runs in the device's frame {0}
        at, asked = placement.point_to_device(x), placement.vector_to_device(commanded)
    try:
        r, tensions, _, saturated, feasible = map_force_floats(
            scene.geometry, *at, *asked, lim.t_min, lim.t_max, scene.strategy
        )
    except SingularPoseError:
        return None
    if not placement.identity:
        r = placement.vector_to_world(r)
    lo, hi = lim.t_min, lim.t_max
    t1, t2, t3 = tensions
    return HapticStep(
        t=t,
        position=x,
        proxy=x if deepest is None else deepest.proxy,
        desired=desired,
        rendered=(r[0], r[1], r[2]),
        tensions=(min(max(t1, lo), hi), min(max(t2, lo), hi), min(max(t3, lo), hi)),
        feasible=feasible,
        in_contact=deepest is not None,
        depth=0.0 if deepest is None else deepest.depth,
        object=name if deepest is not None else "",
        layer="" if deepest is None else deepest.layer,
        saturated=saturated,
    )


TOUCH_RADIUS_M = 0.015
"""A site counts as touched while the finger is in contact within this distance of it, m."""


RELEASE_SHARE = 0.5
"""A press above a tender point's threshold ends below this share of it."""
FORCE_BIN_N = 0.25
"""The force histogram's bin, N (`ContactTotals.force_hist`)."""
FORCE_BINS = 64
"""Its bins: 0 to 16 N, the last one taking every force above."""
PRESSING_IN_M_S = 1e-4
"""The finger presses in while the penetration grows faster than this, m/s."""


@dataclass(frozen=True)
class ContactTotals:
    """What a finger did over a stretch of ticks (see `ContactMetrics`): path length (m), peak
    and mean rendered force in contact (N), time in contact (s), and per point (by name, only
    the points it reached): time in contact near it (s), time pressing it with at least the
    press force (s), when it was first so pressed (s after the start), the peak force near it
    (N) and how many presses went above its threshold (a tender point's); and the time in
    contact per `FORCE_BIN_N` of force (ticks, `force_hist`); the impulse near each point
    (N·s, `impulse_near`), the time in contact near any point (s, `near_s`), and the depth the
    finger pressed in over the time it did (m and s: `press_speed_m_s`)."""

    path_m: float
    peak_n: float
    mean_force_n: float
    contact_s: float
    touched: dict[str, float]
    pressed: dict[str, float] = field(default_factory=dict)
    first: dict[str, float] = field(default_factory=dict)
    peak_near: dict[str, float] = field(default_factory=dict)
    over: dict[str, int] = field(default_factory=dict)
    force_hist: tuple[int, ...] = ()
    impulse_near: dict[str, float] = field(default_factory=dict)
    near_s: float = 0.0
    pressed_in_m: float = 0.0
    pressing_in_s: float = 0.0

    @property
    def press_speed_m_s(self) -> float | None:
        """The mean speed the finger pressed in: the depth gained over the time it grew, m/s
        (None if it never did)."""
        return self.pressed_in_m / self.pressing_in_s if self.pressing_in_s > 0 else None

    def mean_force_near_n(self, name: str) -> float | None:
        """The mean force while in contact near point ``name``, N (None if never there)."""
        t = self.touched.get(name, 0.0)
        return self.impulse_near.get(name, 0.0) / t if t > 0 else None

    @classmethod
    def combined(cls, each: Sequence[ContactTotals]) -> ContactTotals:
        """Several fingers' figures as one: paths, times and presses added, the highest
        peaks, the earliest first presses, the mean force over all their contact time, the
        histograms added."""
        contact = sum(m.contact_s for m in each)

        def merged(name: str, join) -> dict:
            out: dict = {}
            for m in each:
                for k, v in getattr(m, name).items():
                    out[k] = join(out[k], v) if k in out else v
            return out

        def added(a: float, b: float) -> float:
            return round(a + b, 4)

        bins = max((len(m.force_hist) for m in each), default=0)
        return cls(
            path_m=sum(m.path_m for m in each),
            peak_n=max((m.peak_n for m in each), default=0.0),
            mean_force_n=(
                sum(m.mean_force_n * m.contact_s for m in each) / contact if contact > 0 else 0.0
            ),
            contact_s=contact,
            touched=merged("touched", added),
            pressed=merged("pressed", added),
            first=merged("first", min),
            peak_near=merged("peak_near", max),
            over=merged("over", lambda a, b: a + b),
            force_hist=tuple(
                sum(m.force_hist[k] for m in each if k < len(m.force_hist)) for k in range(bins)
            ),
            impulse_near=merged("impulse_near", added),
            near_s=sum(m.near_s for m in each),
            pressed_in_m=sum(m.pressed_in_m for m in each),
            pressing_in_s=sum(m.pressing_in_s for m in each),
        )

    def median_force_n(self) -> float | None:
        """The median force in contact, N, to the histogram's bin (`force_percentile_n`)."""
        return self.force_percentile_n(50.0)

    def force_percentile_n(self, q: float) -> float | None:
        """The ``q``th percentile of the force in contact (over its ticks), N, to the
        histogram's bin: the centre of the bin where q% of the contact ticks are reached (None
        without contact)."""
        total = sum(self.force_hist)
        if total == 0:
            return None
        seen = 0
        for k, n in enumerate(self.force_hist):
            seen += n
            if 100 * seen >= q * total:
                return (k + 0.5) * FORCE_BIN_N
        return None


class ContactMetrics:
    """What a finger did, accumulated tick by tick (SI units): path length (m), peak and
    time-integrated rendered force in contact (N, N·s), time in contact (s), a histogram of
    the force in contact, and per point (the training's 12 sites, or an exam's segments and
    sides) the time in contact within ``radius_m`` of it, the time pressing it with at least
    ``press_n``, when that first happened, the peak force near it and the presses above its
    ``thresholds`` (a tender point's; a press ends when the force near it falls below
    `RELEASE_SHARE` of it or the finger leaves the skin, so that a trembling press counts once),
    the impulse near it; the time in contact near any point, and the depth gained and the time
    taken over the ticks the penetration grew (faster than `PRESSING_IN_M_S`; from the second
    tick in contact on: the first crossed the skin at an unknown moment).

    The servo loop feeds one from every tick (`tchi_web.devices.servo.ServoLoop.observers`);
    a training session without a loop feeds its own. `reset` starts again (a new trial).

    Args:
        points: (N, 3) m, the points whose dwell time is kept; names: their N names.
        radius_m: a point counts as touched while the proxy is this close to it, m.
        press_n: the force that counts as pressing a point, N.
        thresholds: (N,) each point's tender threshold, N (inf: none).
    """

    def __init__(
        self,
        points: np.ndarray,
        names: list[str],
        radius_m: float,
        *,
        press_n: float = math.inf,
        thresholds: Sequence[float] | None = None,
    ):
        self.names = list(names)
        self.radius_m = float(radius_m)
        # floats, not arrays: a servo tick's few comparisons cost less than numpy's calls
        self._points = [
            (float(x), float(y), float(z)) for x, y, z in np.asarray(points, float).reshape(-1, 3)
        ]
        self._r2 = self.radius_m * self.radius_m
        self.press_n = float(press_n)
        limits = [math.inf] * len(self._points) if thresholds is None else list(thresholds)
        self.thresholds = [float(v) for v in limits]
        self.reset()

    def reset(self) -> None:
        """Start again from nothing."""
        n = len(self._points)
        self.path_m = 0.0
        self.peak_n = 0.0
        self.impulse_ns = 0.0
        self.contact_s = 0.0
        self.touched = [0.0] * n  # s, per point
        self.pressed = [0.0] * n  # s, per point
        self.first = [math.nan] * n  # s after the start, per point
        self.peak_near = [0.0] * n  # N, per point
        self.over = [0] * n  # presses, per point
        self.force_hist = [0] * FORCE_BINS
        self.impulse_near = [0.0] * n  # N·s, per point
        self.near_s = 0.0
        self.pressed_in_m = 0.0
        self.pressing_in_s = 0.0
        self._depth: float | None = None  # m, the last tick's penetration (None: off the skin)
        self._above = [False] * n
        self._last: tuple[float, Vec3] | None = None
        self._t0: float | None = None

    def observe(self, t: float, step: HapticStep) -> None:
        """One rendered tick at time ``t`` (s)."""
        x = step.position
        last = self._last
        self._last = (t, x)
        if self._t0 is None:
            self._t0 = t
        if last is None:
            return
        dt = t - last[0]
        if dt <= 0.0:
            return
        x0 = last[1]
        self.path_m += math.sqrt((x[0] - x0[0]) ** 2 + (x[1] - x0[1]) ** 2 + (x[2] - x0[2]) ** 2)
        if not step.in_contact:
            self._depth = None
            if any(self._above):
                self._above = [False] * len(self._above)
            return
        if self._depth is not None:  # the tick that reaches the skin crossed it unseen
            gained = step.depth - self._depth
            if gained > PRESSING_IN_M_S * dt:
                self.pressed_in_m += gained
                self.pressing_in_s += dt
        self._depth = step.depth
        r = step.rendered
        f = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        self.peak_n = max(self.peak_n, f)
        self.impulse_ns += f * dt
        self.contact_s += dt
        self.force_hist[min(int(f / FORCE_BIN_N), FORCE_BINS - 1)] += 1
        px, py, pz = step.proxy
        r2 = self._r2
        near = False
        for i, (sx, sy, sz) in enumerate(self._points):
            d2 = (sx - px) ** 2
            if d2 < r2:
                d2 += (sy - py) ** 2 + (sz - pz) ** 2
            if d2 >= r2:
                continue
            near = True
            self.touched[i] += dt
            self.impulse_near[i] += f * dt
            if f >= self.press_n:
                self.pressed[i] += dt
                if self.first[i] != self.first[i]:  # NaN: the first press
                    self.first[i] = t - self._t0
            if f > self.peak_near[i]:
                self.peak_near[i] = f
            threshold = self.thresholds[i]
            if f > threshold and not self._above[i]:
                self.over[i] += 1
                self._above[i] = True
            elif f < RELEASE_SHARE * threshold:
                self._above[i] = False
        if near:
            self.near_s += dt

    def totals(self) -> ContactTotals:
        """What has been accumulated since the last `reset`."""
        return contact_totals(
            self.path_m,
            self.peak_n,
            self.impulse_ns,
            self.contact_s,
            self.names,
            self.touched,
            pressed=self.pressed,
            first=self.first,
            peak_near=self.peak_near,
            over=self.over,
            force_hist=self.force_hist,
            impulse_near=self.impulse_near,
            near_s=self.near_s,
            pressed_in_m=self.pressed_in_m,
            pressing_in_s=self.pressing_in_s,
        )


def contact_totals(
    path_m: float,
    peak_n: float,
    impulse_ns: float,
    contact_s: float,
    names: list[str],
    touched: Sequence[float],
    *,
    pressed: Sequence[float] = (),
    first: Sequence[float] = (),
    peak_near: Sequence[float] = (),
    over: Sequence[int] = (),
    force_hist: Sequence[int] = (),
    impulse_near: Sequence[float] = (),
    near_s: float = 0.0,
    pressed_in_m: float = 0.0,
    pressing_in_s: float = 0.0,
) -> ContactTotals:
    """`ContactTotals` from accumulated sums (those of `ContactMetrics`, or a servo process's
    published copy of them); a point's entries are kept only where it was reached."""

    def named(values: Sequence[float], digits: int = 4) -> dict[str, float]:
        return {
            n: round(float(v), digits)
            for n, v in zip(names, values, strict=False)
            if v > 0 and math.isfinite(v)
        }

    return ContactTotals(
        path_m=float(path_m),
        peak_n=float(peak_n),
        mean_force_n=float(impulse_ns / contact_s) if contact_s > 0 else 0.0,
        contact_s=float(contact_s),
        touched=named(touched),
        pressed=named(pressed),
        first={n: round(float(v), 4) for n, v in zip(names, first, strict=False) if v == v},
        peak_near=named(peak_near),
        over={n: int(v) for n, v in zip(names, over, strict=False) if v > 0},
        force_hist=tuple(int(v) for v in force_hist),
        impulse_near=named(impulse_near, 6),
        near_s=float(near_s),
        pressed_in_m=float(pressed_in_m),
        pressing_in_s=float(pressing_in_s),
    )


def scene_report(scene: Scene, force_n: float = 2.0) -> dict[str, Any]:
    """A scene summarised, as ``tchi-web inspect --json`` prints it: device, limits, strategy,
    each object (triangles touched and drawn, the share of its vertices where a push of
    ``force_n`` N along the normal is renderable, its mesh report), landmarks, candidate sites,
    regions and the start (SI units)."""
    feasibility = scene.contact_feasibility(force_n)
    objects = []
    for obj in scene.objects:
        index = obj.mesh_index
        entry: dict = {
            "name": obj.name,
            "type": obj.type,
            "touched_triangles": 0 if index is None else len(index.faces),
            "drawn_triangles": obj.triangles(),
        }
        if obj.name in feasibility:
            entry["contact_feasible_share"] = float(feasibility[obj.name].mean())
        report = getattr(obj, "report", None)
        if report is not None:
            entry["mesh"] = {**dataclasses.asdict(report), "summary": report.describe()}
        objects.append(entry)
    landmarks = {}
    sites = {}
    if scene.anatomy is not None:
        landmarks = {
            k: {"bone": v["bone"], "skin": v["skin"], "normal": v["normal"]}
            for k, v in scene.anatomy.landmarks.items()
        }
        sites = {
            k: {"skin": v["skin"], "normal": v["normal"]} for k, v in scene.anatomy.sites.items()
        }
    return {
        "scene": str(scene.path),
        "title": scene.title,
        "devices": devices_report(scene, force_n),
        "pairs": pairs_report(scene),
        "geometry": {"lx": scene.geometry.lx, "lz": scene.geometry.lz},
        "limits": {"t_min": scene.limits.t_min, "t_max": scene.limits.t_max},
        "strategy": scene.strategy,
        "objects": objects,
        "triangles": scene.triangles,
        "landmarks": landmarks,
        "sites": sites,
        "regions": [
            {"name": r.name, "centre": list(r.centre), "radius": r.radius, "factor": r.factor}
            for r in scene.regions
        ],
        "start": scene.start.tolist(),
        "contact_force_n": force_n,
    }


INTERFERENCE_SAMPLES = 400
"""Skin points each device's fingertip is tried at when `devices_report` maps interference."""
FINGERS_APART_M = 0.04
"""Two fingertips closer than this (m, two thimbles side by side) are not a pose the map tries."""


def devices_report(scene: Scene, force_n: float = 2.0) -> list[dict[str, Any]]:
    """Each device of a scene (see ``tchi-web inspect``): its name, placement, base, limits
    and sites, the share of the skin where a push of ``force_n`` N along the normal is
    renderable for it, and how many of its sites."""
    anatomy = scene.anatomy
    out: list[dict[str, Any]] = []
    for slot in scene.devices:
        pl = slot.placement
        entry: dict[str, Any] = {
            "name": slot.name,
            "origin_m": list(pl.origin_m),
            "yaw_deg": math.degrees(pl.yaw_rad),
            "geometry": {"lx": slot.geometry.lx, "lz": slot.geometry.lz},
            "limits": {"t_min": slot.limits.t_min, "t_max": slot.limits.t_max},
            "strategy": slot.strategy,
            "sites": slot.side,
        }
        if anatomy is not None:
            v, n = np.asarray(anatomy.skin.vertices), np.asarray(anatomy.skin.vertex_normals)
            ok = feasible_forces(
                slot.geometry, pl.to_device(v), pl.to_device_vector(force_n * n), slot.limits
            )
            entry["skin_feasible_share"] = float(ok.mean())
            names = slot.sites(anatomy)
            points = np.array([anatomy.sites[k]["skin"] for k in names])
            normals = np.array([anatomy.sites[k]["normal"] for k in names])
            at_sites = feasible_forces(
                slot.geometry,
                pl.to_device(points),
                pl.to_device_vector(force_n * normals),
                slot.limits,
            )
            entry["sites_feasible"] = int(at_sites.sum())
            entry["sites_total"] = len(names)
        out.append(entry)
    return out


def pairs_report(scene: Scene) -> list[dict[str, Any]]:
    """Every pair of a scene's devices on its back (see ``tchi-web inspect``): their
    clearance (`clearances`) with both fingertips on the skin at the two sides of each level,
    and a map over pairs of skin points (`INTERFERENCE_SAMPLES` each, at least
    `FINGERS_APART_M` apart): the share of pairs closer than the scene's clearance, the share
    with each finger on its own side of the spine, and the closest pair. None without a back
    (and none for a device alone)."""
    anatomy = scene.anatomy
    if anatomy is None:
        return []
    return [
        _pair_report(scene, anatomy, a, b)
        for k, a in enumerate(scene.devices)
        for b in scene.devices[k + 1 :]
    ]


def _pair_report(scene: Scene, anatomy: Anatomy, a: DeviceSlot, b: DeviceSlot) -> dict[str, Any]:
    bases_a, bases_b = a.placement.base_points(a.geometry), b.placement.base_points(b.geometry)
    side_a = a.side if a.side != "all" else "left"
    side_b = b.side if b.side != "all" else "right"
    sites = anatomy.sites
    levels = [k.split()[0] for k in sites if k.endswith(f" {side_a}")]
    pairs = [(lv, f"{lv} {side_a}", f"{lv} {side_b}") for lv in levels if f"{lv} {side_b}" in sites]
    at_levels: dict[str, float] = {}
    if pairs:
        tips_a = np.array([sites[x]["skin"] for _, x, _ in pairs])
        tips_b = np.array([sites[y]["skin"] for _, _, y in pairs])
        c = clearances(bases_a, tips_a, bases_b, tips_b)
        at_levels = {level: float(d) for (level, _, _), d in zip(pairs, c, strict=True)}
    v = np.asarray(anatomy.skin.vertices)
    points = v[np.linspace(0, len(v) - 1, INTERFERENCE_SAMPLES).astype(int)]
    i, j = np.meshgrid(np.arange(len(points)), np.arange(len(points)), indexing="ij")
    apart = np.linalg.norm(points[i] - points[j], axis=-1) >= FINGERS_APART_M
    i, j = i[apart], j[apart]
    c = clearances(bases_a, points[i], bases_b, points[j])
    worst = int(np.argmin(c))
    # each finger on its own side of the spine: the pose the two-thumb task uses
    left = np.array([sites[k]["skin"] for k in sites if k.endswith(" left")])
    right = np.array([sites[k]["skin"] for k in sites if k.endswith(" right")])
    across = (left.mean(axis=0) - right.mean(axis=0)) * (1 if side_a == "left" else -1)
    across /= np.linalg.norm(across)
    lateral = (points - 0.5 * (left.mean(axis=0) + right.mean(axis=0))) @ across  # towards A
    own = (lateral[i] > 0.0) & (lateral[j] < 0.0)
    too_close = c < scene.clearance_m
    per_point = np.array(
        [too_close[i == k].mean() if np.any(i == k) else 0.0 for k in range(len(points))]
    )
    return {
        "devices": [a.name, b.name],
        "levels": at_levels,
        "clearance_m": scene.clearance_m,
        "pairs": len(c),
        "too_close_share": float(np.mean(too_close)),
        "own_sides_pairs": int(own.sum()),
        "own_sides_too_close_share": float(np.mean(too_close[own])) if own.any() else 0.0,
        "closest_m": float(c[worst]),
        "closest_at": [points[i[worst]].tolist(), points[j[worst]].tolist()],
        "map": {"points": points.tolist(), "too_close_share": per_point.round(4).tolist()},
    }


# ----------------------------------------------------------------------------- loading


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scene file (see ``scenes/`` and the README for the keys).

    A name without a folder that is not a file here is looked up among the bundled scenes
    (``back.toml``, ``wall.toml``, ...). Objects are built by their registered type
    (`tchi_web.haptics.objects`).

    Raises:
        SceneError: the file is missing or not TOML, or a key is unknown, missing, of the wrong
            type or out of range; the message names the file and the key.
    """
    path, root, folder = _read_scene_file(path)
    title = root.text("title", path.stem)
    defaults = _device_defaults(root)
    objects = _objects(root, LoadContext(folder, *defaults.context))
    backs = [o for o in objects if isinstance(o, BackObject)]
    anatomy = backs[0].anatomy if backs else None
    regions = _regions(root, anatomy)
    if regions and not any(o.takes_regions for o in objects):
        root.fail("compliance", "compliance regions need a back object")
    findings = _findings(root, anatomy)
    root.raw("case", {})  # a case's own table: read by `tchi_web.training.cases`
    slots = _devices(root, defaults, anatomy)
    interference = root.table("interference")
    clearance = interference.number("clearance", CLEARANCE_M, low=0.0, high=1.0)
    interference.done()
    demo_table = root.table("demo")
    demo_force = demo_table.vector("force", None) if "force" in demo_table.data else None
    caption = demo_table.text("caption", "")
    demo_table.done()
    show = root.flag("show_regions", False)
    root.done()
    scene = Scene(
        path=path,
        title=title,
        objects=objects,
        devices=slots,
        clearance_m=clearance,
        regions=regions,
        show_regions=show,
        anatomy=anatomy,
        demo_force=None if demo_force is None else np.asarray(demo_force),
        caption=caption,
    )
    scene.set_regions(regions)
    scene.set_findings(findings)
    return scene


def _read_scene_file(path: str | Path) -> tuple[Path, SceneTable, Path]:
    """The scene file (a bundled scene's name alone is looked up among them), its root and
    the folder its objects' files are found from. A file with ``base = "back.toml"`` is that
    scene with this file's tables in place of the base's (a case: the back and its
    findings); the objects' files are then found from the base's folder, unless the file lists
    its own objects."""
    path = _scene_path(path)
    data = _toml(path)
    folder = path.parent
    if "base" in data:
        base = data.pop("base")
        if not isinstance(base, str):
            raise SceneError(f"{path}: base: must be a scene file's name or path, got {base!r}")
        where = _scene_path(base if Path(base).is_absolute() else path.parent / base, path)
        inherited = _toml(where)
        if "base" in inherited:
            raise SceneError(f"{path}: base: {where} has a base of its own (one level only)")
        if "objects" not in data:
            folder = where.parent
        data = {**inherited, **data}
    return path, SceneTable(str(path), "", data), folder


def _scene_path(path: str | Path, named_in: Path | None = None) -> Path:
    """A scene file's path: as given, or a bundled scene's name alone."""
    path = Path(path)
    if (
        not path.is_file()
        and (SCENES / path.name).is_file()
        and (path.parent == Path() or named_in is not None)
    ):
        path = SCENES / path.name
    if not path.is_file():
        bundled = ", ".join(sorted(p.name for p in SCENES.glob("*.toml")))
        where = f"{named_in}: base" if named_in is not None else str(path)
        raise SceneError(f"{where}: no such scene file {path} (the bundled scenes: {bundled})")
    return path


def _toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None


@dataclass(frozen=True)
class _Defaults:
    """What every device of a scene takes unless its ``[[devices]]`` entry says otherwise: the
    ``[device]`` base, the ``[hardware]``, ``[limits]`` and ``[fingertip]`` tables (as written)
    and the ``[rendering]`` strategy, and the tissue and material the objects are made of."""

    geometry: Geometry
    hardware: dict
    limits: dict
    fingertip: dict
    strategy: Strategy
    context: tuple[Material, Tissue]


def _device_defaults(root: SceneTable) -> _Defaults:
    device = root.table("device")
    geometry = Geometry(
        lx=device.number("lx", 0.8, positive=True, high=10.0),
        lz=device.number("lz", 0.9, positive=True, high=10.0),
    )
    device.done()
    hardware, limits = root.table("hardware"), root.table("limits")
    _limits(limits, _hardware(hardware))  # checked here, under their own names
    rendering = root.table("rendering")
    strategy: Strategy = rendering.text("strategy", "nearest", STRATEGIES)  # type: ignore[assignment]
    d = DEFAULT_MATERIAL
    material = Material(
        stiffness=rendering.number("stiffness", d.stiffness, positive=True, high=1e5),
        damping=rendering.number("damping", d.damping, low=0.0, high=1e3),
        max_force=rendering.number("max_force", d.max_force, positive=True, high=1e3),
        shading=rendering.flag("shading", d.shading),
        crease_angle_deg=rendering.number(
            "crease_angle_deg", d.crease_angle_deg, low=0.0, high=180.0
        ),
        friction=parse_friction(rendering, d.friction),
    )
    rendering.done()
    tissue = _tissue(root.table("tissue"))
    fingertip = root.table("fingertip")
    fingertip.used.update(("start", "clearance", "lengths"))  # checked by each device
    fingertip.done()
    return _Defaults(
        geometry, hardware.data, limits.data, fingertip.data, strategy, (material, tissue)
    )


def _objects(root: SceneTable, ctx: LoadContext) -> list[SceneObject]:
    """The scene's ``[[objects]]``, each built by its registered type."""
    objects: list[SceneObject] = []
    for table in root.tables("objects"):
        load_entry_points("tchi_web.objects")
        kind = table.text("type", REQUIRED, tuple(OBJECT_TYPES))
        cls = OBJECT_TYPES[kind]
        name = table.text("name", kind)
        if any(o.name == name for o in objects):
            table.fail("name", f"{name!r} is used by another object")
        if cls.unique and any(isinstance(o, cls) for o in objects):
            table.fail("type", f"a scene has at most one {kind}")
        objects.append(cls.parse(table, name, ctx))
        table.done()
    return objects


def _hardware(table: SceneTable) -> HardwareSpec:
    kwargs: dict[str, Any] = {}
    for f in fields(HardwareSpec):
        if f.name in table.data:
            if f.name == "home_lengths_m":
                kwargs[f.name] = table.vector(f.name)
            elif f.name in ("encoder_lines", "quadrature"):
                value = table.number(f.name, positive=True)
                if value != int(value):
                    table.fail(f.name, f"must be a whole number, got {value}")
                kwargs[f.name] = int(value)
            else:
                kwargs[f.name] = table.number(f.name)
    table.done()
    return checked(table, "", lambda: HardwareSpec(**kwargs))


def _tissue(table: SceneTable) -> Tissue:
    d = Tissue()
    tissue = checked(
        table,
        "",
        lambda: Tissue(
            skin_stiffness=table.number("skin_stiffness", d.skin_stiffness, positive=True),
            nonlinearity=table.number("nonlinearity", d.nonlinearity, low=0.0),
            bone_stiffness=table.number("bone_stiffness", d.bone_stiffness, positive=True),
            bone_margin=table.number("bone_margin", d.bone_margin, positive=True),
        ),
    )
    table.done()
    return tissue


def _regions(root: SceneTable, anatomy: Anatomy | None) -> list[Region]:
    regions: list[Region] = []
    for table in root.tables("compliance"):
        site = table.raw("site", None)
        if site is not None:
            if anatomy is None:
                table.fail("site", "names a site of the back, but the scene has no back")
            names = {**anatomy.sites, **anatomy.landmarks}  # type: ignore[union-attr]
            if not isinstance(site, str) or site not in names:
                known = ", ".join(anatomy.sites)  # type: ignore[union-attr]
                table.fail("site", f"unknown site {site!r}; known: {known}")
            skin = names[site]["skin"]
            centre = (float(skin[0]), float(skin[1]), float(skin[2]))
            if "centre" in table.data:
                table.fail("centre", "give either site or centre, not both")
        else:
            centre = table.vector("centre", REQUIRED)
        radius = table.number("radius", 0.02, positive=True, high=0.5)
        factor = table.number("factor", REQUIRED, positive=True, high=100.0)
        table.done()
        name = str(site or f"region {len(regions) + 1}")
        regions.append(Region(centre=centre, radius=radius, factor=factor, name=name))
    return regions


def _findings(root: SceneTable, anatomy: Anatomy | None) -> tuple[Finding, ...]:
    """A case's ``[[findings]]``: kind, segment, side and amount, each checked by name."""
    out = []
    for table in root.tables("findings"):
        if anatomy is None:
            table.fail("kind", "a finding needs a scene with the back")
        kind = cast(FindingKind, table.text("kind", REQUIRED, choices=FINDING_KINDS))
        segment = table.text("segment", REQUIRED, choices=SEGMENTS)
        side = cast(FindingSide, table.text("side", REQUIRED, choices=FINDING_SIDES))
        amount = table.number("amount", REQUIRED)
        table.done()
        key = "side" if kind == "asymmetry" and side == "midline" else "amount"
        out.append(checked(table, key, partial(Finding, kind, segment, side, amount)))
    return tuple(out)


def _limits(lim: SceneTable, hardware: HardwareSpec) -> TensionLimits:
    t_min = lim.number("t_min", TensionLimits().t_min, low=0.0)
    t_max = lim.number("t_max", hardware.t_max, positive=True)
    lim.done()
    if t_max > hardware.t_max + 1e-9:
        lim.fail("t_max", f"{t_max} N is more than the motors allow ({hardware.t_max:.3f} N)")
    return checked(lim, "t_max", lambda: TensionLimits(t_min=t_min, t_max=t_max))


def _devices(
    root: SceneTable, defaults: _Defaults, anatomy: Anatomy | None
) -> tuple[DeviceSlot, ...]:
    """The scene's ``[[devices]]`` (one, named `DEVICE_NAME` at the origin, when it lists
    none): each a name, its placement (``origin``, m, and ``yaw_deg`` about y), and its own
    ``lx``/``lz``, ``[devices.hardware]``, ``[devices.limits]`` and
    ``start``/``clearance``/``lengths`` over the scene's ``[device]``, ``[hardware]``,
    ``[limits]`` and ``[fingertip]``."""
    tables = root.tables("devices") or [SceneTable(root.file, "", {"name": DEVICE_NAME})]
    slots: list[DeviceSlot] = []
    for table in tables:
        name = table.text("name", REQUIRED)
        if not name.strip() or any(c in name for c in "/=\n"):
            table.fail(
                "name", f"must be a non-empty name without '/', '=' or a newline, got {name!r}"
            )
        if any(d.name == name for d in slots):
            table.fail("name", f"{name!r} is used by another device")
        slots.append(_device(table, name, defaults, anatomy))
    return tuple(slots)


def _device(
    table: SceneTable, name: str, defaults: _Defaults, anatomy: Anatomy | None
) -> DeviceSlot:
    """One device's slot: its ``[[devices]]`` entry over the scene's defaults."""
    placement = Placement(
        origin_m=table.vector("origin", (0.0, 0.0, 0.0)),
        yaw_rad=math.radians(table.number("yaw_deg", 0.0, low=-360.0, high=360.0)),
    )
    g = Geometry(
        lx=table.number("lx", defaults.geometry.lx, positive=True, high=10.0),
        lz=table.number("lz", defaults.geometry.lz, positive=True, high=10.0),
    )
    own_hw, own_lim = table.table("hardware"), table.table("limits")
    hw_table = SceneTable(own_hw.file, own_hw.where, {**defaults.hardware, **own_hw.data})
    lim_table = SceneTable(own_lim.file, own_lim.where, {**defaults.limits, **own_lim.data})
    hw = _hardware(hw_table)
    lim = _limits(lim_table, hw)
    keys = ("start", "clearance", "lengths")
    own_start = {k: table.data[k] for k in keys if k in table.data}
    table.used.update(keys)
    start_where = table.where if own_start else "fingertip"
    start_table = SceneTable(table.file, start_where, own_start or dict(defaults.fingertip))
    start = _start(start_table, g, anatomy, placement)
    side: Side = table.text("sites", "all", SIDES)  # type: ignore[assignment]
    if side != "all" and anatomy is None:
        table.fail("sites", "names the back's sites, but the scene has no back")
    table.done()
    explicit = frozenset(f"hardware.{k}" for k in hw_table.data) | frozenset(
        f"limits.{k}" for k in lim_table.data
    )
    return DeviceSlot(
        name=name,
        placement=placement,
        geometry=g,
        hardware=hw,
        limits=lim,
        start=start,
        strategy=defaults.strategy,
        explicit=explicit,
        side=side,
    )


def _start(
    table: SceneTable, geometry: Geometry, anatomy: Anatomy | None, placement: Placement
) -> np.ndarray:
    """The fingertip's start in the world: a point, cable lengths (the device's), or a landmark
    and a clearance, m."""
    value = table.raw("start", None)
    marks = {} if anatomy is None else {**anatomy.landmarks, **anatomy.sites}
    if "lengths" in table.data:
        if value is not None:
            table.fail("lengths", "give either start or lengths, not both")
        lengths = table.vector("lengths")
        try:
            start = placement.to_world(forward_kinematics(geometry, lengths))
        except TchiError as exc:
            table.fail("lengths", str(exc))
    elif isinstance(value, str):
        if value not in marks:
            table.fail("start", f"unknown landmark {value!r}")
        clearance = table.number("clearance", 0.03, low=0.0, high=0.3)
        start = np.asarray(marks[value]["skin"]) + clearance * np.asarray(marks[value]["normal"])
    else:
        start = np.asarray(table.vector("start", DEFAULT_START_M))
        table.used.add("clearance")
    if placement.to_device(start)[1] <= 0.0:
        table.fail("start", f"must have y > 0 (in front of the base), got {start.tolist()}")
    table.done()
    return start
