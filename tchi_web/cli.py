"""The ``tchi-web`` command line.

Every command reports bad input as one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Callable, Sequence

import numpy as np

from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    TensionLimits,
    check_force,
    forward_kinematics,
    inverse_kinematics,
    jacobian_determinant,
    map_force,
    statics_jacobian,
)


class UsageError(Exception):
    """Bad command-line input: reported as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise UsageError(f"{self.prog}: {message}")


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return value


def _solve_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve",
        help="kinematics, statics and force feasibility at one pose",
        description="Solve the TCHI at one pose: position, cable lengths, Jacobian, tensions, "
        "the paper's projection test (eqs. 14-20) and the force mapped into the limits.",
    )
    p.add_argument("--lx", type=_number, default=0.8, help="base length Lx, m (default 0.8)")
    p.add_argument("--lz", type=_number, default=0.9, help="base length Lz, m (default 0.9)")
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument(
        "--lengths",
        type=_number,
        nargs=3,
        metavar=("L1", "L2", "L3"),
        help="cable lengths, m (forward kinematics, eq. 4)",
    )
    pose.add_argument(
        "--position",
        type=_number,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="fingertip position, m (inverse kinematics, eq. 2)",
    )
    p.add_argument(
        "--force",
        type=_number,
        nargs=3,
        metavar=("FX", "FY", "FZ"),
        default=(0.0, 0.0, 0.0),
        help="desired fingertip force, N (default 0)",
    )
    p.add_argument("--t-min", type=_number, default=0.22, help="minimum tension, N (0.22)")
    p.add_argument(
        "--t-max",
        type=_number,
        default=None,
        help="maximum tension, N (default: what the paper's motors allow)",
    )
    p.add_argument(
        "--strategy",
        choices=STRATEGIES,
        default="nearest",
        help="mapping of an infeasible force (default nearest)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_solve)


def _solve(args: argparse.Namespace) -> int:
    geometry = Geometry(lx=args.lx, lz=args.lz)
    t_max = HardwareSpec().t_max if args.t_max is None else args.t_max
    limits = TensionLimits(t_min=args.t_min, t_max=t_max)
    if args.lengths is not None:
        lengths = np.array(args.lengths)
        position = forward_kinematics(geometry, lengths)
    else:
        position = np.array(args.position)
        lengths = inverse_kinematics(geometry, position)
    force = np.array(args.force)
    paper = check_force(geometry, position, force)
    bounded = check_force(geometry, position, force, limits)
    mapped = map_force(geometry, position, force, limits, args.strategy)
    result = {
        "position": position.tolist(),
        "lengths": lengths.tolist(),
        "jacobian": statics_jacobian(geometry, position).tolist(),
        "determinant": float(jacobian_determinant(geometry, position)),
        "force": force.tolist(),
        "tensions": paper.tensions.tolist(),
        "L": paper.L,
        "x0": paper.x0,
        "z0": paper.z0,
        "feasible": bounded.feasible,
        "feasible_positive": paper.feasible,
        "projection_feasible": paper.projection_feasible,
        "limits": {"t_min": limits.t_min, "t_max": limits.t_max},
        "reason": bounded.reason,
        "mapped": {
            "force": mapped.force.tolist(),
            "tensions": mapped.tensions.tolist(),
            "strategy": mapped.strategy,
            "error": mapped.error,
            "saturated": list(mapped.saturated),
        },
    }
    if args.json:
        print(
            json.dumps(
                {
                    k: (None if isinstance(v, float) and math.isnan(v) else v)
                    for k, v in result.items()
                }
            )
        )
        return 0

    def vec(v: Sequence[float], unit: str) -> str:
        return "(" + ", ".join(f"{c:+.4f}" for c in v) + f") {unit}"

    verdict = {True: "feasible", False: "NOT feasible"}
    lines = [
        f"geometry       Lx = {geometry.lx:g} m, Lz = {geometry.lz:g} m",
        f"position P     {vec(position, 'm')}",
        f"lengths L      {vec(lengths, 'm')}",
        "jacobian A     "
        + "\n               ".join(vec(row, "") for row in statics_jacobian(geometry, position)),
        f"determinant    {result['determinant']:+.6f}  (eq. 10)",
        f"force F        {vec(force, 'N')}",
        f"tensions T     {vec(paper.tensions, 'N')}  (eq. 13)",
        f"projection     L = {paper.L:+.4f} m, x0 = {paper.x0:+.4f} m, z0 = {paper.z0:+.4f} m"
        "  (eqs. 16-17)",
        f"paper verdict  {verdict[paper.projection_feasible]} by eq. (20); tensions > 0: "
        f"{verdict[paper.feasible]}",
        f"with limits    {verdict[bounded.feasible]} for {limits.t_min:g} N <= t <= "
        f"{limits.t_max:g} N" + (f": {bounded.reason}" if bounded.reason else ""),
        f"mapped ({mapped.strategy:<7}) {vec(mapped.force, 'N')}, tensions "
        f"{vec(mapped.tensions, 'N')}, error {mapped.error:.4f} N",
    ]
    print("\n".join(lines))
    return 0


def _inspect_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a scene file",
        description="Load and validate a scene and summarise it: device, limits, objects, "
        "triangles, landmarks and where contact forces cannot be rendered.",
    )
    p.add_argument("--scene", required=True, help="scene file (.toml)")
    p.add_argument(
        "--force",
        type=_number,
        default=2.0,
        help="contact force along the skin normal for the feasibility share, N (2)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_inspect)


def _inspect(args: argparse.Namespace) -> int:
    from tchi_web.haptics.scene import load_scene

    scene = load_scene(args.scene)
    feasibility = scene.contact_feasibility(args.force)
    objects = []
    for obj in scene.objects:
        entry = {
            "name": obj.name,
            "type": obj.kind,
            "triangles": 0 if obj.mesh is None else len(obj.mesh.faces),
        }
        entry.update({f"{k}_triangles": len(m.faces) for k, m in obj.extra.items()})
        if obj.name in feasibility:
            entry["contact_feasible_share"] = float(feasibility[obj.name].mean())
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
    result = {
        "scene": str(args.scene),
        "title": scene.title,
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
        "contact_force_n": args.force,
    }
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
        print(f"object     {entry['name']} ({entry['type']}, {entry['triangles']} triangles){note}")
    print(f"triangles  {scene.triangles}")
    if landmarks:
        print("landmarks  " + " ".join(landmarks) + f"; {len(sites)} candidate sites")
    for r in scene.regions:
        print(f"region     {r.name}: radius {r.radius:g} m, stiffness x{r.factor:g}")
    print("start      (" + ", ".join(f"{c:.4f}" for c in scene.start) + ") m")
    return 0


def _simulate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="run the haptic pipeline offline along a fingertip trajectory",
        description="Render contact forces and map them into the tension limits along a "
        "trajectory CSV (header t,x,y,z in s and m), as fast as possible.",
    )
    p.add_argument("--scene", required=True, help="scene file (.toml)")
    p.add_argument("--trajectory", required=True, help="input CSV with header t,x,y,z")
    p.add_argument("--out", required=True, help="output CSV")
    p.set_defaults(run=_simulate)


def _simulate(args: argparse.Namespace) -> int:
    from tchi_web.haptics.scene import HapticPipeline, load_scene
    from tchi_web.haptics.trajectory import SIMULATE_COLUMNS, read_trajectory, step_row

    scene = load_scene(args.scene)
    samples = read_trajectory(args.trajectory)
    pipeline = HapticPipeline(scene)
    pipeline.reset(samples[0][2])
    rows = []
    for line, t, position in samples:
        try:
            rows.append(step_row(pipeline.step(t, position)))
        except ValueError as exc:
            raise ValueError(f"{args.trajectory}: line {line}: {exc}") from None
    with open(args.out, "w", newline="") as out:
        writer = csv.writer(out)
        writer.writerow(SIMULATE_COLUMNS)
        writer.writerows(rows)
    contact = sum(1 for r in rows if r[-4] == 1)
    print(f"{len(rows)} steps -> {args.out} ({contact} in contact)")
    return 0


_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _solve_parser,
    _inspect_parser,
    _simulate_parser,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``tchi-web`` argument parser with all its subcommands."""
    parser = _Parser(prog="tchi-web", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
        return args.run(args)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    except ValueError as exc:  # bad values: UnreachableError, SingularPoseError, limits...
        print(f"tchi-web: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
