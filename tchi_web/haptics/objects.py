"""Scene objects: what the fingertip can touch, one class per ``type`` of a scene's [[objects]].

Each object type is one `SceneObject` subclass registered with `register_object`: it reads its
TOML table (`parse`, through a `SceneTable` that names the file and key in every error), holds
its haptic renderer (``step``/``reset``: `ProxyMesh`, `PlaneWall`, `Corner` or any object with
those methods), and says what the app draws for it (`drawables`, layer-neutral meshes). The
bundled types are ``back``, ``mesh``, ``plane`` and ``corner``; a new one is one class::

    @register_object
    class Ball(SceneObject):
        type = "ball"
        ...
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol, TypeVar

import numpy as np

from tchi_web.core import Geometry, TchiError, Vec3, VecLike
from tchi_web.haptics.anatomy import ASSETS, Anatomy, load_back
from tchi_web.haptics.mesh import MeshError, MeshIndex, MeshReport, load_mesh
from tchi_web.haptics.render import (
    Contact,
    Corner,
    Friction,
    Material,
    PlaneWall,
    ProxyMesh,
    Ramp,
    Tissue,
)

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "OBJECT_TYPES",
    "REQUIRED",
    "BackObject",
    "CornerObject",
    "Drawable",
    "LoadContext",
    "MeshObject",
    "PlaneObject",
    "Renderer",
    "SceneError",
    "SceneObject",
    "SceneTable",
    "extension_modules",
    "register_object",
]

WALL_HALF_SIZE_M = 0.5
"""A plane wall is drawn as a square of twice this side (m) around the base's centroid."""


class SceneError(TchiError):
    """A scene file that cannot be used; the message names the file, the key and the problem."""


class SceneTable:
    """One TOML table of a scene file being read: every key must be consumed (`done`), each
    read is checked, and every problem is a `SceneError` naming the file and the key."""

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
            if default is REQUIRED:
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

    def vector(self, key: str, default: Any = None, *, unit: bool = False) -> Vec3:
        value = self._get(key, default)
        ok = isinstance(value, list | tuple) and len(value) == 3
        if not ok or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value):
            self.fail(key, f"must be 3 numbers, got {value!r}")
        v = (float(value[0]), float(value[1]), float(value[2]))
        if not all(math.isfinite(c) for c in v):
            self.fail(key, f"must be finite, got {list(v)}")
        if unit:
            norm = math.sqrt(sum(c * c for c in v))
            if norm == 0:
                self.fail(key, "must not be the zero vector")
            v = (v[0] / norm, v[1] / norm, v[2] / norm)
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

    def table(self, key: str) -> SceneTable:
        value = self._get(key, {})
        return SceneTable(self.file, f"{self.where}.{key}" if self.where else key, value)

    def tables(self, key: str) -> list[SceneTable]:
        value = self._get(key, [])
        if not isinstance(value, list):
            self.fail(key, "must be an array of tables ([[...]])")
        base = f"{self.where}.{key}" if self.where else key
        return [SceneTable(self.file, f"{base}[{i}]", item) for i, item in enumerate(value)]

    def raw(self, key: str, default: Any = None) -> Any:
        return self._get(key, default)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            self.fail(unknown[0], "unknown key")


REQUIRED: Any = object()
"""The default of a key that must be given."""


def checked(table: SceneTable, key: str, build: Callable[[], Any]):
    """Turn a ValueError of a constructor into a SceneError naming the table."""
    try:
        return build()
    except SceneError:
        raise
    except ValueError as exc:
        table.fail(key, str(exc))


def parse_ramp(table: SceneTable) -> Ramp:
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
    return checked(
        ramp,
        "coefficients",
        lambda: Ramp(coefficients=tuple(float(c) for c in coefficients), max_force=max_force),
    )


def parse_friction(table: SceneTable, default: Friction) -> Friction:
    if "friction" not in table.data:
        table.used.add("friction")
        return default
    f = table.table("friction")
    static = f.number("static", 0.0, low=0.0, high=2.0)
    dynamic = f.number("dynamic", static, low=0.0, high=2.0)
    f.done()
    return checked(f, "dynamic", lambda: Friction(static=static, dynamic=dynamic))


class Renderer(Protocol):
    """A haptic renderer: ``reset`` at the start of a session, ``step`` every servo tick."""

    def reset(self, x: VecLike) -> None: ...

    def step(self, x: Vec3, v: Vec3 = (0.0, 0.0, 0.0)) -> Contact: ...


