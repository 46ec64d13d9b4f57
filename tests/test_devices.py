"""Devices and the servo loop with real parts: emulator processes, UDP, a pty, SIGKILL."""

import csv
import os
import random
import signal
import socket
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from processes import LossyRelay, finish, last_json, tchi

from tchi_web import Geometry, statics_jacobian
from tchi_web.devices import (
    FingerPhysics,
    LinkDevice,
    SerialTransport,
    ServoGroup,
    SimulatedDevice,
    UdpTransport,
    scene_target,
    scripted_target,
)
from tchi_web.devices.process import Seqlock
from tchi_web.devices.protocol import (
    Command,
    Fault,
    FrameError,
    MessageType,
    Sample,
    SequenceTracker,
    Status,
    StreamDecoder,
    decode,
    encode,
    now_us,
)
from tchi_web.devices.realtime import PeriodTally
from tchi_web.devices.recording import ROW_DTYPE, read_recording
from tchi_web.devices.registry import parse_device_uri
from tchi_web.devices.servo import ServoLoop
from tchi_web.devices.transports import open_pty
from tchi_web.haptics.scene import SCENES, HapticPipeline, load_scene
from tchi_web.haptics.trajectory import palpation_trajectory

WALL = str(SCENES / "wall.toml")


# ----------------------------------------------------------------------------- protocol


def test_frames_round_trip_and_reject_corruption():
    sample = Sample((1, -2, 300000), (0.22, 1.5, 16.0), 1234, Status.ENABLED, Fault.WATCHDOG)
    data = encode(MessageType.SAMPLE, 7, 123456789, sample.pack())
    frame = decode(data)
    assert (frame.type, frame.seq, frame.timestamp_us) == (MessageType.SAMPLE, 7, 123456789)
    back = Sample.unpack(frame.payload)
    assert back.counts == sample.counts and back.faults == Fault.WATCHDOG
    assert back.applied == pytest.approx(sample.applied)
    command = Command((0.3, 2.0, 5.0))
    assert Command.unpack(
        decode(encode(MessageType.COMMAND, 1, 0, command.pack())).payload
    ).values == pytest.approx(command.values)
    for i in range(len(data)):  # every single flipped bit is caught
        bad = bytearray(data)
        bad[i] ^= 1 << (i % 8)
        with pytest.raises(FrameError):
            decode(bytes(bad))
    with pytest.raises(FrameError, match="too short"):
        decode(data[:10])


def test_stream_decoder_resynchronises_after_garbage():
    frames = [encode(MessageType.HEARTBEAT, i, i * 1000) for i in range(5)]
    rng = random.Random(1)
    stream = b"".join(
        bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40))) + f for f in frames
    )
    corrupt = bytearray(frames[2])
    corrupt[-1] ^= 0xFF
    stream += bytes(corrupt) + frames[0]
    decoder = StreamDecoder()
    got = []
    for k in range(0, len(stream), 7):  # arriving in small pieces
        got += decoder.feed(stream[k : k + 7])
    assert [f.seq for f in got] == [0, 1, 2, 3, 4, 0]
    assert decoder.corrupt >= 6


def test_sequence_tracker_counts_loss_duplicates_and_reordering():
    tracker = SequenceTracker()
    accepted = [tracker.accept(s) for s in (1, 2, 5, 4, 5, 6, 9, 9, 2**32 - 1)]
    assert accepted == [True, True, True, False, False, True, True, False, False]
    s = tracker.stats
    assert (s.received, s.duplicated, s.reordered) == (5, 2, 2)  # 5 and 9 came twice
    assert s.lost == 2 + 2 - 1  # 3, 4 missing then 4 late; 7, 8 missing; 2**32-1 never was


# ----------------------------------------------------------------------------- processes


