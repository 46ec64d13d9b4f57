"""Benchmark of the servo loop at 1 kHz against the device emulator over UDP.

Starts ``tchi-web emulate`` as a separate process on 127.0.0.1, runs the servo loop against it
for ``--seconds`` (60 by default) with the wall scene (the emulated user pushing into the wall),
then again with the haptic back scene (the emulated student palpating the 12 candidate sites
and the midline, over and over), and a third time on the back with the observer the app's servo
process feeds every tick (the training's `ContactMetrics`: path, forces, the time near each
site), and prints for each: achieved rate, period jitter p50/p99, the share of periods over 2 ms,
missed deadlines, link counters and the mean time per stage; for the third, the apply stage's
cost of the observer (its "record" stage against the second run's).

Then two fingers: the two-thumb scene, one emulator per thumb (each palpating its side of the
spine), first the left thumb's device alone, then both in one servo group: rate, jitter p99,
periods over 2 ms, and the two-device tick (both devices' stages and the cables' clearance
check) against twice the one-device tick.

First it measures the machine's floor: the loop's own wait (same priority, same sleep-then-spin)
with no work at all, in the same process. Periods over 2 ms there come from the machine (a
virtual CPU descheduled by its host, interrupts), not from tchi-web; each run's share is also
printed as a ratio to the floor's.

Run: python bench/loop.py [--seconds 60] [--only two]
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


def machine_floor(seconds: float) -> float:
    """Run the servo loop's wait alone at 1 kHz for ``seconds``; print and return the share of
    periods over 2 ms."""
    period = 1e-3
    tally = PeriodTally(period)
    longest = 0.0

    def spin() -> None:
        nonlocal longest
        margin = spin_margin_s(realtime_priority())  # the loop's own priority and spin margin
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
        f"machine floor ({seconds:g} s of the loop's wait with no work): rate "
        f"{tally.periods / (tally.last - tally.first):.2f} Hz, periods over 2 ms "
        f"{tally.over_budget} of {tally.periods} ({100 * share:.3f}%), longest "
        f"{1e3 * longest:.1f} ms"
    )
    return share


def versus_floor(share: float, floor: float) -> str:
    """A share of periods over 2 ms as a ratio to the machine floor's."""
    if floor == 0.0:
        return "the machine floor had none"
    return f"{share / floor:.2f}x the machine floor"


