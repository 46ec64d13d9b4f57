"""Render contact forces and map them into the tension limits along a trajectory CSV (header
t,x,y,z in s and m), or along the scripted palpation session of a scene with the back, as fast
as possible; write the rows a recording holds.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from collections.abc import Iterator
from typing import Any

from tchi_web.cli.common import (
    UsageError,
    number,
)
from tchi_web.core import (
    TchiError,
    inverse_kinematics,
)


def _check_palpation(args: argparse.Namespace) -> None:
    """The scripted palpation's --duration (s) and --rate (Hz)."""
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"tchi-web simulate: --duration must be > 0 s, got {args.duration:g}")
    if not (math.isfinite(args.rate) and 10 <= args.rate <= 10_000):
        raise UsageError(f"tchi-web simulate: --rate must be 10..10000 Hz, got {args.rate:g}")


def _samples(args: argparse.Namespace, scene) -> Iterator[tuple[str, float, Any]]:
    """(where, t, position) of each step: the trajectory file's rows, or the palpation."""
    from tchi_web.haptics.trajectory import palpation_trajectory, read_trajectory

    if args.trajectory is not None:
        for line, t, position in read_trajectory(args.trajectory):
            yield f"{args.trajectory}: line {line}", t, position
        return
    if scene.anatomy is None:
        raise UsageError(
            f"tchi-web simulate: {args.scene} has no back to palpate: give --trajectory"
        )
    _check_palpation(args)
    _, points = palpation_trajectory(scene.anatomy, rate_hz=args.rate)
    for k in range(round(args.duration * args.rate)):  # the closed path, again and again
        yield f"t = {k / args.rate:.3f} s", k / args.rate, points[k % len(points)]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", required=True, help="scene file (.toml)")
    p.add_argument(
        "--trajectory",
        default=None,
        help="input CSV with header t,x,y,z (default: the scripted palpation session, repeated)",
    )
    p.add_argument(
        "--duration",
        type=number,
        default=30.0,
        help="without --trajectory: seconds of palpation (default 30)",
    )
    p.add_argument(
        "--rate", type=number, default=1000.0, help="without --trajectory: rows per s (1000)"
    )
    p.add_argument(
        "--out", required=True, help="output: .csv, or .tchi (a recording, as `run` writes)"
    )


def run(args: argparse.Namespace) -> int:
    from tchi_web.devices.recording import Recorder, TickState, check_output, scene_meta
    from tchi_web.haptics.scene import HapticPipeline, load_scene
    from tchi_web.haptics.trajectory import TrajectoryError

    check_output(args.out)
    scene = load_scene(args.scene)
    if len(scene.devices) > 1:
        return _simulate_fingers(args, scene)
    meta = scene_meta(scene, device="simulate", trajectory=str(args.trajectory or "palpate"))
    samples = _samples(args, scene)
    first = next(samples, None)
    if first is None:
        raise UsageError(f"tchi-web simulate: {args.trajectory} has no rows")
    pipeline = HapticPipeline(scene)
    pipeline.reset(first[2])
    recorder = Recorder.for_output(args.out, objects=[o.name for o in scene.objects], meta=meta)
    steps = contact = 0
    began = time.perf_counter()
    t_first = t_last = float(first[1])
    try:
        for k, (where, t, position) in enumerate(itertools.chain([first], samples), start=1):
            try:
                step = pipeline.step(t, position)
            except TchiError as exc:
                raise TrajectoryError(f"{where}: {exc}") from None
            L = inverse_kinematics(scene.geometry, step.position).tolist()
            recorder.append(TickState(step=step, lengths=(L[0], L[1], L[2]), seq=k))
            steps += 1
            contact += step.in_contact
            t_last = t
    except BaseException:  # a bad row or ^C: no half-written output is left behind
        recorder.discard()
        raise
    recorder.close()
    spent = time.perf_counter() - began
    covered = t_last - t_first
    print(
        f"{steps} steps -> {args.out} ({contact} in contact): {covered:.1f} s of fingertip "
        f"motion rendered in {spent:.1f} s, {covered / spent:.1f}x real time"
    )
    return 0


def _simulate_fingers(args: argparse.Namespace, scene) -> int:
    """``simulate`` on a scene with several devices: every finger palpates its side of the
    spine at once (`palpation_trajectory` in step), each on its own proxy and through its own
    device's filter; one row per device per step, with the clearance between them."""
    import numpy as np

    from tchi_web.core import device_clearances
    from tchi_web.devices.recording import Recorder, TickState, scene_meta
    from tchi_web.devices.simulated import PAIRED_TRAVEL_S
    from tchi_web.haptics.scene import HapticPipeline
    from tchi_web.haptics.trajectory import palpation_trajectory

    if args.trajectory is not None:
        raise UsageError(
            f"tchi-web simulate: --trajectory is one finger's path; {args.scene} has "
            f"{len(scene.devices)} devices (without it, each palpates its side)"
        )
    if scene.anatomy is None:
        raise UsageError(f"tchi-web simulate: {args.scene} has no back to palpate")
    _check_palpation(args)
    views = [scene.for_device(name) for name in scene.device_names]
    paths = []
    for view in views:
        slot = view.devices[0]
        _, points = palpation_trajectory(
            scene.anatomy,
            rate_hz=args.rate,
            sites=slot.sites(scene.anatomy),
            sweep=slot.side == "all",
            travel_s=None if slot.side == "all" else PAIRED_TRAVEL_S,
        )
        paths.append(points)
    pipelines = [HapticPipeline(view) for view in views]
    for pipeline, points in zip(pipelines, paths, strict=True):
        pipeline.reset(points[0])
    bases = [tuple(map(tuple, v.placement.base_points(v.geometry).tolist())) for v in views]
    meta = scene_meta(scene, views=views, device="simulate", trajectory="palpate")
    recorder = Recorder.for_output(args.out, objects=[o.name for o in scene.objects], meta=meta)
    n = round(args.duration * args.rate)
    contact = too_close = 0
    closest = math.inf
    began = time.perf_counter()
    try:
        for k in range(n):
            t = k / args.rate
            steps = [
                pipeline.step(t, points[k % len(points)])
                for pipeline, points in zip(pipelines, paths, strict=True)
            ]
            clearance, least, _ = device_clearances(bases, [step.position for step in steps])
            closest = min(closest, least)
            too_close += least < scene.clearance_m
            for d, (view, step) in enumerate(zip(views, steps, strict=True)):
                at = view.placement.to_device(np.asarray(step.position))
                L = inverse_kinematics(view.geometry, at).tolist()
                tick = TickState(step=step, lengths=(L[0], L[1], L[2]), seq=k + 1)
                recorder.append(tick, d, clearance[d])
                contact += step.in_contact
    except BaseException:
        recorder.discard()
        raise
    recorder.close()
    spent = time.perf_counter() - began
    print(
        f"{n} steps of {len(views)} fingers -> {args.out} ({contact} finger-steps in contact): "
        f"{n / args.rate:.1f} s of palpation rendered in {spent:.1f} s, "
        f"{n / args.rate / spent:.1f}x real time; closest approach {1e3 * closest:.1f} mm, "
        f"{too_close} steps under the {1e3 * scene.clearance_m:.0f} mm clearance"
    )
    return 0