def test_a_frame_that_arrives_while_the_host_is_held_up_is_not_late_forever():
    """The host can be held up between starting a read and receiving (a descheduled CPU); a
    frame sent in that gap must not become the 'fastest' one that makes every later frame
    late. Real UDP sockets; the device side sends during the hold-up. The hold-up is injected
    into the Python transport's receive, so this runs the Python reference link (the compiled
    one takes its arrival time after its drain the same way)."""
    scene = load_scene(WALL)
    device_side, address = UdpTransport.listen(parse_device_uri("udp://127.0.0.1:0"))
    sample = Sample((0, 0, 0), (0.22, 0.22, 0.22), 0, Status.ENABLED, Fault.NONE).pack()
    seq = iter(range(1, 100))

    def send() -> None:
        device_side.peer = host_addr
        device_side.send(encode(MessageType.SAMPLE, next(seq), now_us(), sample))

    class HeldUp(UdpTransport):
        hold = False

        def receive(self):
            if self.hold:
                time.sleep(0.030)
                send()
                time.sleep(0.001)
            return super().receive()

    transport = HeldUp.connect(parse_device_uri(address))
    host_addr = transport.sock.getsockname()
    link = LinkDevice(
        transport, "udp://test", scene.geometry, scene.hardware, scene.limits, compiled=False
    )
    transport.hold = True
    assert link.read() is not None
    transport.hold = False
    for _ in range(20):
        send()
        time.sleep(0.002)
        assert link.read() is not None
    # Measured from the hold-up frame, all 20 would be 30 ms late; a stall of this machine
    # can genuinely delay one or two.
    assert transport.stats.received == 21 and transport.stats.late <= 2


@pytest.mark.slow
def test_a_udp_socket_that_cannot_receive_ends_the_link_with_a_reason():
    """A closed socket under the transport: receive returns (it used to retry forever) and
    the device reports the link lost, naming the error."""
    scene = load_scene(WALL)
    device_side, address = UdpTransport.listen(parse_device_uri("udp://127.0.0.1:0"))
    transport = UdpTransport.connect(parse_device_uri(address))
    transport.sock.close()
    assert transport.receive() == []
    assert transport.error.startswith("receiving failed (Bad file descriptor")
    device = LinkDevice(transport, address, scene.geometry, scene.hardware, scene.limits)
    device.read()
    assert not device.status.link_ok
    assert "receiving failed" in device.status.message
    device_side.close()


def test_driver_against_the_emulator_over_udp(emulator, tmp_path):
    emu = emulator("--listen", "udp://127.0.0.1:0", "--scene", WALL, "--script", "push")
    out = tmp_path / "run.csv"
    rc, stdout, err = finish(
        tchi(
            "run",
            "--device",
            emu.uri,
            "--scene",
            WALL,
            "--duration",
            "1.5",
            "--out",
            str(out),
            "--json",
        )
    )
    assert rc == 0, err
    stats = last_json(stdout)
    assert stats["ticks"] == 1500 and not stats["link_lost"]
    link = stats["devices"]["tchi"]["link"]
    assert link["received"] > 1300 and link["corrupt"] == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1500
    y = np.array([float(r["y"]) for r in rows])
    assert y[-1] - y[0] > 0.03  # the emulated user pushes +y
    t = np.array([[float(r[k]) for k in ("t1", "t2", "t3")] for r in rows])
    assert t.min() >= 0.22 - 1e-12 and t.max() <= 16.638
    assert "stopped:" in emu.stop()  # clean exit on SIGTERM
    assert emu.proc.returncode == 0


@pytest.mark.slow
def test_driver_against_the_emulator_over_a_pty(emulator):
    emu = emulator("--listen", "serial://pty", "--scene", WALL)
    assert emu.uri.startswith("serial:///dev/")
    rc, stdout, err = finish(
        tchi(
            "run",
            "--device",
            emu.uri + "?baud=921600",
            "--scene",
            WALL,
            "--duration",
            "1",
            "--json",
        )
    )
    assert rc == 0, err
    stats = last_json(stdout)
    assert stats["devices"]["tchi"]["link"]["received"] > 800 and not stats["link_lost"]


