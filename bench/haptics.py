"""Benchmark of haptic rendering on the bundled back, against compiled closest-point libraries.

Runs the haptic pipeline along a scripted palpation session (12 candidate sites pressed and
rubbed, then a sweep down the midline) the way the servo loop does (`realtime_section`: old
objects frozen, young garbage collected between ticks) and prints the median, p99 and max of
the contact step (`HapticPipeline.contact`: the proxy and the tissue force) and of the whole
pipeline step (contact, then `map_force` and the tick's record), in contact and over every
tick; then the compiled pipeline step (`CompiledPipeline`: the same contact and map in the
servo tick's C code, one call) on the same session, checked against the Python one.
Baselines, on the same contact points of the same session in the same process, one point per
call: the closest-point queries of open3d (`RaycastingScene.compute_closest_points`),
python-fcl (`distance` to a BVH), libigl (a prebuilt `AABB`) and trimesh, each printed as a
ratio to each step (install them with ``pip install -e .[bench]``; a missing one is skipped).
Then the proxy's distance error against exact closest points, fast slides over a sphere, and the
tissue along the midline.

Run: python bench/haptics.py [--baseline-points N]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import itertools
import math
import time

import numpy as np
import trimesh
from timing import per_call_us

from tchi_web.devices.compiled import CompiledPipeline
from tchi_web.devices.realtime import realtime_section
from tchi_web.haptics.mesh import MeshIndex
from tchi_web.haptics.render import Friction, ProxyMesh
from tchi_web.haptics.scene import SCENES, HapticPipeline, load_scene
from tchi_web.haptics.trajectory import palpation_trajectory


def run(pipeline: HapticPipeline, t: np.ndarray, positions: np.ndarray):
    """The session through the pipeline: (contact flags, feasible flags, proxy depths m,
    contact step µs, pipeline step µs), as the servo loop runs it."""
    pipeline.reset(positions[0])
    n = len(t)
    touching, feasible = np.zeros(n, bool), np.zeros(n, bool)
    depth, contact_us, step_us = np.zeros(n), np.empty(n), np.empty(n)
    clock = time.perf_counter_ns
    rows = positions.tolist()
    with realtime_section():
        for i, (ti, p) in enumerate(zip(t.tolist(), rows, strict=True)):
            if gc.get_count()[0] > 200:  # the loop's slack collection, between ticks
                gc.collect(0)
            t0 = clock()
            x = (p[0], p[1], p[2])
            desired, deepest, name = pipeline.contact(ti, x)
            t1 = clock()
            step = pipeline.map(ti, x, desired, deepest, name)
            t2 = clock()
            contact_us[i], step_us[i] = t1 - t0, t2 - t0
            touching[i], feasible[i], depth[i] = step.in_contact, step.feasible, step.depth
    return touching, feasible, depth, contact_us / 1e3, step_us / 1e3


def run_compiled(scene, t: np.ndarray, positions: np.ndarray):
    """The session through the compiled pipeline (`CompiledPipeline`: the servo tick's contact
    and map in C, as the compiled tick runs them, without the link): (contact flags, step µs
    per call), and how many steps' tensions differ from the Python pipeline's by over 1e-12 N."""
    compiled, python = CompiledPipeline(scene), HapticPipeline(load_scene(SCENES / "back.toml"))
    compiled.step(0.0, positions[0])  # configured, its regions set: c.step is the tick's call
    compiled.reset(positions[0])
    python.reset(positions[0])
    n = len(t)
    touching, step_us = np.zeros(n, bool), np.empty(n)
    clock = time.perf_counter_ns
    c = compiled.c
    differ = 0
    with realtime_section():
        for i, (ti, p) in enumerate(zip(t.tolist(), positions.tolist(), strict=True)):
            if gc.get_count()[0] > 200:
                gc.collect(0)
            x = (p[0], p[1], p[2])
            t0 = clock()
            c.step(ti, x)
            step_us[i] = (clock() - t0) / 1e3
            touching[i] = compiled.row[17] != 0.0
            reference = python.step(ti, x).tensions
            differ += (
                max(abs(a - b) for a, b in zip(compiled.row[13:16], reference, strict=True)) > 1e-12
            )
    return touching, step_us, differ


def floor_us(n: int, busy_us: float) -> np.ndarray:
    """The machine's floor: ``n`` timed spins of ``busy_us`` each (µs taken), with no work, as
    the session is run: what the OS and a virtual CPU's host add by themselves."""
    clock = time.perf_counter_ns
    out = np.empty(n)
    busy = int(busy_us * 1e3)
    with realtime_section():
        for i in range(n):
            t0 = clock()
            while clock() - t0 < busy:
                pass
            out[i] = clock() - t0
    return out / 1e3


def figures(us: np.ndarray) -> str:
    return (
        f"median {np.median(us):.1f} µs, p99 {np.percentile(us, 99):.1f} µs, max {us.max():.0f} µs"
    )


