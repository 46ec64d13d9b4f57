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

import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    SingularPoseError,
    Strategy,
    TensionLimits,
    feasible_forces,
    forward_kinematics,
    map_force,
)
from tchi_web.haptics.anatomy import ASSETS, Anatomy, load_back
from tchi_web.haptics.mesh import MeshError, MeshIndex, load_mesh
from tchi_web.haptics.render import (
    Contact,
    Corner,
    Friction,
    PlaneWall,
    ProxyMesh,
    Ramp,
    Region,
    Tissue,
)

__all__ = [
    "SCENES",
    "HapticPipeline",
    "HapticStep",
    "Scene",
    "SceneError",
    "SceneObject",
    "load_scene",
]

SCENES = Path(__file__).resolve().parents[2] / "scenes"
"""The folder of the bundled scene files."""


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the file, the key and the problem."""


@dataclass
class SceneObject:
    """One touchable object of a scene.

    Attributes:
        name: unique name (the app shows it as ``/scene/<name>``).
        kind: "back", "mesh", "plane" or "corner".
        renderer: its haptic renderer (`ProxyMesh`, `PlaneWall` or `Corner`).
        mesh: the triangles to draw (None for planes and corners).
        extra: other meshes to draw with it (the back's spine).
    """

    name: str
    kind: str
    renderer: ProxyMesh | PlaneWall | Corner
    mesh: trimesh.Trimesh | None = None
    extra: dict[str, trimesh.Trimesh] = field(default_factory=dict)


@dataclass
class Scene:
    """A loaded, validated scene (SI units, device frame)."""

    path: Path | None
    title: str
    geometry: Geometry
    hardware: HardwareSpec
    limits: TensionLimits
    strategy: Strategy
    objects: list[SceneObject]
    start: np.ndarray
    regions: list[Region]
    show_regions: bool
    anatomy: Anatomy | None = None
    demo_force: np.ndarray | None = None
    caption: str = ""

    @property
    def triangles(self) -> int:
        """Triangles of all drawn meshes."""
        meshes = [o.mesh for o in self.objects if o.mesh is not None]
        meshes += [m for o in self.objects for m in o.extra.values()]
        return sum(len(m.faces) for m in meshes)

    def contact_feasibility(self, force: float = 2.0) -> dict[str, np.ndarray]:
        """Per mesh vertex: can a contact force of ``force`` N along its outward normal be rendered?

        Shows a scene author where a student's pushing would be filtered. Returns name -> (V,)
        bool for every mesh object.
        """
        out = {}
        for obj in self.objects:
            if isinstance(obj.renderer, ProxyMesh):
                index = obj.renderer.index
                forces = index.vertex_normals * force
                out[obj.name] = feasible_forces(self.geometry, index.vertices, forces, self.limits)
        return out


@dataclass(slots=True)
class HapticStep:
    """One tick of the pipeline (SI units).

    Attributes:
        t: time, s. position: the fingertip, m.
        proxy: proxy of the deepest contact (the fingertip when free), m.
        desired: the scene's contact force, N. rendered: what the cables render, N.
        tensions: cable tensions, N, inside the limits.
        feasible: the desired force was renderable as it was.
        in_contact: any object touched. depth: deepest penetration, m.
        object, layer: what is touched ("" when free).
        saturated: cables at a limit.
    """

    t: float
    position: tuple[float, float, float]
    proxy: tuple[float, float, float]
    desired: tuple[float, float, float]
    rendered: tuple[float, float, float]
    tensions: tuple[float, float, float]
    feasible: bool
    in_contact: bool
    depth: float
    object: str
    layer: str
    saturated: tuple[int, ...]


class HapticPipeline:
    """Contact rendering of a scene followed by the feasibility filter (`map_force`)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._previous: tuple[float, tuple[float, float, float]] | None = None

    def reset(self, position: Sequence[float]) -> None:
        """Start a new session with the fingertip at ``position`` (m)."""
        for obj in self.scene.objects:
            obj.renderer.reset(position)
        self._previous = None

    def contact(
        self, t: float, x: tuple[float, float, float]
    ) -> tuple[tuple[float, ...], Contact | None, str]:
        """Every object's contact at time ``t`` (s), fingertip x (m): (desired force N, deepest
        contact or None, its object's name)."""
        if self._previous is None or t <= self._previous[0]:
            v = (0.0, 0.0, 0.0)
        else:
            t0, x0 = self._previous
            dt = t - t0
            v = ((x[0] - x0[0]) / dt, (x[1] - x0[1]) / dt, (x[2] - x0[2]) / dt)
        self._previous = (t, x)
        fx = fy = fz = 0.0
        deepest: Contact | None = None
        name = ""
        for obj in self.scene.objects:
            c = obj.renderer.step(x, v)
            if c.in_contact:
                fx += c.force[0]
                fy += c.force[1]
                fz += c.force[2]
                if deepest is None or c.depth > deepest.depth:
                    deepest, name = c, obj.name
        return (fx, fy, fz), deepest, name

    def step(self, t: float, position: Sequence[float]) -> HapticStep:
        """Render one tick at time ``t`` (s) with the fingertip at ``position`` (m)."""
        x = (float(position[0]), float(position[1]), float(position[2]))
        desired, deepest, name = self.contact(t, x)
        return self.map(t, x, desired, deepest, name)

    def map(self, t: float, x, desired, deepest: Contact | None, name: str) -> HapticStep:
        """The feasibility filter: `map_force` of ``desired`` with the scene's strategy."""
        limits = self.scene.limits
        try:
            mapped = map_force(self.scene.geometry, x, desired, limits, self.scene.strategy)
        except SingularPoseError:  # on the base plane nothing can be rendered: keep cables taut
            t_min = limits.t_min
            return HapticStep(
                t,
                x,
                x,
                desired,
                (0.0, 0.0, 0.0),
                (t_min, t_min, t_min),
                False,
                deepest is not None,
                0.0,
                name,
                "",
                (1, 2, 3),
            )
        r = mapped.force.tolist()
        tensions = mapped.tensions.tolist()
        if deepest is None:
            return HapticStep(
                t,
                x,
                x,
                desired,
                (r[0], r[1], r[2]),
                (tensions[0], tensions[1], tensions[2]),
                mapped.feasible,
                False,
                0.0,
                "",
                "",
                mapped.saturated,
            )
        return HapticStep(
            t,
            x,
            deepest.proxy,
            desired,
            (r[0], r[1], r[2]),
            (tensions[0], tensions[1], tensions[2]),
            mapped.feasible,
            True,
            deepest.depth,
            name,
            deepest.layer,
            mapped.saturated,
        )


# ----------------------------------------------------------------------------- loading


class _Table:
    """One TOML table being read: every key must be consumed, each read is checked."""

    def __init__(self, file: str, where: str, data: Any):
        self.file, self.where = file, where
        if not isinstance(data, dict):
            self.fail("", f"must be a table, got {type(data).__name__}")
        self.data = dict(data)
        self.used: set[str] = set()

    def fail(self, key: str, problem: str):
        name = f"{self.where}.{key}" if self.where and key else self.where or key
        raise SceneError(f"{self.file}: {name}: {problem}")

    def _get(self, key: str, default: Any):
        self.used.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                self.fail(key, "is required")
            return default
        return self.data[key]

    def number(
        self,
        key: str,
        default: Any = None,
        *,
        low: float | None = None,
        high: float | None = None,
        positive: bool = False,
    ) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value}")
        if positive and value <= 0:
            self.fail(key, f"must be > 0, got {value}")
        if low is not None and value < low:
            self.fail(key, f"must be >= {low}, got {value}")
        if high is not None and value > high:
            self.fail(key, f"must be <= {high}, got {value}")
        return value

    def vector(self, key: str, default: Any = None, *, unit: bool = False) -> tuple[float, ...]:
        value = self._get(key, default)
        ok = isinstance(value, list | tuple) and len(value) == 3
        if not ok or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value):
            self.fail(key, f"must be 3 numbers, got {value!r}")
        v = tuple(float(c) for c in value)
        if not all(math.isfinite(c) for c in v):
            self.fail(key, f"must be finite, got {list(v)}")
        if unit:
            norm = math.sqrt(sum(c * c for c in v))
            if norm == 0:
                self.fail(key, "must not be the zero vector")
            v = tuple(c / norm for c in v)
        return v

    def text(self, key: str, default: Any = None, choices: Sequence[str] | None = None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def flag(self, key: str, default: bool) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {value!r}")
        return value

    def table(self, key: str) -> _Table:
        value = self._get(key, {})
        return _Table(self.file, f"{self.where}.{key}" if self.where else key, value)

    def tables(self, key: str) -> list[_Table]:
        value = self._get(key, [])
        if not isinstance(value, list):
            self.fail(key, "must be an array of tables ([[...]])")
        base = f"{self.where}.{key}" if self.where else key
        return [_Table(self.file, f"{base}[{i}]", item) for i, item in enumerate(value)]

    def raw(self, key: str, default: Any = None) -> Any:
        return self._get(key, default)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            self.fail(unknown[0], "unknown key")


_REQUIRED = object()


def _checked(table: _Table, key: str, build: Callable[[], Any]):
    """Turn a ValueError of a constructor into a SceneError naming the table."""
    try:
        return build()
    except SceneError:
        raise
    except ValueError as exc:
        table.fail(key, str(exc))


def _ramp(table: _Table) -> Ramp:
    ramp = table.table("ramp")
    coefficients = ramp.raw("coefficients", list(Ramp().coefficients))
    if (
        not isinstance(coefficients, list)
        or not coefficients
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in coefficients)
    ):
        ramp.fail("coefficients", f"must be a list of numbers, got {coefficients!r}")
    max_force = ramp.number("max_force", Ramp().max_force, positive=True)
    ramp.done()
    return _checked(
        ramp,
        "coefficients",
        lambda: Ramp(coefficients=tuple(float(c) for c in coefficients), max_force=max_force),
    )


