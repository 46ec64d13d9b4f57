"""Protocol v1.1 with both reference devices: `tchi-web emulate` (Python) and the C firmware in
``firmware/`` built with cc. The same host tests run against both: the conformance checklist, a
second run against a running device, recovery after a host stall, a stray frame far ahead, and
DEVICE_INFO checked against the scene."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT
from processes import firmware_args

from tchi_web.devices import DeviceEmulator, FingerPhysics, UdpTransport
from tchi_web.devices.conformance import run_checks
from tchi_web.devices.protocol import (
    COMMAND_PAYLOAD,
    LinkStats,
    MessageType,
    SequenceTracker,
    decode,
    encode,
    f32,
)
from tchi_web.devices.recording import read_recording
from tchi_web.haptics.scene import load_scene

WALL = str(ROOT / "scenes" / "wall.toml")


class Device:
    """A reference device in its own process, listening on 127.0.0.1 (port chosen by it)."""

    def __init__(self, kind: str, firmware: str, scene: str = WALL):
        if kind == "emulator":
            cmd = [sys.executable, "-m", "tchi_web", "emulate", "--listen", "udp://127.0.0.1:0",
                   "--scene", scene]  # fmt: skip
        else:
            cmd = [firmware, "--listen", "127.0.0.1:0", *firmware_args(load_scene(scene))]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline().strip()
        assert line.startswith("listening on "), line
        self.uri = line.removeprefix("listening on ")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.communicate()


@pytest.fixture(params=["emulator", "firmware"])
def device(request, firmware):
    d = Device(request.param, firmware)
    yield d
    d.stop()


def run(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tchi_web", "run", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finished(proc: subprocess.Popen, timeout: float = 60) -> tuple[int, dict, str, str]:
    """The run's exit code, its JSON line (if any) with its one device's figures (``device``
    its record) over the loop's, stderr and stdout."""
    out, err = proc.communicate(timeout=timeout)
    lines = out.strip().splitlines()
    stats = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}
    if stats:
        (device,) = stats.pop("devices").values()
        stats = {**stats, **device}
    return proc.returncode, stats, err, out


def started(proc: subprocess.Popen) -> str:
    """Wait until the run's loop is running (its first line names the device)."""
    line = proc.stdout.readline()
    assert line.startswith("device "), line + proc.stderr.read()
    time.sleep(0.2)
    return line


def stall(proc: subprocess.Popen, seconds: float) -> None:
    """Hold the host up (SIGSTOP) for ``seconds``: the device's watchdog trips meanwhile."""
    proc.send_signal(signal.SIGSTOP)
    time.sleep(seconds)
    proc.send_signal(signal.SIGCONT)


