"""The ``tchi-web`` command line.

Every command reports bad input (a `TchiError`: a bad argument, scene, trajectory, recording or
device) as one line on stderr and exit status 2, never a traceback. Anything else is a bug: it
keeps its traceback and exits 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NoReturn

import numpy as np

from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    TchiError,
    TensionLimits,
    VecLike,
    check_force,
    forward_kinematics,
    inverse_kinematics,
    jacobian_determinant,
    map_force,
    statics_jacobian,
)
from tchi_web.devices.recording import MODES
from tchi_web.devices.simulated import SCRIPTS


class UsageError(TchiError):
    """Bad command-line input: reported as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not argparse's usage block
        raise UsageError(f"{self.prog}: {message}")


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return value


def _scene_argument(p: argparse.ArgumentParser, what: str = "") -> None:
    p.add_argument(
        "--scene",
        default=None,
        help=f"scene file {what + ' ' if what else ''}(default: the bundled back, back.toml; "
        "a bundled scene's name alone also works)",
    )


def _mode_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode", choices=MODES, default="force", help="servo control mode (default force)"
    )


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


def _inspect_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a scene file",
        description="Load and validate a scene and summarise it: device, limits, objects, "
        "triangles, landmarks and where contact forces cannot be rendered.",
    )
    _scene_argument(p)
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

    args.scene = _scene_path(args.scene)
    scene = load_scene(args.scene)
    feasibility = scene.contact_feasibility(args.force)
    objects = []
    for obj in scene.objects:
        index = obj.mesh_index
        entry: dict = {
            "name": obj.name,
            "type": obj.type,
            "touched_triangles": 0 if index is None else len(index.faces),
            "drawn_triangles": obj.triangles(),
        }
        if obj.name in feasibility:
            entry["contact_feasible_share"] = float(feasibility[obj.name].mean())
        report = getattr(obj, "report", None)
        if report is not None:
            entry["mesh"] = {**dataclasses.asdict(report), "summary": report.describe()}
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
        touched = entry["touched_triangles"]
        surface = f", {touched} touched" if touched else ""
        drawn = sum(entry["drawn_triangles"].values())
        print(
            f"object     {entry['name']} ({entry['type']}, {drawn} triangles drawn{surface}){note}"
        )
        if "mesh" in entry:
            print(f"           mesh: {entry['mesh']['summary']}")
    print(f"triangles  {scene.triangles} drawn")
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
        "trajectory CSV (header t,x,y,z in s and m), or along the scripted palpation session "
        "of a scene with the back, as fast as possible; write the rows a recording holds.",
    )
    p.add_argument("--scene", required=True, help="scene file (.toml)")
    p.add_argument(
        "--trajectory",
        default=None,
        help="input CSV with header t,x,y,z (default: the scripted palpation session, repeated)",
    )
    p.add_argument(
        "--duration",
        type=_number,
        default=30.0,
        help="without --trajectory: seconds of palpation (default 30)",
    )
    p.add_argument(
        "--rate", type=_number, default=1000.0, help="without --trajectory: rows per s (1000)"
    )
    p.add_argument(
        "--out", required=True, help="output: .csv, or .tchi (a recording, as `run` writes)"
    )
    p.set_defaults(run=_simulate)


def _simulate_samples(args: argparse.Namespace, scene) -> Iterator[tuple[str, float, Any]]:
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
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"tchi-web simulate: --duration must be > 0 s, got {args.duration:g}")
    if not (math.isfinite(args.rate) and 10 <= args.rate <= 10_000):
        raise UsageError(f"tchi-web simulate: --rate must be 10..10000 Hz, got {args.rate:g}")
    _, points = palpation_trajectory(scene.anatomy, rate_hz=args.rate)
    for k in range(round(args.duration * args.rate)):  # the closed path, again and again
        yield f"t = {k / args.rate:.3f} s", k / args.rate, points[k % len(points)]