def _friction(table: _Table, default: Friction) -> Friction:
    if "friction" not in table.data:
        table.used.add("friction")
        return default
    f = table.table("friction")
    static = f.number("static", 0.0, low=0.0, high=2.0)
    dynamic = f.number("dynamic", static, low=0.0, high=2.0)
    f.done()
    return _checked(f, "dynamic", lambda: Friction(static=static, dynamic=dynamic))


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scene file (see ``scenes/`` and the README for the keys).

    Raises:
        SceneError: the file is missing or not TOML, or a key is unknown, missing, of the wrong
            type or out of range; the message names the file and the key.
    """
    path = Path(path)
    file = str(path)
    if not path.is_file():
        raise SceneError(f"{file}: no such scene file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"{file}: not valid TOML ({exc})") from None
    root = _Table(file, "", data)
    title = root.text("title", path.stem)

    device = root.table("device")
    geometry = Geometry(
        lx=device.number("lx", 0.8, positive=True, high=10.0),
        lz=device.number("lz", 0.9, positive=True, high=10.0),
    )
    device.done()

    hw_table = root.table("hardware")
    hw_kwargs: dict[str, Any] = {}
    for f in fields(HardwareSpec):
        if f.name in hw_table.data:
            if f.name == "home_lengths_m":
                hw_kwargs[f.name] = hw_table.vector(f.name)
            elif f.name in ("encoder_lines", "quadrature"):
                value = hw_table.number(f.name, positive=True)
                if value != int(value):
                    hw_table.fail(f.name, f"must be a whole number, got {value}")
                hw_kwargs[f.name] = int(value)
            else:
                hw_kwargs[f.name] = hw_table.number(f.name)
    hw_table.done()
    hardware = _checked(hw_table, "", lambda: HardwareSpec(**hw_kwargs))

    lim = root.table("limits")
    t_min = lim.number("t_min", hardware.t_min, low=0.0)
    t_max = lim.number("t_max", hardware.t_max, positive=True)
    lim.done()
    if t_max > hardware.t_max + 1e-9:
        lim.fail("t_max", f"{t_max} N is more than the motors allow ({hardware.t_max:.3f} N)")
    limits = _checked(lim, "t_max", lambda: TensionLimits(t_min=t_min, t_max=t_max))

    rendering = root.table("rendering")
    strategy = rendering.text("strategy", "nearest", STRATEGIES)
    stiffness = rendering.number("stiffness", 800.0, positive=True, high=1e5)
    damping = rendering.number("damping", 0.5, low=0.0, high=1e3)
    max_force = rendering.number("max_force", 15.0, positive=True, high=1e3)
    shading = rendering.flag("shading", True)
    friction = _friction(rendering, Friction())
    rendering.done()

    tissue_table = root.table("tissue")
    defaults = Tissue()
    tissue = _checked(
        tissue_table,
        "",
        lambda: Tissue(
            skin_stiffness=tissue_table.number(
                "skin_stiffness", defaults.skin_stiffness, positive=True
            ),
            nonlinearity=tissue_table.number("nonlinearity", defaults.nonlinearity, low=0.0),
            bone_stiffness=tissue_table.number(
                "bone_stiffness", defaults.bone_stiffness, positive=True
            ),
            bone_margin=tissue_table.number("bone_margin", defaults.bone_margin, positive=True),
        ),
    )
    tissue_table.done()

    anatomy: Anatomy | None = None
    objects: list[SceneObject] = []
    object_tables = root.tables("objects")
    for table in object_tables:
        kind = table.text("type", _REQUIRED, ("back", "mesh", "plane", "corner"))
        name = table.text("name", kind)
        if any(o.name == name for o in objects):
            table.fail("name", f"{name!r} is used by another object")
        obj_stiffness = table.number("stiffness", stiffness, positive=True, high=1e5)
        obj_damping = table.number("damping", damping, low=0.0, high=1e3)
        if kind in ("back", "mesh"):
            obj_friction = _friction(table, friction)
            material = {
                "stiffness": obj_stiffness,
                "damping": obj_damping,
                "friction": obj_friction,
                "shading": shading,
                "max_force": max_force,
            }
            if kind == "back":
                if anatomy is not None:
                    table.fail("type", "a scene has at most one back")
                anatomy = load_back(ASSETS)
                index = MeshIndex(anatomy.skin.vertices, anatomy.skin.faces)
                renderer = ProxyMesh(
                    name, index, **material, tissue=tissue, bone_depth=anatomy.tissue_depth
                )
                objects.append(
                    SceneObject(name, kind, renderer, anatomy.skin, {"spine": anatomy.spine})
                )
            else:
                rel = table.text("path", _REQUIRED)
                scale = table.number("scale", 1.0, positive=True)
                offset = table.vector("offset", (0.0, 0.0, 0.0))
                mesh_path = (path.parent / rel).resolve()
                try:
                    mesh = load_mesh(mesh_path, scale=scale)
                except MeshError as exc:
                    table.fail("path", str(exc))
                mesh.apply_translation(offset)
                index = MeshIndex(mesh.vertices, mesh.faces)
                renderer = ProxyMesh(name, index, **material)
                objects.append(SceneObject(name, kind, renderer, mesh))
        else:
            ramp = _ramp(table)
            point = table.vector("point", _REQUIRED)
            if kind == "plane":
                normal = table.vector("normal", _REQUIRED, unit=True)
                renderer = PlaneWall(
                    name=name, point=point, normal=normal, ramp=ramp, damping=obj_damping
                )
            else:
                normals = table.raw("normals", _REQUIRED)
                if not isinstance(normals, list) or len(normals) != 2:
                    table.fail("normals", "must be two 3-vectors")
                walls = []
                for i, n in enumerate(normals):
                    sub = _Table(file, f"{table.where}.normals", {str(i): n})
                    unit = sub.vector(str(i), unit=True)
                    walls.append(
                        PlaneWall(
                            name=f"{name}[{i}]",
                            point=point,
                            normal=unit,
                            ramp=ramp,
                            damping=obj_damping,
                        )
                    )
                if (
                    abs(sum(a * b for a, b in zip(walls[0].normal, walls[1].normal, strict=True)))
                    > 0.999
                ):
                    table.fail("normals", "the two walls of a corner must not be parallel")
                renderer = Corner(name=name, walls=(walls[0], walls[1]))
            objects.append(SceneObject(name, kind, renderer))
        table.done()

    regions = []
    for table in root.tables("compliance"):
        site = table.raw("site", None)
        if site is not None:
            if anatomy is None:
                table.fail("site", "names a site of the back, but the scene has no back")
            names = {**anatomy.sites, **anatomy.landmarks}
            if not isinstance(site, str) or site not in names:
                table.fail("site", f"unknown site {site!r}; known: {', '.join(anatomy.sites)}")
            centre = tuple(names[site]["skin"])
            if "centre" in table.data:
                table.fail("centre", "give either site or centre, not both")
        else:
            centre = table.vector("centre", _REQUIRED)
        radius = table.number("radius", 0.02, positive=True, high=0.5)
        factor = table.number("factor", _REQUIRED, positive=True, high=100.0)
        table.done()
        regions.append(
            Region(
                centre=centre,
                radius=radius,
                factor=factor,
                name=str(site or f"region {len(regions) + 1}"),
            )
        )
    for obj in objects:
        if obj.kind == "back":
            obj.renderer.regions = tuple(regions)  # type: ignore[union-attr]
    if regions and anatomy is None:
        root.fail("compliance", "compliance regions need a back object")

    fingertip = root.table("fingertip")
    start_value = fingertip.raw("start", None)
    if "lengths" in fingertip.data:
        if start_value is not None:
            fingertip.fail("lengths", "give either start or lengths, not both")
        lengths = fingertip.vector("lengths")
        try:
            start_value = forward_kinematics(geometry, lengths).tolist()
        except ValueError as exc:
            fingertip.fail("lengths", str(exc))
    if isinstance(start_value, str):
        if anatomy is None or start_value not in {**anatomy.landmarks, **anatomy.sites}:
            fingertip.fail("start", f"unknown landmark {start_value!r}")
        mark = {**anatomy.landmarks, **anatomy.sites}[start_value]
        clearance = fingertip.number("clearance", 0.03, low=0.0, high=0.3)
        start = np.asarray(mark["skin"]) + clearance * np.asarray(mark["normal"])
    elif start_value is not None and "lengths" in fingertip.data:
        start = np.asarray(start_value)
    else:
        start = np.asarray(fingertip.vector("start", (-0.3, 0.25, -0.3)))
        fingertip.used.add("clearance")
    if start[1] <= 0.0:
        fingertip.fail("start", f"must have y > 0 (in front of the base), got {start.tolist()}")
    fingertip.done()

    demo_table = root.table("demo")
    demo_force = demo_table.vector("force", None) if "force" in demo_table.data else None
    caption = demo_table.text("caption", "")
    demo_table.done()
    show = root.flag("show_regions", False)
    root.done()
    return Scene(
        path,
        title,
        geometry,
        hardware,
        limits,
        strategy,
        objects,
        start,
        regions,
        show,
        anatomy,
        None if demo_force is None else np.asarray(demo_force),
        caption,
    )