def run_through(relay: LossyRelay, *args: str):
    """``tchi-web run --json`` on the wall through ``relay`` (started here, stopped after)."""
    relay.start()
    try:
        return finish(
            tchi("run", "--device", f"udp://127.0.0.1:{relay.port}", "--scene", WALL, *args,
                 "--json")
        )  # fmt: skip
    finally:
        relay.stop.set()


@pytest.mark.slow
def test_a_lossy_corrupting_link_is_survived_and_counted(emulator):
    emu = emulator("--listen", "udp://127.0.0.1:0", "--scene", WALL, "--script", "push")
    relay = LossyRelay(emu.port)
    rc, stdout, err = run_through(relay, "--duration", "2")
    assert rc == 0, err
    link = last_json(stdout)["devices"]["tchi"]["link"]
    assert link["lost"] > 100 and link["corrupt"] > 10 and link["reordered"] > 10
    assert link["received"] > 1000
    assert relay.counts["dropped"] > 500


@pytest.mark.slow
def test_a_short_gap_is_not_a_fault(emulator, tmp_path):
    """On a link losing 10% of the datagrams (2% corrupt, 2% twice, 3% reordered) and, every
    0.2 s, four samples in a row (a host hiccup), the force comes back after each short gap
    within a few ticks: at most 5% of the commands after the first rise sit at t_min (when
    every stale sample restarted the 0.5 s ramp-in, which waits for the pressing finger's force
    to fall under 1 N, most of them did), and every tension stays inside the limits."""
    emu = emulator("--listen", "udp://127.0.0.1:0", "--scene", WALL, "--script", "push")
    relay = LossyRelay(emu.port, drop=0.10, flip=0.02, duplicate=0.02, reorder=0.03, burst=(200, 4))
    rec = tmp_path / "lossy.tchi"
    rc, stdout, err = run_through(relay, "--duration", "3", "--out", str(rec))
    assert rc == 0, err
    stats = last_json(stdout)["devices"]["tchi"]
    assert stats["link"]["lost"] > 100 and relay.counts["bursts"] >= 10
    assert stats["bridged"] >= 5
    data = read_recording(rec).data
    limits = load_scene(WALL).limits
    tensions = np.stack([data["t1"], data["t2"], data["t3"]], axis=1)
    assert tensions.min() >= limits.t_min and tensions.max() <= limits.t_max
    rise = np.flatnonzero(tensions.max(axis=1) > limits.t_min + 0.05)[0]
    at_t_min = np.all(tensions[rise:] == limits.t_min, axis=1).mean()
    assert at_t_min <= 0.05, f"{at_t_min:.1%} of the commands after the first rise at t_min"


@pytest.mark.slow
def test_emulator_killed_mid_run_drops_to_t_min_and_exits_3(emulator, tmp_path):
    emu = emulator("--listen", "udp://127.0.0.1:0", "--scene", WALL, "--script", "push")
    rec = tmp_path / "lost.tchi"
    run = tchi("run", "--device", emu.uri, "--scene", WALL, "--duration", "60", "--out", str(rec))
    deadline = time.monotonic() + 60.0  # the run's start-up: seconds on a busy machine
    while time.monotonic() < deadline:  # until the loop drives the device (rows on disk)
        if rec.exists() and rec.stat().st_size > 1000 * ROW_DTYPE.itemsize:
            break
        time.sleep(0.01)
    emu.proc.kill()
    killed = time.monotonic()
    rc, _, err = finish(run)
    ended = time.monotonic()
    assert rc == 3
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "link lost" in lines[0] and "t_min" in lines[0]
    assert ended - killed < 2.0  # ended on its own, long before the 10 s
    data = read_recording(rec).data
    live = np.flatnonzero(data["seq"] > 0)
    after = slice(live[-1] + 1, None)
    assert len(data["t"][after]) > 0
    assert np.all(data["t1"][after] == 0.22) and np.all(data["t3"][after] == 0.22)
    assert data["t"][-1] - data["t"][live[-1]] <= 0.050  # link declared lost within 50 ms