def _simulate(args: argparse.Namespace) -> int:
    from tchi_web.devices.recording import Recorder, TickState, read_recording, scene_meta
    from tchi_web.haptics.scene import HapticPipeline, load_scene
    from tchi_web.haptics.trajectory import TrajectoryError

    scene = load_scene(args.scene)
    out = str(args.out)
    tchi = out.endswith(".tchi")
    path = out if tchi else out + ".tmp.tchi"
    meta = scene_meta(scene, device="simulate", trajectory=str(args.trajectory or "palpate"))
    samples = _simulate_samples(args, scene)
    first = next(samples, None)
    if first is None:
        raise UsageError(f"tchi-web simulate: {args.trajectory} has no rows")
    pipeline = HapticPipeline(scene)
    pipeline.reset(first[2])
    recorder = Recorder(path, objects=[o.name for o in scene.objects], meta=meta)
    steps = contact = 0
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
    except BaseException:  # a bad row or ^C: no half-written output is left behind
        recorder.close()
        os.unlink(path)
        raise
    recorder.close()
    if not tchi:
        read_recording(path).to_csv(out)
        os.unlink(path)
    print(f"{steps} steps -> {args.out} ({contact} in contact)")
    return 0


def _run_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run the servo loop on a device, without the web app",
        description="Run the haptic servo loop: read the device, render the scene, map the "
        "forces into the tension limits, command the cables, record every tick.",
    )
    p.add_argument(
        "--device",
        default="sim",
        help="sim[?script=hold|push|palpate], udp://HOST:PORT, serial://PATH, "
        "replay://FILE (default sim)",
    )
    _scene_argument(p)
    _mode_argument(p)
    p.add_argument(
        "--target",
        default=None,
        help="position-control target: X,Y,Z in m or a landmark such as T6",
    )
    p.add_argument("--duration", type=_number, default=None, help="seconds (default: until ^C)")
    p.add_argument("--rate", type=_number, default=1000.0, help="loop rate, Hz (default 1000)")
    p.add_argument("--out", default=None, help="recording: .tchi (binary) or .csv")
    p.add_argument(
        "--playback",
        default=None,
        help="haptic playback: lead the finger along a recording's path (position mode); the "
        "stretches the cables cannot render are listed",
    )
    p.add_argument(
        "--fault-limit",
        type=int,
        default=5,
        help="more device faults than this within 10 s end the run, exit 4 (default 5; each "
        "fault before that is recovered from: ENABLE, then the force ramps in again)",
    )
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    p.set_defaults(run=_run)


def _scene_path(value: str | None):
    from tchi_web.haptics.scene import SCENES

    return SCENES / "back.toml" if value is None else value


