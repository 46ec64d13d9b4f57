"""Load and validate a scene and summarise it: device, limits, objects, triangles, landmarks and
where contact forces cannot be rendered.
"""

from __future__ import annotations

import argparse
import json

from tchi_web.cli.common import (
    number,
    scene_argument,
    scene_path,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scene_argument(p)
    p.add_argument(
        "--force",
        type=number,
        default=2.0,
        help="contact force along the skin normal for the feasibility share, N (2)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from tchi_web.haptics.scene import FINGERS_APART_M, load_scene, scene_report

    args.scene = scene_path(args.scene)
    scene = load_scene(args.scene)
    result = {**scene_report(scene, args.force), "scene": str(args.scene)}
    objects, landmarks, sites = result["objects"], result["landmarks"], result["sites"]
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"scene      {args.scene}: {scene.title}")
    print(
        f"device     Lx = {scene.geometry.lx:g} m, Lz = {scene.geometry.lz:g} m; tensions "
        f"{scene.limits.t_min:g}..{scene.limits.t_max:.3f} N; strategy {scene.strategy}"
    )
    for entry in objects:
        share = entry.get("contact_feasible_share")
        note = (
            ""
            if share is None
            else (
                f", a {args.force:g} N push along the normal is renderable on "
                f"{100 * share:.1f}% of its vertices"
            )
        )
        touched = entry["touched_triangles"]
        surface = f", {touched} touched" if touched else ""
        drawn = sum(entry["drawn_triangles"].values())
        print(
            f"object     {entry['name']} ({entry['type']}, {drawn} triangles drawn{surface}){note}"
        )
        if "mesh" in entry:
            print(f"           mesh: {entry['mesh']['summary']}")
    for entry in result["devices"] if len(result["devices"]) > 1 else []:
        where = ", ".join(f"{c:+.3f}" for c in entry["origin_m"])
        line = (
            f"device     {entry['name']}: B2 at ({where}) m, turned {entry['yaw_deg']:g} deg; "
            f"Lx = {entry['geometry']['lx']:g} m, Lz = {entry['geometry']['lz']:g} m"
        )
        if "skin_feasible_share" in entry:
            line += (
                f"; a {args.force:g} N push renderable on {100 * entry['skin_feasible_share']:.1f}%"
                f" of the skin and at {entry['sites_feasible']} of its {entry['sites_total']} "
                f"sites ({entry['sites']})"
            )
        print(line)
        if "levels" in entry:
            levels = ", ".join(f"{k} {1e3 * v:.0f}" for k, v in entry["levels"].items())
            print(f"clearance  both fingers at a level (mm): {levels}")
        if "interference" in entry:
            m = entry["interference"]
            limit = f"{1e3 * m['clearance_m']:.0f} mm"
            print(
                f"clearance  over {m['pairs']} pairs of skin points (fingers "
                f"{1e3 * FINGERS_APART_M:.0f} mm apart or more): "
                f"{100 * m['too_close_share']:.1f}% closer than {limit}, closest "
                f"{1e3 * m['closest_m']:.1f} mm; with each finger on its own side of the spine: "
                f"{100 * m['own_sides_too_close_share']:.1f}% of {m['own_sides_pairs']} pairs"
            )
    print(f"triangles  {scene.triangles} drawn")
    if landmarks:
        print("landmarks  " + " ".join(landmarks) + f"; {len(sites)} candidate sites")
    for r in scene.regions:
        print(f"region     {r.name}: radius {r.radius:g} m, stiffness x{r.factor:g}")
    print("start      (" + ", ".join(f"{c:.4f}" for c in scene.start) + ") m")
    return 0
