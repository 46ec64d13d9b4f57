"""Chaos benchmark of the live path: ``tchi-web serve`` stopped and killed at random moments.

Each run starts ``tchi-web serve`` on the wall scene against a ``tchi-web emulate`` device over
UDP (``--no-record``) and does one of, chosen at random:

1. SIGTERM or SIGINT at a random moment of start-up (0-3 s after the start);
2. SIGTERM or SIGINT while it serves;
3. SIGKILL of ``serve`` (the parent) while it serves;
4. SIGKILL of its servo process while it serves;
5. SIGKILL of the emulator (a device that goes silent) while it serves.

It prints the stops that hung (no exit within 2 s of a signal, or 10 s of a lost device),
the processes left behind (orphaned servo processes above all), the time to stop (median and
max, s), for the parent's SIGKILL the time until its servo process was gone (median and max,
ms; target 100 ms), and whether each failure reached the user (``serve``'s exit status and its
one line on stderr).

Run: python bench/chaos.py [--runs 50] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from processes import gone, marked, serve, serving, servo_of, tchi

from tchi_web.app.viewer import free_port
from tchi_web.haptics.scene import SCENES

WALL = str(SCENES / "wall.toml")
STOP_WITHIN_S = 2.0
"""A stop after a signal must end within this long, s."""
LOST_WITHIN_S = 10.0
"""A serve whose servo process or device died must end within this long, s."""
KINDS = ("signal at start-up", "signal while serving", "kill serve", "kill servo", "kill device")


def ended(proc: subprocess.Popen, timeout: float) -> float | None:
    """Seconds until ``proc`` ended (None: it did not within ``timeout``)."""
    start = time.monotonic()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return None
    return time.monotonic() - start


def one_run(kind: str, rng: random.Random) -> dict:
    """One start and stop of ``serve``; what happened."""
    emu = tchi("emulate", "--listen", "udp://127.0.0.1:0", "--scene", WALL)
    uri = emu.stdout.readline().strip().removeprefix("listening on ")
    marker = uuid.uuid4().hex
    proc = serve(
        "--device", uri, "--scene", WALL, "--no-record", "--port", str(free_port()), marker=marker
    )
    result: dict = {"kind": kind, "hung": False, "told": True, "servo_gone_ms": None}
    try:
        if kind == "signal at start-up":
            time.sleep(rng.uniform(0.0, 3.0))
        else:
            serving(proc)
            time.sleep(rng.uniform(0.0, 1.0))
        if kind in ("signal at start-up", "signal while serving"):
            proc.send_signal(rng.choice([signal.SIGTERM, signal.SIGINT]))
            took = ended(proc, STOP_WITHIN_S)
            result["hung"] = took is None
        elif kind == "kill serve":
            servo = servo_of(proc.pid)
            start = time.monotonic()
            proc.kill()
            took = 0.0
            result["hung"] = not gone([servo], timeout=LOST_WITHIN_S)
            result["servo_gone_ms"] = 1e3 * (time.monotonic() - start)
        else:
            victim = servo_of(proc.pid) if kind == "kill servo" else emu.pid
            os.kill(victim, signal.SIGKILL)
            took = ended(proc, LOST_WITHIN_S)
            result["hung"] = took is None
            err = proc.stderr.read() if took is not None else ""
            lines = err.strip().splitlines()
            result["told"] = proc.returncode == 3 and len(lines) == 1
        result["stop_s"] = took
    finally:
        for p in (proc, emu):
            if p.poll() is None:
                p.kill()
                p.wait()
    result["left"] = len(marked(marker)) if not gone(marked(marker), timeout=5.0) else 0
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="starts and stops of serve")
    parser.add_argument("--seed", type=int, default=1, help="random seed")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    results = [one_run(rng.choice(KINDS), rng) for _ in range(args.runs)]
    stops = [r["stop_s"] for r in results if r.get("stop_s")]
    servo = [r["servo_gone_ms"] for r in results if r["servo_gone_ms"] is not None]
    print(f"{args.runs} runs of tchi-web serve against tchi-web emulate (seed {args.seed})")
    for kind in KINDS:
        print(f"  {kind:>22}: {sum(r['kind'] == kind for r in results)} runs")
    print(f"  stops that hung: {sum(r['hung'] for r in results)}")
    print(f"  processes left behind: {sum(r['left'] for r in results)}")
    if stops:
        print(
            f"  time to stop: median {np.median(stops):.3f} s, max {max(stops):.3f} s "
            f"(target {STOP_WITHIN_S:g} s after a signal)"
        )
    if servo:
        print(
            f"  servo process gone after its parent's SIGKILL: median {np.median(servo):.1f} ms,"
            f" max {max(servo):.1f} ms (target 100 ms)"
        )
    told = [r for r in results if r["kind"] in ("kill servo", "kill device")]
    print(f"  failures that reached the user (exit 3, one line): {sum(r['told'] for r in told)}"
          f" of {len(told)}")  # fmt: skip


if __name__ == "__main__":
    main()