def baselines(skin: trimesh.Trimesh, points: np.ndarray) -> dict[str, np.ndarray]:
    """Per-point closest-point queries on the skin, µs per call, by library."""
    vertices = np.ascontiguousarray(skin.vertices, dtype=np.float64)
    faces = np.ascontiguousarray(skin.faces, dtype=np.int64)
    rows = [(p,) for p in points]
    out = {}
    if importlib.util.find_spec("open3d"):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )
        tensors = [(o3d.core.Tensor(p[None].astype(np.float32)),) for p in points]
        out["open3d RaycastingScene.compute_closest_points"] = per_call_us(
            lambda q: scene.compute_closest_points(q)["points"], tensors
        )
    if importlib.util.find_spec("fcl"):
        import fcl

        bvh = fcl.BVHModel()
        bvh.beginModel(len(vertices), len(faces))
        bvh.addSubModel(vertices, faces.astype(np.int32))
        bvh.endModel()
        body = fcl.CollisionObject(bvh)
        point = fcl.CollisionObject(fcl.Sphere(1e-12))
        request = fcl.DistanceRequest(enable_nearest_points=True)

        def fcl_query(p):
            point.setTranslation(p)
            result = fcl.DistanceResult()
            fcl.distance(body, point, request, result)
            return result.nearest_points[0]

        out["python-fcl distance (BVH)"] = per_call_us(fcl_query, rows)
    if importlib.util.find_spec("igl"):
        import igl

        tree = igl.AABB()
        tree.init(vertices, faces)
        out["libigl AABB.squared_distance"] = per_call_us(
            lambda p: tree.squared_distance(vertices, faces, p[None]), rows
        )
    skin_query = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.proximity.closest_point(skin_query, points[:2])  # build its tree first
    out["trimesh.proximity.closest_point"] = per_call_us(
        lambda p: trimesh.proximity.closest_point(skin_query, p[None]), rows[:200]
    )
    return out


