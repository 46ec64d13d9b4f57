"""Triangle meshes prepared for haptic-rate queries, and validated, cleaned loading of user meshes.

A `MeshIndex` buckets triangles in a uniform grid and precomputes, per face, its outward plane,
the dual vectors that turn a point into barycentric coordinates, and the faces across its edges.
Its compiled kernel (``_proxy.c``) answers a segment query (does the proxy's path from ``a`` to
``b`` enter the surface, and where first?) on the few triangles in the cells the segment
crosses, and runs the proxy's whole constraint solve for a servo tick: about a microsecond on a
100,000-triangle mesh, where a brute-force closest-point query takes milliseconds.

`load_mesh` reads any format trimesh reads and cleans it (`clean_mesh`): merged vertices, no
degenerate or repeated faces, outward normals on closed parts, and a `MeshReport` of it.

Units: metres. Faces are wound counter-clockwise seen from outside (outward normals).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from tchi_web.haptics._proxy import Kernel

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "MAX_EXTENT_M",
    "MAX_TRIANGLES",
    "MeshError",
    "MeshIndex",
    "MeshReport",
    "clean_mesh",
    "load_mesh",
]

MAX_TRIANGLES = 2_000_000
"""User meshes with more triangles than this are refused (haptic rendering needs a mesh that
fits comfortably in memory and in the grid)."""

MAX_EXTENT_M = 10.0
"""User meshes larger than this (m, bounding-box diagonal) are refused: the TCHI's workspace is
under a metre, so such a mesh is in the wrong units."""

MERGE_M = 1e-8
"""Vertices closer than this (m, on a grid of this pitch) are one vertex when a mesh is cleaned:
far below any feature a finger can feel, far above float32 rounding of a PLY or STL file of a
part under 10 m (about 1e-7 relative, so 1e-8 m at 0.1 m)."""
DEGENERATE_M = 1e-9
"""Faces lower than this (m, smallest height) are removed when a mesh is cleaned: their normal
is rounding noise."""
ON_FACE_M = 1e-9
"""A point this close below a face's plane (m) is on the face: the proxy's projection accepts it as
outside (`tchi_web.haptics.render`), so a segment starting there must still enter the face, or a
touch-down landing 1e-11 m inside it would pass through (float32 PLY files make such landings
common)."""
PLANE_M = 1e-9
"""A goal this close to a face's plane (m) is held by that face when the proxy settles: the
projection's own rounding on a 1 m scene is about 1e-15 m, a finger's steps are millimetres."""
BARY_TOL = 1e-9
"""Barycentric slack of "inside the triangle" (dimensionless): a point on a shared edge is in
both faces, so a cast along an edge cannot slip between them."""
GRID_PAD_M = 1e-8
"""Faces' boxes are widened this much (m) when bucketed, so rounding at a cell's side cannot
hide a face from a cast (the compiled kernel widens its cells alike)."""
CONTAINS_TOL = 1e-9
"""Barycentric slack (dimensionless) of `MeshIndex.contains`: the friction anchor's test."""
KERNEL_TOLERANCES = (ON_FACE_M, PLANE_M, BARY_TOL, GRID_PAD_M)
"""What the compiled kernel is given: it defines no tolerance of its own."""
MAX_CONSTRAINT_STEPS = 64
"""Casts, slides and edge walks one proxy tick may take. A tick at palpation speed needs 1-3; a
3 m/s slide over a 1 mm mesh about 20. When it runs out the proxy stays where it got to, still
outside every face, and goes on the next tick."""
_MAX_CELL_ENTRIES = 8_000_000


class MeshError(ValueError):
    """A mesh that cannot be rendered: empty, not triangles, non-finite or absurdly large."""


@dataclass(frozen=True, kw_only=True)
class MeshReport:
    """What loading did to a user mesh, and what it is (`clean_mesh`).

    Attributes:
        merged_vertices: vertices merged into another at the same place (within `MERGE_M`).
        degenerate_faces: faces removed for having no area (a side under `DEGENERATE_M` high).
        duplicate_faces: faces removed for repeating another's three vertices.
        flipped_faces: faces turned round so that every normal points out (closed meshes).
        watertight: every edge has exactly two faces: the mesh encloses a solid.
        open_edges: edges with one face only (0 when watertight).
        parts: connected parts (a box standing on a slab in one file is 2).
    """

    merged_vertices: int = 0
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    flipped_faces: int = 0
    watertight: bool = True
    open_edges: int = 0
    parts: int = 1

    def describe(self) -> str:
        """One line for ``tchi-web inspect``."""
        done = [
            f"{n} {what}"
            for n, what in (
                (self.merged_vertices, "vertices merged"),
                (self.degenerate_faces, "degenerate faces removed"),
                (self.duplicate_faces, "duplicate faces removed"),
                (self.flipped_faces, "faces turned outward"),
            )
            if n
        ]
        shape = (
            "closed"
            if self.watertight
            else f"NOT watertight ({self.open_edges} open edges): touched from its outside only"
        )
        parts = f", {self.parts} parts" if self.parts > 1 else ""
        return f"{shape}{parts}; " + (", ".join(done) if done else "nothing to clean")