@pytest.mark.slow
def test_host_killed_mid_run_trips_the_emulator_watchdog(emulator):
    monitor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    monitor.bind(("127.0.0.1", 0))
    monitor.settimeout(0.5)
    port = monitor.getsockname()[1]
    emu = emulator(
        "--listen",
        "udp://127.0.0.1:0",
        "--scene",
        WALL,
        "--script",
        "push",
        "--monitor",
        f"udp://127.0.0.1:{port}",
    )
    host = tchi("run", "--device", emu.uri, "--scene", WALL, "--duration", "60")
    deadline = time.monotonic() + 60.0  # the host's start-up: seconds on a busy machine
    while time.monotonic() < deadline:  # until the host has enabled the device and drives it
        try:
            if Sample.unpack(decode(monitor.recv(2048)).payload).status & Status.ENABLED:
                break
        except TimeoutError:
            continue
    time.sleep(0.2)  # commands flowing for a while: the host is in its loop
    host.kill()
    host.wait()
    samples = []
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        try:
            samples.append(Sample.unpack(decode(monitor.recv(2048)).payload))
        except TimeoutError:
            break
    enabled = [s for s in samples if s.status & Status.ENABLED]
    tripped = [s for s in samples if s.faults & Fault.WATCHDOG]
    assert enabled and tripped
    first = tripped[0]
    before = samples[samples.index(first) - 1]
    # It trips on the first tick that finds the last command more than 20 ms old, and not
    # before: the tick before it was still enabled, within the watchdog period.
    assert first.command_age_us > 20_000 and not before.faults & Fault.WATCHDOG
    assert before.status & Status.ENABLED and before.command_age_us <= 20_000
    assert first.applied == pytest.approx((0.22, 0.22, 0.22))
    assert not first.status & Status.ENABLED


def test_emulator_survives_garbage_datagrams(emulator):
    emu = emulator("--listen", "udp://127.0.0.1:0", "--scene", WALL)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(3)
    for k in range(2000):
        blob = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 60)))
        if rng.random() < 0.3:
            blob = b"TC\x01" + blob  # plausible-looking headers too
        sock.sendto(blob, ("127.0.0.1", emu.port))
        if k % 50 == 49:
            time.sleep(0.005)  # paced, so the kernel does not drop them before the emulator
    rc, _, err = finish(tchi("run", "--device", emu.uri, "--scene", WALL, "--duration", "0.5"))
    assert rc == 0, err
    assert emu.proc.poll() is None
    out = emu.stop()
    corrupt = int(out.split(" corrupt")[0].rsplit(" ", 1)[1])
    assert corrupt >= 1900 and emu.proc.returncode == 0


