"""Benchmark of the servo loop against the device emulator over UDP, compiled and in Python.

Starts ``tchi-web emulate`` as a separate process on 127.0.0.1 (at the loop's rate, ``--rate``,
1 kHz by default) and runs the servo loop against it for ``--seconds`` (60 by default): the
wall scene (the emulated user pushing into the wall), then the haptic back (the emulated
student palpating the 12 candidate sites and the midline, over and over), then the back with
the observer the app's servo process feeds every tick (the training's `ContactMetrics`). Each
runs twice in this process: ticking in one compiled call per device (`CompiledTick`), then in
Python (`ServoLoop(compiled=False)` on the Python link: the reference), and prints for each:
achieved rate, period jitter p50/p99, periods over two periods, missed deadlines, link counters,
the mean time per stage, the median and 99th percentile of one device's tick (its stages,
`ServoLoop.work`) and of the whole tick (every device's and the group's: the clearance check,
the wait's bookkeeping), and the compiled tick's median as a ratio to the Python one's.

Then two fingers: the two-thumb scene, one emulator per thumb (each palpating its side of the
spine), first the left thumb's device alone, then both in one servo group: rate, periods over
two periods, and the two-device tick (both devices' ticks and the cables' clearance check)
against twice the one-device tick; compiled, then in Python.

First it measures the machine's floor: the loop's own wait (same priority, same sleep-then-spin)
with no work at all, in the same process, at the same rate. Periods over two periods there come
from the machine (a virtual CPU descheduled by its host, interrupts), not from tchi-web; each
run's share is also printed as a ratio to the floor's.

Run: python bench/loop.py [--seconds 60] [--rate 1000] [--only two]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from tchi_web.devices.realtime import (
    PeriodTally,
    realtime_priority,
    realtime_section,
    spin_margin_s,
    wait_until,
)
from tchi_web.devices.registry import open_device
from tchi_web.devices.servo import LoopStats, ServoGroup, ServoLoop
from tchi_web.haptics.scene import SCENES, TOUCH_RADIUS_M, ContactMetrics, load_scene

ROOT = Path(__file__).resolve().parents[1]


def machine_floor(seconds: float, rate_hz: float = 1000.0) -> float:
    """Run the servo loop's wait alone at ``rate_hz`` for ``seconds``; print and return the
    share of periods over two periods."""
    period = 1.0 / rate_hz
    tally = PeriodTally(period)
    longest = 0.0

    def spin() -> None:
        nonlocal longest
        margin = spin_margin_s(realtime_priority(), period)  # the loop's priority, its spin
        with realtime_section():  # and its switch interval and frozen objects
            deadline = last = time.perf_counter()
            for _ in range(round(seconds / period)):
                wait_until(deadline, margin)
                now = time.perf_counter()
                tally.add(now)
                longest = max(longest, now - last)
                last = now
                deadline += period

    thread = threading.Thread(target=spin, name="floor")
    thread.start()
    thread.join()
    share = tally.over_budget / tally.periods
    print(
        f"machine floor ({seconds:g} s of the loop's wait at {rate_hz:g} Hz with no work): rate "
        f"{tally.periods / (tally.last - tally.first):.2f} Hz, periods over two periods "
        f"({2e3 * period:g} ms) {tally.over_budget} of {tally.periods} ({100 * share:.3f}%), "
        f"longest {1e3 * longest:.2f} ms"
    )
    return share


def versus_floor(share: float, floor: float) -> str:
    """A share of periods over two periods as a ratio to the machine floor's."""
    if floor == 0.0:
        return "the machine floor had none"
    return f"{share / floor:.2f}x the machine floor"


