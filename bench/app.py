"""Benchmark of the browser app: the servo loop with 0 and with 10 connected clients.

Starts the app on the default scene (the haptic back) on 127.0.0.1 with the simulated student
palpating (the scripted session, repeated), and measures the servo loop's rate, period jitter
and periods over 2 ms over ``--seconds`` in three phases, after measuring the machine's floor
(`bench/loop.py`'s ``machine_floor``: the loop's wait alone, before the app starts):

1. no client (the baseline);
2. ``--clients`` websocket clients in a process of their own, speaking viser's protocol and
   decoding every frame as a browser does; each counts the scene updates it receives (new
   fingertip positions: viser sends only what changed);
3. one real headless Chromium page (Debian's chromium, 1280 x 800), which counts the same
   updates in the frames its web worker receives, and the frames it draws (on this machine
   WebGL is software-rendered, so drawing, not delivery, limits what it shows). Skipped with a
   message when chromium or playwright is missing.

It prints the loop figures of each phase, their ratio to the baseline, and the update rates.
Then the time an instructor's edit takes to reach every page as the servo process's answer:
``--pages`` headless websocket clients, one of them an instructor who changes t_min in the
Device panel ``--edits`` times; from each edit sent to the last page holding the answered value
(the median and the largest), and to the station's own copy of the answer.
``--lighting plain`` serves the view lit for computers without a GPU (no environment map):
compare the page's frames per second with the default's.

Run: python bench/app.py [--seconds 20] [--clients 10] [--lighting image|plain] [--pages 5]
[--edits 20]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import websockets
from loop import machine_floor, versus_floor

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import CHROMIUM_FLAGS
from guiclient import GuiClient, decode_frame, panel_of

from tchi_web.app.server import TchiApp
from tchi_web.app.view import LIGHTINGS, Lighting
from tchi_web.app.viewer import free_port
from tchi_web.haptics.scene import SCENES


def start_app(lighting: Lighting = "image") -> tuple[TchiApp, int]:
    """The app as ``tchi-web serve`` runs it (the back, the simulated student palpating), on a
    free port of 127.0.0.1, started and given 2 s to settle: (app, port)."""
    port = free_port()
    app = TchiApp(
        SCENES / "back.toml",
        device="sim?script=palpate",
        port=port,
        instructor_token="bench",
        lighting=lighting,
    )
    app.start()
    time.sleep(2.0)
    return app, port


def loop_figures(app: TchiApp, seconds: float, window: float | None = None) -> dict[str, float]:
    """Sleep ``seconds``, then the loop's figures over the last ``window`` s (default: those)."""
    time.sleep(seconds)
    periods = app.station.process.recent_periods(window or seconds)
    jitter = np.abs(periods - app.station.process.period) * 1e3
    return {
        "rate_hz": (len(periods)) / periods.sum(),
        "jitter_p50_ms": float(np.percentile(jitter, 50)),
        "jitter_p99_ms": float(np.percentile(jitter, 99)),
        "over_two_periods_share": float(np.mean(periods > 2 * app.station.process.period)),
    }


def scene_updates(frame: bytes) -> int:
    """How many new fingertip positions (any device's) one frame from the server carries."""
    return sum(
        1
        for m in decode_frame(frame)
        if str(m.get("name", "")).endswith("/fingertip") and "position" in m
    )


async def client(url: str, seconds: float, counts: list[int], index: int) -> None:
    async with websockets.connect(url, max_size=None, subprotocols=["viser-v1.1.1"]) as ws:
        start = None
        while True:
            message = await ws.recv()
            updates = scene_updates(message) if isinstance(message, bytes) else 0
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


DRAWN = """seconds => new Promise(resolve => {
  const t0 = performance.now();
  let frames = 0;
  function frame() {
    frames += 1;
    if (performance.now() - t0 < 1000 * seconds) requestAnimationFrame(frame);
    else resolve([frames, (performance.now() - t0) / 1000]);
  }
  requestAnimationFrame(frame);
})"""