def test_recording_cut_by_sigkill_reads_back(tmp_path):
    rec = tmp_path / "killed.tchi"
    run = tchi(
        "run", "--device", "sim?script=push", "--scene", WALL, "--duration", "30", "--out", str(rec)
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # wait until half a second is on disk
        if rec.exists() and rec.stat().st_size > 600 * ROW_DTYPE.itemsize:
            break
        time.sleep(0.01)
    seen = read_recording(rec)
    observed, t_seen = time.monotonic(), float(seen.data["t"][-1])
    time.sleep(0.5)
    run.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    run.wait()
    data = read_recording(rec).data
    assert len(data["t"]) > len(seen)
    assert np.all(np.diff(data["t"]) > 0)  # whole rows only, in order
    at_kill = t_seen + (killed - observed)  # the loop had run at least this long
    assert data["t"][-1] >= at_kill - 0.1
    assert np.all(data["t1"] >= 0.22)


@pytest.mark.slow
def test_paper_figure_7_reproduced(cli, tmp_path):
    """scenes/wall.toml, the simulated user moving +y into the wall under force control."""
    out = tmp_path / "fig7.csv"
    run = cli(
        "run",
        "--device",
        "sim?script=push",
        "--scene",
        WALL,
        "--mode",
        "force",
        "--duration",
        "3",
        "--out",
        str(out),
    )
    assert run.rc == 0, run.err
    rows = list(csv.DictReader(out.open()))
    keys = ("t", "x", "y", "z", "fd_x", "fd_y", "fd_z", "fr_x", "fr_y", "fr_z", "t1", "t2", "t3")
    every = {k: np.array([float(r[k]) for r in rows]) for k in keys}
    assert len(rows) == 3000 and every["t"][-1] >= 2.99  # s since the start, one row a tick
    # A tick whose sample went stale (this process descheduled for over 3 ms on a loaded
    # machine) renders nothing: it commands t_min and has no sample number. Such ticks are rare,
    # and the figure is read from the ticks that rendered, as the pipeline saw them.
    live = np.array([int(r["seq"]) != 0 for r in rows])
    assert live.sum() >= 2970
    for k in ("t1", "t2", "t3"):
        np.testing.assert_array_equal(every[k][~live], 0.22)
    rows = [r for r, keep in zip(rows, live, strict=True) if keep]
    col = {k: v[live] for k, v in every.items()}
    # The wall as the scene file states it, read here with tomllib, not through the code.
    wall = tomllib.loads(Path(WALL).read_text())["objects"][0]
    wall_y, (c1, c2) = wall["point"][1], wall["ramp"]["coefficients"]
    cap, damping = wall["ramp"]["max_force"], wall["damping"]
    # Positions (7a): mostly +y with small unintended x/z motion.
    assert np.ptp(col["y"]) > 0.1 and np.ptp(col["x"]) < 0.01 and np.ptp(col["z"]) < 0.01
    # Forces (7b): contact exactly where the finger is past the plane, and the desired force is
    # the paper's polynomial ramp of the depth (plus the wall's damping) along -y.
    touching = np.array([r["in_contact"] == "1" for r in rows])
    np.testing.assert_array_equal(touching, col["y"] > wall_y)
    assert touching.any() and not touching[:1000].any()
    depth = col["y"][touching] - wall_y
    # The velocity the pipeline sees: the backward difference between the ticks it rendered
    # (whatever their spacing on a loaded machine).
    vy = (np.diff(col["y"]) / np.diff(col["t"]))[touching[1:]]
    ramp = np.minimum(c1 * depth + c2 * depth**2, cap)
    np.testing.assert_allclose(-col["fd_y"][touching], ramp + damping * vy, atol=1e-6)
    assert np.abs(col["fd_x"]).max() == 0.0 and np.abs(col["fd_z"]).max() == 0.0
    assert col["fr_y"][touching].min() < -0.95 * cap  # "the y force increases greatly"
    # The rendered force is what the tensions make: F = A T (eq. 8), at every row.
    g = Geometry(0.8, 0.9)
    for k in range(0, len(rows), 50):
        A = statics_jacobian(g, (col["x"][k], col["y"][k], col["z"][k]))
        T = np.array([col["t1"][k], col["t2"][k], col["t3"][k]])
        F = np.array([col["fr_x"][k], col["fr_y"][k], col["fr_z"][k]])
        np.testing.assert_allclose(A @ T, F, atol=1e-9)
    # Tensions (7c): every cable taut, never below the paper's 0.22 N.
    assert min(every["t1"].min(), every["t2"].min(), every["t3"].min()) >= 0.22


# ----------------------------------------------------------------------------- servo loop


def sim_loop(scene, start, **kwargs):
    physics = FingerPhysics(
        scene.geometry, scene.hardware, scene.limits, start, scripted_target("hold", start)
    )
    device = SimulatedDevice(scene.geometry, scene.hardware, scene.limits, physics)
    return ServoLoop(device, scene, realtime=False, **kwargs), physics


def test_force_ramps_in_and_never_slams_a_finger_that_starts_inside():
    scene = load_scene(SCENES / "back.toml")
    mark = scene.anatomy.landmarks["T6"]
    skin, normal = np.array(mark["skin"]), np.array(mark["normal"])
    loop, physics = sim_loop(scene, skin - 0.006 * normal, ramp_s=0.5)
    loop.pipeline.reset(skin + 0.03 * normal)
    loop.device.open()
    stage = dict.fromkeys(("read", "kinematics", "contact", "map", "command", "record"), 0.0)
    gains, desired = [], []
    for i in range(1500):
        if i == 300:  # the student eases off after 0.3 s
            physics.hold_target(skin - 0.001 * normal)
        loop.tick(i * 1e-3, stage)
        gains.append(loop.state.gain)
        desired.append(np.linalg.norm(loop.state.step.desired))
    gains = np.array(gains)
    assert desired[0] > 3.0 and np.all(gains[:300] == 0.0)  # inside and pushing: no force yet
    armed = int(np.argmax(gains > 0))
    assert armed > 300 and desired[armed] < 1.0  # the ramp starts once the force is small
    assert np.all(np.diff(gains) <= 1e-3 / 0.5 + 1e-12)  # never faster than 1/ramp_s per s
    assert gains[-1] == 1.0
    assert np.linalg.norm(loop.state.step.rendered) > 0.2  # and then the back is felt


def test_position_control_guides_the_finger_to_a_landmark():
    """Cables only pull towards the base: guidance from 1 cm off the skin over T8 to a hover
    point 6 cm off the skin over T10, through the feasibility filter."""
    scene = load_scene(SCENES / "back.toml")
    over = {
        k: (
            np.array(scene.anatomy.landmarks[k]["skin"]),
            np.array(scene.anatomy.landmarks[k]["normal"]),
        )
        for k in ("T8", "T10")
    }
    start = over["T8"][0] + 0.01 * over["T8"][1]
    target = over["T10"][0] + 0.06 * over["T10"][1]
    loop, physics = sim_loop(scene, start, mode="position", target=target, ramp_s=0.1)
    stats = ServoGroup([loop]).run(3.0)
    assert stats.ticks == 3000
    # The user's hand holds still at the start; the cables pull the finger towards T10.
    moved = np.linalg.norm(start - target) - np.linalg.norm(physics.x - target)
    assert moved > 0.015
    assert loop.state.step.feasible and np.all(
        np.array(loop.state.step.tensions) >= scene.limits.t_min
    )


def test_period_figures_are_kept_in_bounded_memory_and_match_numpy():
    """A server runs for hours: the loop tallies its periods instead of keeping them."""
    rng = np.random.default_rng(3)
    periods = 0.001 + rng.normal(0.0, 2e-5, 50_000)
    periods[::997] += 0.0015  # a late wake-up now and then
    periods[5] = 0.05  # and one 50 ms stall, beyond the histogram
    starts = 12.0 + np.concatenate([[0.0], np.cumsum(periods)])
    tally = PeriodTally(0.001)
    for start in starts:
        tally.add(float(start))
    jitter_ms = np.abs(periods - 0.001) * 1e3
    assert tally.periods == 50_000 and tally.over_budget == np.sum(periods > 0.002) == 52
    assert tally.last - tally.first == pytest.approx(periods.sum())
    for q in (50, 99):
        assert tally.jitter_percentile_ms(q) == pytest.approx(np.percentile(jitter_ms, q), abs=1e-4)
    assert len(tally.bins) == 200_001


def test_the_palpation_session_is_a_closed_loop_that_touches_only_where_it_presses():
    """The ``palpate`` script repeats, so it must end where it starts, move through the air
    at a hand's speed, and meet the skin only at the 12 sites and along the midline."""
    scene = load_scene(SCENES / "back.toml")
    t, p = palpation_trajectory(scene.anatomy)
    assert np.array_equal(p[0], p[-1])
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) / (t[1] - t[0]) <= 0.8  # m/s
    pipeline = HapticPipeline(scene)
    pipeline.reset(p[0])
    touching = np.array([np.any(pipeline.contact(ti, pi)[0]) for ti, pi in zip(t, p, strict=True)])
    assert np.count_nonzero(np.diff(touching.astype(int)) == 1) == 12 + 1
    target = scene_target("palpate", scene)
    period = t[-1]
    for when in (0.5, 7.3, 20.0):
        assert target(when + 2 * period) == pytest.approx(target(when), abs=1e-9)


