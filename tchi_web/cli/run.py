"""Run the haptic servo loop: read every device of the scene, render, map the forces into the
tension limits, command the cables, record every tick.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from tchi_web.cli.common import (
    UsageError,
    device_uris,
    mode_argument,
    number,
    per_device,
    scene_argument,
    scene_path,
    stop_signal,
)
from tchi_web.core import TchiError, VecLike

if TYPE_CHECKING:
    from tchi_web.devices.servo import ServoGroup, ServoLoop

PLAYBACK_MISS_N = 1.0
"""Haptic playback: a tick is not rendered as asked when the rendered force misses the guiding
force by more than this, N (taut cables alone miss it by their bias, about 0.4 N on the back)."""

Path = Callable[[float], VecLike]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--device",
        action="append",
        default=None,
        help="sim[?script=hold|push|palpate], udp://HOST:PORT, serial://PATH, "
        "replay://FILE (default sim); NAME=URI for one of the scene's devices (repeat it; a "
        "bare URI drives every device not named)",
    )
    scene_argument(p)
    mode_argument(p)
    p.add_argument(
        "--target",
        action="append",
        default=None,
        help="position-control target: X,Y,Z in m or a landmark such as T6; NAME=TARGET for "
        "one device (as --device)",
    )
    p.add_argument("--duration", type=number, default=None, help="seconds (default: until ^C)")
    p.add_argument("--rate", type=number, default=1000.0, help="loop rate, Hz (default 1000)")
    p.add_argument("--out", default=None, help="recording: .tchi (binary) or .csv")
    p.add_argument(
        "--playback",
        default=None,
        help="haptic playback: lead each finger along its path in a recording (position mode; "
        "the recording's device of the same name); the stretches the cables cannot render are "
        "listed",
    )
    p.add_argument(
        "--fault-limit",
        type=int,
        default=5,
        help="more device faults than this within 10 s end the run, exit 4 (default 5; each "
        "fault before that is recovered from: ENABLE, then the force ramps in again)",
    )
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")


def _checked(args: argparse.Namespace) -> None:
    """Every argument that needs no scene, before a file is created or a device opened."""
    from tchi_web.devices.recording import check_output
    from tchi_web.devices.servo import RATE_RANGE_HZ

    if args.duration is not None and args.duration <= 0:
        raise UsageError("tchi-web run: --duration must be > 0 s")
    if args.fault_limit < 0:
        raise UsageError("tchi-web run: --fault-limit must be >= 0")
    low, high = RATE_RANGE_HZ
    if not low <= args.rate <= high:
        raise UsageError(f"tchi-web run: --rate must be {low:g}..{high:g} Hz, got {args.rate:g}")
    if args.out is not None:
        check_output(args.out)


def _target(scene) -> Callable[[str], list[float]]:
    """A ``--target`` value as a point, m: X,Y,Z, or a landmark (1 cm off its skin)."""

    def parse(value: str) -> list[float]:
        if scene.anatomy is not None and value in scene.anatomy.landmarks:
            mark = scene.anatomy.landmarks[value]
            return [s + 0.01 * n for s, n in zip(mark["skin"], mark["normal"], strict=True)]
        try:
            parts = [float(v) for v in value.split(",")]
        except ValueError:
            parts = []
        if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
            raise TchiError(f"must be X,Y,Z in m or a landmark, got {value!r}")
        return parts

    return parse


def _playback_paths(file: str, names) -> tuple[dict[str, Path], float]:
    """Each device's fingertip path in a recording (its device of the same name) as t (s from
    its start) -> position (m), and the recording's length, s."""
    from tchi_web.devices.recording import RecordingError, read_recording
    from tchi_web.devices.review import columns

    recording = read_recording(file)
    if len(recording) < 2:
        raise RecordingError(f"{file}: the recording has fewer than 2 rows: no path to play")
    paths: dict[str, Path] = {}
    for name in names:
        finger = recording.finger(name)
        if len(finger) < 2:
            raise RecordingError(f"{file}: the recording has fewer than 2 rows of {name}")
        d = finger.data
        times = np.asarray(d["t"], dtype=float) - float(d["t"][0])
        points = columns(finger, ("x", "y", "z"))

        def path(t: float, times=times, points=points) -> VecLike:
            k = min(max(int(np.searchsorted(times, t)), 1), len(times) - 1)
            a, b = times[k - 1], times[k]
            s = min(max((t - a) / (b - a), 0.0), 1.0) if b > a else 1.0
            return tuple((1 - s) * points[k - 1] + s * points[k])

        paths[name] = path
    return paths, recording.duration_s


