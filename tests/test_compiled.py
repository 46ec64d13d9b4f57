"""The compiled servo tick (`tchi_web.devices.compiled`, ``_servo.c``) against the Python
pipeline and loop, the reference: the same tensions to 1e-12 N, the same flags and the same
events, over 10⁵ ticks in all.

- 80,000 pipeline steps (`CompiledPipeline` against `HapticPipeline`): strokes pressing into
  every object type (a plane wall, a corner, a user mesh without tissue, the back), every case
  of the library (each finding the tissue renders: texture, boggy, asymmetry, restriction;
  tenderness is the patient's reaction, not a force),
  a placed device (the right thumb) and the three strategies;
- 20,000 servo ticks over real UDP sockets, a scripted device feeding the same frames to a
  compiled loop and a Python one: faults and their recoveries, gaps bridged and not, the
  ramp-in held off by a finger that starts inside the back, DEVICE_INFO, lost, duplicated and
  reordered frames, new findings and a new strategy in the middle.
"""

from __future__ import annotations

import math
import socket
import subprocess
import time

import numpy as np
import pytest
import trimesh
from processes import finish, firmware_args, last_json, tchi

from tchi_web.core import inverse_kinematics
from tchi_web.core.placement import device_clearances
from tchi_web.devices import _servo
from tchi_web.devices.compiled import CompiledPipeline, compilable
from tchi_web.devices.link import LinkDevice
from tchi_web.devices.protocol import (
    DEVICE_INFO_DIRECTIONS_AT,
    DeviceInfo,
    Fault,
    MessageType,
    Sample,
    Status,
    decode,
    encode,
    now_us,
)
from tchi_web.devices.registry import open_device, parse_device_uri
from tchi_web.devices.servo import STAGES, ServoLoop
from tchi_web.devices.transports import UdpTransport
from tchi_web.haptics.findings import Finding
from tchi_web.haptics.render import Corner, ProxyMesh
from tchi_web.haptics.scene import SCENES, HapticPipeline, load_scene

CASES = sorted((SCENES / "cases").glob("*.toml"))