@pytest.mark.parametrize("mode", ["force", "combined"])
def test_tensions_stay_in_limits_in_every_mode(mode):
    scene = load_scene(SCENES / "wall.toml")
    loop, physics = sim_loop(scene, scene.start, mode=mode)
    physics.target = scripted_target("push", scene.start, speed=0.1)
    physics.hold_target(None)
    loop.device.open()
    stage = dict.fromkeys(("read", "kinematics", "contact", "map", "command", "record"), 0.0)
    for i in range(2500):
        loop.tick(i * 1e-3, stage)
        t = np.array(loop.state.step.tensions)
        assert np.all(t >= scene.limits.t_min) and np.all(t <= scene.limits.t_max)
        assert np.allclose(physics.applied, t)
    assert loop.state.step.in_contact


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--device", "tcp://x"], "device URI"),
        (["--device", "udp://127.0.0.1"], "HOST:PORT"),
        (["--device", "sim?script=dance"], "unknown script"),
        (["--device", "sim?colour=red"], "unknown option"),
        (["--duration", "-1"], "--duration"),
        (["--mode", "telepathy"], "mode"),
        (["--target", "1,2"], "--target"),
        (["--device", "serial:///dev/nonexistent-tty"], "cannot open"),
        (["--device", "udp://127.0.0.1:9"], "no answer"),
    ],
)
@pytest.mark.slow
def test_run_bad_arguments(cli, args, needle):
    run = cli("run", "--scene", WALL, "--duration", "0.2", *args)
    assert run.rc == 2, run.out + run.err
    assert needle in run.err and len(run.err.strip().splitlines()) == 1
    assert "Traceback" not in run.err


