"""Triangle meshes prepared for haptic-rate queries, and validated loading of user meshes.

A `MeshIndex` buckets triangles in a uniform grid and precomputes, per face, its outward plane
and the dual vectors that turn a point into barycentric coordinates. A segment query (does the
proxy's path from ``a`` to ``b`` enter the surface, and where first?) then touches only the few
triangles in the cells the segment crosses: tens of microseconds on a 100,000-triangle mesh,
where a brute-force closest-point query takes milliseconds.

Units: metres. Faces are wound counter-clockwise seen from outside (outward normals).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["MAX_EXTENT_M", "MAX_TRIANGLES", "MeshError", "MeshIndex", "load_mesh"]

MAX_TRIANGLES = 2_000_000
"""User meshes with more triangles than this are refused (haptic rendering needs a mesh that
fits comfortably in memory and in the grid)."""

MAX_EXTENT_M = 10.0
"""User meshes larger than this (m, bounding-box diagonal) are refused: the TCHI's workspace is
under a metre, so such a mesh is in the wrong units."""

ON_FACE_M = 1e-9
"""A point this close below a face's plane (m) is on the face: the proxy's projection accepts it as
outside (`tchi_web.haptics.render`), so a segment starting there must still enter the face, or a
touch-down landing 1e-11 m inside it would pass through (float32 PLY files make such landings
common)."""
_MAX_CELL_ENTRIES = 8_000_000


class MeshError(ValueError):
    """A mesh that cannot be rendered: empty, not triangles, non-finite or absurdly large."""


def load_mesh(path: str | Path, *, scale: float = 1.0) -> trimesh.Trimesh:
    """Load a triangle mesh in any format trimesh reads, validated for haptic rendering.

    Args:
        path: mesh file.
        scale: factor applied to the vertices (e.g. 0.001 for a file in millimetres).

    Raises:
        MeshError: missing or unreadable file, no triangles, non-finite vertices, more than
            `MAX_TRIANGLES` triangles or larger than `MAX_EXTENT_M` after scaling.
    """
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
    return mesh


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
        vertex_normals: (V, 3) area-weighted unit vertex normals, for force shading.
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
        self._planes4 = np.column_stack([normals, -packed[:, 3]])  # n·q - o = [n, -o]·[q, 1]
        self.face_data: list[list[float]] = packed.tolist()
        vn = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], cross)
        norm = np.linalg.norm(vn, axis=1, keepdims=True)
        self.vertex_normals = np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)
        self._vn_list: list[list[float]] = self.vertex_normals.tolist()
        self._face_list: list[list[int]] = self.faces.tolist()
        self._build_adjacency()
        self._build_grid(tri, cell)

    def _build_adjacency(self) -> None:
        """``neighbours[f][k]``: the face across the edge of f opposite its vertex k (-1 at a
        boundary); ``convex[f][k]``: that neighbour bends away below f's plane."""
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
            convex[f_ids, k] = height <= 0.0
        self.neighbours: list[list[int]] = neighbours.tolist()
        self.convex: list[list[bool]] = convex.tolist()
        order = np.argsort(faces.ravel(), kind="stable")
        counts = np.bincount(faces.ravel(), minlength=len(self.vertices))
        splits = np.split(order // 3, np.cumsum(counts)[:-1])
        self.vertex_faces: list[list[int]] = [part.tolist() for part in splits]

    def exit_edge(
        self, face: int, a: tuple[float, float, float], b: tuple[float, float, float]
    ) -> tuple[float, int] | None:
        """Where the segment a -> b (in ``face``'s plane, a inside) leaves the triangle.

        Returns ``(lam, k)``: the point a + lam (b - a) on the edge opposite vertex k, or None
        when b is inside the triangle too.
        """
        wa = self.barycentric(face, a)
        wb = self.barycentric(face, b)
        best = None
        for k in range(3):
            if wb[k] < -1e-12:
                drop = wa[k] - wb[k]
                lam = max(wa[k], 0.0) / drop if drop > 0.0 else 0.0
                if best is None or lam < best[0]:
                    best = (lam, k)
        return best

    def closest_in_fan(
        self, vertex: int, x: tuple[float, float, float]
    ) -> tuple[tuple[float, float, float], int]:
        """Nearest point to x (m) on the faces around ``vertex``: ``(point, face)``."""
        best, best_face, best_d2 = x, -1, math.inf
        vl = self.vertices
        for face in self.vertex_faces[vertex]:
            a, b, c = (vl[i] for i in self._face_list[face])
            q = _closest_on_triangle(np.asarray(x), a, b, c)
            d2 = float(np.dot(q - x, q - x))
            if d2 < best_d2:
                best, best_face, best_d2 = (float(q[0]), float(q[1]), float(q[2])), face, d2
        return best, best_face

    def nearest_vertex(self, face: int, q: tuple[float, float, float]) -> int:
        """The vertex of ``face`` nearest q."""
        return min(self._face_list[face], key=lambda v: math.dist(self.vertices[v].tolist(), q))

    def shared_edge(self, face: int, other: int) -> tuple[int, int]:
        """The two vertex ids of the edge ``face`` and ``other`` share."""
        a = self._face_list[face]
        b = set(self._face_list[other])
        i, j = (v for v in a if v in b)
        return i, j

    def _build_grid(self, tri: np.ndarray, cell: float | None) -> None:
        lo = tri.min(axis=1)
        hi = tri.max(axis=1)
        if cell is None:
            edges = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)
            cell = 2.0 * float(np.median(edges[edges > 0])) if np.any(edges > 0) else 1.0
        self.origin = lo.min(axis=0) - 1e-9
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
        keys_all = np.concatenate(keys)
        ids_all = np.concatenate(ids)
        order = np.lexsort((keys_all[:, 2], keys_all[:, 1], keys_all[:, 0]))
        keys_all, ids_all = keys_all[order], ids_all[order]
        boundaries = np.flatnonzero(np.any(np.diff(keys_all, axis=0) != 0, axis=1)) + 1
        starts = np.concatenate([[0], boundaries])
        ends = np.concatenate([boundaries, [len(keys_all)]])
        self._grid: dict[tuple[int, int, int], np.ndarray] = {
            tuple(keys_all[s].tolist()): ids_all[s:e] for s, e in zip(starts, ends, strict=True)
        }
        self._empty = np.empty(0, dtype=np.int64)
        self._last_range: tuple[int, ...] | None = None
        self._last_ids = self._empty
        self._last_planes = self._planes4[:0]

    def candidates(self, lo: tuple[float, ...], hi: tuple[float, ...]) -> np.ndarray:
        """Ids of faces in the grid cells overlapping the box [lo, hi] (m), possibly more.

        The last answer is reused while it covers the box: the casts of one servo tick, and
        of the next ticks, mostly fall in the same few cells.
        """
        o, c = self.origin, self.cell
        i0 = math.floor((lo[0] - o[0]) / c)
        j0 = math.floor((lo[1] - o[1]) / c)
        k0 = math.floor((lo[2] - o[2]) / c)
        i1 = math.floor((hi[0] - o[0]) / c)
        j1 = math.floor((hi[1] - o[1]) / c)
        k1 = math.floor((hi[2] - o[2]) / c)
        last = self._last_range
        if (
            last is not None
            and last[0] <= i0
            and last[1] <= j0
            and last[2] <= k0
            and i1 <= last[3]
            and j1 <= last[4]
            and k1 <= last[5]
        ):
            return self._last_ids  # a superset of candidates is as good
        key = (i0, j0, k0, i1, j1, k1)
        grid = self._grid
        found = [
            grid[(i, j, k)]
            for i in range(i0, i1 + 1)
            for j in range(j0, j1 + 1)
            for k in range(k0, k1 + 1)
            if (i, j, k) in grid
        ]
        ids = self._empty if not found else found[0] if len(found) == 1 else np.concatenate(found)
        self._last_range, self._last_ids = key, ids
        self._last_planes = self._planes4[ids]
        return ids

    def first_hit(
        self,
        a: tuple[float, float, float],
        b: tuple[float, float, float],
        skip: Sequence[int] = (),
    ) -> tuple[float, int] | None:
        """First entry of the segment a -> b into the surface (crossing a face from outside).

        Returns ``(s, face)`` with the crossing point a + s (b - a), 0 <= s <= 1, or None.
        Faces in ``skip`` (those already holding a proxy) are ignored.
        """
        lo = (min(a[0], b[0]), min(a[1], b[1]), min(a[2], b[2]))
        hi = (max(a[0], b[0]), max(a[1], b[1]), max(a[2], b[2]))
        ids = self.candidates(lo, hi)
        if len(ids) == 0:
            return None
        heights = self._last_planes @ ((a[0], b[0]), (a[1], b[1]), (a[2], b[2]), (1.0, 1.0))
        cross = np.flatnonzero((heights[:, 0] >= -ON_FACE_M) & (heights[:, 1] < 0.0))
        if len(cross) == 0:
            return None
        best: tuple[float, int] | None = None
        dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        found = ids[cross].tolist()
        for (ha, hb), face in zip(heights[cross].tolist(), found, strict=True):
            drop = ha - hb
            s = ha / drop if drop > 0.0 else 0.0
            if (best is not None and s >= best[0]) or face in skip:
                continue
            f = self.face_data[face]
            qx, qy, qz = a[0] + s * dx, a[1] + s * dy, a[2] + s * dz
            u = f[4] * qx + f[5] * qy + f[6] * qz - f[7]
            v = f[8] * qx + f[9] * qy + f[10] * qz - f[11]
            if u >= -1e-9 and v >= -1e-9 and u + v <= 1.0 + 1e-9:
                best = (max(s, 0.0), face)
        return best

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
        return u >= -1e-9 and v >= -1e-9 and u + v <= 1.0 + 1e-9

    def shaded_normal(self, face: int, weights: tuple[float, float, float]) -> tuple[float, ...]:
        """Unit normal interpolated from the vertex normals (force shading)."""
        i0, i1, i2 = self._face_list[face]
        a, b, c = self._vn_list[i0], self._vn_list[i1], self._vn_list[i2]
        w0, w1, w2 = weights
        nx = w0 * a[0] + w1 * b[0] + w2 * c[0]
        ny = w0 * a[1] + w1 * b[1] + w2 * c[1]
        nz = w0 * a[2] + w1 * b[2] + w2 * c[2]
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm < 1e-12:
            return tuple(self.face_data[face][0:3])
        return nx / norm, ny / norm, nz / norm

    def face_vertices(self, face: int) -> list[int]:
        """The three vertex ids of ``face``."""
        return self._face_list[face]


def _closest_on_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point to p on triangle abc (Voronoi regions of vertices, edges, face)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)