def fast_slides(speeds=(0.1, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)) -> None:
    """10 mm deep round a 50 mm icosphere (5,120 faces of about 3 mm) at each speed (m/s):
    the force's largest error against k x the exact depth, and the proxy's lag."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    index = MeshIndex(sphere.vertices, sphere.faces)
    k, deep = 500.0, 0.010
    worst_ok = None
    parts = []
    for speed in speeds:
        renderer = ProxyMesh("ball", index, stiffness=k, damping=0.0, shading=False)
        arc = np.arange(0.0, 2 * math.pi, speed * 1e-3 / (0.05 - deep))
        ring = np.column_stack([np.cos(arc), np.sin(arc), 0.2 * np.sin(3 * arc)])
        ring = (0.05 - deep) * ring / np.linalg.norm(ring, axis=1, keepdims=True)
        renderer.reset(tuple(ring[0] * 1.5))
        for s in np.linspace(1.5, 1.0, 50):
            renderer.step(tuple(ring[0] * s))
        contacts = [renderer.step(tuple(p)) for p in ring.tolist()]
        _, exact, _ = trimesh.proximity.closest_point(sphere, ring)
        force = np.array([math.dist(c.force, (0, 0, 0)) for c in contacts])
        error = np.abs(force - k * exact) / (k * exact)
        lag = np.array([c.depth for c in contacts]) - exact
        parts.append(f"{speed:g} m/s {100 * error.max():.2f}% ({1e3 * lag.max():.3f} mm)")
        if error.max() <= 0.05:
            worst_ok = speed
    print(
        "fast slides 10 mm deep round a 50 mm sphere, largest force error vs k x exact depth "
        "(largest proxy lag): " + ", ".join(parts) + f"; within 5% up to {worst_ok:g} m/s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--baseline-points",
        type=int,
        default=2000,
        help="contact points each library is timed on (default 2000)",
    )
    args = parser.parse_args()

    scene = load_scene(SCENES / "back.toml")
    skin = scene.anatomy.skin
    t, positions = palpation_trajectory(scene.anatomy)
    pipeline = HapticPipeline(scene)
    run(pipeline, t[:2000], positions[:2000])  # warm-up
    contact, feasible, _, contact_us, step_us = run(pipeline, t, positions)
    print(
        f"haptic pipeline on the bundled back ({len(skin.faces)} skin triangles, "
        f"{scene.triangles} in the scene), {len(t)} steps of a palpation session "
        f"({100 * contact.mean():.0f}% in contact, {100 * feasible[contact].mean():.0f}% of "
        "contact forces renderable as asked)"
    )
    print(
        f"contact step (proxy and tissue force), in contact ({contact.sum()} ticks): "
        f"{figures(contact_us[contact])}"
    )
    print(f"  every tick ({len(t)}): {figures(contact_us)}")
    print(f"pipeline step (contact, map_force, record), in contact: {figures(step_us[contact])}")
    print(f"  every tick: {figures(step_us)} (targets: p99 < 100 µs, no tick > 300 µs)")
    run_compiled(load_scene(SCENES / "back.toml"), t[:2000], positions[:2000])  # warm-up
    c_contact, c_us, differ = run_compiled(load_scene(SCENES / "back.toml"), t, positions)
    print(
        f"compiled pipeline step (contact and map in C, one call), in contact "
        f"({c_contact.sum()} ticks): {figures(c_us[c_contact])}; every tick: {figures(c_us)}; "
        f"{differ} of {len(t)} steps' tensions differ from the Python pipeline's by over 1e-12 N"
    )
    floor = floor_us(len(t), float(np.median(step_us)))
    print(
        f"  ticks over 300 µs: {int(np.sum(step_us > 300))} of {len(t)}; the machine's floor "
        f"(as many timed {np.median(step_us):.1f} µs spins with no work): "
        f"{int(np.sum(floor > 300))} over 300 µs, max {floor.max():.0f} µs"
    )

    touching = np.flatnonzero(contact)
    pick = touching[np.linspace(0, len(touching) - 1, args.baseline_points).astype(int)]
    step_med = float(np.median(step_us[contact]))
    contact_med = float(np.median(contact_us[contact]))
    compiled_med = float(np.median(c_us[c_contact]))
    print(
        f"closest-point queries on {len(pick)} of the session's contact points, one per call "
        "(ratio = the library's median / the step's median, in contact; >= 1 means the step is "
        "as fast; target for the compiled step: >= 2, half a python-fcl query):"
    )
    for name, us in baselines(skin, positions[pick]).items():
        med = float(np.median(us))
        print(
            f"  {name}: {figures(us)} -> contact step {med / contact_med:.2f}x, pipeline step "
            f"{med / step_med:.2f}x, compiled pipeline step {med / compiled_med:.2f}x"
        )

    frictionless = load_scene(SCENES / "back.toml")
    for obj in frictionless.objects:
        obj.renderer.friction = Friction()
    exact_contact, _, exact_depth, _, _ = run(HapticPipeline(frictionless), t, positions)
    touching = np.flatnonzero(exact_contact)
    sample = touching[np.linspace(0, len(touching) - 1, 2000).astype(int)]
    proxy_distance = exact_depth[sample]
    _, exact, _ = trimesh.proximity.closest_point(skin, positions[sample])
    error = np.abs(proxy_distance - exact) * 1e3
    print(
        f"proxy distance error vs exact closest points ({len(sample)} contact steps, no "
        f"friction): median {np.median(error):.4f} mm, p99 {np.percentile(error, 99):.4f} mm, "
        f"max {error.max():.4f} mm (target < 0.1 mm)"
    )
    fast_slides()
    midline(load_scene(SCENES / "back.toml"))


def midline(scene) -> None:
    """Force 4 mm deep over each process vs the gap below it; continuity along the midline."""
    from tchi_web.haptics.anatomy import LEVELS

    renderer = scene.objects[0].renderer
    renderer.friction, renderer.damping = Friction(), 0.0
    index, marks = renderer.index, scene.anatomy.landmarks

    def on_skin(point, normal):
        a, b = point + 0.03 * normal, point - 0.03 * normal
        s, _ = index.first_hit(tuple(a), tuple(b))
        return a + s * (b - a)

    def pressed(skin, normal):
        pipeline = HapticPipeline(scene)
        pipeline.reset(skin + 0.02 * normal)
        path = [skin + d * normal for d in np.arange(0.02, -0.004 - 1e-9, -1e-4)]
        for i, p in enumerate(path):
            step = pipeline.step(i * 1e-3, p)
        return float(np.linalg.norm(step.desired))

    rises = []
    for upper, lower in itertools.pairwise(LEVELS):
        a, b = marks[upper], marks[lower]
        normal = np.asarray(a["normal"])
        gap = on_skin((np.asarray(a["skin"]) + np.asarray(b["skin"])) / 2, normal)
        rises.append(pressed(np.asarray(a["skin"]), normal) - pressed(gap, normal))
    path = []
    for a, b in itertools.pairwise(LEVELS):
        pa, pb = np.asarray(marks[a]["skin"]), np.asarray(marks[b]["skin"])
        normal = np.asarray(marks[a]["normal"])
        for s in np.linspace(0, 1, max(2, int(np.linalg.norm(pb - pa) / 0.00025)), endpoint=False):
            path.append(on_skin(pa + s * (pb - pa), normal) - 0.004 * normal)
    pipeline = HapticPipeline(scene)
    pipeline.reset(path[0] + 0.03 * np.asarray(marks[LEVELS[0]]["normal"]))
    forces = np.array([pipeline.step(i * 1e-3, p).desired for i, p in enumerate(path)])
    jump = np.linalg.norm(np.diff(forces[5:], axis=0), axis=1).max()
    print(
        f"midline, 4 mm under the skin: over each spinous process the force is "
        f"{min(rises):.2f}-{max(rises):.2f} N higher than in the gap below it (target >= "
        f"0.3 N); sweeping C7 to L5 in 0.25 mm steps the force changes by at most "
        f"{jump:.3f} N per step"
    )


if __name__ == "__main__":
    main()