def test_the_conformance_checklist_passes(device):
    out = subprocess.run(
        [sys.executable, "-m", "tchi_web", "conformance", "--device", device.uri, "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    result = json.loads(out.stdout)
    failed = [c for c in result["checks"] if not c["passed"]]
    assert out.returncode == 0 and result["passed"], failed
    assert len(result["checks"]) == 10


def trips_after_host_stalls(rows: np.ndarray, watchdog_s: float = 0.020) -> int:
    """The device's watchdog trips only when the host went quiet: a stretch of faulty rows
    begins only right after a gap between the host's own ticks (its rows' clock) long enough
    for no command to have come for the watchdog's period. A device that drops the host's
    commands (the old emulator after a second run's sequence restart) trips with no such
    gap. Returns how many trips ended before the run did (each a recovery)."""
    faulty = rows["faults"] != 0
    gaps = np.diff(rows["t"])
    starts = np.flatnonzero(faulty & ~np.concatenate([[False], faulty[:-1]]))
    for k in starts:
        assert k > 0 and gaps[max(0, k - 5) : k].max() >= watchdog_s - 0.005, (
            f"a watchdog trip at row {k} with the host ticking every "
            f"{1e3 * gaps[max(0, k - 5) : k].max():.1f} ms or less"
        )
    return len(starts) - int(faulty[-1])


@pytest.mark.slow
def test_a_second_run_against_a_running_device_renders_and_a_stall_is_recovered(device, tmp_path):
    """The old emulator dropped the second run's commands (its sequence restarted at 1) and
    the host never re-enabled after a watchdog: force was gone for good. Now each run's ENABLE
    opens a session, and a 60 ms host stall (the watchdog trips) is recovered from."""
    for k in range(2):
        out = tmp_path / f"run{k}.tchi"
        rc, stats, err, _ = finished(run("--device", device.uri, "--scene", WALL, "--duration",
                                      "0.5", "--json", "--out", str(out)))  # fmt: skip
        assert rc == 0, err
        rows = read_recording(out).data
        # Each run renders: the device obeys its commands. A loaded machine may hold the host
        # up past the 20 ms watchdog now and then: each such trip follows a stall of the
        # host's own, and is recovered from.
        assert len(rows) == 500 and np.any((rows["seq"] != 0) & (rows["faults"] == 0))
        recovered = trips_after_host_stalls(rows)
        assert stats["faults"] in ([], ["device fault 0x1"])
        assert stats["recoveries"] >= recovered and not stats["gave_up"]
        assert stats["device"]["minor_version"] == 1
        assert stats["priority"] in ("normal",) or stats["priority"].startswith("SCHED_FIFO")
    host = run("--device", device.uri, "--scene", WALL, "--duration", "1.2", "--json")
    started(host)
    stall(host, 0.06)
    rc, stats, err, _ = finished(host)
    assert rc == 0, err
    assert stats["faults"] == ["device fault 0x1"]  # WATCHDOG
    assert stats["recoveries"] >= 1 and not stats["gave_up"] and not stats["link_lost"]


def test_a_stray_frame_far_ahead_is_recovered_from(device):
    """One valid COMMAND numbered a million ahead, from another socket, moves the device's
    window past the host's numbers: the host's commands are dropped, the watchdog trips, and
    the host's next ENABLE opens a new window."""
    host = run("--device", device.uri, "--scene", WALL, "--duration", "1", "--json")
    started(host)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    address = device.uri.removeprefix("udp://").rsplit(":", 1)
    payload = COMMAND_PAYLOAD.pack(0, 1.0, 1.0, 1.0)
    stray.sendto(encode(MessageType.COMMAND, 1_000_000, 0, payload), (address[0], int(address[1])))
    stray.close()
    rc, stats, err, _ = finished(host)
    assert rc == 0, err
    assert stats["recoveries"] >= 1 and stats["faults"] == ["device fault 0x1"]


def test_repeated_faults_end_the_run_with_exit_4(firmware):
    d = Device("firmware", firmware)
    try:
        host = run("--device", d.uri, "--scene", WALL, "--duration", "3", "--fault-limit", "1",
                   "--json")  # fmt: skip
        started(host)
        stall(host, 0.06)
        time.sleep(0.6)
        stall(host, 0.06)
        rc, stats, err, _ = finished(host)
    finally:
        d.stop()
    assert rc == 4
    assert stats["gave_up"] and stats["recoveries"] == 1
    assert err.strip().splitlines() == [
        "tchi-web run: gave up: 2 device faults within 10 s (more than 1); cables commanded "
        "to t_min"
    ]


def test_device_info_fills_what_the_scene_leaves_open_and_refuses_a_mismatch(firmware, tmp_path):
    """The device homes at other lengths and has a 12 mm pulley. A scene that does not say
    adopts both (and the t_max they imply); one that sets the radius is refused in one line."""
    d = subprocess.Popen(
        [firmware, "--listen", "127.0.0.1:0",
         *firmware_args(load_scene(WALL), "--home", "0.45,0.62,1.01", "--radius", "0.012",
                        "--t-max", "12")],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    uri = d.stdout.readline().strip().removeprefix("listening on ")
    open_scene = WALL  # sets [limits] t_min = 0.22 (the device's too), no [hardware]
    strict = tmp_path / "strict.toml"
    strict.write_text((ROOT / "scenes" / "wall.toml").read_text() + "\n[hardware]\n"
                      "pulley_radius_m = 0.010\n")  # fmt: skip
    try:
        proc = run("--device", uri, "--scene", open_scene, "--duration", "0.5", "--json")
        rc, stats, err, printed = finished(proc)
        refused = run("--device", uri, "--scene", str(strict), "--duration", "0.5")
        rc2, _, err2, _ = finished(refused)
    finally:
        d.send_signal(signal.SIGTERM)
        d.communicate(timeout=10)
    assert rc == 0, err
    out = stats["device"]
    assert out["firmware"] == "tchi-fw posix-udp" and out["pulley_radius_m"] == f32(0.012)
    assert "adopted from the device: home_lengths_m, pulley_radius_m, t_max" in printed
    assert rc2 == 2
    assert err2.strip().splitlines() == [
        f"tchi-web: error: {uri}: the device's hardware.pulley_radius_m is 0.012, the "
        "scene's is 0.01: fix the scene's [hardware] or the device"
    ]


def test_a_flood_of_stray_numbers_does_not_make_lost_absurd():
    """Valid frames with random numbers (a flood of garbage that happens to be valid) used to
    count 2e13 lost; a jump past MAX_GAP counts once as jumped."""
    import random

    tracker = SequenceTracker(stats=LinkStats())
    rng = random.Random(1)
    for k in range(1, 2001):
        tracker.accept(k if k % 3 else rng.getrandbits(32))
    assert tracker.stats.lost < 10_000 and tracker.stats.jumped > 100


class _OldWays(DeviceEmulator):
    """A device written from the v1 document's gaps: HEARTBEAT feeds the watchdog and the clamp
    compares in float64."""

    def _handle(self, frame, now):
        if frame.type == MessageType.HEARTBEAT:
            self.last_command = now
            return
        super()._handle(frame, now)
        if frame.type == MessageType.COMMAND and len(frame.payload) == COMMAND_PAYLOAD.size:
            _, *values = COMMAND_PAYLOAD.unpack(frame.payload)
            if self.enabled and all(math.isfinite(v) for v in values):
                lo, hi = self.limits.t_min, self.limits.t_max  # float64
                self.saturated = any(v < lo or v > hi for v in values)


class _AgeSinceEnable(DeviceEmulator):
    """A device that reports (and judges) the command age from its last ENABLE, not from its
    last COMMAND: the age grows however often the host commands."""

    def command_age_us(self, now: float) -> int:
        return int(1e6 * (now - self.enabled_at))

    def _handle(self, frame, now):
        if frame.type == MessageType.ENABLE:
            self.enabled_at = now
        super()._handle(frame, now)


def _serve_a_device(kind: str, ports) -> None:
    """A device of ``kind`` (a class of this module) on a UDP socket of 127.0.0.1, in a process
    of its own (as a real device is, not a thread of the checklist's process): its port goes to
    ``ports``; it serves until terminated."""
    scene = load_scene(WALL)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    physics = FingerPhysics(scene.geometry, scene.hardware, scene.limits, scene.start,
                            lambda t: tuple(scene.start))  # fmt: skip
    device = globals()[kind](UdpTransport(sock), physics, scene.limits)
    device.enabled_at = 0.0
    ports.put(sock.getsockname()[1])
    device.serve()


def checklist_of(kind: str) -> dict:
    """The conformance checklist's results against a device of ``kind`` in its own process."""
    import multiprocessing as mp

    from webpage import wait_for

    ctx = mp.get_context("spawn")
    ports = ctx.Queue()
    proc = ctx.Process(target=_serve_a_device, args=(kind, ports), daemon=True)
    proc.start()
    host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host.bind(("127.0.0.1", 0))
    try:
        port = wait_for(lambda: not ports.empty() and ports.get(), timeout=60, what="its port")
        assert proc.is_alive()
        return {r.name: r for r in run_checks(UdpTransport(host, ("127.0.0.1", port)))}
    finally:
        proc.terminate()
        proc.join(10)
        host.close()


def test_the_checklist_fails_a_device_written_the_old_way():
    """HEARTBEAT feeding the watchdog and a float64 clamp fail their two checks, and only
    them; a command age counted from ENABLE fails the command check, however busy the host
    (the age is judged against when the host last fed the device)."""
    results = checklist_of("_OldWays")
    assert not results["clamping and SATURATED"].passed
    assert "float32" in results["clamping and SATURATED"].detail
    assert not results["watchdog"].passed and "HEARTBEAT" in results["watchdog"].detail
    passed = {name for name, r in results.items() if r.passed}
    assert passed == set(results) - {"clamping and SATURATED", "watchdog"}, results
    results = checklist_of("_AgeSinceEnable")
    assert results["enable"].passed, results["enable"]
    assert not results["command"].passed and "after the host's last COMMAND" in (
        results["command"].detail
    )


def test_the_document_s_worked_examples_decode_to_what_it_says():
    import re

    from tchi_web.devices.protocol import DeviceInfo, Sample

    text = (ROOT / "docs" / "protocol.md").read_text()
    blocks = [bytes.fromhex(b.replace("\n", " ")) for b in re.findall(r"```\n([0-9a-f \n]+)```",
                                                                       text)]  # fmt: skip
    frames = [decode(b) for b in blocks]
    assert [f.type for f in frames] == [1, 2, 3, 4, 5, 6]
    sample = Sample.unpack(frames[0].payload)
    assert sample.counts == (120, -45, 3) and sample.command_age_us == 800
    assert [round(v, 6) for v in sample.applied] == [0.22, 1.5, 2.0]
    assert frames[1].seq == 42 and COMMAND_PAYLOAD.unpack(frames[1].payload)[0] == 0
    info = DeviceInfo.unpack(frames[5].payload)
    assert info.firmware == "tchi-fw posix-udp" and info.counts_per_turn == 2000
    assert info.watchdog_us == 20_000 and info.directions == (1, 1, 1)


def test_an_edit_is_a_request_the_device_answers_in_every_page(firmware, make_app, tmp_path):
    """The C firmware reports a 12 mm pulley and other home lengths: the app drives it with
    them (t_max 28.2 mN·m x 5.9 / 12 mm = 13.865 N, not the 10 mm default's 16.638 N). An
    instructor's edit asking t_max 16 N is a request the servo process answers: every page's
    Device panel shows 13.865 N and why, the recording under way notes the change, and the next
    recording's header carries what the device took. A smaller pulley is refused the same way:
    the device keeps the one it reports."""
    from guiclient import GuiClient, panel_of
    from webpage import TOKEN, wait_for

    from tchi_web.app.panels import DevicePanel
    from tchi_web.devices.recording import read_notes

    d = subprocess.Popen(
        [firmware, "--listen", "127.0.0.1:0",
         *firmware_args(load_scene(WALL), "--home", "0.45,0.62,1.01", "--radius", "0.012")],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    uri = d.stdout.readline().strip().removeprefix("listening on ")
    cap = 0.0282 * 5.9 / f32(0.012)
    pages: list[GuiClient] = []
    try:
        app = make_app(WALL, device=uri, recordings=tmp_path)
        device = app.station.devices[0]
        hw, lim = device.slot.hardware, device.limits
        assert hw.pulley_radius_m == f32(0.012) and lim.t_max == pytest.approx(cap, rel=1e-6)
        assert hw.home_lengths_m == pytest.approx((0.45, 0.62, 1.01), abs=1e-6)
        first = app.station.recording
        wait_for(lambda: first.exists() and first.stat().st_size > 0, what="the header")
        meta = read_recording(first).meta
        assert meta["hardware"]["pulley_radius_m"] == f32(0.012)
        assert meta["limits"]["t_max"] == pytest.approx(cap, rel=1e-6)
        assert meta["devices"][0]["device_info"]["firmware"] == "tchi-fw posix-udp"
        panels = []
        for _ in range(2):
            before = set(app.panels)
            pages.append(GuiClient(app.url))
            panels.append(panel_of(app, DevicePanel, before))
        assert all(p.t_max.value == pytest.approx(cap, abs=1e-3) for p in panels)
        pages[0].unlock(TOKEN)
        pages[0].set(panels[0].t_min, 0.3)
        wait_for(lambda: device.limits.t_min == pytest.approx(0.3), what="t_min taken")
        pages[0].set(panels[0].t_max, 16.0)
        why = "the device caps t_max at 13.865 N: its pulley is 12 mm"
        for page, panel in zip(pages, panels, strict=True):
            wait_for(lambda p=page: p.seen(why), what="the answer in every page")
            wait_for(lambda q=panel: q.t_max.value == pytest.approx(cap, abs=1e-3), what="t_max")
        assert device.limits.t_max == pytest.approx(cap, rel=1e-6) and why in device.note
        pages[0].set(panels[0].pulley, 0.006)  # 27.7 N of t_max if it were taken
        for page in pages:
            wait_for(lambda p=page: p.seen("keeps its pulley of 12 mm"), what="the refusal")
        assert device.slot.hardware.pulley_radius_m == f32(0.012)
        assert device.limits.t_max == pytest.approx(cap, rel=1e-6)
        app.station.stop_recording()
        second = app.station.start_recording()
        wait_for(lambda: second.exists() and second.stat().st_size > 0, what="a second header")
        limits = read_recording(second).meta["devices"][0]["limits"]
        assert limits["t_max"] == pytest.approx(cap, rel=1e-6) and limits["t_min"] == 0.3
        changes = [n for n in read_notes(first) if n["kind"] == "settings"]
        assert changes and changes[-1]["device"]["limits"]["t_max"] == pytest.approx(cap)
    finally:
        for page in pages:
            page.close()
        d.send_signal(signal.SIGTERM)
        d.communicate(timeout=10)
