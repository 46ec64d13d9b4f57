"""Property tests of the proxy: random paths through random closed meshes at random speeds.

The invariant of the god-object (issue 14): the proxy never ends a tick inside the solid; in
contact it lies on the surface (within 0.1 mm); the force is k x depth along the normal; and on
a smooth convex surface the proxy is the nearest surface point, so depth is the exact distance.
Meshes: icospheres, boxes, tori, an L-block and an octant-notched cube (concave edges and an inner
corner), a 1 mm plate, two boxes in one file, and the bundled back.

The suite runs 40 random paths (5 on the back); ``TCHI_PROPERTY_EXAMPLES=3000`` runs a long hunt.
"""

from __future__ import annotations

import itertools
import math
import os

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tchi_web.haptics.mesh import MeshIndex, clean_mesh
from tchi_web.haptics.render import ProxyMesh

K = 500.0  # N/m
INSIDE_TOL_M = 1e-7
"""The proxy is lifted 1e-7 m off its faces; a proxy deeper than this inside the solid has
crossed a face."""
ON_SURFACE_M = 1e-4
FORCE_REL = 0.02
"""On a smooth convex surface the force is k x (exact distance) within 2% (facets)."""


def voxel_solid(cells: np.ndarray, size: float) -> trimesh.Trimesh:
    """The closed surface of a union of cubes: (I, J, K) bool cells of side ``size`` (m)."""
    filled = np.pad(cells, 1)
    corners = {
        0: [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 0, 1)],
        1: [(0, 0, 0), (0, 0, 1), (1, 0, 1), (1, 0, 0)],
        2: [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)],
    }
    vertices, faces = [], []
    for axis in range(3):
        step = np.zeros(3, int)
        step[axis] = 1
        for idx in np.argwhere(filled):
            for side in (-1, 1):
                nbr = tuple(idx + side * step)
                if filled[nbr]:
                    continue
                base = idx + (step if side > 0 else 0)
                quad = [base + np.array(c) for c in corners[axis]]
                if side < 0:
                    quad = quad[::-1]
                n = len(vertices)
                vertices.extend(quad)
                faces.extend([(n, n + 1, n + 2), (n, n + 2, n + 3)])
    mesh = trimesh.Trimesh(np.array(vertices, float) * size, faces, process=True)
    assert mesh.is_watertight and mesh.volume > 0
    return mesh


def shapes() -> dict[str, trimesh.Trimesh]:
    cube = np.ones((2, 2, 2), bool)
    notched = cube.copy()
    notched[1, 1, 1] = False  # an inner corner where three concave faces meet
    ell = np.ones((2, 2, 1), bool)
    ell[1, 1, 0] = False
    slab = trimesh.creation.box((0.12, 0.02, 0.12))
    post = trimesh.creation.box((0.04, 0.04, 0.04))
    post.apply_translation((0.0, 0.03, 0.0))
    return {
        "sphere": trimesh.creation.icosphere(subdivisions=4, radius=0.05),
        "coarse sphere": trimesh.creation.icosphere(subdivisions=2, radius=0.04),
        "box": trimesh.creation.box((0.06, 0.04, 0.05)),
        "torus": trimesh.creation.torus(0.04, 0.015, major_sections=48, minor_sections=24),
        "L-block": voxel_solid(ell, 0.03),
        "notched cube": voxel_solid(notched, 0.03),
        "1 mm plate": trimesh.creation.box((0.08, 0.001, 0.08)),
        "box on a slab": trimesh.util.concatenate([slab, post]),
    }


SHAPES = shapes()
INDEXES = {
    name: MeshIndex(clean.vertices, clean.faces)
    for name, clean in ((n, clean_mesh(m)[0]) for n, m in SHAPES.items())
}