def emulate(scene_name: str, script: str, *device: str) -> subprocess.Popen:
    """``tchi-web emulate`` on 127.0.0.1 (``device``: ``--device NAME`` of a scene with several)."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tchi_web",
            "emulate",
            "--listen",
            "udp://127.0.0.1:0",
            "--scene",
            str(SCENES / scene_name),
            "--script",
            script,
            *(["--device", device[0]] if device else []),
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def listening(emulator: subprocess.Popen) -> str:
    return emulator.stdout.readline().strip().removeprefix("listening on ")  # type: ignore[union-attr]


def timing(stats: LoopStats, floor: float, loops: list[ServoLoop]) -> None:
    periods = max(stats.ticks - 1, 1)
    stale = sum(loop.stats.stale for loop in loops)
    print(
        f"  rate {stats.rate_hz:.2f} Hz ({100 * (stats.rate_hz / 1000 - 1):+.3f}% of 1 kHz; "
        f"target within 1%), jitter p50 {stats.jitter_p50_ms:.4f} ms, p99 "
        f"{stats.jitter_p99_ms:.4f} ms"
    )
    print(
        f"  periods over two periods: {stats.over_two_periods} of {periods} "
        f"({100 * stats.over_two_periods / periods:.3f}%; target < 0.1%; "
        f"{versus_floor(stats.over_two_periods / periods, floor)}), missed deadlines "
        f"{stats.missed}, stale samples {stale}, link lost {stats.link_lost}"
    )
    print(
        f"  a tick's work (every device's and the group's): median {stats.tick_p50_us:.1f} µs, "
        f"p99 {stats.tick_p99_us:.1f} µs; ticking in {_how(loops)}"
    )


def _how(loops: list[ServoLoop]) -> str:
    whys = {loop.compiled_why for loop in loops}
    return "one compiled call per device" if whys == {""} else "Python (" + "; ".join(whys) + ")"


def run_two(seconds: float, floor: float) -> None:
    """The two-thumb scene: the left thumb's device alone, then both in one `ServoGroup`."""
    name = "back_two_thumbs.toml"
    world = load_scene(SCENES / name)
    names = list(world.device_names)
    emulators = [emulate(name, "palpate", n) for n in names]
    try:
        uris = [listening(e) for e in emulators]
        view = world.for_device(names[0])
        alone = ServoLoop(open_device(uris[0], view), view)
        one = ServoGroup([alone]).run(seconds)
        print(f"{name}, {names[0]} alone ({seconds:g} s at 1 kHz over UDP):")
        timing(one, floor, [alone])
        loops = [ServoLoop(open_device(u, v), v) for u, v in zip(uris, world.views(), strict=True)]
        group = ServoGroup(loops)
        both = group.run(seconds)
    finally:
        for e in emulators:
            e.terminate()
            e.wait(10)
    print(f"{name}, {' and '.join(names)} in one loop ({seconds:g} s):")
    timing(both, floor, loops)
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
        f"{inter['check_us']:.1f} µs per tick"
    )
    tick_one = sum(one.stage_us.values())
    tick_two = sum(both.stage_us.values())  # both devices' stages and the clearance check
    print(
        f"  the two-device tick {tick_two:.1f} µs against twice the one-device tick "
        f"{2 * tick_one:.1f} µs: ratio {tick_two / (2 * tick_one):.2f}"
    )


def run(
    scene_name: str, script: str, seconds: float, floor: float, *, observe: bool = False
) -> LoopStats:
    emulator = emulate(scene_name, script)
    try:
        uri = listening(emulator)
        scene = load_scene(SCENES / scene_name)
        loop = ServoLoop(open_device(uri, scene), scene)
        if observe:  # as the app's servo process does: the trial's metrics from every tick
            sites = scene.anatomy.sites if scene.anatomy is not None else {}
            points = np.array([s["skin"] for s in sites.values()], dtype=float).reshape(-1, 3)
            metrics = ContactMetrics(points, list(sites), TOUCH_RADIUS_M)
            loop.observers.append(lambda tick: metrics.observe(tick.step.t, tick.step))
        stats = ServoGroup([loop]).run(seconds)
    finally:
        emulator.terminate()
        emulator.wait(10)
    stages = ", ".join(f"{k} {v:.1f}" for k, v in stats.stage_us.items())
    watched = ", the trial metrics observed every tick" if observe else ""
    print(f"{scene_name} ({script}{watched}), {seconds:g} s at 1 kHz over UDP to {uri}:")
    timing(stats, floor, [loop])
    print(f"  link: {loop.stats.link}")
    print(f"  mean time per stage, µs: {stages}")
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each run, s")
    parser.add_argument("--only", choices=("two",), default=None, help="only the two fingers")
    args = parser.parse_args()
    floor = machine_floor(args.seconds)
    if args.only == "two":
        run_two(args.seconds, floor)
        return
    run("wall.toml", "push", args.seconds, floor)
    plain = run("back.toml", "palpate", args.seconds, floor)
    watched = run("back.toml", "palpate", args.seconds, floor, observe=True)
    a, b = plain.stage_us["record"], watched.stage_us["record"]
    print(
        f"the observer's cost: apply stage's record part {b:.1f} µs per tick with it, {a:.1f} µs "
        f"without ({b - a:+.1f} µs; the whole tick {sum(watched.stage_us.values()):.1f} against "
        f"{sum(plain.stage_us.values()):.1f} µs, ratio "
        f"{sum(watched.stage_us.values()) / sum(plain.stage_us.values()):.2f})"
    )
    run_two(args.seconds, floor)


if __name__ == "__main__":
    main()