def clean_mesh(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, MeshReport]:
    """A copy of ``mesh`` fit for the proxy, and what was done.

    Vertices at the same place (within `MERGE_M`) are merged, so that faces share edges and the
    proxy can walk from one to the next and shade across them (an STL file stores every
    triangle's own three corners); faces with no area or repeating another are removed; a
    closed mesh's faces are turned so that every normal points out of its part. A mesh that is
    not watertight is kept: it is touched from the side its normals face, and flagged.
    """
    import trimesh  # imported when a mesh is built: a second of start-up

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    keys = np.round(vertices / MERGE_M).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    merged = len(vertices) - len(first)
    faces = inverse[faces]
    vertices = vertices[first]
    tri = vertices[faces]
    heights = _triangle_heights(tri)
    repeated = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    )
    keep = ~repeated & (heights > DEGENERATE_M)
    degenerate = int((~keep).sum())
    faces = faces[keep]
    _, unique = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    duplicate = len(faces) - len(unique)
    faces = faces[np.sort(unique)]
    cleaned = trimesh.Trimesh(vertices, faces, process=False)
    cleaned.remove_unreferenced_vertices()
    flipped = 0
    parts = cleaned.body_count
    if cleaned.is_watertight:
        before = cleaned.face_normals.copy()
        trimesh.repair.fix_normals(cleaned, multibody=True)
        flipped = int((np.einsum("ij,ij->i", before, cleaned.face_normals) < 0).sum())
    edges = np.sort(cleaned.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    report = MeshReport(
        merged_vertices=merged,
        degenerate_faces=degenerate,
        duplicate_faces=duplicate,
        flipped_faces=flipped,
        watertight=bool(cleaned.is_watertight),
        open_edges=int((counts == 1).sum()),
        parts=int(parts),
    )
    return cleaned, report


def _triangle_heights(tri: np.ndarray) -> np.ndarray:
    """Each triangle's smallest height, m: twice its area over its longest side. (F, 3, 3)."""
    double_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    sides = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    return np.divide(double_area, sides, out=np.zeros_like(double_area), where=sides > 0)


def load_mesh(path: str | Path, *, scale: float = 1.0) -> tuple[trimesh.Trimesh, MeshReport]:
    """Load a triangle mesh in any format trimesh reads, validated and cleaned (`clean_mesh`).

    Args:
        path: mesh file.
        scale: factor applied to the vertices (e.g. 0.001 for a file in millimetres).

    Returns:
        The cleaned mesh, m, and what cleaning did.

    Raises:
        MeshError: missing or unreadable file, no triangles, non-finite vertices, more than
            `MAX_TRIANGLES` triangles or larger than `MAX_EXTENT_M` after scaling.
    """
    import trimesh  # imported when a mesh is built: a second of start-up

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such mesh file")
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise MeshError(f"{path}: cannot read as a mesh ({exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: contains no triangles")
    mesh = trimesh.Trimesh(loaded.vertices * float(scale), loaded.faces, process=False)
    check_mesh(mesh, str(path))
    cleaned, report = clean_mesh(mesh)
    if len(cleaned.faces) == 0:
        raise MeshError(f"{path}: all triangles are degenerate")
    return cleaned, report


def check_mesh(mesh: trimesh.Trimesh, name: str) -> None:
    """Raise `MeshError` naming ``name`` unless ``mesh`` is a sane triangle mesh."""
    faces = np.asarray(mesh.faces)
    vertices = np.asarray(mesh.vertices)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise MeshError(f"{name}: contains no triangles")
    if len(faces) > MAX_TRIANGLES:
        raise MeshError(f"{name}: {len(faces)} triangles is more than {MAX_TRIANGLES}")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{name}: has non-finite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{name}: faces refer to missing vertices")
    extent = float(np.linalg.norm(np.ptp(vertices[faces.ravel()], axis=0)))
    if extent > MAX_EXTENT_M:
        raise MeshError(
            f"{name}: {extent:.3g} m across, more than {MAX_EXTENT_M} m (wrong units? "
            "use scale = 0.001 for millimetres)"
        )
    if extent == 0.0:
        raise MeshError(f"{name}: all triangles are degenerate")


class MeshIndex:
    """A triangle mesh bucketed for fast segment queries.

    Args:
        vertices: (V, 3) m.
        faces: (F, 3) vertex indices, outward winding.
        cell: grid cell edge, m; by default twice the median edge length.

    Attributes:
        vertices, faces: as given (float64, int64).
        normals: (F, 3) outward unit face normals.
        vertex_normals: (V, 3) area-weighted unit vertex normals (force shading splits them at
            creases: `corner_normals`).
        face_data: per face a list of 12 floats used by the renderer's fast path:
            normal (3), plane offset n·v0, dual vector d1 (3), d1·v0, dual vector d2 (3), d2·v0,
            so that for a point q in the plane the barycentric coordinates are
            u = d1·q - d1·v0 (weight of v1), v = d2·q - d2·v0 (weight of v2), w = 1 - u - v.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, cell: float | None = None):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        tri = self.vertices[self.faces]
        v0 = tri[:, 0]
        e1 = tri[:, 1] - v0
        e2 = tri[:, 2] - v0
        cross = np.cross(e1, e2)
        double_area = np.linalg.norm(cross, axis=1)
        good = double_area > 1e-18
        normals = np.zeros_like(cross)
        normals[good] = cross[good] / double_area[good, None]
        self.normals = normals
        # Dual basis of (e1, e2) in the face plane: d1·e1 = 1, d1·e2 = 0, d2·e1 = 0, d2·e2 = 1.
        g11 = np.einsum("ij,ij->i", e1, e1)
        g12 = np.einsum("ij,ij->i", e1, e2)
        g22 = np.einsum("ij,ij->i", e2, e2)
        det = np.where(good, g11 * g22 - g12 * g12, 1.0)
        d1 = (g22[:, None] * e1 - g12[:, None] * e2) / det[:, None]
        d2 = (g11[:, None] * e2 - g12[:, None] * e1) / det[:, None]
        d1[~good] = 0.0
        d2[~good] = 0.0
        packed = np.column_stack(
            [
                normals,
                np.einsum("ij,ij->i", normals, v0),
                d1,
                np.einsum("ij,ij->i", d1, v0),
                d2,
                np.einsum("ij,ij->i", d2, v0),
            ]
        )
        packed[~good, 3] = math.inf  # degenerate faces can never be crossed
        self._packed = packed
        self.face_data: list[list[float]] = packed.tolist()
        self._cross = cross
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], cross)
        norm = np.linalg.norm(vn, axis=1, keepdims=True)
        self.vertex_normals = np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)
        self._face_list: list[list[int]] = self.faces.tolist()
        self._build_adjacency()
        self._build_grid(tri, cell)

    def _build_adjacency(self) -> None:
        """``neighbours[f][k]``: the face across the edge of f opposite its vertex k (-1 at a
        boundary); ``convex[f][k]``: that neighbour bends away below f's plane or lies in it."""
        faces = self.faces
        n = len(faces)
        edges = np.stack([faces[:, [1, 2]], faces[:, [2, 0]], faces[:, [0, 1]]], axis=1)
        keys = np.sort(edges.reshape(-1, 2), axis=1)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        same = np.all(keys[order[1:]] == keys[order[:-1]], axis=1)
        first, second = order[:-1][same], order[1:][same]
        neighbours = np.full(3 * n, -1, dtype=np.int64)
        neighbours[first] = second // 3
        neighbours[second] = first // 3
        neighbours = neighbours.reshape(n, 3)
        # The vertex of the neighbour that is not on the shared edge, against f's plane.
        convex = np.zeros((n, 3), dtype=bool)
        for k in range(3):
            nb = neighbours[:, k]
            has = nb >= 0
            f_ids = np.flatnonzero(has)
            g = nb[has]
            shared = np.sort(edges[f_ids, k], axis=1)
            g_faces = faces[g]
            off_edge = (g_faces != shared[:, :1]) & (g_faces != shared[:, 1:])
            q = self.vertices[g_faces[np.arange(len(g)), np.argmax(off_edge, axis=1)]]
            height = np.einsum("ij,ij->i", self.normals[f_ids], q - self.vertices[faces[f_ids, 0]])
            convex[f_ids, k] = height <= ON_FACE_M  # flat counts as convex: walk across
        self.neighbours: list[list[int]] = neighbours.tolist()
        self.convex: list[list[bool]] = convex.tolist()
        order = np.argsort(faces.ravel(), kind="stable")
        counts = np.bincount(faces.ravel(), minlength=len(self.vertices))
        splits = np.split(order // 3, np.cumsum(counts)[:-1])
        self.vertex_faces: list[list[int]] = [part.tolist() for part in splits]

    def _build_grid(self, tri: np.ndarray, cell: float | None) -> None:
        lo = tri.min(axis=1) - GRID_PAD_M
        hi = tri.max(axis=1) + GRID_PAD_M
        if cell is None:
            edges = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)
            cell = 2.0 * float(np.median(edges[edges > 0])) if np.any(edges > 0) else 1.0
        self.origin = lo.min(axis=0) - GRID_PAD_M
        while True:
            first = np.floor((lo - self.origin) / cell).astype(np.int64)
            last = np.floor((hi - self.origin) / cell).astype(np.int64)
            span = last - first + 1
            if int(np.prod(span, axis=1).sum()) <= _MAX_CELL_ENTRIES:
                break
            cell *= 2.0
        self.cell = float(cell)
        keys, ids = [], []
        face_ids = np.arange(len(tri))
        for dx in range(int(span[:, 0].max())):
            for dy in range(int(span[:, 1].max())):
                for dz in range(int(span[:, 2].max())):
                    sel = (span[:, 0] > dx) & (span[:, 1] > dy) & (span[:, 2] > dz)
                    keys.append(first[sel] + (dx, dy, dz))
                    ids.append(face_ids[sel])
        cells = np.concatenate(keys)
        dims = cells.max(axis=0) + 1
        linear = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        order = np.argsort(linear, kind="stable")
        linear, cell_faces = linear[order], np.concatenate(ids)[order]
        cell_keys, starts = np.unique(linear, return_index=True)
        counts = np.array([len(f) for f in self.vertex_faces], dtype=np.int64)
        self._arrays = (  # the kernel reads these in place: they live as long as it does
            self.vertices,
            self.faces,
            np.ascontiguousarray(self._packed),
            np.array(self.neighbours, dtype=np.int64).reshape(-1, 3),
            np.array(self.convex, dtype=np.bool_).reshape(-1, 3),
            np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            np.array([f for fs in self.vertex_faces for f in fs] or [0], dtype=np.int64),
            np.ascontiguousarray(cell_keys, dtype=np.int64),
            np.append(starts, len(linear)).astype(np.int64),
            np.ascontiguousarray(cell_faces, dtype=np.int64),
        )
        self.kernel = Kernel(
            *self._arrays,
            tuple(self.origin.tolist()),
            self.cell,
            (int(dims[0]), int(dims[1]), int(dims[2])),
            MAX_CONSTRAINT_STEPS,
            KERNEL_TOLERANCES,
        )

    def first_hit(
        self,
        a: tuple[float, float, float],
        b: tuple[float, float, float],
        skip: Sequence[int] = (),
    ) -> tuple[float, int] | None:
        """First entry of the segment a -> b (m) into the surface (crossing a face from outside).

        A face is entered when a is outside its plane or on it (no more than `ON_FACE_M` below)
        and b is strictly inside, crossing within the triangle. Returns ``(s, face)`` with the
        crossing point a + s (b - a), 0 <= s <= 1 (the smallest s; ties go to the lowest face
        id), or None. Faces in ``skip`` (those already holding a proxy) are ignored.
        """
        return self.kernel.first_hit(a, b, skip)

    def first_hits(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """`first_hit` for many segments a[k] -> b[k] (both (N, 3), m), in compiled code: the
        crossing's s (N,), NaN where a segment enters nothing."""
        starts = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 3)
        ends = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 3)
        if starts.shape != ends.shape:
            raise ValueError(f"first_hits needs as many ends as starts, got {a.shape}, {b.shape}")
        return np.frombuffer(self.kernel.first_hits(starts, ends), dtype=np.float64).copy()

    def barycentric(self, face: int, q: tuple[float, float, float]) -> tuple[float, float, float]:
        """Barycentric weights (w0, w1, w2) of point q (m) projected into ``face``'s plane."""
        f = self.face_data[face]
        u = f[4] * q[0] + f[5] * q[1] + f[6] * q[2] - f[7]
        v = f[8] * q[0] + f[9] * q[1] + f[10] * q[2] - f[11]
        return 1.0 - u - v, u, v

    def contains(self, face: int, q: tuple[float, float, float]) -> bool:
        """Whether q (in or near ``face``'s plane) projects into the closed triangle."""
        f = self.face_data[face]
        u = f[4] * q[0] + f[5] * q[1] + f[6] * q[2] - f[7]
        v = f[8] * q[0] + f[9] * q[1] + f[10] * q[2] - f[11]
        return u >= -CONTAINS_TOL and v >= -CONTAINS_TOL and u + v <= 1.0 + CONTAINS_TOL

    def shading_lists(self, crease_angle_deg: float) -> tuple[list, list]:
        """`corner_normals` and `creases` as nested lists (the proxy's per-tick lookups on
        floats), computed once per angle and shared (read-only) by every renderer of this
        index."""
        cache = self.__dict__.setdefault("_shading_lists", {})
        if crease_angle_deg not in cache:
            normals, creases = self.shading_arrays(crease_angle_deg)
            cache[crease_angle_deg] = (normals.tolist(), creases.tolist())
        return cache[crease_angle_deg]

    def shading_arrays(self, crease_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """`corner_normals` (F, 3, 3) and `creases` (F, 3) at ``crease_angle_deg``, computed
        once per angle and shared (read-only) by every renderer of this index (the compiled
        servo tick copies them)."""
        cache = self.__dict__.setdefault("_shading_arrays", {})
        if crease_angle_deg not in cache:
            cache[crease_angle_deg] = (
                self.corner_normals(crease_angle_deg),
                self.creases(crease_angle_deg),
            )
        return cache[crease_angle_deg]

    def corner_normals(self, crease_angle_deg: float) -> np.ndarray:
        """Force-shading normals split at creases: (F, 3, 3), one unit normal per face corner.

        Round each vertex, its faces fall into groups joined across edges that turn by no more
        than ``crease_angle_deg`` (degrees, `creases`); each corner takes the area-weighted
        mean normal of its group. A smooth surface so shades continuously across its edges,
        while a sharp edge keeps each side's own normal (a cube's face feels flat up to its
        edges).
        """
        faces = self.faces
        n = len(faces)
        nb = np.array(self.neighbours, dtype=np.int64).reshape(-1, 3)
        smooth = ~self.creases(crease_angle_deg)
        f_ids, k_ids = np.nonzero(smooth)
        g_ids = nb[f_ids, k_ids]
        pairs = []
        for shift in (1, 2):  # the two ends of the edge opposite vertex k
            pos_f = (k_ids + shift) % 3
            v = faces[f_ids, pos_f]
            pos_g = np.argmax(faces[g_ids] == v[:, None], axis=1)
            pairs.append(np.column_stack([3 * f_ids + pos_f, 3 * g_ids + pos_g]))
        edges = np.concatenate(pairs) if pairs else np.empty((0, 2), np.int64)
        label = np.arange(3 * n)
        while True:  # connected corners share the smallest label (a fan takes a few rounds)
            low = np.minimum(label[edges[:, 0]], label[edges[:, 1]])
            new = label.copy()
            np.minimum.at(new, edges[:, 0], low)
            np.minimum.at(new, edges[:, 1], low)
            new = new[new]
            if np.array_equal(new, label):
                break
            label = new
        weighted = np.repeat(self._cross, 3, axis=0)
        total = np.column_stack([np.bincount(label, weighted[:, i], 3 * n) for i in range(3)])
        group = total[label]
        norm = np.linalg.norm(group, axis=1, keepdims=True)
        flat = np.repeat(self.normals, 3, axis=0)
        out = np.where(norm > 1e-300, group / np.where(norm > 1e-300, norm, 1.0), flat)
        return out.reshape(n, 3, 3)

    def creases(self, crease_angle_deg: float) -> np.ndarray:
        """(F, 3) bool: the edge of each face opposite its vertex k turns more than
        ``crease_angle_deg`` (degrees) to the neighbour across it, or is an open border."""
        cos_limit = math.cos(math.radians(min(max(crease_angle_deg, 0.0), 180.0)))
        nb = np.array(self.neighbours, dtype=np.int64).reshape(-1, 3)
        turn = np.einsum("ij,ikj->ik", self.normals, self.normals[np.maximum(nb, 0)])
        return (nb < 0) | (turn < cos_limit - 1e-12)

    def face_vertices(self, face: int) -> list[int]:
        """The three vertex ids of ``face``."""
        return self._face_list[face]