def emulate(scene_name: str, script: str, rate_hz: float, *device: str) -> subprocess.Popen:
    """``tchi-web emulate`` on 127.0.0.1 at ``rate_hz`` (``device``: ``--device NAME`` of a
    scene with several)."""
    return subprocess.Popen(
        [sys.executable, "-m", "tchi_web", "emulate", "--listen", "udp://127.0.0.1:0"]
        + ["--scene", str(SCENES / scene_name), "--script", script, "--rate", f"{rate_hz:g}"]
        + (["--device", device[0]] if device else []),
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def listening(emulator: subprocess.Popen) -> str:
    return emulator.stdout.readline().strip().removeprefix("listening on ")  # type: ignore[union-attr]


def device(uri: str, scene, rate_hz: float, compiled: bool):
    """The device at ``uri``; ``compiled=False`` keeps the Python link too (its decoder and
    sequence tracker: the whole reference path)."""
    d = open_device(uri, scene, rate_hz=rate_hz)
    if not compiled:
        d.wire = None  # type: ignore[attr-defined]
    return d


def how(loops: list[ServoLoop]) -> str:
    """How the loops ticked."""
    whys = {loop.compiled_why for loop in loops}
    return "one compiled call per device" if whys == {""} else "Python (" + "; ".join(whys) + ")"


def timing(stats: LoopStats, floor: float, loops: list[ServoLoop], rate_hz: float) -> None:
    periods = max(stats.ticks - 1, 1)
    stale = sum(loop.stats.stale for loop in loops)
    print(
        f"  rate {stats.rate_hz:.2f} Hz ({100 * (stats.rate_hz / rate_hz - 1):+.3f}% of "
        f"{rate_hz:g} Hz; target within 1%), jitter p50 {stats.jitter_p50_ms:.4f} ms, p99 "
        f"{stats.jitter_p99_ms:.4f} ms"
    )
    print(
        f"  periods over two periods: {stats.over_two_periods} of {periods} "
        f"({100 * stats.over_two_periods / periods:.3f}%; target <= 0.1%; "
        f"{versus_floor(stats.over_two_periods / periods, floor)}), missed deadlines "
        f"{stats.missed} ({100 * stats.missed / max(stats.ticks, 1):.3f}%), stale samples "
        f"{stale}, link lost {stats.link_lost}"
    )
    each = ", ".join(
        f"{loop.name or 'the device'} median {loop.work.percentile_us(50):.1f} µs (p99 "
        f"{loop.work.percentile_us(99):.1f})"
        for loop in loops
    )
    print(
        f"  one device's tick, ticking in {how(loops)}: {each}; the whole tick (every device's "
        f"and the group's) median {stats.tick_p50_us:.1f} µs, p99 {stats.tick_p99_us:.1f} µs"
    )


def run_two(seconds: float, floor: float, rate_hz: float, compiled: bool) -> float:
    """The two-thumb scene: the left thumb's device alone, then both in one `ServoGroup`;
    returns the median two-device tick, µs (both devices' ticks and the clearance check)."""
    name = "back_two_thumbs.toml"
    world = load_scene(SCENES / name)
    names = list(world.device_names)
    emulators = [emulate(name, "palpate", rate_hz, n) for n in names]
    try:
        uris = [listening(e) for e in emulators]
        view = world.for_device(names[0])
        alone = ServoLoop(device(uris[0], view, rate_hz, compiled), view, rate_hz=rate_hz,
                          compiled=compiled)  # fmt: skip
        one = ServoGroup([alone]).run(seconds)
        print(f"{name}, {names[0]} alone ({seconds:g} s at {rate_hz:g} Hz over UDP):")
        timing(one, floor, [alone], rate_hz)
        loops = [
            ServoLoop(device(u, v, rate_hz, compiled), v, rate_hz=rate_hz, compiled=compiled)
            for u, v in zip(uris, world.views(), strict=True)
        ]
        group = ServoGroup(loops)
        both = group.run(seconds)
    finally:
        for e in emulators:
            e.terminate()
            e.wait(10)
    print(f"{name}, {' and '.join(names)} in one loop ({seconds:g} s):")
    timing(both, floor, loops, rate_hz)
    for n, loop in zip(names, loops, strict=True):
        st = loop.stats
        print(
            f"  {n}: stale samples {st.stale}, faults {st.faults or 'none'}, recoveries "
            f"{st.recoveries}, link {st.link}"
        )
    inter = group.interference()
    print(
        f"  closest approach of the cables {1e3 * (inter['closest_m'] or 0):.1f} mm "
        f"({inter['too_close_ticks']} ticks under {1e3 * world.clearance_m:g} mm); the check "
        f"{inter['check_us']:.1f} µs per tick (mean)"
    )
    two = sum(loop.work.percentile_us(50) for loop in loops) + inter["check_us"]
    print(
        f"  the two-device tick (both devices' median ticks and the mean check) {two:.1f} µs "
        f"against twice the one-device median tick {2 * alone.work.percentile_us(50):.1f} µs"
    )
    return two


def run(
    scene_name: str,
    script: str,
    seconds: float,
    floor: float,
    rate_hz: float,
    *,
    compiled: bool,
    observe: bool = False,
) -> ServoLoop:
    emulator = emulate(scene_name, script, rate_hz)
    try:
        uri = listening(emulator)
        scene = load_scene(SCENES / scene_name)
        loop = ServoLoop(device(uri, scene, rate_hz, compiled), scene, rate_hz=rate_hz,
                         compiled=compiled)  # fmt: skip
        if observe:  # as the app's servo process does: the trial's metrics from every tick
            sites = scene.anatomy.sites if scene.anatomy is not None else {}
            points = np.array([s["skin"] for s in sites.values()], dtype=float).reshape(-1, 3)
            metrics = ContactMetrics(points, list(sites), TOUCH_RADIUS_M)
            loop.observers.append(lambda tick: metrics.observe(tick.step.t, tick.step))
        stats = ServoGroup([loop]).run(seconds)
    finally:
        emulator.terminate()
        emulator.wait(10)
    stages = ", ".join(f"{k} {v:.1f}" for k, v in stats.stage_us.items() if v)
    watched = ", the trial metrics observed every tick" if observe else ""
    print(f"{scene_name} ({script}{watched}), {seconds:g} s at {rate_hz:g} Hz over UDP to {uri}:")
    timing(stats, floor, [loop], rate_hz)
    print(f"  link: {loop.stats.link}")
    print(f"  mean time per stage, µs: {stages}")
    return loop


def both_ways(scene_name: str, script: str, args, floor: float, **kw) -> None:
    """``scene_name`` compiled, then in Python: the medians' ratio."""
    fast = run(scene_name, script, args.seconds, floor, args.rate, compiled=True, **kw)
    slow = run(scene_name, script, args.seconds, floor, args.rate, compiled=False, **kw)
    a, b = fast.work.percentile_us(50), slow.work.percentile_us(50)
    print(
        f"  => one device's median tick compiled {a:.1f} µs, in Python {b:.1f} µs: "
        f"{b / a:.1f}x faster (target <= 25 µs)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each run, s")
    parser.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    parser.add_argument("--only", choices=("two",), default=None, help="only the two fingers")
    args = parser.parse_args()
    floor = machine_floor(args.seconds, args.rate)
    if args.only is None:
        both_ways("wall.toml", "push", args, floor)
        both_ways("back.toml", "palpate", args, floor)
        both_ways("back.toml", "palpate", args, floor, observe=True)
    fast = run_two(args.seconds, floor, args.rate, compiled=True)
    slow = run_two(args.seconds, floor, args.rate, compiled=False)
    print(
        f"=> the two-device tick compiled {fast:.1f} µs, in Python {slow:.1f} µs: "
        f"{slow / fast:.1f}x faster (target <= 50 µs)"
    )


if __name__ == "__main__":
    main()