def test_emulate_bad_arguments(cli):
    run = cli("emulate", "--listen", "tcp://nowhere")
    assert run.rc == 2 and "--listen" in run.err


@pytest.mark.slow
def test_replay_plays_a_recording_back(cli, tmp_path):
    rec = tmp_path / "push.tchi"
    assert (
        cli(
            "run",
            "--device",
            "sim?script=push",
            "--scene",
            WALL,
            "--duration",
            "1",
            "--out",
            str(rec),
        ).rc
        == 0
    )
    out = tmp_path / "replay.csv"
    run = cli(
        "run", "--device", f"replay://{rec}", "--scene", WALL, "--duration", "1", "--out", str(out)
    )
    assert run.rc == 0, run.err
    original = read_recording(rec).data
    rows = list(csv.DictReader(out.open()))
    y = np.array([float(r["y"]) for r in rows])
    # The replay follows the recording's own clock: its tick k is (k + 1) ms into it, however
    # promptly either run's ticks came (a late tick of the recorded run is in its clock), to
    # the encoders' quantisation.
    recorded_t = original["t"] - original["t"][0]
    at = np.interp(1e-3 * np.arange(1, len(y) + 1), recorded_t, original["y"])
    assert len(y) == 1000 and np.max(np.abs(y - at)) < 2e-4
    assert np.ptp(original["y"]) > 0.02 and np.ptp(y) == pytest.approx(np.ptp(at), abs=2e-4)


def test_protocol_document_matches_the_code():
    import re

    from tchi_web.devices import protocol

    text = (ROOT / "docs" / "protocol.md").read_text()
    assert f"SAMPLE payload ({protocol.SAMPLE_PAYLOAD.size} bytes)" in text
    assert f"COMMAND payload ({protocol.COMMAND_PAYLOAD.size} bytes)" in text
    assert f"DEVICE_INFO payload ({protocol.DEVICE_INFO_PAYLOAD.size} bytes, v1.1)" in text
    assert protocol.HEADER.size == 18 and "| 18+n | 4 | CRC-32 |" in text
    for message in protocol.MessageType:
        assert re.search(rf"\| {message.value} \| {message.name} \|", text), message.name
    for flag in protocol.Fault:
        if flag:
            assert f"bit {flag.value.bit_length() - 1} {flag.name}" in text


