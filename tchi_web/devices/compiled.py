"""The servo tick in compiled code: one C call per tick per device (``_servo.c``).

`CompiledTick` sets up `_servo.Tick` for one `ServoLoop` whose device talks over the compiled
UDP link (`LinkDevice.wire`) and whose objects are the bundled renderers (`ProxyMesh`,
`PlaneWall`, `Corner`), in force mode. Its `run` does what `ServoLoop.tick` does on a healthy
tick, in one call: drain the link and check its frames, forward kinematics (eq. 4), every
object's contact (the proxy's kernel, tissue, regions, friction, shading), the ramp-in, the
force map (`map_force_floats`, eqs. 9-20), tensions clamped to the limits, the COMMAND sent,
and the tick's row. Python sets it up, keeps it in step with the scene (`refresh`), owns
everything else and reads its row (`state`).

What is not a healthy tick (no fresh sample, a fault or its recovery, a lost link, DEVICE_INFO,
a gap, unreachable lengths, pending regions, a guide, a path) runs in Python, the reference: the
C tick then only drained the link. The proxies', the ramp's and the pipeline's state move
between the two (`release`, `load`) so that either can tick next. tests/test_compiled.py holds
the two to the same tensions (1e-12 N), flags and events.

Every constant the C code uses is passed from here, from the one Python definition.
"""

from __future__ import annotations

import time
from array import array
from typing import Any

import numpy as np

from tchi_web.core import HardwareSpec, VecLike
from tchi_web.core.mapping import ACTIVE_SETS, FORCE_LIMIT_N, STRATEGIES, WELL_CONDITIONED_DET
from tchi_web.core.model import FK_ROUNDING, POSITION_LIMIT_M, SINGULAR_TOLERANCE_M
from tchi_web.devices._servo import HELD, PYTHON, ROW_SIZE, SAFE, Link, Tick
from tchi_web.devices.link import LinkDevice
from tchi_web.devices.recording import TickState
from tchi_web.haptics.mesh import CONTAINS_TOL, ON_FACE_M
from tchi_web.haptics.render import (
    LIFT_M,
    ON_EDGE,
    RELAXATION_S,
    TOUCH_EPS_M,
    Corner,
    PlaneWall,
    ProxyMesh,
    Region,
)
from tchi_web.haptics.scene import HapticStep, Scene

__all__ = ["LAYERS", "CompiledPipeline", "CompiledTick", "compilable"]

LAYERS = ("", "surface", "skin", "tissue", "bone")
"""The C tick's layer codes, in order."""
CONSTANTS = (
    SINGULAR_TOLERANCE_M,
    POSITION_LIMIT_M,
    FK_ROUNDING,
    FORCE_LIMIT_N,
    WELL_CONDITIONED_DET,
    TOUCH_EPS_M,
    ON_EDGE,
    LIFT_M,
    RELAXATION_S,
    CONTAINS_TOL,
    ON_FACE_M,
)
_RENDERERS = (ProxyMesh, PlaneWall, Corner)


def compilable(loop: Any) -> str:
    """Why ``loop`` (a `ServoLoop`) cannot tick in compiled code ("" when it can)."""
    if not isinstance(loop.device, LinkDevice) or loop.device.wire is None:
        return "its device is not on the compiled UDP link"
    if loop.mode != "force":
        return f"it runs in {loop.mode} mode (force mode is compiled)"
    for obj in loop.scene.objects:
        if type(obj.renderer) not in _RENDERERS:
            return f"{obj.name} is rendered by {type(obj.renderer).__name__}"
        if isinstance(obj.renderer, Corner) and len(obj.renderer.walls) != 2:
            return f"{obj.name} is a corner of {len(obj.renderer.walls)} walls"
    return ""


def _wall(w: PlaneWall) -> tuple:
    return (w.normal, w.offset, w.ramp.coefficients, w.ramp.max_force, w.damping)


def _spec(renderer: ProxyMesh | PlaneWall | Corner) -> tuple:
    if isinstance(renderer, PlaneWall):
        return ("plane", _wall(renderer))
    if isinstance(renderer, Corner):
        return ("corner", _wall(renderer.walls[0]), _wall(renderer.walls[1]))
    r = renderer
    shading = r.shading
    corner, creased = r.index.shading_arrays(r.crease_angle_deg) if shading else (None, None)
    tissue = r.tissue
    return (
        "mesh",
        r.index.kernel,
        (r.stiffness, r.damping, r.friction.static, r.friction.dynamic, r.max_force),
        shading,
        np.ascontiguousarray(corner, dtype=np.float64) if corner is not None else None,
        np.ascontiguousarray(creased, dtype=np.uint8) if creased is not None else None,
        None
        if tissue is None
        else (
            tissue.skin_stiffness,
            tissue.nonlinearity,
            tissue.bone_stiffness,
            tissue.bone_margin,
            tissue.skin_layer,
        ),
        None if r.bone_depth is None else np.asarray(r.bone_depth, dtype=np.float64),
    )