def _loops(args: argparse.Namespace, scene) -> tuple[list[ServoLoop], str, dict[str, str]]:
    """Every device's loop (opened: its record adopted, so that the header holds it), the
    control mode and each device's URI; each argument checked before the first device opens."""
    from tchi_web.devices.registry import open_device
    from tchi_web.devices.servo import ServoLoop

    names = scene.device_names
    uris = device_uris("run", args.device, scene, "sim")
    targets = per_device("run", "--target", args.target, names, None, _target(scene))
    paths: dict[str, Path | None] = dict.fromkeys(names)
    mode = args.mode
    if args.playback is not None:
        found, duration = _playback_paths(args.playback, names)
        paths.update(found)
        mode = "position"
        args.duration = duration if args.duration is None else args.duration
    stop_signal().take()  # every argument checked: it opens the devices now
    loops = []
    for view in scene.views():
        name = view.devices[0].name
        path = paths[name]
        if path is not None:  # a simulated finger starts where the path does
            view.update_device(0, start=np.asarray(path(0.0), dtype=float))
        device = open_device(uris[name], view, rate_hz=args.rate)
        loop = ServoLoop(
            device,
            view,
            mode=mode,
            rate_hz=args.rate,
            target=targets[name] if path is None else path(0.0),
            path=path,
            fault_limit=args.fault_limit,
        )
        loops.append(loop)
    for loop in loops:
        loop.device.open()
    return loops, mode, uris


class _Playback:
    """Each tick of a haptic playback: the stretches each finger's rendered force missed the
    guiding force by more than `PLAYBACK_MISS_N` (s from the start: (from, to))."""

    def __init__(self, group: ServoGroup):
        from tchi_web.devices.servo import Spans

        self.spans = [Spans() for _ in group.loops]

    def __call__(self, group: ServoGroup) -> None:
        for loop, spans in zip(group.loops, self.spans, strict=True):
            st = loop.state
            if st is not None and math.dist(st.step.desired, st.step.rendered) > PLAYBACK_MISS_N:
                spans.add(group.stats.ticks, st.step.t)


def run(args: argparse.Namespace) -> int:
    import signal

    from tchi_web.devices.recording import Recorder
    from tchi_web.devices.servo import ServoGroup
    from tchi_web.haptics.scene import load_scene

    _checked(args)
    scene = load_scene(scene_path(args.scene))
    loops, mode, uris = _loops(args, scene)
    group = ServoGroup(loops)
    if args.out is not None:
        group.recorder = Recorder.for_output(
            args.out,
            objects=[o.name for o in scene.objects],
            meta=group.header(
                device=" ".join(f"{name}={uri}" for name, uri in uris.items()),
                mode=mode,
                rate_hz=args.rate,
                playback=str(args.playback or ""),
            ),
        )
    recorder = group.recorder
    playback = _Playback(group) if args.playback is not None else None

    def announce(group: ServoGroup) -> None:  # said once the loop runs: what is driven
        for name, loop in zip(group.names, group.loops, strict=True):
            print(f"device {name}: {loop.device.describe()}", flush=True)
        group.after_tick = playback
        if playback is not None:
            playback(group)

    group.after_tick = announce
    stop_signal(group.halt)  # a second signal interrupts the tick; its `finally` commands t_min
    if hasattr(signal, "SIGXFSZ"):  # a file size limit fails the recording, not the loop
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        group.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        if recorder is not None and group.recorder is recorder:  # not dropped by a failure
            recorder.close()
    kept = recorder if recorder is not None and group.recorder is recorder else None
    if kept is not None and kept.csv is None:
        _notes(kept.path, group, playback)
    _report(args, group, playback)
    return _exit_status(group)