def _targets(scene, rng, n):
    """Points on the objects' surfaces with their outward normals; on a back with findings,
    half of them at the findings' regions."""
    out = []
    for obj in scene.objects:
        r = obj.renderer
        if isinstance(r, ProxyMesh):
            index = r.index
            picks = list(rng.integers(0, len(index.vertices), n))
            for region in r.regions:  # the findings' and the compliance regions
                near = np.linalg.norm(index.vertices - np.asarray(region.centre), axis=1)
                close = np.flatnonzero(near < region.radius)
                picks += list(rng.choice(close, min(len(close), n // 2)))
            out += [(index.vertices[i], index.vertex_normals[i]) for i in picks]
        else:
            walls = r.walls if isinstance(r, Corner) else (r,)
            for _ in range(n):
                w = walls[rng.integers(len(walls))]
                n_ = np.asarray(w.normal)
                out.append((np.asarray(w.point) + rng.normal(0, 0.02, 3) * (1 - np.abs(n_)), n_))
    return out


def strokes(scene, rng, ticks):
    """A fingertip path (ticks, 3), m: from the start, strokes that approach a surface point,
    press 2-30 mm in along its normal while sliding up to 20 mm sideways, and come out."""
    targets = _targets(scene, rng, 60)
    x = np.asarray(scene.start, float)
    path = []
    while len(path) < ticks:
        p, n = targets[rng.integers(len(targets))]
        n = n / np.linalg.norm(n)
        above = p + 0.01 * n
        depth = rng.uniform(0.002, 0.03)
        side = np.cross(n, rng.normal(size=3))
        side /= np.linalg.norm(side)
        path += list(np.linspace(x, above, int(np.linalg.norm(above - x) / 5e-4) + 1))
        s = np.linspace(0.0, 1.0, int(rng.integers(100, 400)))
        press = (
            above[None]
            - (0.01 + depth) * np.sin(np.pi * s)[:, None] * n[None]
            + rng.uniform(0, 0.02) * np.sin(2 * np.pi * s)[:, None] * side[None]
        )
        path += list(press)
        x = press[-1]
    return np.asarray(path[:ticks])


def box_scene(tmp_path):
    trimesh.creation.box(extents=(0.1, 0.04, 0.1)).export(tmp_path / "box.stl")
    path = tmp_path / "box.toml"
    path.write_text(
        """
[[objects]]
type = "mesh"
name = "box"
path = "box.stl"
offset = [-0.3, 0.42, -0.3]
friction = { static = 0.4, dynamic = 0.2 }
[fingertip]
start = [-0.3, 0.3, -0.3]
"""
    )
    return path


def _same_steps(a, b, where):
    floats_a = (*a.tensions, *a.rendered, *a.desired, *a.proxy, *a.position, a.depth)
    floats_b = (*b.tensions, *b.rendered, *b.desired, *b.proxy, *b.position, b.depth)
    worst = max(abs(p - q) for p, q in zip(floats_a, floats_b, strict=True))
    assert worst <= 1e-12, (where, a, b)
    flags_a = (a.feasible, a.in_contact, a.saturated, a.layer, a.object)
    assert flags_a == (b.feasible, b.in_contact, b.saturated, b.layer, b.object), (where, a, b)
    return worst


def _scenes(tmp_path):
    """(label, loader, strategy, ticks): 80,000 ticks in all."""
    runs = [
        ("wall", lambda: load_scene(SCENES / "wall.toml"), "nearest", 5000),
        ("corner", lambda: load_scene(SCENES / "corner.toml"), "nearest", 5000),
        ("box", lambda: load_scene(box_scene(tmp_path)), "nearest", 5000),
        ("back clamp", lambda: load_scene(SCENES / "back.toml"), "clamp", 4000),
        ("back scale", lambda: load_scene(SCENES / "back.toml"), "scale", 4000),
        ("back nearest", lambda: load_scene(SCENES / "back.toml"), "nearest", 4000),
    ]
    two = SCENES / "back_two_thumbs.toml"
    runs.append(
        (
            "right thumb",
            lambda: (w := load_scene(two)).for_device(w.device_names[1]),
            "nearest",
            4000,
        )
    )
    for case in CASES:
        runs.append((case.stem, lambda case=case: load_scene(case), "nearest", 49000 // len(CASES)))
    return runs


def test_the_compiled_pipeline_renders_what_the_python_one_does(tmp_path):
    """80,000 steps: equal to 1e-12 (they come out bit for bit equal: one order of the same
    float operations); every object type touched, every tissue layer reached, every finding's
    region pressed."""
    total, layers, kinds_pressed = 0, set(), set()
    rng = np.random.default_rng(20261222)
    for label, load, strategy, ticks in _scenes(tmp_path):
        a, b = load(), load()
        a.update_device(0, strategy=strategy)
        b.update_device(0, strategy=strategy)
        python, compiled = HapticPipeline(a), CompiledPipeline(b)
        path = strokes(a, rng, ticks)
        python.reset(path[0])
        compiled.reset(path[0])
        contacts = 0
        regions = a.finding_regions()
        for k, x in enumerate(path):
            sa, sb = python.step(k * 1e-3, x), compiled.step(k * 1e-3, x)
            _same_steps(sa, sb, (label, k))
            contacts += sa.in_contact
            layers.add(sa.layer)
            for region in regions:
                if sa.in_contact and math.dist(sa.proxy, region.centre) < region.radius:
                    kinds_pressed.add(region.name.split()[0])
        assert contacts > ticks // 5, label  # the strokes press into the objects
        total += ticks
    assert total >= 80000
    assert layers == {"", "surface", "skin", "tissue", "bone"}
    assert kinds_pressed == {"texture", "boggy", "asymmetry", "restriction"}


class ScriptedDevice:
    """The device side of two links at once: it sends the same frames to a compiled host and
    a Python one (real UDP sockets on 127.0.0.1) and reads back what each commands."""

    def __init__(self, scene):
        self.socks = []
        self.hosts = []
        for compiled in (False, True):
            device_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            device_side.bind(("127.0.0.1", 0))
            device_side.setblocking(False)
            host, port = device_side.getsockname()
            uri = parse_device_uri(f"udp://{host}:{port}")
            transport = UdpTransport.connect(uri)
            link = LinkDevice(
                transport,
                "udp://scripted",
                scene.geometry,
                scene.hardware,
                scene.limits,
                lost_after_s=60.0,
                compiled=compiled,
            )
            self.socks.append((device_side, transport.sock.getsockname()))
            self.hosts.append(link)
        hw = scene.hardware
        self.home, self.step = np.asarray(hw.home_lengths_m), hw.metres_per_count
        self.geometry = scene.geometry
        self.seq = 0

    def counts(self, x):
        lengths = inverse_kinematics(self.geometry, x)
        return tuple(int(c) for c in np.round((lengths - self.home) / self.step))

    def sample(self, x, faults=0, seq=None):
        if seq is None:
            self.seq += 1
            seq = self.seq
        payload = Sample(self.counts(x), (0.2, 0.2, 0.2), 0, Status.ENABLED, Fault(faults)).pack()
        return encode(MessageType.SAMPLE, seq, now_us(), payload)

    def info(self, scene, watchdog_us):
        hw, lim = scene.hardware, scene.limits
        self.seq += 1
        info = DeviceInfo(
            home_lengths_m=hw.home_lengths_m,
            counts_per_turn=hw.counts_per_turn,
            gear_ratio=hw.gear_ratio,
            pulley_radius_m=hw.pulley_radius_m,
            t_min=lim.t_min,
            t_max=lim.t_max,
            watchdog_us=watchdog_us,
            sample_period_us=1000,
            firmware="scripted",
            version=(1, 0, 0),
        )
        return encode(MessageType.DEVICE_INFO, self.seq, now_us(), info.pack())

    def send(self, frames):
        """The same datagrams to both hosts (loopback UDP is in the receiver's queue when
        sendto returns)."""
        for sock, host in self.socks:
            for frame in frames:
                sock.sendto(frame, host)

    def commands(self):
        """Each host's frames since the last call: [(type, payload)]."""
        out = []
        for sock, _ in self.socks:
            got = []
            while True:
                try:
                    data = sock.recv(2048)
                except BlockingIOError:
                    break
                frame = decode(data)
                got.append((frame.type, frame.payload))
            out.append(got)
        return out


def test_the_compiled_tick_runs_the_loop_the_python_one_does():
    """20,000 ticks on the back, over real UDP sockets: tensions to 1e-12 N and the same
    commands on the wire, the same gains, safe ticks, held-off spans, stale samples, bridged
    gaps, faults, recoveries and link counts. The compiled loop ticks in C except where Python
    has to: a fault and its recovery, a gap, findings waiting for the finger to lift."""
    scene_a, scene_b = load_scene(SCENES / "back.toml"), load_scene(SCENES / "back.toml")
    device = ScriptedDevice(scene_a)
    loops = [
        ServoLoop(link, s, stale_s=0.05, compiled=c)
        for link, s, c in zip(device.hosts, (scene_a, scene_b), (False, True), strict=True)
    ]
    rng = np.random.default_rng(7)
    path = strokes(scene_a, rng, 20000)
    skin, normal = scene_a.anatomy.segment_point("T6", "left")
    unit = np.asarray(normal) / np.linalg.norm(normal)
    above, deep = np.asarray(skin) + 0.01 * unit, np.asarray(skin) - 0.012 * unit
    path[1800:1900] = np.linspace(path[1799], above, 100)
    path[1900:1950] = np.linspace(above, deep, 50)
    path[1950:2300] = deep  # pressing through the fault at 2000: the ramp-in waits after it
    path[2300:2400] = np.linspace(deep, above, 100)
    for loop in loops:
        loop.prepare()
        loop.pipeline.reset(path[0])
    assert compilable(loops[1]) == "" and loops[1].compiled is not None
    sums = [dict.fromkeys(STAGES, 0.0) for _ in loops]
    worst = 0.0
    compiled_ticks = 0
    for k, x in enumerate(path):
        if 2000 <= k < 2040:  # a fault for 40 ms, then healthy again: recovered
            frames = [device.sample(x, faults=int(Fault.WATCHDOG))]
        elif k in (3000, 3001, 6000, 9000):  # gaps: no sample (stale: t_min at once)
            time.sleep(0.06)
            frames = []
        elif 6001 <= k < 6010:  # after the gap at 6000 the finger is 5 mm away: not bridged
            frames = [device.sample(x + np.array([0.005, 0.0, 0.0]))]
        elif k == 5000:  # two frames lost...
            skipped = device.seq + 1
            device.seq += 2
            frames = [device.sample(x)]
        elif k == 5001:  # one duplicated
            frames = [device.sample(x)] * 2
        elif k == 5002:  # and one of the lost two arriving late: reordered, dropped
            frames = [device.sample(x), device.sample(x, seq=skipped)]
        else:
            frames = [device.sample(x)]
        if k == 4000:  # DEVICE_INFO with a 20 ms watchdog: the longest gap bridged
            frames.append(device.info(scene_a, 20000))
        if k == 8000:
            finding = Finding("restriction", "T7", "left", 1.3)
            for loop in loops:
                loop.set_findings((finding,))
        if k == 12000:
            for loop in loops:
                loop.set_strategy("scale")
        device.send(frames)
        t = k * 1e-3
        for loop, stage_sum in zip(loops, sums, strict=True):
            loop.tick(t, stage_sum)
        a, b = loops[0].state, loops[1].state
        assert a is not None and b is not None
        worst = max(worst, _same_steps(a.step, b.step, k))
        assert (a.safe, a.gain, a.faults, a.seq, a.lengths) == (
            b.safe,
            b.gain,
            b.faults,
            b.seq,
            b.lengths,
        ), k
        sent_a, sent_b = device.commands()
        assert sent_a == sent_b, k
        compiled_ticks += loops[1].compiled.in_c
    sa, sb = loops[0].stats, loops[1].stats
    for name in ("held_off_s", "stale", "bridged", "recoveries", "faults", "fault"):
        assert getattr(sa, name) == getattr(sb, name), name
    assert loops[0].held_off_spans == loops[1].held_off_spans
    assert sa.held_off_s > 0.1 and sa.stale == 4 and sa.bridged == 2 and sa.recoveries == 1
    link_a, link_b = (loop.device.status.stats for loop in loops)
    assert link_a == link_b
    assert (link_a.lost, link_a.duplicated, link_a.reordered) == (1, 1, 1)
    assert link_a.received == 20000 - 4 + 1  # all but the gaps', and DEVICE_INFO
    assert compiled_ticks > 19000  # the rest ran in Python: faults, gaps, pending findings
    assert worst <= 1e-12


def test_the_compiled_link_counts_what_the_python_one_counts():
    """3,000 datagrams in batches, the same to a compiled link and a Python one: in order,
    duplicated, reordered, lost, jumps past MAX_GAP, the sequence wrapping past 2³², corrupt
    (a bad CRC, magic, version, length, a truncated frame), a sample of the wrong size and a
    DEVICE_INFO with a bad direction: the same counts and the same newest sample after every
    batch."""
    scene = load_scene(SCENES / "wall.toml")
    device = ScriptedDevice(scene)
    rng = np.random.default_rng(3)
    seq = 2**32 - 700
    x = np.asarray(scene.start)
    for _ in range(300):
        frames = []
        for _ in range(int(rng.integers(1, 20))):
            roll = rng.random()
            if roll < 0.55:
                seq = (seq + 1) % 2**32
            elif roll < 0.65:
                seq = (seq + int(rng.integers(2, 40))) % 2**32  # lost frames
            elif roll < 0.67:
                seq = (seq + int(rng.integers(1025, 5000))) % 2**32  # a jump
            elif roll < 0.8:
                seq = (seq - int(rng.integers(0, 30))) % 2**32  # a duplicate or older one
            frame = bytearray(device.sample(x + rng.normal(0, 0.01, 3), seq=seq))
            damage = rng.random()
            if damage < 0.03:
                frame[-1] ^= 0xFF  # CRC
            elif damage < 0.05:
                frame[0] = ord("X")  # magic
            elif damage < 0.06:
                frame[2] = 2  # version
            elif damage < 0.07:
                frame = frame[:-3]  # truncated
            elif damage < 0.08:
                frame = bytearray(encode(MessageType.SAMPLE, seq, now_us(), b"\0" * 30))
            frames.append(bytes(frame))
        if rng.random() < 0.05:
            info = bytearray(device.info(scene, 20000))
            info[18 + DEVICE_INFO_DIRECTIONS_AT] = 5  # a direction not +1 or -1: corrupt
            crc = zlib_crc(bytes(info[:-4]))
            frames.append(bytes(info[:-4]) + crc)
        device.send(frames)
        python, compiled = (host.read() for host in device.hosts)
        a, b = (host.status.stats for host in device.hosts)
        assert a == b
        assert (python is None) == (compiled is None)
        if python is not None and compiled is not None:
            assert (python.seq, python.counts, python.lengths, python.faults) == (
                compiled.seq,
                compiled.counts,
                compiled.lengths,
                compiled.faults,
            )
    assert a.corrupt > 20 and a.lost > 50 and a.jumped > 3 and a.duplicated > 10


def zlib_crc(data: bytes) -> bytes:
    import zlib

    return zlib.crc32(data).to_bytes(4, "little")


def test_the_compiled_crc_and_clearances_equal_the_python_ones():
    """The frames' CRC-32 against zlib's over random payloads; the servo group's compiled
    clearance check against `device_clearances` on 2,000 random poses of three devices."""
    import zlib

    rng = np.random.default_rng(11)
    for n in (0, 1, 18, 50, 300, 4096):
        data = rng.bytes(n)
        assert _servo.crc32(data) == zlib.crc32(data)
    for _ in range(2000):
        bases = [tuple(tuple(p) for p in rng.normal(0, 0.2, (3, 3))) for _ in range(3)]
        tips = [tuple(rng.normal(0, 0.2, 3)) for _ in range(3)]
        if rng.random() < 0.2:
            tips[int(rng.integers(3))] = None
        each, worst, parts = device_clearances(bases, tips, 0.008)
        c_each, c_worst, c_parts = _servo.clearances(bases, tips, 0.008)
        assert c_worst == worst and c_parts == parts
        np.testing.assert_array_equal(c_each, np.where(np.isinf(each), np.nan, each))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["emulator", "firmware"])
def test_the_two_thumb_back_holds_4_khz(kind, emulator, firmware):
    """``tchi-web run --scene back_two_thumbs.toml --rate 4000`` for 3 s against two devices
    at 4 kHz (two emulators palpating each its side, or two C firmware harnesses): every tick
    of the run ticked (no link lost), no watchdog tripped, the rate within 1%, missed deadlines
    under 1%, each device ticking in one compiled call."""
    world = load_scene(SCENES / "back_two_thumbs.toml")
    names = list(world.device_names)
    devices, procs = [], []
    for name in names:
        if kind == "emulator":
            scene = str(SCENES / "back_two_thumbs.toml")
            e = emulator("--listen", "udp://127.0.0.1:0", "--scene", scene, "--device", name,
                         "--script", "palpate", "--rate", "4000")  # fmt: skip
            uri = e.uri
        else:
            view = world.for_device(name)
            args = firmware_args(view, "--rate", "4000")
            p = subprocess.Popen([firmware, "--listen", "127.0.0.1:0", *args],
                                 stdout=subprocess.PIPE, text=True)  # fmt: skip
            procs.append(p)
            uri = p.stdout.readline().strip().removeprefix("listening on ")  # type: ignore[union-attr]
        devices += ["--device", f"{name}={uri}"]
    try:
        run = tchi("run", "--scene", str(SCENES / "back_two_thumbs.toml"), *devices,
                   "--rate", "4000", "--duration", "3", "--json")  # fmt: skip
        rc, out, err = finish(run, timeout=60)
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)
    assert rc == 0, err
    summary = last_json(out)
    assert summary["ticks"] == 12000 and not summary["link_lost"]
    assert summary["rate_hz"] == pytest.approx(4000.0, rel=0.01)
    assert summary["missed"] <= 120
    for name in names:
        device = summary["devices"][name]
        assert device["faults"] == [] and device["recoveries"] == 0, (name, device)
        assert device["stage_us"]["tick"] > 0.0  # the compiled call ticked


def test_at_4_khz_the_loop_spins_a_bounded_share_and_publishes_at_1_khz():
    """The wait before a deadline spins at most 15% of a period (a SCHED_FIFO thread that spins
    most of every period uses up the kernel's real-time budget and is stopped 50 ms); the servo
    process (a real `LoopProcess` on the simulated device) writes its rows every fourth tick at
    4 kHz, every tick at 1 kHz: its shared row's sequence (two steps a write) against its
    ticks."""
    from tchi_web.devices.process import LoopProcess
    from tchi_web.devices.realtime import SPIN_MARGIN_FIFO_S, spin_margin_s

    assert spin_margin_s("SCHED_FIFO 40", 1e-3) == SPIN_MARGIN_FIFO_S  # 1 kHz as before
    assert spin_margin_s("SCHED_FIFO 40", 1 / 4000) == pytest.approx(0.15 / 4000)
    assert spin_margin_s("normal", 1 / 4000) == pytest.approx(0.15 / 4000)
    for rate, every in ((4000.0, 4), (1000.0, 1)):
        process = LoopProcess(SCENES / "wall.toml", {"tchi": "sim"}, rate_hz=rate)
        process.start()
        try:
            deadline = time.monotonic() + 60
            while process.stats.ticks < 200 and time.monotonic() < deadline:
                time.sleep(0.01)
            process.stop()
            ticks = process.stats.ticks
            writes = process._shared.states[0].sequence.value // 2
        finally:
            process.stop()
        assert ticks >= 200
        assert ticks // every <= writes <= ticks // every + 1, (rate, ticks, writes)


def test_opening_an_open_link_sends_nothing(emulator):
    """A group reopening a device that ``run`` opened would leave the others without commands
    for its wait (their watchdogs trip at 20 ms): the second open sends no frame."""
    e = emulator("--listen", "udp://127.0.0.1:0", "--scene", str(SCENES / "wall.toml"))
    scene = load_scene(SCENES / "wall.toml")
    link = open_device(e.uri, scene)
    assert isinstance(link, LinkDevice) and link.wire is not None
    link.open()
    sent = link.wire.seq_out
    assert sent >= 2  # ENABLE and a command at least
    link.open()
    assert link.wire.seq_out == sent
    link.close()


def test_a_long_window_of_the_period_ring_leaves_the_slots_being_written():
    """The Loop panel's and the benches' window over the tick-start ring: at 4 kHz 20 s is more
    than the ring holds; the window stops `RING_SLACK` short of the slots the writer is about
    to overwrite, so every period read is one the loop ran (it read minus the window once)."""
    from tchi_web.devices.realtime import RING_SLACK, RING_TICKS, PeriodRing

    ring = PeriodRing()
    period = 1 / 4000
    for k in range(RING_TICKS + 20000):
        ring.add(k * period)
    periods = ring.recent_periods(20.0, period)
    assert len(periods) == RING_TICKS - RING_SLACK - 1
    np.testing.assert_allclose(periods, period, rtol=1e-6)
