"""Benchmark of the app's servo loop at a high rate: the two-thumb back at 4 kHz (``--rate``)
against two palpating emulators, with 30 websocket clients (``--clients``) beside the loop.

As ``tchi-web serve --scene back_two_thumbs.toml --rate 4000 --device left=... --device
right=...`` runs it: the servo process (`LoopProcess`) ticks both devices in one compiled call
each, and the viser server in this process streams the scene to the clients, each in a process
of its own decoding every frame as a browser does (`bench/app.py`'s clients).

First the machine's floor at the same rate (the loop's own wait with no work,
`bench/loop.py`'s ``machine_floor``). Then, after the app settles, two phases of ``--seconds``
each: no client, then the clients. For each it prints, from the servo process's own figures
(its tick-start ring, its tick and missed-deadline counts, each device's faults): the measured
rate against the asked one, missed deadlines, periods over two periods (with their ratio to
the floor's), the median and 99th percentile of the period's jitter, and any watchdog trip
(a device fault, with the recoveries).

Run: python bench/rate.py [--rate 4000] [--seconds 20] [--clients 30]
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np
from app import crowd
from loop import emulate, listening, machine_floor, versus_floor

from tchi_web.app.server import TchiApp
from tchi_web.app.viewer import free_port
from tchi_web.haptics.scene import SCENES, load_scene

SCENE = "back_two_thumbs.toml"


def phase(app: TchiApp, seconds: float, floor: float) -> dict[str, float]:
    """The servo process's figures over the next ``seconds`` (s)."""
    process = app.station.process
    before = process.stats
    time.sleep(seconds)
    after = process.stats
    periods = process.recent_periods(seconds)  # the ring holds the last 15 s at 4 kHz
    period = process.period
    ticks = after.ticks - before.ticks
    over = float(np.mean(periods > 2 * period))
    jitter = np.abs(periods - period) * 1e3
    return {
        "window_s": float(periods.sum()),
        "rate_hz": len(periods) / periods.sum(),
        "missed": after.missed - before.missed,
        "ticks": ticks,
        "over": over,
        "floor_ratio": versus_floor(over, floor),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
    }


def say(name: str, f: dict, rate_hz: float) -> None:
    missed = f["missed"] / max(f["ticks"], 1)
    rate = f["rate_hz"]
    print(
        f"  {name}: rate {rate:.2f} Hz over its last {f['window_s']:.1f} s "
        f"({100 * (rate / rate_hz - 1):+.3f}% of {rate_hz:g} Hz; target within 1%), missed "
        f"deadlines {f['missed']} of {f['ticks']} ({100 * missed:.3f}%; target <= 1%), periods "
        f"over two periods {100 * f['over']:.3f}% of that window (target <= 0.1%; "
        f"{f['floor_ratio']}), jitter p50 {f['jitter_p50_ms']:.4f} ms, p99 "
        f"{f['jitter_p99_ms']:.4f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=4000.0, help="loop rate, Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="each phase, s")
    parser.add_argument("--clients", type=int, default=30, help="websocket clients")
    args = parser.parse_args()
    floor = machine_floor(args.seconds, args.rate)
    names = list(load_scene(SCENES / SCENE).device_names)
    emulators = [emulate(SCENE, "palpate", args.rate, n) for n in names]
    uris = [listening(e) for e in emulators]
    port = free_port()
    app = TchiApp(
        SCENES / SCENE,
        device=dict(zip(names, uris, strict=True)),
        port=port,
        rate_hz=args.rate,
        instructor_token="bench",
        record=False,
    )
    try:
        app.start()
        time.sleep(3.0)
        print(
            f"{SCENE} at {args.rate:g} Hz in the app's servo process, two emulators palpating "
            f"(each at {args.rate:g} Hz), {args.seconds:g} s per phase:"
        )
        say("no client", phase(app, args.seconds, floor), args.rate)
        here, there = multiprocessing.Pipe()
        url = f"ws://127.0.0.1:{port}"
        clients = multiprocessing.Process(
            target=crowd, args=(url, args.seconds + 4.0, args.clients, there)
        )
        clients.start()
        time.sleep(3.0)  # every client connected and sent the scene
        say(f"{args.clients} clients", phase(app, args.seconds, floor), args.rate)
        counts = here.recv() if here.poll(args.seconds + 30.0) else [0] * args.clients
        clients.join(10)
        rates = np.array(counts) / (args.seconds + 4.0)  # from each client's first update
        print(
            f"  scene updates received per client: min {rates.min():.1f}/s, median "
            f"{np.median(rates):.1f}/s"
        )
        for device in app.station.process.devices:
            st = device.stats
            print(
                f"  {device.name}: faults {st.faults or 'none'} (a watchdog trip is one), "
                f"recoveries {st.recoveries}, stale samples {st.stale}"
            )
    finally:
        app.stop()
        for process in emulators:
            process.terminate()
            process.wait(10)


if __name__ == "__main__":
    main()
