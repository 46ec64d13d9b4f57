"""Real ``tchi-web`` processes for the tests: a command (`tchi`), its end (`finish`), its JSON
summary (`last_json`), the device emulator (`Emulator`; the ``emulator`` fixture of the
``conftest`` starts them and kills what a test leaves running), ``serve`` and the processes it
starts (`serve`, `serving`, `marked`, `children`, `gone`), and a lossy UDP link between
a host and a device (`LossyRelay`)."""

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import ROOT


def firmware_args(scene, *extra: str) -> list[str]:
    """The C firmware harness's options for a loaded scene (one device's view): its geometry,
    its start in the device's frame, its hardware and limits."""
    hw, lim = scene.hardware, scene.limits
    start = scene.placement.to_device(scene.start)
    return [
        "--lx", repr(scene.geometry.lx),
        "--lz", repr(scene.geometry.lz),
        "--start", ",".join(repr(float(v)) for v in start),
        "--home", ",".join(repr(v) for v in hw.home_lengths_m),
        "--counts-per-turn", str(hw.counts_per_turn),
        "--gear", repr(hw.gear_ratio),
        "--radius", repr(hw.pulley_radius_m),
        "--t-min", repr(lim.t_min),
        "--t-max", repr(lim.t_max),
        *extra,
    ]  # fmt: skip


def tchi(*args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "tchi_web", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


class Emulator:
    def __init__(self, *args):
        self.proc = tchi("emulate", *args)
        line = self.proc.stdout.readline().strip()
        assert line.startswith("listening on "), line + self.proc.stderr.read()
        self.uri = line.removeprefix("listening on ")

    @property
    def port(self) -> int:
        return int(self.uri.rsplit(":", 1)[1])

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=10)
        return out


def finish(proc, timeout=30):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def last_json(out):
    return json.loads(out.strip().splitlines()[-1])


def serve(*args: str, marker: str | None = None, **kwargs) -> subprocess.Popen:
    """``tchi-web serve`` with ``args`` (stdout and stderr piped; ``kwargs`` to ``Popen``);
    ``marker`` goes into the environment of it and of every process it starts (see
    `marked`)."""
    env = dict(os.environ)
    if marker is not None:
        env[MARKER] = marker
    return tchi("serve", *args, env=env, **kwargs)


def serving(proc: subprocess.Popen, timeout: float = 120.0) -> list[str]:
    """The lines ``serve`` prints until its instructor token (it serves then)."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not any("instructor token" in x for x in lines):
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"serve ended: {lines} {proc.stderr.read()}")
        lines.append(line)
    return lines


MARKER = "TCHI_TEST_MARKER"


def marked(marker: str) -> list[int]:
    """The live processes whose environment holds ``marker`` (a zombie is not live)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if f"{MARKER}={marker}".encode() in environ.split(b"\0") and state != "Z":
            found.append(int(entry.name))
    return found


def children(pid: int) -> list[int]:
    """The child processes of ``pid``."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def gone(pids, timeout: float = 30.0) -> bool:
    """Whether every process of ``pids`` ended (or is a zombie) within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not [p for p in pids if _alive(p)]:
            return True
        time.sleep(0.01)
    return False


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def servo_of(pid: int) -> int:
    """The servo process of the app ``pid`` runs (its spawned child that is not
    multiprocessing's resource tracker)."""
    found = []
    for child in children(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:
            found.append(child)
    assert len(found) == 1, found
    return found[0]


class LossyRelay(threading.Thread):
    """UDP relay host <-> emulator: drops a share of the datagrams, flips a bit in some, sends
    some twice (duplicates) and holds some back until after the next one (reordering); with
    ``burst`` (every, length), it also drops ``length`` samples in a row after every ``every``
    from the device (a host hiccup: a short gap of stale samples)."""

    def __init__(
        self,
        target_port: int,
        *,
        drop: float = 0.20,
        flip: float = 0.05,
        duplicate: float = 0.0,
        reorder: float = 0.05,
        burst: tuple[int, int] | None = None,
        seed: int = 7,
    ):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.device = ("127.0.0.1", target_port)
        self.host = None
        self.rng = random.Random(seed)
        self.shares = (drop, drop + flip, 1.0 - reorder - duplicate, 1.0 - reorder)
        self.burst = burst
        self.from_device = 0
        self.held = []
        self.stop = threading.Event()
        self.counts = {"dropped": 0, "flipped": 0, "delayed": 0, "duplicated": 0, "bursts": 0}

    def run(self):
        from tchi_web.devices.realtime import EMULATOR_PRIORITY, realtime_priority

        # a relay held up for 40 ms would lose the link itself: it runs as the emulator does
        realtime_priority(EMULATOR_PRIORITY)
        dropped, flipped, duplicated, delayed = self.shares
        while not self.stop.is_set():
            try:
                data, sender = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            if sender != self.device:
                self.host = sender
            to = self.device if sender != self.device else self.host
            if sender == self.device and self.burst is not None:
                every, length = self.burst
                self.from_device += 1
                if self.from_device % every < length:
                    self.counts["bursts"] += self.from_device % every == 0
                    continue
            r = self.rng.random()
            if r < dropped:
                self.counts["dropped"] += 1
                continue
            if r < flipped:
                data = bytearray(data)
                data[self.rng.randrange(len(data))] ^= 1 << self.rng.randrange(8)
                self.counts["flipped"] += 1
            if r > delayed:
                self.held.append((data, to))  # sent after the next one: reordered
                self.counts["delayed"] += 1
                continue
            self.sock.sendto(bytes(data), to)
            if duplicated < r <= delayed:
                self.sock.sendto(bytes(data), to)
                self.counts["duplicated"] += 1
            while self.held:
                self.sock.sendto(*self.held.pop())