def _parse_target(value: str | None, scene):
    if value is None:
        return None
    if scene.anatomy is not None and value in scene.anatomy.landmarks:
        mark = scene.anatomy.landmarks[value]
        return [s + 0.01 * n for s, n in zip(mark["skin"], mark["normal"], strict=True)]
    try:
        parts = [float(v) for v in value.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise UsageError(f"tchi-web run: --target must be X,Y,Z in m or a landmark, got {value!r}")
    return parts


PLAYBACK_MISS_N = 1.0
"""Haptic playback: a tick is not rendered as asked when the rendered force misses the guiding
force by more than this, N (taut cables alone miss it by their bias, about 0.4 N on the back)."""


def _playback_path(file: str) -> tuple[Callable[[float], VecLike], float]:
    """A recording's fingertip path as t (s from its start) -> position (m), and its length, s."""
    from tchi_web.devices.recording import RecordingError, read_recording
    from tchi_web.devices.review import columns

    recording = read_recording(file)
    if len(recording) < 2:
        raise RecordingError(f"{file}: the recording has fewer than 2 rows: no path to play")
    d = recording.data
    times = np.asarray(d["t"], dtype=float) - float(d["t"][0])
    points = columns(recording, ("x", "y", "z"))

    def path(t: float) -> VecLike:
        k = min(max(int(np.searchsorted(times, t)), 1), len(times) - 1)
        a, b = times[k - 1], times[k]
        s = min(max((t - a) / (b - a), 0.0), 1.0) if b > a else 1.0
        return tuple((1 - s) * points[k - 1] + s * points[k])

    return path, float(times[-1])


def _run(args: argparse.Namespace) -> int:
    import signal
    import tempfile

    from tchi_web.devices.recording import Recorder, add_note, read_recording, scene_meta
    from tchi_web.devices.registry import open_device
    from tchi_web.devices.servo import ServoLoop
    from tchi_web.haptics.scene import load_scene

    scene = load_scene(_scene_path(args.scene))
    target = _parse_target(args.target, scene)
    if args.duration is not None and args.duration <= 0:
        raise UsageError("tchi-web run: --duration must be > 0 s")
    lead, mode = None, args.mode
    if args.playback is not None:
        lead, duration = _playback_path(args.playback)
        mode = "position"
        scene.start = np.asarray(lead(0.0), dtype=float)  # a simulated finger starts there
        if args.duration is None:
            args.duration = duration
    device = open_device(args.device, scene, rate_hz=args.rate)
    recorder = None
    csv_out = None
    if args.out is not None:
        path = args.out
        if str(path).endswith(".csv"):
            csv_out = path
            fd, path = tempfile.mkstemp(suffix=".tchi", dir=os.path.dirname(os.path.abspath(path)))
            os.close(fd)
        recorder = Recorder(
            path,
            objects=[o.name for o in scene.objects],
            meta=scene_meta(
                scene,
                device=args.device,
                mode=mode,
                rate_hz=args.rate,
                playback=str(args.playback or ""),
            ),
        )
    if lead is not None:
        target = lead(0.0)
    if args.fault_limit < 0:
        raise UsageError("tchi-web run: --fault-limit must be >= 0")
    loop = ServoLoop(
        device,
        scene,
        mode=mode,
        rate_hz=args.rate,
        target=target,
        recorder=recorder,
        path=lead,
        fault_limit=args.fault_limit,
    )
    unrendered: list[tuple[float, float]] = []
    watch: Callable[[ServoLoop], None] | None = None
    if lead is not None:  # note the stretches the feasibility filter could not render

        def note_unrendered(loop: ServoLoop) -> None:
            st = loop.state
            if st is None:
                return
            s = st.step
            miss = math.dist(s.desired, s.rendered)
            if miss <= PLAYBACK_MISS_N:
                return
            t = s.t
            if unrendered and t - unrendered[-1][1] < 2.5 * loop.period:
                unrendered[-1] = (unrendered[-1][0], t)
            else:
                unrendered.append((t, t))

        watch = note_unrendered
    describe = getattr(device, "describe", None)  # a live device: what it said it is
    if describe is not None:  # said as soon as the loop runs, so a user sees what is driven

        def announce(loop: ServoLoop) -> None:
            print(f"device {describe()}", flush=True)
            loop.after_tick = watch
            if watch is not None:
                watch(loop)

        loop.after_tick = announce
    else:
        loop.after_tick = watch
    previous = signal.signal(signal.SIGTERM, lambda *_: loop.stop_event.set())
    try:
        stats = loop.run(args.duration)
    except KeyboardInterrupt:
        loop.stop_event.set()
        stats = loop.stats
    finally:
        signal.signal(signal.SIGTERM, previous)
        if recorder is not None:
            recorder.close()
    if recorder is not None and csv_out is None:  # the playback's stretches, for the viewer
        for a, b in unrendered:
            text = f"not rendered as asked for {1e3 * (b - a):.0f} ms"
            add_note(recorder.path, a, "unrendered", text, end_t=b)
    if csv_out is not None and recorder is not None:
        read_recording(recorder.path).to_csv(csv_out)
        os.unlink(recorder.path)
    summary = stats.as_dict()
    info = getattr(device, "info", None)
    summary["device"] = None if info is None else dataclasses.asdict(info)
    if lead is not None:
        total = sum(b - a for a, b in unrendered)
        listed = ", ".join(f"{a:.3f}-{b:.3f} s" for a, b in unrendered[:10])
        more = f" and {len(unrendered) - 10} more" if len(unrendered) > 10 else ""
        print(
            f"playback of {args.playback}: {len(unrendered)} stretches not rendered as asked "
            f"({total:.3f} s in all){': ' + listed + more if unrendered else ''}"
        )
        summary["unrendered"] = [[round(a, 4), round(b, 4)] for a, b in unrendered]
    print(
        f"{stats.ticks} ticks in {stats.duration_s:.3f} s: {stats.rate_hz:.1f} Hz, jitter p50 "
        f"{stats.jitter_p50_ms:.3f} ms, p99 {stats.jitter_p99_ms:.3f} ms, {stats.missed} missed,"
        f" {stats.over_2ms} periods over 2 ms, {stats.stale} stale samples, "
        f"{stats.recoveries} recoveries from device faults"
    )
    if args.json:
        print(json.dumps(summary))
    if stats.gave_up:
        print(f"tchi-web run: {stats.message}; cables commanded to t_min", file=sys.stderr)
        return 4
    if stats.link_lost:
        print(
            f"tchi-web run: device link lost ({stats.message}); cables commanded to t_min",
            file=sys.stderr,
        )
        return 3
    return 0


def _conformance_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "conformance",
        help="run the protocol v1.1 conformance checklist against a device",
        description="Drive a device with raw protocol frames and check, item by item, what "
        "docs/protocol.md requires of it: samples, DEVICE_INFO, ENABLE, commands, clamping "
        "and SATURATED in float32, BAD_COMMAND, the sequence window, DISABLE, the watchdog "
        "and garbage. Exit 0 when every item passes, 1 when one fails.",
    )
    p.add_argument("--device", required=True, help="udp://HOST:PORT or serial://PATH")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_conformance)