def _notes(path, group: ServoGroup, playback: _Playback | None) -> None:
    """The stretches a viewer shows: each device's force held off, a playback's misses."""
    from tchi_web.devices.recording import add_note, device_labels

    missed = playback.spans if playback is not None else [[] for _ in group.loops]
    labels = device_labels(group.names)
    for label, loop, spans in zip(labels, group.loops, missed, strict=True):
        who = f"{label}: " if label else ""
        for a, b in loop.held_off_spans:
            add_note(path, a, "held off", who + loop.stats.held_off, end_t=b)
        for a, b in spans:
            text = f"{who}not rendered as asked for {1e3 * (b - a):.0f} ms"
            add_note(path, a, "unrendered", text, end_t=b)


def _report(args: argparse.Namespace, group: ServoGroup, playback: _Playback | None) -> None:
    """The run's lines and its JSON: the loop's figures, then each device's."""
    st = group.stats
    summary = {**st.as_dict(), "devices": {}, "interference": group.interference()}
    print(
        f"{st.ticks} ticks of {len(group.loops)} device{'s' * (len(group.loops) != 1)} in "
        f"{st.duration_s:.3f} s: {st.rate_hz:.1f} Hz, jitter p50 {st.jitter_p50_ms:.3f} ms, p99 "
        f"{st.jitter_p99_ms:.3f} ms, {st.missed} missed, {st.over_two_periods} periods over two "
        f"({2000 / args.rate:g} ms)"
    )
    spans = playback.spans if playback is not None else [[] for _ in group.loops]
    for name, loop, missed in zip(group.names, group.loops, spans, strict=True):
        ds = loop.stats
        entry = ds.as_dict()
        entry["device"] = None if loop.device.info is None else loop.device.info.as_dict()
        print(
            f"{name}: {ds.stale} stale samples, {ds.recoveries} recoveries from device faults"
            f"{', ' + ds.message if ds.message else ''}"
        )
        if ds.held_off_s > 0:
            print(f"{name}: {ds.held_off} (for {ds.held_off_s:.3f} s in all)")
        if playback is not None:
            total = sum(b - a for a, b in missed)
            listed = ", ".join(f"{a:.3f}-{b:.3f} s" for a, b in missed[:10])
            more = f" and {len(missed) - 10} more" if len(missed) > 10 else ""
            print(
                f"{name}: playback of {args.playback}: {len(missed)} stretches not rendered as "
                f"asked ({total:.3f} s in all){': ' + listed + more if missed else ''}"
            )
            entry["unrendered"] = [[round(a, 4), round(b, 4)] for a, b in missed]
        summary["devices"][name] = entry
    inter = summary["interference"]
    if inter["closest_m"] is not None:
        print(
            f"closest approach of the devices' cables: {1e3 * inter['closest_m']:.1f} mm "
            f"(clearance {1e3 * group.clearance_m:.0f} mm; {inter['too_close_ticks']} ticks "
            "closer)"
        )
    if args.json:
        print(json.dumps(summary))


def _exit_status(group: ServoGroup) -> int:
    """How a run ended, for its exit status, with one line on stderr: 4 when a device kept
    faulting, 3 when a link was lost (the device named where there are several), 5 when the
    recording stopped, else 0."""
    st = group.stats
    if st.gave_up:
        print(f"tchi-web run: {st.message}; cables commanded to t_min", file=sys.stderr)
        return 4
    if st.link_lost:
        print(
            f"tchi-web run: device link lost ({st.message}); cables commanded to t_min",
            file=sys.stderr,
        )
        return 3
    if st.record_error:
        print(
            f"tchi-web run: recording stopped ({st.record_error}); the rows before it are readable",
            file=sys.stderr,
        )
        return 5
    return 0