# ------------------------------------------------------------------ process and thread edges


def test_a_reader_never_returns_a_half_written_row():
    """The writer (the servo process) can be descheduled half way through a row; a reader
    must then keep the last consistent row, never the mix."""
    lock = Seqlock(np.dtype([("a", "<f8"), ("b", "<f8")]))
    fresh = Seqlock.__new__(Seqlock)  # a second reader of the same memory, as in the parent
    fresh.__setstate__(lock.__getstate__())
    assert lock.read() is None
    lock.write((1.0, 1.0))
    assert tuple(lock.read()) == (1.0, 1.0)
    lock.sequence.value += 1  # the writer starts its next row ...
    np.frombuffer(lock.buffer, dtype=lock.dtype)[0]["a"] = 2.0  # ... and stops half way
    assert tuple(lock.read()) == (1.0, 1.0)  # the last consistent row, not (2.0, 1.0)
    assert fresh.read() is None  # a reader that never saw a whole row gets none
    np.frombuffer(lock.buffer, dtype=lock.dtype)[0]["b"] = 2.0
    lock.sequence.value += 1  # done
    assert tuple(lock.read()) == (2.0, 2.0) == tuple(fresh.read())


def _write_pairs(lock: Seqlock, n: int) -> None:
    for k in range(1, n + 1):
        lock.write((float(k), float(k)))


def test_a_reader_in_another_process_sees_only_whole_rows():
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    lock = Seqlock(np.dtype([("a", "<f8"), ("b", "<f8")]), ctx)
    writer = ctx.Process(target=_write_pairs, args=(lock, 300_000), daemon=True)
    writer.start()
    seen = 0
    while writer.is_alive() or seen == 0:
        row = lock.read()
        if row is not None:
            assert row["a"] == row["b"]
            seen += 1
    writer.join(10)
    assert seen > 100 and tuple(lock.read()) == (300_000.0, 300_000.0)


def test_a_run_puts_the_process_wide_settings_back():
    """The switch interval and gc.freeze() are process-wide: a finished run restores both."""
    import gc

    scene = load_scene(WALL)
    before = sys.getswitchinterval()
    assert gc.get_freeze_count() == 0
    loop, _ = sim_loop(scene, scene.start)
    loop.realtime = True  # the real wait, section and all
    ServoGroup([loop]).run(0.05)
    assert sys.getswitchinterval() == before
    assert gc.get_freeze_count() == 0


def test_a_serial_port_that_fails_is_a_lost_link_not_silence():
    """Unplugging the device (its side of a pty closes) ends the link with the reason."""
    scene = load_scene(WALL)
    master, path = open_pty()
    transport = SerialTransport.connect(parse_device_uri(f"serial://{path}"))
    link = LinkDevice(transport, f"serial://{path}", scene.geometry, scene.hardware, scene.limits)
    os.close(master)
    deadline = time.monotonic() + 2.0
    while link.status.link_ok and time.monotonic() < deadline:
        link.read()
        link.command((0.22, 0.22, 0.22))
        time.sleep(0.005)
    assert not link.status.link_ok
    assert "serial I/O failed" in link.status.message and path in link.status.message
    transport.close()


def test_the_cli_maps_only_its_own_errors_to_exit_2(monkeypatch):
    """Bad input (a TchiError) is one line and exit 2; a bug keeps its traceback."""
    from tchi_web import cli

    assert cli.main(["solve", "--lengths", "0.4", "0.6", "9"]) == 2  # unreachable: bad input

    def bug(args):
        raise ValueError("a bug, not bad input")

    parser = cli.build_parser("solve")
    monkeypatch.setattr(cli, "build_parser", lambda command=None: parser)
    parser._subparsers._group_actions[0].choices["solve"].set_defaults(run=bug)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["solve", "--lengths", "0.4", "0.6", "1.0"])