def browser_phase(app: TchiApp, seconds: float) -> dict[str, float] | str:
    """Loop figures while one Chromium page shows the app, and what the page got and drew."""
    path = shutil.which("chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return "skipped: playwright is not installed"
    if path is None:
        return "skipped: Debian's chromium is not installed"
    received: list[int] = []

    def watch(ws) -> None:
        ws.on("framereceived", lambda data: received.append(scene_updates(data) or 0))

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=path, args=CHROMIUM_FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.on("websocket", watch)  # viser's web worker's socket too
            page.goto(app.url)
            page.wait_for_function(
                "() => window.__viserMutable && "
                "window.__viserMutable.nodeRefFromName['/tchi/fingertip']",
                timeout=120_000,
            )
            page.wait_for_timeout(3000)  # the initial scene, and frames already queued
            before = sum(received)
            drawn, elapsed = page.evaluate(DRAWN, seconds)
            updates = sum(received) - before
        finally:
            browser.close()
    figures = loop_figures(app, 0.0, window=elapsed)
    figures.update(received_per_s=updates / elapsed, drawn_per_s=drawn / elapsed)
    return figures


def answer_phase(app: TchiApp, pages: int, edits: int) -> dict[str, list[float]]:
    """``pages`` headless clients, the first an instructor who asks for a new t_min ``edits``
    times: for each edit, the seconds until the station holds the servo process's answer and
    until every other page received the answered value in its Device panel (the instructor's
    own page shows what it typed, which is what the device took)."""
    from tchi_web.app.panels import DevicePanel

    clients, panels = [], []
    for _ in range(pages):
        before = set(app.panels)
        clients.append(GuiClient(app.url))
        panels.append(panel_of(app, DevicePanel, before))
    clients[0].unlock("bench")
    device = app.station.devices[0]
    out: dict[str, list[float]] = {"station": [], "pages": []}
    try:
        for k in range(edits):
            value = round(0.22 + 0.01 * (k % 2 + 1), 3)
            seen = [c.count() for c in clients]
            start = time.perf_counter()
            clients[0].set(panels[0].t_min, value)
            while device.limits.t_min != value:
                if time.perf_counter() - start > 10.0:
                    raise RuntimeError(f"the servo process did not answer t_min {value} N in 10 s")
                time.sleep(0.0005)
            out["station"].append(time.perf_counter() - start)
            for client, panel, since in zip(clients[1:], panels[1:], seen[1:], strict=True):
                uuid = panel.t_min._impl.uuid
                while not _received(client, since, uuid, value):
                    if time.perf_counter() - start > 10.0:
                        raise RuntimeError(f"a page did not get t_min {value} N in 10 s")
                    time.sleep(0.0005)
            out["pages"].append(time.perf_counter() - start)
    finally:
        for client in clients:
            client.close()
    return out


def _received(client: GuiClient, since: int, uuid: str, value: float) -> bool:
    """Whether ``client`` received ``value`` for widget ``uuid`` after its message ``since``."""
    with client._lock:
        fresh = client.messages[since:]
    return any(
        m.get("type") == "GuiUpdateMessage"
        and m.get("uuid") == uuid
        and m.get("updates", {}).get("value") == value
        for m in fresh
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each phase, s")
    parser.add_argument("--clients", type=int, default=10, help="clients in the second phase")
    parser.add_argument("--lighting", choices=LIGHTINGS, default="image", help="the view's light")
    parser.add_argument("--pages", type=int, default=5, help="pages of the edit's answer")
    parser.add_argument("--edits", type=int, default=20, help="edits of t_min timed")
    args = parser.parse_args()
    floor = machine_floor(args.seconds)
    app, port = start_app(args.lighting)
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
        browser = browser_phase(app, args.seconds)
        answers = answer_phase(app, args.pages, args.edits)
    finally:
        app.stop()
    print(
        f"app on {app.station.scene.title} (lighting {app.lighting}), simulated fingertip "
        "palpating; loop targets: rate "
        "within 1% of 1 kHz, under 0.1% of periods over 2 ms"
    )
    phases = [("0 clients", alone), (f"{args.clients} clients", crowded)]
    if isinstance(browser, dict):
        phases.append(("Chromium", browser))
    for name, f in phases:
        over = f["over_two_periods_share"]
        print(
            f"  {name:>10}: rate {f['rate_hz']:.2f} Hz, jitter p50 {f['jitter_p50_ms']:.4f} ms, "
            f"p99 {f['jitter_p99_ms']:.4f} ms, periods over two "
            f"{100 * over:.3f}% ({versus_floor(over, floor)})"
        )
    for name, f in phases[1:]:
        print(
            f"  ratio {name} / 0 clients: rate {f['rate_hz'] / alone['rate_hz']:.4f}, jitter "
            f"p99 {f['jitter_p99_ms'] / max(alone['jitter_p99_ms'], 1e-9):.2f}"
        )
    rates = np.array(counts) / args.seconds
    print(
        f"  scene updates received per websocket client: min {rates.min():.1f}/s, median "
        f"{np.median(rates):.1f}/s (target >= 30/s; the app publishes at {app.update_hz:g} Hz)"
    )
    if isinstance(browser, dict):
        print(
            f"  Chromium page: received {browser['received_per_s']:.1f} scene updates/s, drew "
            f"{browser['drawn_per_s']:.1f} frames/s (software WebGL)"
        )
    else:
        print(f"  Chromium page: {browser}")
    station, every = (np.array(answers[k]) * 1e3 for k in ("station", "pages"))
    print(
        f"  an instructor's edit of t_min, {args.edits} times, {args.pages} pages: the servo "
        f"process's answer in the station after median {np.median(station):.1f} ms (max "
        f"{station.max():.1f}), in every other page after median {np.median(every):.1f} ms (max "
        f"{every.max():.1f}; target 100 ms)"
    )


if __name__ == "__main__":
    main()