def _conformance(args: argparse.Namespace) -> int:
    from tchi_web.devices.conformance import run_checks
    from tchi_web.devices.registry import DeviceError, connect_transport

    try:
        transport = connect_transport(args.device)
    except DeviceError as exc:
        raise UsageError(f"tchi-web conformance: --device: {exc}") from None
    try:
        results = run_checks(transport)
    finally:
        transport.close()
    failed = [r for r in results if not r.passed]
    if args.json:
        print(
            json.dumps(
                {
                    "device": args.device,
                    "passed": not failed,
                    "checks": [dataclasses.asdict(r) for r in results],
                }
            )
        )
    else:
        for r in results:
            print(f"{'PASS' if r.passed else 'FAIL'}  {r.name}: {r.detail}")
        print(
            f"{len(results) - len(failed)} of {len(results)} checks passed"
            + (f"; failed: {', '.join(r.name for r in failed)}" if failed else "")
        )
    return 1 if failed else 0


def _emulate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "emulate",
        help="emulate TCHI firmware (protocol v1.1) in this process",
        description="Behave as the device's firmware: integrate a simulated TCHI at 1 kHz, "
        "answer with encoder counts, apply commanded tensions within limits, trip a 20 ms "
        "watchdog.",
    )
    p.add_argument(
        "--listen",
        required=True,
        help="udp://HOST:PORT (port 0 picks one) or serial://pty (a pseudo-terminal)",
    )
    _scene_argument(p, "for geometry, limits and the start")
    p.add_argument(
        "--script",
        choices=SCRIPTS,
        default="hold",
        help="what the simulated user does (default hold)",
    )
    p.add_argument("--rate", type=_number, default=1000.0, help="firmware rate, Hz (1000)")
    p.add_argument("--watchdog", type=_number, default=0.020, help="watchdog period, s (0.020)")
    p.add_argument("--monitor", default=None, help="udp://HOST:PORT that gets every sample too")
    p.set_defaults(run=_emulate)


