"""Run the haptic servo loop: read the device, render the scene, map the forces into the tension
limits, command the cables, record every tick.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    scene_argument,
    scene_path,
    stop_signal,
)
from tchi_web.core import (
    VecLike,
)

if TYPE_CHECKING:
    from tchi_web.devices.servo import LoopStats

PLAYBACK_MISS_N = 1.0
"""Haptic playback: a tick is not rendered as asked when the rendered force misses the guiding
force by more than this, N (taut cables alone miss it by their bias, about 0.4 N on the back)."""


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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--device",
        action="append",
        default=None,
        help="sim[?script=hold|push|palpate], udp://HOST:PORT, serial://PATH, "
        "replay://FILE (default sim); on a scene with several devices, NAME=URI for each "
        "(repeat it; a bare URI drives every device not named)",
    )
    scene_argument(p)
    mode_argument(p)
    p.add_argument(
        "--target",
        default=None,
        help="position-control target: X,Y,Z in m or a landmark such as T6",
    )
    p.add_argument("--duration", type=number, default=None, help="seconds (default: until ^C)")
    p.add_argument("--rate", type=number, default=1000.0, help="loop rate, Hz (default 1000)")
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


def run(args: argparse.Namespace) -> int:
    import signal

    from tchi_web.devices.recording import Recorder, add_note, check_output, scene_meta
    from tchi_web.devices.registry import open_device, parse_device_uri
    from tchi_web.devices.servo import RATE_RANGE_HZ, ServoLoop
    from tchi_web.haptics.scene import load_scene

    # every argument is checked before a file is created or the device opened
    if args.duration is not None and args.duration <= 0:
        raise UsageError("tchi-web run: --duration must be > 0 s")
    if args.fault_limit < 0:
        raise UsageError("tchi-web run: --fault-limit must be >= 0")
    low, high = RATE_RANGE_HZ
    if not low <= args.rate <= high:
        raise UsageError(f"tchi-web run: --rate must be {low:g}..{high:g} Hz, got {args.rate:g}")
    if args.out is not None:
        check_output(args.out)
    scene = load_scene(scene_path(args.scene))
    uris = device_uris("run", args.device, scene, "sim")
    if len(uris) > 1:
        return _run_group(args, scene, uris)
    args.device = next(iter(uris.values()))
    parse_device_uri(args.device)
    target = _parse_target(args.target, scene)
    lead, mode = None, args.mode
    if args.playback is not None:
        lead, duration = _playback_path(args.playback)
        mode = "position"
        scene.start = np.asarray(lead(0.0), dtype=float)  # a simulated finger starts there
        if args.duration is None:
            args.duration = duration
    stop_signal().take()  # every argument checked: it opens the device now
    device = open_device(args.device, scene, rate_hz=args.rate)
    if lead is not None:
        target = lead(0.0)
    loop = ServoLoop(
        device,
        scene,
        mode=mode,
        rate_hz=args.rate,
        target=target,
        path=lead,
        fault_limit=args.fault_limit,
    )
    device.open()  # the device's record adopted now, so that the header below holds it
    recorder = None
    if args.out is not None:
        loop.recorder = recorder = Recorder.for_output(
            args.out,
            objects=[o.name for o in scene.objects],
            meta=scene_meta(
                scene,
                device=args.device,
                mode=mode,
                rate_hz=args.rate,
                playback=str(args.playback or ""),
                device_info=_info_dict(device),
            ),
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
    stop_signal(loop.halt)  # a second signal interrupts the tick; its `finally` commands t_min
    if hasattr(signal, "SIGXFSZ"):  # a file size limit fails the recording, not the loop
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        stats = loop.run(args.duration)
    except KeyboardInterrupt:
        stats = loop.stats
    finally:
        if recorder is not None and loop.recorder is recorder:  # not dropped by a failure
            recorder.close()
    kept = recorder if recorder is not None and loop.recorder is recorder else None
    if kept is not None and kept.csv is None:  # the playback's stretches, for the viewer
        for a, b in loop.held_off_spans:
            add_note(kept.path, a, "held off", stats.held_off, end_t=b)
        for a, b in unrendered:
            text = f"not rendered as asked for {1e3 * (b - a):.0f} ms"
            add_note(kept.path, a, "unrendered", text, end_t=b)
    summary = stats.as_dict()
    summary["device"] = _info_dict(device)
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
    if stats.held_off_s > 0:
        print(f"{stats.held_off} (for {stats.held_off_s:.3f} s in all)")
    if args.json:
        print(json.dumps(summary))
    return _exit_status([("", stats)], stats.record_error)


def _run_group(args: argparse.Namespace, scene, uris: dict[str, str]) -> int:
    """``run`` on a scene with several devices: one `ServoGroup`, one recording, the figures
    per device and in all."""
    import signal

    from tchi_web.devices.recording import Recorder, scene_meta
    from tchi_web.devices.registry import open_device
    from tchi_web.devices.servo import ServoGroup, ServoLoop

    for option in ("target", "playback"):
        if getattr(args, option) is not None:
            raise UsageError(f"tchi-web run: --{option} needs a scene with one device")
    stop_signal().take()  # every argument checked: it opens the devices now
    views = [scene.for_device(name) for name in uris]
    loops = []
    for view, uri in zip(views, uris.values(), strict=True):
        device = open_device(uri, view, rate_hz=args.rate)
        loops.append(
            ServoLoop(device, view, mode=args.mode, rate_hz=args.rate, fault_limit=args.fault_limit)
        )
    for loop in loops:
        loop.device.open()  # each device's record adopted before the header is written
    recorder = None
    if args.out is not None:
        recorder = Recorder.for_output(
            args.out,
            objects=[o.name for o in scene.objects],
            meta=scene_meta(
                scene,
                views=views,
                device=" ".join(f"{n}={u}" for n, u in uris.items()),
                mode=args.mode,
                rate_hz=args.rate,
                device_info={
                    n: _info_dict(loop.device) for n, loop in zip(uris, loops, strict=True)
                },
            ),
        )
    group = ServoGroup(loops, clearance_m=scene.clearance_m, recorder=recorder)

    def announce(group: ServoGroup) -> None:  # said once the loop runs: what is driven
        for name, loop in zip(uris, loops, strict=True):
            describe = getattr(loop.device, "describe", None)
            print(f"device {name}: {describe() if describe else uris[name]}", flush=True)
        group.after_tick = None

    group.after_tick = announce
    stop_signal(group.halt)
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        group.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        if recorder is not None and group.recorder is recorder:
            recorder.close()
    first = group.stats
    summary = {
        "all": {
            k: first.as_dict()[k]
            for k in ("ticks", "missed", "rate_hz", "jitter_p50_ms", "jitter_p99_ms", "over_2ms")
        },
        "devices": {},
        "interference": group.interference(),
    }
    summary["all"]["stage_us"] = {
        stage: round(sum(loop.stats.stage_us.get(stage, 0.0) for loop in loops), 2)
        for stage in first.stage_us
    }
    print(
        f"{first.ticks} ticks of {len(loops)} devices in {first.duration_s:.3f} s: "
        f"{first.rate_hz:.1f} Hz, jitter p50 {first.jitter_p50_ms:.3f} ms, p99 "
        f"{first.jitter_p99_ms:.3f} ms, {first.missed} missed, {first.over_2ms} periods over 2 ms"
    )
    for name, loop in zip(uris, loops, strict=True):
        st = loop.stats
        entry = st.as_dict()
        entry["device"] = _info_dict(loop.device)
        summary["devices"][name] = entry
        print(
            f"{name}: {st.stale} stale samples, {st.recoveries} recoveries from device faults"
            f"{', ' + st.message if st.message else ''}"
        )
    inter = summary["interference"]
    closest = inter["closest_m"]
    print(
        f"closest approach of the devices' cables: "
        f"{'n/a' if closest is None else f'{1e3 * closest:.1f} mm'} (clearance "
        f"{1e3 * scene.clearance_m:.0f} mm; {inter['too_close_ticks']} ticks closer)"
    )
    if args.json:
        print(json.dumps(summary))
    named = [(name, loop.stats) for name, loop in zip(uris, loops, strict=True)]
    return _exit_status(named, first.record_error)


def _exit_status(devices: list[tuple[str, LoopStats]], record_error: str) -> int:
    """How a run ended, for its exit status, with one line on stderr: 4 when a device kept
    faulting, 3 when a link was lost (the device named when there are several), 5 when the
    recording stopped, else 0."""
    for name, st in devices:
        who = f"{name}: " if name else ""
        if st.gave_up:
            print(f"tchi-web run: {who}{st.message}; cables commanded to t_min", file=sys.stderr)
            return 4
        if st.link_lost:
            print(
                f"tchi-web run: {who}device link lost ({st.message}); cables commanded to t_min",
                file=sys.stderr,
            )
            return 3
    if record_error:
        print(
            f"tchi-web run: recording stopped ({record_error}); the rows before it are readable",
            file=sys.stderr,
        )
        return 5
    return 0


def _info_dict(device: object) -> dict | None:
    """The device's DEVICE_INFO record as a dict (None for a v1.0, simulated or replayed one)."""
    info = getattr(device, "info", None)
    return None if info is None else dataclasses.asdict(info)