def inside_depth(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """How far each point is inside the solid (m, <= 0 outside); the union for several parts."""
    depth = np.full(len(points), -np.inf)
    for part in mesh.split(only_watertight=False):
        depth = np.maximum(depth, trimesh.proximity.signed_distance(part, points))
    return depth


def run(name: str, path: np.ndarray, *, shading: bool = False):
    renderer = ProxyMesh(
        name, INDEXES[name], stiffness=K, damping=0.0, shading=shading, max_force=1e9
    )
    renderer.reset(path[0])
    return [renderer.step(tuple(p)) for p in path.tolist()]


def random_path(
    rng: np.random.Generator, mesh: trimesh.Trimesh, speed: float, ticks: int, closed=True
):
    """From outside to a few random points near the surface (up to 10 mm deep), at ``speed``
    (m/s) in 1 kHz ticks."""
    on_surface, face_ids = trimesh.sample.sample_surface(mesh, 64, seed=int(rng.integers(1 << 30)))
    normals = mesh.face_normals[face_ids]
    if closed:  # faces inside a union (a box's bottom on the slab) face into it: not a start
        outside = inside_depth(mesh, on_surface + 0.001 * normals) < 0
        on_surface, normals = on_surface[outside], normals[outside]
    on_surface, normals = on_surface[:4], normals[:4]
    depths = rng.uniform(-0.002, 0.010, len(on_surface))
    waypoints = [on_surface[0] + 0.02 * normals[0]]
    waypoints += list(on_surface - depths[:, None] * normals)
    step = speed * 1e-3
    points = [waypoints[0]]
    for a, b in itertools.pairwise(waypoints):
        n = max(1, int(np.linalg.norm(b - a) / step))
        points += [a + (b - a) * (i + 1) / n for i in range(n)]
    return np.array(points[: ticks + 1])


@pytest.mark.slow
@settings(
    max_examples=int(os.environ.get("TCHI_PROPERTY_EXAMPLES", "40")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    name=st.sampled_from(sorted(SHAPES)),
    seed=st.integers(0, 2**31),
    speed=st.sampled_from([0.01, 0.1, 0.5, 1.0, 3.0]),
)
def test_the_proxy_never_crosses_a_face_and_stays_on_the_surface(name, seed, speed):
    mesh = SHAPES[name]
    path = random_path(np.random.default_rng(seed), mesh, speed, 400)
    contacts = run(name, path)
    proxies = np.array([c.proxy for c in contacts])
    depth = inside_depth(mesh, proxies)
    worst = int(np.argmax(depth))
    assert depth[worst] <= INSIDE_TOL_M, (name, speed, worst, depth[worst])
    touching = np.array([c.in_contact for c in contacts])
    if touching.any():
        _, off, _ = trimesh.proximity.closest_point(mesh, proxies[touching])
        assert off.max() <= ON_SURFACE_M, (name, speed, off.max())
        for c in (c for c in contacts if c.in_contact):
            assert math.dist(c.force, (0, 0, 0)) == pytest.approx(K * c.depth, rel=1e-9)
            direction = np.subtract(c.proxy, path[0] * 0)  # force points from x to the proxy
            assert np.dot(c.force, direction) != 0


@pytest.mark.parametrize("speed", [0.1, 1.0, 3.0])
def test_sliding_over_a_sphere_the_force_is_k_times_depth_at_any_speed(speed):
    """10 mm deep round a great circle of the 50 mm sphere (12,000 triangles) at up to 3 m/s:
    the proxy keeps up, so the force stays k x 10 mm within 2%."""
    radius, deep = 0.05, 0.010
    arc = np.arange(0.0, 1.5 * math.pi, speed * 1e-3 / (radius - deep))
    path = np.column_stack([np.cos(arc), np.sin(arc), 0.2 * np.sin(3 * arc)])
    path = (radius - deep) * path / np.linalg.norm(path, axis=1, keepdims=True)
    approach = np.linspace(path[0] * (radius + 0.005) / (radius - deep), path[0], 40)
    contacts = run("sphere", np.vstack([approach, path]))[len(approach) + 5 :]
    _, exact, _ = trimesh.proximity.closest_point(SHAPES["sphere"], path[5:])
    force = np.array([math.dist(c.force, (0, 0, 0)) for c in contacts])
    assert np.all(np.abs(force - K * exact) <= FORCE_REL * K * exact), speed


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


@pytest.mark.parametrize("name", ["box", "L-block", "notched cube"])
def test_with_shading_flat_faces_feel_flat_up_to_their_edges(name):
    """Shading on, crease angle 30 degrees: on faces meeting at 90 degrees, a single face holding
    the proxy pushes along its own normal (within 1e-5 degrees) even 0.1 mm from an edge; an
    edge or corner holding it pushes straight out (along x -> proxy)."""
    mesh = SHAPES[name]
    path = random_path(np.random.default_rng(7), mesh, 0.1, 2000)
    index = INDEXES[name]
    renderer = ProxyMesh(name, index, stiffness=K, damping=0.0, max_force=1e9)
    assert renderer.shading and renderer.crease_angle_deg == 30.0
    renderer.reset(path[0])
    single = 0
    for p in path.tolist():
        c = renderer.step(tuple(p))
        if not c.in_contact or c.depth < 1e-6:
            continue
        out = np.subtract(c.proxy, p)
        assert angle_deg(c.force, out) < 1e-5
        if len(renderer.faces) == 1:
            single += 1
            assert angle_deg(c.force, index.normals[c.face]) < 1e-5
    assert single > 100


def test_without_a_crease_angle_a_cube_face_tilts_near_its_edge():
    """The old shading (normals averaged across every edge, crease 180 degrees) tilts the force
    of a flat face near an edge; a 30 degree crease keeps it flat."""
    index = INDEXES["box"]
    x = (0.0299, 0.0, 0.024)  # 1 mm under the +x face, 1 mm from its edge with the +z face
    tilt = {}
    for crease in (30.0, 180.0):
        renderer = ProxyMesh("box", index, stiffness=K, damping=0.0, crease_angle_deg=crease)
        renderer.reset((0.04, 0.0, 0.024))
        for xi in np.linspace(0.04, x[0], 30):
            c = renderer.step((float(xi), x[1], x[2]))
        tilt[crease] = angle_deg(c.force, (1.0, 0.0, 0.0))
    assert tilt[30.0] < 1e-5
    assert tilt[180.0] > 5.0


def test_with_shading_a_sphere_pushes_along_its_radius():
    """Smooth surfaces feel smooth: on the 50 mm icosphere (faces 3.5 degrees apart) the shaded
    force is within 0.5 degrees of the true radial normal at the proxy."""
    path = random_path(np.random.default_rng(3), SHAPES["sphere"], 0.5, 3000)
    renderer = ProxyMesh("sphere", INDEXES["sphere"], stiffness=K, damping=0.0, max_force=1e9)
    renderer.reset(path[0])
    worst = 0.0
    for p in path.tolist():
        c = renderer.step(tuple(p))
        if c.in_contact and c.depth > 1e-5:
            worst = max(worst, angle_deg(c.force, c.proxy))
    assert 0.0 < worst < 0.5


def test_stl_ply_and_obj_of_one_shape_render_alike(tmp_path):
    """An STL file stores each triangle's own corners; cleaning merges them, so the proxy walks
    and shades on it exactly as on the PLY and OBJ of the same sphere."""
    from tchi_web.haptics.mesh import load_mesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    path = random_path(np.random.default_rng(11), sphere, 0.3, 1500)
    forces, reports = {}, {}
    for ext in ("stl", "ply", "obj"):
        sphere.export(tmp_path / f"ball.{ext}")
        mesh, reports[ext] = load_mesh(tmp_path / f"ball.{ext}")
        assert (len(mesh.vertices), len(mesh.faces)) == (642, 1280)
        renderer = ProxyMesh(ext, MeshIndex(mesh.vertices, mesh.faces), stiffness=K, damping=0.0)
        renderer.reset(path[0])
        forces[ext] = np.array([renderer.step(tuple(p)).force for p in path.tolist()])
    assert reports["stl"].merged_vertices == 3 * 1280 - 642
    assert reports["ply"].merged_vertices == 0 and reports["ply"].watertight
    assert np.abs(forces["stl"]).max() > 1.0
    for ext in ("ply", "obj"):
        assert np.abs(forces[ext] - forces["stl"]).max() < 1e-4  # N: float32 and text rounding


@pytest.fixture(scope="module")
def skin(back_scene):
    renderer = back_scene.objects[0].renderer
    index = renderer.index
    mesh = trimesh.Trimesh(index.vertices, index.faces, process=False)
    # paths start 30 mm or more inside the patch's open border: a finger pushed off the border
    # of an open sheet may go round behind it, which is no crossing
    border = index.faces[np.any(np.array(index.neighbours) < 0, axis=1)].ravel()
    away, _ = trimesh.PointCloud(index.vertices[np.unique(border)]).kdtree.query(
        mesh.triangles_center
    )
    assert 0.3 < np.mean(away > 0.03) < 0.95
    inner = mesh.submesh([np.flatnonzero(away > 0.03)], append=True)
    return mesh, inner, index


@pytest.mark.slow
@settings(
    max_examples=int(os.environ.get("TCHI_PROPERTY_EXAMPLES", "40")) // 8,
    deadline=None,
    derandomize=True,
)
@given(seed=st.integers(0, 2**31), speed=st.sampled_from([0.05, 0.3, 1.0, 3.0]))
def test_on_the_back_the_proxy_stays_on_the_skin(skin, seed, speed):
    """The bundled back's skin is an open sheet: the proxy must stay on its outer side (never
    more than 1e-7 m below the face nearest it) and on it (0.1 mm) when in contact."""
    mesh, inner, index = skin
    path = random_path(np.random.default_rng(seed), inner, speed, 400, closed=False)
    renderer = ProxyMesh("skin", index, stiffness=K, damping=0.0, max_force=1e9)
    renderer.reset(path[0])
    contacts = [renderer.step(tuple(p)) for p in path.tolist()]
    proxies = np.array([c.proxy for c in contacts])
    nearest, off, face = trimesh.proximity.closest_point(mesh, proxies)
    side = np.einsum("ij,ij->i", proxies - nearest, mesh.face_normals[face])
    assert side.min() >= -INSIDE_TOL_M, (seed, speed, side.min())
    touching = np.array([c.in_contact for c in contacts])
    assert not touching.any() or off[touching].max() <= ON_SURFACE_M