def _emulate(args: argparse.Namespace) -> int:
    import signal

    from tchi_web.devices.emulator import DeviceEmulator
    from tchi_web.devices.registry import DeviceError, listen_transport, parse_device_uri
    from tchi_web.devices.simulated import FingerPhysics, scene_target
    from tchi_web.haptics.scene import load_scene

    scene = load_scene(_scene_path(args.scene))
    if args.script == "palpate" and scene.anatomy is None:
        raise UsageError("tchi-web emulate: --script palpate needs a scene with the back")
    physics = FingerPhysics(
        scene.geometry,
        scene.hardware,
        scene.limits,
        scene.start,
        scene_target(args.script, scene),
    )
    try:
        transport, address = listen_transport(args.listen)
    except DeviceError as exc:
        raise UsageError(f"tchi-web emulate: --listen: {exc}") from None
    monitor = None
    if args.monitor:
        uri = parse_device_uri(args.monitor)
        if uri.scheme != "udp":
            raise UsageError("tchi-web emulate: --monitor must be udp://HOST:PORT")
        monitor = uri.host_port()
    emulator = DeviceEmulator(
        transport,
        physics,
        scene.limits,
        rate_hz=args.rate,
        watchdog_s=args.watchdog,
        monitor=monitor,
    )
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: emulator.stop_event.set())
    print(f"listening on {address}", flush=True)
    emulator.serve()
    stats = transport.stats
    print(
        f"stopped: {emulator.seq} samples sent, {stats.received} frames received, "
        f"{stats.corrupt} corrupt, {stats.lost} lost",
        flush=True,
    )
    return 0


def _serve_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve the browser app (the default scene with a simulated fingertip)",
        description="Start the servo loop and a viser server that shows the TCHI, its forces "
        "and the scene live in the browser.",
    )
    _scene_argument(p)
    p.add_argument(
        "--device",
        default=None,
        help="device URI (default: the simulated fingertip; on a scene with the back, "
        "sim?script=palpate, the scripted palpation session)",
    )
    _server_arguments(p)
    _recording_arguments(p)
    p.set_defaults(run=_serve)


def _recording_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--recordings",
        default=None,
        help="folder of the session recordings (default: recordings in the data folder, "
        "$TCHI_WEB_DATA or ~/.local/share/tchi-web)",
    )
    p.add_argument(
        "--no-record",
        action="store_true",
        help="do not record the session from the start (the instructor can start it)",
    )


def _server_arguments(p: argparse.ArgumentParser, port: int = 8080, *, mode: bool = True) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=port, help=f"port (default {port})")
    p.add_argument(
        "--instructor-token",
        default=None,
        help="token that unlocks the instructor role (default: random, printed)",
    )
    if mode:
        _mode_argument(p)


def _listening(command: str, args: argparse.Namespace, make: Callable[[], Any]) -> tuple:
    """The server ``make`` builds on ``args.host``/``args.port``, and an event set by SIGTERM
    or SIGINT; a bad port or an address in use is one line (exit 2)."""
    import signal
    import threading

    if not 0 < args.port < 65536:
        raise UsageError(f"tchi-web {command}: --port must be 1-65535, got {args.port}")
    try:
        server = make()
    except OSError as exc:
        where = f"{args.host}:{args.port}"
        raise UsageError(f"tchi-web {command}: cannot serve on {where} ({exc})") from None
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    return server, done


def _serve(args: argparse.Namespace, command: str = "serve", **options: Any) -> int:
    from tchi_web.app.server import TchiApp

    app, done = _listening(
        command,
        args,
        lambda: TchiApp(
            _scene_path(args.scene),
            device=args.device,
            host=args.host,
            port=args.port,
            instructor_token=args.instructor_token,
            mode=args.mode,
            record=not args.no_record,
            recordings=args.recordings,
            **options,
        ),
    )
    app.start()
    print(f"tchi-web serving {app.station.scene.title} at {app.url}", flush=True)
    if app.trainer is not None:
        print(f"training results: {app.trainer.store.url}", flush=True)
    print(f"instructor token: {app.station.token}", flush=True)
    while not done.wait(0.2):
        if app.station.loop.stats.link_lost:
            print(
                f"tchi-web {command}: device link lost ({app.station.loop.stats.message}); cables "
                "commanded to t_min",
                file=sys.stderr,
            )
            app.stop()
            return 3
    app.stop()
    print("stopped: cables at t_min", flush=True)
    return 0