def _more(region: Region) -> tuple[float, ...]:
    return (region.maxwell_n_per_m, region.shift_m, *region.normal)


class _Compiled:
    """What the compiled pipeline and tick share: the C tick over a scene's objects, kept in
    step with the scene's settings and regions, and its row read as a `HapticStep`."""

    def __init__(self, scene: Scene, link: Link | None, resume_s: float):
        self.scene = scene
        self.row = array("d", bytes(8 * ROW_SIZE))
        """The last tick's row (the ROW_* layout of ``_servo.c``)."""
        self.renderers: list[Any] = [obj.renderer for obj in scene.objects]
        self.names = [obj.name for obj in scene.objects]
        self.c = Tick(link, self.row, CONSTANTS, ACTIVE_SETS, [_spec(r) for r in self.renderers])
        """The C tick (``_servo.Tick``)."""
        self.resume_s = resume_s
        self._key: tuple = ()
        self._regions: list = [None] * len(self.renderers)
        self._meshes = [(i, r) for i, r in enumerate(self.renderers) if isinstance(r, ProxyMesh)]

    def _configure(
        self, hardware: HardwareSpec, directions: tuple, per_count: float, timing: tuple
    ) -> None:
        slot = self.scene.devices[0]
        g, lim, pl = slot.geometry, slot.limits, slot.placement
        c, s = pl._cs  # type: ignore[attr-defined]
        self.c.configure(
            g.lx,
            g.lz,
            tuple(hardware.home_lengths_m),
            per_count,
            tuple(directions),
            lim.t_min,
            lim.t_max,
            STRATEGIES.index(slot.strategy),
            (c, s),
            tuple(pl.origin_m),
            pl.identity,
            *timing,
        )

    def _follow_regions(self) -> None:
        for i, r in self._meshes:
            if r.regions is not self._regions[i]:
                self._regions[i] = r.regions
                self.c.set_regions(
                    i,
                    [
                        (*g.centre, g.radius, g.factor, g.spring_factor, *_more(g))
                        for g in r.regions
                    ],
                )

    def haptic_step(self) -> HapticStep:
        """The last tick as the `HapticStep` the Python pipeline makes."""
        r = self.row
        which = int(r[19])
        bits = int(r[21])
        return HapticStep(
            t=r[0],
            position=(r[1], r[2], r[3]),
            proxy=(r[4], r[5], r[6]),
            desired=(r[7], r[8], r[9]),
            rendered=(r[10], r[11], r[12]),
            tensions=(r[13], r[14], r[15]),
            feasible=r[16] != 0.0,
            in_contact=r[17] != 0.0,
            depth=r[18],
            object=self.names[which] if which >= 0 else "",
            layer=LAYERS[int(r[20])],
            saturated=tuple(k + 1 for k in range(3) if bits >> k & 1),
        )


class CompiledPipeline(_Compiled):
    """`HapticPipeline` in compiled code (the servo tick's contact and map, without a device):
    for tests against the Python pipeline and for benches.

    Args:
        scene: a scene whose objects are the bundled renderers (`ProxyMesh`, `PlaneWall`,
            `Corner`); its first device's settings are used.
    """

    def __init__(self, scene: Scene):
        for obj in scene.objects:
            if type(obj.renderer) not in _RENDERERS:
                raise ValueError(f"{obj.name} is rendered by {type(obj.renderer).__name__}")
        super().__init__(scene, None, 0.0)
        self.hardware = scene.devices[0].hardware

    def reset(self, position: VecLike) -> None:
        """Start a new session with the fingertip at ``position`` (m): every proxy free there."""
        p = (float(position[0]), float(position[1]), float(position[2]))
        objects = [(p, [], False, 0.0, 0.0) for _ in self.renderers]
        self.c.set_state((0.0, False, 0.0, None, None, objects))

    def step(self, t: float, position: VecLike) -> HapticStep:
        """`HapticPipeline.step`: render one tick at ``t`` (s) with the fingertip at
        ``position`` (m)."""
        if self.scene.devices[0] is not (self._key or (None,))[0]:
            self._key = (self.scene.devices[0],)
            self._configure(self.hardware, (1, 1, 1), 1.0, (1e-3, 1.0, 1.0, 1.0, False, 1.0, 1.0))
        self._follow_regions()
        self.c.step(t, (float(position[0]), float(position[1]), float(position[2])))
        return self.haptic_step()


