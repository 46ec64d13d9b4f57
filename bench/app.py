"""Benchmark of the browser app: the servo loop with 0 and with 10 connected clients.

Starts the app on the default scene (the haptic back, simulated fingertip) on 127.0.0.1, lets the
simulated student palpate, and measures the servo loop's rate, period jitter and periods over
2 ms over ``--seconds`` with no client, then again with 10 websocket clients connected (viser's
own protocol, reading every message as a browser does; real browsers would add a software WebGL
renderer each on this machine), in a process of their own. It prints both, their ratio, and
the scene updates per second each client received (decoded frames that update /tchi nodes).

Run: python bench/app.py [--seconds 20] [--clients 10]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import socket
import time

import msgspec
import numpy as np
import websockets
import zstandard

from tchi_web.app.server import TchiApp
from tchi_web.haptics.scene import SCENES

_ZSTD = zstandard.ZstdDecompressor()


def loop_figures(app: TchiApp, seconds: float) -> dict[str, float]:
    time.sleep(seconds)
    periods = app.loop.recent_periods(seconds)
    jitter = np.abs(periods - app.loop.period) * 1e3
    return {
        "rate_hz": (len(periods)) / periods.sum(),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
        "over_2ms_share": float(np.mean(periods > 0.002)),
    }


def scene_updates(frame: bytes) -> int | None:
    """1 if a viser frame (zstd-compressed msgpack) updates a /tchi node, 0 if not, None if it
    is not a frame of messages. viser sends only what changed, so a still fingertip is absent
    from a frame that moves the cables' colours."""
    if len(frame) < 16:
        return None
    size = int.from_bytes(frame[8:16], "little")
    try:
        body = msgspec.msgpack.decode(_ZSTD.decompress(frame[16 : 16 + size]))
    except (zstandard.ZstdError, msgspec.DecodeError):
        return None
    messages = body.get("messages", []) if isinstance(body, dict) else []
    return sum(
        1
        for m in messages
        if isinstance(m, dict) and m.get("name") == "/tchi/fingertip" and "position" in m
    )


async def client(url: str, seconds: float, counts: list[int], index: int) -> None:
    async with websockets.connect(url, max_size=None, subprotocols=["viser-v1.1.1"]) as ws:
        start = None
        while True:
            message = await ws.recv()
            updates = scene_updates(message) if isinstance(message, bytes) else None
            if start is None:
                if updates:
                    start = time.monotonic()  # the first live update after the initial scene
                continue
            if time.monotonic() - start > seconds:
                return
            counts[index] += updates or 0


def crowd(url: str, seconds: float, n: int, pipe) -> None:
    counts = [0] * n

    async def run():
        await asyncio.gather(*(client(url, seconds, counts, i) for i in range(n)))

    asyncio.run(run())
    pipe.send(counts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each phase, s")
    parser.add_argument("--clients", type=int, default=10, help="clients in the second phase")
    args = parser.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = TchiApp(
        SCENES / "back.toml", device="sim?script=palpate", port=port, instructor_token="bench"
    )
    app.start()
    time.sleep(2.0)
    try:
        alone = loop_figures(app, args.seconds)
        parent, child = multiprocessing.Pipe()
        url = f"ws://127.0.0.1:{port}"
        runner = multiprocessing.Process(
            target=crowd, args=(url, args.seconds, args.clients, child)
        )
        runner.start()  # a process of its own, as browsers are
        time.sleep(3.0)  # let the clients receive the initial scene
        crowded = loop_figures(app, args.seconds - 3.0)
        counts = parent.recv()
        runner.join(30)
    finally:
        app.stop()
    print(
        f"app on {app.scene.title}, simulated fingertip palpating; loop targets: rate within "
        "1% of 1 kHz, under 0.1% of periods over 2 ms"
    )
    for name, f in (("0 clients", alone), (f"{args.clients} clients", crowded)):
        print(
            f"  {name:>10}: rate {f['rate_hz']:.2f} Hz, jitter p50 {f['jitter_p50_ms']:.4f} ms, "
            f"p99 {f['jitter_p99_ms']:.4f} ms, periods over 2 ms "
            f"{100 * f['over_2ms_share']:.3f}%"
        )
    print(
        f"  ratio {args.clients} clients / 0 clients: rate "
        f"{crowded['rate_hz'] / alone['rate_hz']:.4f}, jitter p99 "
        f"{crowded['jitter_p99_ms'] / max(alone['jitter_p99_ms'], 1e-9):.2f}"
    )
    rates = np.array(counts) / args.seconds
    print(
        f"  scene updates received per client: min {rates.min():.1f}/s, median "
        f"{np.median(rates):.1f}/s (target >= 30/s; the app publishes at {app.update_hz:g} Hz)"
    )


if __name__ == "__main__":
    main()