def _train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="palpation training: the student's task and the instructor's dashboard",
        description="Serve the training page (the Virtual Haptic Back task with feedback, "
        "scores stored in the results store, the instructor dashboard), or run a simulated "
        "student's course against the store with --simulate-student.",
    )
    _scene_argument(p)
    p.add_argument(
        "--device", default=None, help="device URI (default: the simulated fingertip, sim)"
    )
    p.add_argument(
        "--store",
        default=None,
        help="results store: an SQLAlchemy URL (default: SQLite in the user's data directory)",
    )
    _server_arguments(p)
    _recording_arguments(p)
    p.add_argument(
        "--method",
        choices=("staircase", "quest"),
        default="staircase",
        help="the practice's adaptive procedure (default staircase; quest needs the quest extra)",
    )
    p.add_argument(
        "--simulate-student",
        default=None,
        metavar="weber=W[,final=F][,name=N][,seed=S]",
        help="run a simulated student's course (pre-test, practice sessions, post-test) "
        "instead of serving",
    )
    p.add_argument("--sessions", type=int, default=6, help="practice sessions (default 6)")
    p.add_argument("--json", action="store_true", help="print the course's results as JSON")
    p.set_defaults(run=_train)


def _student_options(text: str) -> dict[str, str]:
    options = {}
    for part in text.split(","):
        key, eq, value = part.partition("=")
        if not eq or key.strip() not in ("weber", "final", "name", "seed"):
            raise UsageError(
                f"tchi-web train: --simulate-student: {part!r} is not weber=, final=, name= "
                "or seed="
            )
        options[key.strip()] = value.strip()
    if "weber" not in options:
        raise UsageError("tchi-web train: --simulate-student needs weber=W (a fraction)")
    return options


def _train(args: argparse.Namespace) -> int:
    from tchi_web.training.store import open_store

    if args.simulate_student is None:
        from tchi_web.app.training import TRAINING_PANELS

        store = open_store(args.store)
        if args.device is None:
            args.device = "sim"
        return _serve(args, "train", store=store, panels=TRAINING_PANELS, method=args.method)
    options = _student_options(args.simulate_student)
    if not 1 <= args.sessions <= 100:
        raise UsageError(f"tchi-web train: --sessions must be 1-100, got {args.sessions}")

    def number(key: str, kind: type = float):
        try:
            return kind(options[key])
        except ValueError:
            raise UsageError(
                f"tchi-web train: --simulate-student: {key}={options[key]} is not a "
                f"{'whole number' if kind is int else 'number'}"
            ) from None

    weber = number("weber")
    final = number("final") if "final" in options else None
    seed = number("seed", int) if "seed" in options else 0
    from tchi_web.haptics.scene import load_scene
    from tchi_web.training.student import SimulatedStudent, run_course

    scene = load_scene(_scene_path(args.scene))
    student = SimulatedStudent(weber, final, sessions=args.sessions, seed=seed)
    name = options.get("name", f"simulated weber={weber:g}")
    store = open_store(args.store)
    results = run_course(scene, student, name=name, store=store, seed=seed, method=args.method)
    rows = [
        {
            "session_id": r.session_id,
            "kind": r.kind,
            "method": r.method,
            "weber_fraction": r.weber_fraction,
            "weber_ci": list(r.weber_ci) if r.weber_ci else None,
            "accuracy": r.accuracy,
            "mean_time_s": r.mean_time_s,
            "trials": len(r.trials),
        }
        for r in results
    ]
    if args.json:
        print(json.dumps({"student": name, "store": store.url, "sessions": rows}))
    else:
        for r in rows:
            w = "-" if r["weber_fraction"] is None else f"{r['weber_fraction']:.1%}"
            print(
                f"{r['kind']:9s} Weber {w:>6s}  accuracy {r['accuracy']:.0%}  {r['trials']} trials"
            )
        print(f"stored in {store.url} as {name!r}")
    return 0


def _view_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view",
        help="open recorded sessions in the browser: timeline, events, plots, compare, export",
        description="Serve the session viewer: the first recording opens in every browser, the "
        "second (if given) is overlaid for comparison; the recordings folder can be browsed.",
    )
    p.add_argument("files", nargs="*", help="recordings (.tchi): one to view, a second to compare")
    _server_arguments(p, 8081, mode=False)
    p.add_argument("--recordings", default=None, help="folder of recordings to browse")
    p.set_defaults(run=_view)