@dataclass(frozen=True)
class Drawable:
    """A triangle mesh the app draws for an object (no viser here: layer 2).

    Attributes:
        name: node name under ``/scene/`` (``back``, ``spine``, ``wall``, ``corner/wall0``).
        vertices: (V, 3) m, device frame. faces: (F, 3) vertex indices.
        role: ``"skin"`` (the back's skin, see-through on request), ``"inner"`` (drawn only
            when the skin is see-through: the spine), ``"surface"`` (a user mesh) or
            ``"wall"`` (a translucent, double-sided plane).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    role: Literal["skin", "inner", "surface", "wall"] = "surface"


@dataclass(frozen=True)
class LoadContext:
    """What an object's `parse` needs from the rest of its scene file.

    Attributes:
        folder: the scene file's folder (relative mesh paths start here).
        material: the scene's [rendering] material, each object's default.
        tissue: the scene's [tissue] parameters.
    """

    folder: Path
    material: Material
    tissue: Tissue


class SceneObject(ABC):
    """One touchable object of a scene (subclass and `register_object` for a new type).

    Attributes:
        type: the ``type`` key that selects this class in a scene file.
        unique: at most one object of this type in a scene.
        takes_regions: the scene's [[compliance]] regions apply to its renderer.
        name: unique name in its scene. renderer: its haptic renderer.
    """

    type: ClassVar[str]
    unique: ClassVar[bool] = False
    takes_regions: ClassVar[bool] = False

    def __init__(self, name: str, renderer: Renderer):
        self.name, self.renderer = name, renderer

    @classmethod
    @abstractmethod
    def parse(cls, table: SceneTable, name: str, ctx: LoadContext) -> SceneObject:
        """Build the object from its [[objects]] table (``type`` and ``name`` already read)."""

    @abstractmethod
    def drawables(self, geometry: Geometry) -> list[Drawable]:
        """What the app draws for it, for a device of this geometry."""

    @property
    def mesh_index(self) -> MeshIndex | None:
        """The touched triangle mesh, if it is one (for feasibility maps)."""
        return None

    def triangles(self) -> dict[str, int]:
        """Triangles drawn, per drawable."""
        return {d.name: len(d.faces) for d in self.drawables(Geometry())}


OBJECT_TYPES: dict[str, type[SceneObject]] = {}
_T = TypeVar("_T", bound=SceneObject)
"""Registered object types by their ``type`` key."""


def extension_modules() -> list[str]:
    """The modules outside tchi-web that registered an object type (a servo process imports
    them before it loads a scene)."""
    return sorted({c.__module__ for c in OBJECT_TYPES.values()} - {__name__})


def register_object(cls: type[_T]) -> type[_T]:
    """Class decorator: make ``cls`` the object type for scene tables with ``type = cls.type``."""
    if cls.type in OBJECT_TYPES and OBJECT_TYPES[cls.type] is not cls:
        raise SceneError(f"object type {cls.type!r} is registered twice")
    OBJECT_TYPES[cls.type] = cls
    return cls


def _material(table: SceneTable, ctx: LoadContext) -> Material:
    """An object's material: its own stiffness, damping and friction, else the scene's."""
    base = ctx.material
    return Material(
        stiffness=table.number("stiffness", base.stiffness, positive=True, high=1e5),
        damping=table.number("damping", base.damping, low=0.0, high=1e3),
        friction=parse_friction(table, base.friction),
        shading=base.shading,
        crease_angle_deg=base.crease_angle_deg,
        max_force=base.max_force,
    )


class _MeshBacked(SceneObject):
    """An object rendered by a `ProxyMesh` over its first drawable."""

    renderer: ProxyMesh

    @property
    def mesh_index(self) -> MeshIndex:
        return self.renderer.index


@functools.cache
def bundled_back() -> tuple[Anatomy, MeshIndex]:
    """The bundled anatomy and its skin's `MeshIndex`, built once per process (both read-only:
    every scene with the back, and every finger of one, shares them)."""
    anatomy = load_back(ASSETS)
    return anatomy, MeshIndex(anatomy.skin.vertices, anatomy.skin.faces)


@register_object
class BackObject(_MeshBacked):
    """The bundled back (skin with layered tissue) and its spine (``type = "back"``)."""

    type = "back"
    unique = True
    takes_regions = True

    def __init__(self, name: str, renderer: ProxyMesh, anatomy: Anatomy):
        super().__init__(name, renderer)
        self.anatomy = anatomy

    @classmethod
    def parse(cls, table: SceneTable, name: str, ctx: LoadContext) -> BackObject:
        material = _material(table, ctx)
        anatomy, index = bundled_back()
        renderer = ProxyMesh(
            name,
            index,
            **material.as_kwargs(),
            tissue=ctx.tissue,
            bone_depth=anatomy.tissue_depth,
        )
        return cls(name, renderer, anatomy)

    def drawables(self, geometry: Geometry) -> list[Drawable]:
        """The whole torso as a person sees it (the touched skin patch is part of it, drawn
        from the same surface), and the spine under it."""
        torso, spine = self.anatomy.torso.mesh, self.anatomy.spine
        return [
            Drawable(self.name, torso.vertices, torso.faces, "skin"),
            Drawable("spine", spine.vertices, spine.faces, "inner"),
        ]


@register_object
class MeshObject(_MeshBacked):
    """A user mesh in any format trimesh reads (``type = "mesh"``, ``path``, ``scale``,
    ``offset``)."""

    type = "mesh"

    def __init__(self, name: str, renderer: ProxyMesh, mesh: trimesh.Trimesh, report: MeshReport):
        super().__init__(name, renderer)
        self.mesh = mesh
        self.report = report

    @classmethod
    def parse(cls, table: SceneTable, name: str, ctx: LoadContext) -> MeshObject:
        material = _material(table, ctx)
        rel = table.text("path", REQUIRED)
        scale = table.number("scale", 1.0, positive=True)
        offset = table.vector("offset", (0.0, 0.0, 0.0))
        try:
            mesh, report = load_mesh((ctx.folder / rel).resolve(), scale=scale)
        except MeshError as exc:
            table.fail("path", str(exc))
        mesh.apply_translation(offset)
        index = MeshIndex(mesh.vertices, mesh.faces)
        return cls(name, ProxyMesh(name, index, **material.as_kwargs()), mesh, report)

    def drawables(self, geometry: Geometry) -> list[Drawable]:
        return [Drawable(self.name, self.mesh.vertices, self.mesh.faces)]


def _wall_quad(wall: PlaneWall, geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """A square of the wall's plane, centred where the base triangle's centroid projects."""
    n = np.asarray(wall.normal)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    centroid = geometry.base_points.mean(axis=0)
    c = centroid - float(np.dot(centroid - np.asarray(wall.point), n)) * n
    h = WALL_HALF_SIZE_M
    corners = np.array(
        [c + h * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    )
    return corners, np.array([[0, 1, 2], [0, 2, 3]])


def _wall(
    table: SceneTable, name: str, key: str, normal: Vec3, ramp: Ramp, point: Vec3, damping: float
) -> PlaneWall:
    return checked(
        table,
        key,
        lambda: PlaneWall(name=name, point=point, normal=normal, ramp=ramp, damping=damping),
    )


def _wall_keys(table: SceneTable, ctx: LoadContext) -> tuple[float, Ramp, Vec3]:
    """The keys a plane and a corner share: damping (N·s/m), ramp, a point on the wall (m)."""
    damping = table.number("damping", ctx.material.damping, low=0.0, high=1e3)
    return damping, parse_ramp(table), table.vector("point", REQUIRED)


@register_object
class PlaneObject(SceneObject):
    """The paper's virtual wall (``type = "plane"``: ``point``, ``normal`` towards free space,
    ``ramp``, ``damping``)."""

    type = "plane"
    renderer: PlaneWall

    @classmethod
    def parse(cls, table: SceneTable, name: str, ctx: LoadContext) -> PlaneObject:
        damping, ramp, point = _wall_keys(table, ctx)
        normal = table.vector("normal", REQUIRED, unit=True)
        return cls(name, _wall(table, name, "normal", normal, ramp, point, damping))

    def drawables(self, geometry: Geometry) -> list[Drawable]:
        return [Drawable(self.name, *_wall_quad(self.renderer, geometry), "wall")]


@register_object
class CornerObject(SceneObject):
    """A concave corner of two walls (``type = "corner"``: ``point``, two ``normals``)."""

    type = "corner"
    renderer: Corner

    @classmethod
    def parse(cls, table: SceneTable, name: str, ctx: LoadContext) -> CornerObject:
        damping, ramp, point = _wall_keys(table, ctx)
        normals = table.raw("normals", REQUIRED)
        if not isinstance(normals, list) or len(normals) != 2:
            table.fail("normals", "must be two 3-vectors")
        sub = SceneTable(
            table.file, f"{table.where}.normals", {str(i): n for i, n in enumerate(normals)}
        )
        units = [sub.vector(str(i), unit=True) for i in range(2)]
        if abs(float(np.dot(units[0], units[1]))) > 0.999:
            table.fail("normals", "the two walls of a corner must not be parallel")
        walls = [
            _wall(table, f"{name}[{i}]", "normals", n, ramp, point, damping)
            for i, n in enumerate(units)
        ]
        return cls(name, Corner(name=name, walls=(walls[0], walls[1])))

    def drawables(self, geometry: Geometry) -> list[Drawable]:
        return [
            Drawable(f"{self.name}/wall{i}", *_wall_quad(wall, geometry), "wall")
            for i, wall in enumerate(self.renderer.walls)
        ]
