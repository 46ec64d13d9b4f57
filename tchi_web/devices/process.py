"""The servo loop in a process of its own, for hosts that also serve web pages.

A thread shares Python's GIL with everything else in its process; a web server encoding scene
updates for many browsers then delays the haptic loop by milliseconds. `LoopProcess` runs the
device and `ServoLoop` in a spawned child process: it publishes every tick into shared memory
(a seqlock-protected array of doubles, plus the ring of tick start times) and takes commands
(target, geometry, limits, strategy, pose) from a queue it polls every 20 ticks. It offers the
parts of `ServoLoop` the app uses: ``state``, ``stats``, ``target``, ``period``,
``recent_periods``, ``set_target``, ``release_hand``, ``start`` and ``stop``.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tchi_web.devices.device import DeviceError, parse_device_uri
from tchi_web.devices.recording import LAYERS
from tchi_web.devices.servo import LoopStats, ServoLoop, TickState, open_device

__all__ = ["LoopProcess"]

_RING = 1 << 16
# Layout of the shared state (doubles).
_T, _POS, _LEN, _PROXY, _FD, _FR, _TEN = 0, 1, 4, 7, 10, 13, 16
_FEASIBLE, _CONTACT, _DEPTH, _GAIN, _SAFE, _FAULTS, _OBJECT, _LAYER = range(19, 27)
_TICKS, _MISSED, _STALE, _LOST, _FIFO, _RUNNING = range(27, 33)
_SIZE = 33


def _child(scene_path, uri, mode, rate_hz, state, seq, starts, count, commands, replies):
    from tchi_web.core import Geometry, TensionLimits
    from tchi_web.haptics.scene import load_scene

    try:
        scene = load_scene(scene_path)
        device = open_device(uri, scene, rate_hz=rate_hz)
        device.open()  # fail here, before "ready", if the device does not answer
        loop = ServoLoop(device, scene, mode=mode, rate_hz=rate_hz)
    except Exception as exc:  # reported to the parent, which raises it
        replies.put(("error", f"{type(exc).__name__}: {exc}"))
        return
    names = ["", *(o.name for o in scene.objects)]

    def apply(command) -> None:
        kind, *args = command
        if kind == "stop":
            loop.stop_event.set()
        elif kind == "target":
            loop.set_target(args[0])
        elif kind == "release":
            loop.release_hand()
        elif kind == "geometry":
            scene.geometry = device.geometry = Geometry(*args)
            if hasattr(device, "physics"):
                device.physics.geometry = scene.geometry
        elif kind == "limits":
            scene.hardware = args[2]
            scene.limits = TensionLimits(args[0], args[1])
            loop._safe = (scene.limits.t_min,) * 3
        elif kind == "strategy":
            scene.strategy = args[0]
        elif kind == "pose" and hasattr(device, "physics"):
            device.physics.x = np.array(args[0], dtype=float)
            device.physics.v[:] = 0.0

    def publish(loop: ServoLoop) -> None:
        s = loop.state
        k = loop.stats.ticks
        if k % 20 == 0:
            try:
                while True:
                    apply(commands.get_nowait())
            except queue.Empty:
                pass
        n = loop._n_starts
        starts[(n - 1) % _RING] = loop._starts[(n - 1) & 0xFFFF]
        count.value = n
        if s is None:
            return
        seq.value += 1  # odd: writing
        row = [
            s.t,
            *s.position,
            *s.lengths,
            *s.proxy,
            *s.desired,
            *s.rendered,
            *s.tensions,
            float(s.feasible),
            float(s.in_contact),
            s.depth,
            s.gain,
            float(s.safe),
            float(s.faults),
            float(names.index(s.object) if s.object in names else 0),
            float(LAYERS.index(s.layer) if s.layer in LAYERS else 0),
            float(k),
            float(loop.stats.missed),
            float(loop.stats.stale),
            float(loop.stats.link_lost),
            float(loop.stats.priority != "normal"),
            1.0,
        ]
        state[0:_SIZE] = row
        seq.value += 1  # even: done

    loop.after_tick = publish
    replies.put(("ready", ""))
    stats = loop.run()
    state[_RUNNING] = 0.0
    state[_LOST] = float(stats.link_lost)
    replies.put(("done", stats.message))


class LoopProcess:
    """`ServoLoop` in a spawned process (see the module docstring).

    Args:
        scene_path: the scene file the child loads (the parent draws its own copy).
        device: device URI; the child opens the device.
        mode, rate_hz: as for `ServoLoop`.
    """

    def __init__(
        self,
        scene_path: str | Path,
        device: str,
        *,
        mode: str = "force",
        rate_hz: float = 1000.0,
        start: Sequence[float] = (0.0, 0.3, 0.0),
        objects: Sequence[str] = (),
    ):
        parse_device_uri(device)  # a bad URI is an error now, not in the child
        ctx = mp.get_context("spawn")
        self.period = 1.0 / rate_hz
        self.target = tuple(float(c) for c in start)
        self._objects = ["", *objects]
        self._state = ctx.Array("d", _SIZE, lock=False)
        self._seq = ctx.Value("Q", 0, lock=False)
        self._starts = ctx.Array("d", _RING, lock=False)
        self._count = ctx.Value("Q", 0, lock=False)
        self._commands = ctx.Queue()
        self._replies = ctx.Queue()
        self._process = ctx.Process(
            target=_child,
            name="tchi-servo",
            daemon=True,
            args=(
                str(scene_path),
                device,
                mode,
                rate_hz,
                self._state,
                self._seq,
                self._starts,
                self._count,
                self._commands,
                self._replies,
            ),
        )
        self._message = ""

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the child; raises `DeviceError` if it cannot open the device."""
        self._process.start()
        try:
            kind, message = self._replies.get(timeout=timeout_s)
        except queue.Empty:
            self._process.kill()
            raise DeviceError("the servo process did not start") from None
        if kind == "error":
            self._process.join(5)
            raise DeviceError(message.split(": ", 1)[-1])

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (its last command is t_min) and wait for the child."""
        if self._process.is_alive():
            self._commands.put(("stop",))
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()

    def command(self, *command) -> None:
        self._commands.put(command)

    def set_target(self, position: Sequence[float]) -> None:
        self.target = tuple(float(c) for c in position)
        self.command("target", self.target)

    def release_hand(self) -> None:
        self.command("release")

    def _read(self) -> list[float]:
        for _ in range(100):
            before = self._seq.value
            if before % 2 == 0:
                row = self._state[0:_SIZE]
                if self._seq.value == before:
                    return row
            time.sleep(0)
        return self._state[0:_SIZE]

    @property
    def state(self) -> TickState | None:
        r = self._read()
        if self._seq.value == 0:
            return None
        obj = int(r[_OBJECT])
        return TickState(
            r[_T],
            tuple(r[_POS : _POS + 3]),
            tuple(r[_LEN : _LEN + 3]),
            tuple(r[_PROXY : _PROXY + 3]),
            tuple(r[_FD : _FD + 3]),
            tuple(r[_FR : _FR + 3]),
            tuple(r[_TEN : _TEN + 3]),
            bool(r[_FEASIBLE]),
            bool(r[_CONTACT]),
            r[_DEPTH],
            self._objects[obj] if obj < len(self._objects) else "",
            LAYERS[int(r[_LAYER])],
            r[_GAIN],
            bool(r[_SAFE]),
            int(r[_FAULTS]),
        )

    @property
    def stats(self) -> LoopStats:
        r = self._read()
        dead = self._process.pid is not None and not self._process.is_alive()
        lost = bool(r[_LOST]) or dead
        if lost and not self._message:
            try:
                while True:
                    kind, message = self._replies.get_nowait()
                    if kind == "done" and message:
                        self._message = message
            except queue.Empty:
                pass
            self._message = self._message or "the servo process ended"
        faults = [f"device fault 0x{int(r[_FAULTS]):x}"] if r[_FAULTS] else []
        return LoopStats(
            ticks=int(r[_TICKS]),
            missed=int(r[_MISSED]),
            stale=int(r[_STALE]),
            link_lost=lost,
            faults=faults,
            message=self._message if lost else "",
            priority="SCHED_FIFO 40" if r[_FIFO] else "normal",
        )

    def recent_periods(self, seconds: float) -> np.ndarray:
        n_total = self._count.value
        n = min(n_total, _RING, int(seconds / self.period) + 1)
        idx = np.arange(n_total - n, n_total) % _RING
        return np.diff(np.frombuffer(self._starts, dtype=np.float64)[idx])