def _view(args: argparse.Namespace) -> int:
    from tchi_web.app.viewer import RecordingViewer

    if len(args.files) > 2:
        raise UsageError("tchi-web view: give at most two recordings (one and its comparison)")
    viewer, done = _listening(
        "view",
        args,
        lambda: RecordingViewer(
            args.files,
            recordings=args.recordings,
            host=args.host,
            port=args.port,
            instructor_token=args.instructor_token,
        ),
    )
    for path in viewer.paths:
        warning = viewer.review(path).recording.warning
        if warning:
            print(f"tchi-web view: {warning}", file=sys.stderr)
    print(f"tchi-web viewing {', '.join(args.files) or viewer.folder} at {viewer.url}", flush=True)
    print(f"instructor token: {viewer.token}", flush=True)
    done.wait()
    viewer.stop()
    return 0


def _export_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a recording (or a range of it) as CSV, MCAP or one HTML replay",
        description="Write a recording's rows between --from and --to (s from its start) as "
        "CSV, as MCAP (one topic per stream, JSON schemas: Foxglove opens it), or as a "
        "self-contained HTML file replaying the 3D scene with no server.",
    )
    p.add_argument("file", help="the recording (.tchi)")
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--csv", default=None, help="write CSV here")
    out.add_argument("--mcap", default=None, help="write MCAP here")
    out.add_argument("--html", default=None, help="write the HTML replay here")
    p.add_argument("--from", dest="t_from", type=_number, default=None, help="start, s")
    p.add_argument("--to", dest="t_to", type=_number, default=None, help="end, s")
    p.add_argument("--fps", type=_number, default=15.0, help="HTML replay frames per s (15)")
    p.set_defaults(run=_export)


def _export(args: argparse.Namespace) -> int:
    from tchi_web.devices.recording import read_recording

    recording = read_recording(args.file)
    if recording.warning:
        print(f"tchi-web export: {recording.warning}", file=sys.stderr)
    if len(recording) == 0:
        raise UsageError(f"tchi-web export: {args.file}: the recording has no rows")
    t0 = float(recording.data["t"][0])
    duration = recording.duration_s
    a = 0.0 if args.t_from is None else args.t_from
    b = duration if args.t_to is None else args.t_to
    if not (0.0 <= a <= duration):
        raise UsageError(f"tchi-web export: --from must be 0..{duration:.3f} s, got {a:g}")
    if b < a:
        raise UsageError(f"tchi-web export: --to ({b:g} s) must not be before --from ({a:g} s)")
    if args.csv:
        n = recording.to_csv(args.csv, t0 + a, t0 + b)
        print(f"{n} rows ({a:.3f}-{min(b, duration):.3f} s) -> {args.csv}")
    elif args.mcap:
        from tchi_web.devices.review import export_mcap, find_events

        events = find_events(recording)
        n = export_mcap(recording, args.mcap, t0 + a, t0 + b, events=events)
        print(f"{n} messages ({a:.3f}-{min(b, duration):.3f} s) -> {args.mcap}")
    else:
        from tchi_web.app.viewer import Review, export_html

        if not (math.isfinite(args.fps) and 1 <= args.fps <= 60):
            raise UsageError(f"tchi-web export: --fps must be 1..60, got {args.fps:g}")
        frames = export_html(Review.open(args.file), args.html, a, b, fps=args.fps)
        print(f"{frames} frames ({a:.3f}-{min(b, duration):.3f} s) -> {args.html}")
    return 0


_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _solve_parser,
    _inspect_parser,
    _conformance_parser,
    _simulate_parser,
    _run_parser,
    _emulate_parser,
    _serve_parser,
    _train_parser,
    _view_parser,
    _export_parser,
]


def build_parser() -> argparse.ArgumentParser:
    """The ``tchi-web`` argument parser with all its subcommands."""
    parser = _Parser(prog="tchi-web", description=(__doc__ or "tchi-web").splitlines()[0])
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
    except TchiError as exc:  # bad input: a scene, a device, unreachable lengths, limits...
        print(f"tchi-web: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