class CompiledTick(_Compiled):
    """One device's servo tick in one C call (see the module docstring).

    Args:
        loop: a `ServoLoop` that `compilable` accepts.
        resume_s: after a bridged gap the force returns to its gain over this long, s.
    """

    def __init__(self, loop: Any, resume_s: float):
        why = compilable(loop)
        if why:
            raise ValueError(f"{loop.name} cannot tick in compiled code: {why}")
        device = loop.device
        assert isinstance(device, LinkDevice) and device.wire is not None  # compilable says so
        super().__init__(loop.scene, device.wire, resume_s)
        self.loop, self.device = loop, device
        self.in_c = False
        """The C tick holds the proxies', the ramp's and the pipeline's state (else Python)."""

    def refresh(self) -> None:
        """Follow the scene and the device: their settings and the meshes' regions."""
        loop, device = self.loop, self.device
        slot = loop.scene.devices[0]
        key = self._key
        if (
            not key
            or slot is not key[0]
            or device.hardware is not key[1]
            or device._directions is not key[2]
            or device._metres_per_count != key[3]
        ):
            self._key = (slot, device.hardware, device._directions, device._metres_per_count)
            timing = (loop.period, loop.ramp_s, loop.ramp_below, self.resume_s, loop.realtime)
            self._configure(
                device.hardware,
                device._directions,
                device._metres_per_count,
                (*timing, loop.stale_s, device.lost_after_s),
            )
        self._follow_regions()

    def tick(self, t: float, stage_sum: dict[str, float]) -> bool:
        """The loop's tick in one compiled call, when nothing needs Python: no guide, gap,
        pending regions or findings, path, or fault being recovered. False when Python ticks
        (the compiled call then only drained the device's link)."""
        loop = self.loop
        if (
            loop.guide is not None
            or loop.gap is not None
            or loop._pending_regions is not None
            or loop._pending_findings is not None
            or loop.path is not None
            or loop.recovery.since is not None
            or loop.stats.fault
        ):
            return False
        clock = time.perf_counter
        a = clock()
        left = self.run(t)
        b = clock()
        stage_sum["tick"] += b - a
        if left & PYTHON:
            return False
        if left & HELD:
            depth, name = self.deepest
            loop._held_off(t, self.contact_force_n, depth, name)
        if left & SAFE:
            self.release()
            loop._go_safe(t, 0, self.position)
        else:
            loop._row_pending = True
            if loop.observers:
                loop._publish(self.state())
        stage_sum["record"] += clock() - b
        return True

    def run(self, t: float) -> int:
        """One tick at ``t`` (s from the start): what is left to Python (`PYTHON`: the whole
        tick but the link's drain; `HELD`: the ramp waits; `SAFE`: the base plane, command
        t_min; 0: done)."""
        self.refresh()
        if not self.in_c:
            self.load()
        return self.c.run(t)

    def load(self) -> None:
        """The Python objects' state into the C tick."""
        loop = self.loop
        objects = [
            (r.proxy, r.faces, r.stuck, r.arm_m, r._dt)
            if isinstance(r, ProxyMesh)
            else ((0.0, 0.0, 0.0), [], False, 0.0, 0.0)
            for r in self.renderers
        ]
        previous = loop.pipeline._previous
        self.c.set_state(
            (loop._gain, loop._armed, loop._resume_to, previous, loop._last_x, objects)
        )
        self.in_c = True

    def release(self) -> None:
        """The C tick's state back into the Python objects (before a Python tick)."""
        if not self.in_c:
            return
        loop = self.loop
        gain, armed, resume_to, previous, last_x, objects = self.c.get_state()
        loop._gain, loop._armed, loop._resume_to, loop._last_x = gain, armed, resume_to, last_x
        loop.pipeline._previous = previous
        for r, (proxy, faces, stuck, arm_m, dt) in zip(self.renderers, objects, strict=True):
            if isinstance(r, ProxyMesh):
                r.proxy, r.faces, r.stuck, r.arm_m, r._dt = proxy, faces, stuck, arm_m, dt
        self.in_c = False

    def state(self) -> TickState:
        """The last compiled tick as a `TickState` (what the Python tick publishes)."""
        r = self.row
        return TickState(
            step=self.haptic_step(),
            lengths=(r[22], r[23], r[24]),
            mode="force",
            gain=r[25],
            faults=0,
            seq=int(r[26]),
        )

    @property
    def position(self) -> tuple[float, float, float]:
        """The last compiled tick's fingertip, world, m."""
        r = self.row
        return (r[1], r[2], r[3])

    @property
    def contact_force_n(self) -> float:
        """The last compiled tick's unramped contact force, N (what the ramp-in waits on)."""
        return self.row[27]

    @property
    def deepest(self) -> tuple[float, str]:
        """The last compiled tick's deepest contact: depth (m) and object ("" when free)."""
        r = self.row
        return (r[18], self.names[int(r[19])]) if r[17] != 0.0 else (0.0, "")
