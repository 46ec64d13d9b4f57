"""Solve the TCHI at one pose: position, cable lengths, Jacobian, tensions, the paper's projection
test (eqs. 14-20) and the force mapped into the limits.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from tchi_web.cli.common import (
    number,
)
from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    TensionLimits,
    VecLike,
    check_force,
    forward_kinematics,
    inverse_kinematics,
    jacobian_determinant,
    map_force,
    statics_jacobian,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lx", type=number, default=0.8, help="base length Lx, m (default 0.8)")
    p.add_argument("--lz", type=number, default=0.9, help="base length Lz, m (default 0.9)")
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument(
        "--lengths",
        type=number,
        nargs=3,
        metavar=("L1", "L2", "L3"),
        help="cable lengths, m (forward kinematics, eq. 4)",
    )
    pose.add_argument(
        "--position",
        type=number,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="fingertip position, m (inverse kinematics, eq. 2)",
    )
    p.add_argument(
        "--force",
        type=number,
        nargs=3,
        metavar=("FX", "FY", "FZ"),
        default=(0.0, 0.0, 0.0),
        help="desired fingertip force, N (default 0)",
    )
    p.add_argument("--t-min", type=number, default=0.22, help="minimum tension, N (0.22)")
    p.add_argument(
        "--t-max",
        type=number,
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


def run(args: argparse.Namespace) -> int:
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

    def vec(v: VecLike, unit: str) -> str:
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
