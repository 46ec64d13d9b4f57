"""Benchmark of haptic rendering on the bundled back: the whole pipeline per servo step.

Runs `HapticPipeline.step` (contact, tissue force, friction, map_force, tensions) along a scripted
palpation session (12 candidate sites pressed and rubbed, then a sweep down the midline) and
prints the median, p99 and max per step in contact (and over every tick). The baselines run on
points of the same session where the finger is in contact: a cold `MeshIndex` segment query (the
cast a touch-down makes, with no proxy state to reuse) and `trimesh.proximity.closest_point`, one
point per call and all points in one batched call, each printed as a ratio to the in-contact
step. Then it replays the
session without friction and compares the proxy's distance to the fingertip with the exact
closest-point distance (the proxy's distance error). Last, the tissue along the midline:
the force 4 mm under the skin over each spinous process against the gap below it, and the
largest step change of the force sweeping down the midline 4 mm deep in 0.25 mm steps.

Run: python bench/haptics.py [--baseline-points N]
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import trimesh
from timing import per_call_us

from tchi_web.haptics.render import Friction
from tchi_web.haptics.scene import SCENES, HapticPipeline, load_scene
from tchi_web.haptics.trajectory import palpation_trajectory


def run(pipeline: HapticPipeline, t: np.ndarray, positions: np.ndarray):
    pipeline.reset(positions[0])
    steps, times = [], np.empty(len(t))
    clock = time.perf_counter_ns
    rows = positions.tolist()
    for i, (ti, p) in enumerate(zip(t.tolist(), rows, strict=True)):
        t0 = clock()
        steps.append(pipeline.step(ti, p))
        times[i] = clock() - t0
    return steps, times / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--baseline-points",
        type=int,
        default=200,
        help="points timed with trimesh's closest_point (default 200)",
    )
    args = parser.parse_args()

    scene = load_scene(SCENES / "back.toml")
    skin = scene.anatomy.skin
    t, positions = palpation_trajectory(scene.anatomy)
    pipeline = HapticPipeline(scene)
    run(pipeline, t[:2000], positions[:2000])  # warm-up
    steps, times = run(pipeline, t, positions)
    contact = np.array([s.in_contact for s in steps])
    feasible = np.array([s.feasible for s in steps])
    print(
        f"haptic pipeline on the bundled back ({len(skin.faces)} skin triangles, "
        f"{scene.triangles} in the scene), {len(t)} steps of a palpation session "
        f"({100 * contact.mean():.0f}% in contact, {100 * feasible[contact].mean():.0f}% of "
        "contact forces renderable as asked)"
    )
    in_contact = times[contact]
    med = float(np.median(in_contact))
    print(
        f"pipeline step in contact ({contact.sum()} steps): median {med:.1f} µs, p99 "
        f"{np.percentile(in_contact, 99):.1f} µs, max {in_contact.max():.0f} µs "
        "(targets: median <= 50 µs, p99 <= 200 µs)"
    )
    print(
        f"  every tick ({len(times)}, free space included): median {np.median(times):.1f} µs, "
        f"p99 {np.percentile(times, 99):.1f} µs, max {times.max():.0f} µs"
    )

    # Baselines, on points of the same session where the finger touches the skin.
    touching = np.flatnonzero(contact)
    pick = touching[np.linspace(0, len(touching) - 1, args.baseline_points).astype(int)]
    index = scene.objects[0].renderer.index
    casts = []  # a touch-down: the segment from 20 mm out along the skin normal to the point
    for i in pick:
        proxy = np.asarray(steps[i].proxy)
        normal = np.asarray(
            index.vertex_normals[np.argmin(np.linalg.norm(index.vertices - proxy, axis=1))]
        )
        casts.append((tuple((proxy + 0.02 * normal).tolist()), tuple(positions[i].tolist())))
    cold = per_call_us(lambda a, b: index.first_hit(a, b), casts)
    trimesh.proximity.closest_point(skin, positions[pick[:2]])  # build its tree first
    single = per_call_us(
        lambda q: trimesh.proximity.closest_point(skin, q), [(positions[i : i + 1],) for i in pick]
    )
    t0 = time.perf_counter_ns()
    trimesh.proximity.closest_point(skin, positions[pick])
    batched = (time.perf_counter_ns() - t0) / 1e3 / len(pick)
    print(f"baselines on {len(pick)} contact points (the in-contact step median / baseline):")
    print(
        f"  a cold MeshIndex segment query (a touch-down cast, no proxy state): median "
        f"{np.median(cold):.1f} µs -> the step costs {med / np.median(cold):.2f}x of it"
    )
    print(
        f"  trimesh.proximity.closest_point, one point per call: median {np.median(single):.0f} "
        f"µs -> the step is {np.median(single) / med:.0f}x faster (target >= 100x)"
    )
    print(
        f"  trimesh.proximity.closest_point, all {len(pick)} points in one call: {batched:.0f} "
        f"µs per point -> the step is {batched / med:.0f}x faster"
    )

    frictionless = load_scene(SCENES / "back.toml")
    for obj in frictionless.objects:
        obj.renderer.friction = Friction()
    exact_steps, _ = run(HapticPipeline(frictionless), t, positions)
    touching = np.flatnonzero([s.in_contact for s in exact_steps])
    sample = touching[np.linspace(0, len(touching) - 1, 2000).astype(int)]
    proxy_distance = np.array([exact_steps[i].depth for i in sample])
    _, exact, _ = trimesh.proximity.closest_point(skin, positions[sample])
    error = np.abs(proxy_distance - exact) * 1e3
    print(
        f"proxy distance error vs exact closest points ({len(sample)} contact steps, no "
        f"friction): median {np.median(error):.4f} mm, p99 {np.percentile(error, 99):.4f} mm, "
        f"max {error.max():.4f} mm (target < 0.1 mm)"
    )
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
