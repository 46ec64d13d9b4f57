"""The simulated device: a user's fingertip and the mechanism, in software.

`FingerPhysics` is the simulated world behind the simulated device and the emulator: a user's
fingertip (a mass held by a spring-damper towards a target: a dragged point, a trajectory or a
script) pulled by three cables through motors with gear, pulley and friction, read by quantised
encoders. `SimulatedDevice` is a `HapticDevice` over it.

Its URI is ``sim`` (options ``?script=hold|push|palpate&speed=M_PER_S``), registered by
`tchi_web.devices.registry`.

`simulate_following` runs a simulated student following an expert's ghost through the servo
loop on the simulated device: the student's hand aims at where it means to go (the expert's
path, late and off by the student's error: ``intent``), the guidance pulls towards the ghost,
and every tick's force goes through the feasibility filter as on the real device.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tchi_web.core import (
    Geometry,
    HardwareSpec,
    TensionLimits,
    Vec3,
    VecLike,
    inverse_kinematics,
)
from tchi_web.core.model import pose_frame
from tchi_web.devices.device import DeviceSample, DeviceStatus, HapticDevice, tchi_specs
from tchi_web.devices.guidance import Guide
from tchi_web.devices.protocol import Fault, Status
from tchi_web.devices.servo import STAGES, ServoLoop
from tchi_web.devices.uri import DeviceError, DeviceURI
from tchi_web.haptics.scene import HapticStep, Scene
from tchi_web.haptics.trajectory import finger_palpation

__all__ = [
    "SCRIPTS",
    "FingerPhysics",
    "FollowingRun",
    "SimulatedDevice",
    "check_simulated",
    "open_simulated",
    "scene_physics",
    "scene_target",
    "scripted_target",
    "simulate_following",
]

SCRIPTS = ("hold", "push", "palpate")
"""What the simulated user does: hold still, the paper's Figure 7 push, palpate the back."""
HAND_N_PER_M = 600.0
"""A palpating hand's stiffness about where it aims, N/m (firm: it presses 2 N within 4 mm)."""
FINGER_MASS_KG = 0.15
"""The simulated finger's mass (`FingerPhysics`), kg."""


def scripted_target(
    script: str,
    start: VecLike,
    *,
    speed: float = 0.05,
    trajectory: tuple[np.ndarray, np.ndarray] | None = None,
    repeat: bool = False,
) -> Callable[[float], Vec3]:
    """A target motion for the simulated finger: t (s) -> position (m).

    ``hold``: stay at the start. ``push``: the paper's Figure 7 experiment, moving +y at
    ``speed`` m/s with small unintended x/z motion (2 mm, 1 mm). ``trajectory``: follow
    (t, positions) arrays, holding the last point, or starting again from the first when
    ``repeat`` (for a closed path, such as the palpation session).
    """
    s0: Vec3 = (float(start[0]), float(start[1]), float(start[2]))
    if script == "hold":
        return lambda t: s0
    if script == "push":

        def push(t: float) -> Vec3:
            return (
                s0[0] + 0.002 * math.sin(2.1 * t),
                s0[1] + speed * t,
                s0[2] + 0.001 * math.sin(3.3 * t + 0.5),
            )

        return push
    if script == "trajectory" and trajectory is not None:
        times, points = trajectory
        duration = float(times[-1] - times[0])
        ts = [float(v) for v in times]
        ps: list[Vec3] = [(float(p[0]), float(p[1]), float(p[2])) for p in points]

        def follow(t: float) -> Vec3:
            """The path at ``t`` (s), linear between its samples (as np.interp, on floats:
            the emulator calls this at the firmware's rate)."""
            if repeat and duration > 0.0:
                t = ts[0] + (t - ts[0]) % duration
            j = bisect.bisect_right(ts, t) - 1
            if j < 0:
                return ps[0]
            if j >= len(ts) - 1:
                return ps[-1]
            a, b = ps[j], ps[j + 1]
            w = (t - ts[j]) / (ts[j + 1] - ts[j])
            return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))

        return follow
    raise DeviceError(f"unknown script {script!r}: use hold, push or palpate")


STEP_DIGITS = 6
"""A substep is rounded to 1 µs (10⁻⁶ s), so an emulator stepping by the time that passed
reuses a few hundred transitions instead of computing one per tick."""
TRANSITIONS_KEPT = 4096


class FingerPhysics:
    """The simulated user and mechanism: finger mass on a spring to a target, three cables.

    Args:
        geometry, hardware: the TCHI.
        limits: the mechanism's own tension limits (commands are clamped to them).
        start: initial fingertip, m.
        target: t -> where the user wants the finger, m.
        finger_mass: kg; finger_stiffness: N/m; finger_damping: N·s/m (the user's hold).
        friction_n: Coulomb friction of each cable's transmission, N.
        substep: integration step, s.
    """

    def __init__(
        self,
        geometry: Geometry,
        hardware: HardwareSpec,
        limits: TensionLimits,
        start: VecLike,
        target: Callable[[float], Vec3],
        *,
        finger_mass: float = FINGER_MASS_KG,
        finger_stiffness: float = 300.0,
        finger_damping: float = 8.0,
        friction_n: float = 0.03,
        substep: float = 5e-4,
    ):
        self.geometry, self.hardware, self.limits = geometry, hardware, limits
        self._x = [float(start[0]), float(start[1]), float(start[2])]
        self._v = [0.0, 0.0, 0.0]
        self.t = 0.0
        self.target = target
        self.m, self.k, self.b = finger_mass, finger_stiffness, finger_damping
        self.friction = friction_n
        self.substep = substep
        self._step_key: tuple[float, ...] = ()
        self._transitions: dict[tuple[float, ...], tuple[float, ...]] = {}
        self._step: tuple[float, ...] = ()
        self.applied_n: Vec3 = (limits.t_min, limits.t_min, limits.t_min)
        """The tensions the mechanism applies, N (the commanded ones, clamped)."""
        self.home = tuple(float(v) for v in hardware.home_lengths_m)
        self._held: Vec3 | None = None

    @property
    def x(self) -> np.ndarray:
        """The fingertip, (3,) m (a copy: assign a new one to move it)."""
        return np.array(self._x)

    @x.setter
    def x(self, position: VecLike) -> None:
        self._x = [float(position[0]), float(position[1]), float(position[2])]

    @property
    def v(self) -> np.ndarray:
        """The fingertip's velocity, (3,) m/s (a copy: assign a new one to change it)."""
        return np.array(self._v)

    @v.setter
    def v(self, velocity: VecLike) -> None:
        self._v = [float(velocity[0]), float(velocity[1]), float(velocity[2])]

    @property
    def applied(self) -> np.ndarray:
        """`applied_n` as an array, (3,) N."""
        return np.array(self.applied_n)

    def set_tensions(self, tensions: VecLike) -> bool:
        """Apply commanded tensions, clamped to the mechanism's limits; True if clamped. On
        floats: the emulator applies every command at the firmware's rate."""
        lo, hi = self.limits.t_min, self.limits.t_max
        try:
            t = [float(tensions[0]), float(tensions[1]), float(tensions[2])]
        except (TypeError, ValueError, IndexError):
            t = [math.nan]
        if len(tensions) != 3 or not all(math.isfinite(v) for v in t):
            self.applied_n = (lo, lo, lo)
            return True
        c = [min(max(v, lo), hi) for v in t]
        self.applied_n = (c[0], c[1], c[2])
        return c != t

    def hold_target(self, position: VecLike | None) -> None:
        """Override the scripted target with a fixed point (a drag), or None to release."""
        self._held = (
            None
            if position is None
            else (float(position[0]), float(position[1]), float(position[2]))
        )

    def _transition(self, h: float) -> tuple[float, ...]:
        """The exact step of m x'' + b x' + k x = u over ``h`` s with u held (zero-order
        hold): x1 = p00 x + p01 v + g0 u, v1 = p10 x + p11 v + g1 u, from the matrix
        exponential of the augmented system (scaling and squaring of its Taylor series).
        Kept per step length (`TRANSITIONS_KEPT` of them): an emulator steps by the time that
        really passed, a few lengths over and over."""
        key = (h, self.m, self.k, self.b)
        kept = self._transitions.get(key)
        if kept is not None:
            return kept
        if self._step_key != key:
            m, k, b = self.m, self.k, self.b
            M = np.array([[0.0, 1.0, 0.0], [-k / m, -b / m, 1.0 / m], [0.0, 0.0, 0.0]]) * h
            squarings = max(0, math.ceil(math.log2(max(np.abs(M).sum(axis=1).max(), 1e-12))) + 4)
            M = M / 2**squarings
            E, term = np.eye(3), np.eye(3)
            for j in range(1, 14):
                term = term @ M / j
                E = E + term
            for _ in range(squarings):
                E = E @ E
            self._step_key = key
            self._step = (E[0, 0], E[0, 1], E[1, 0], E[1, 1], E[0, 2], E[1, 2])
            if len(self._transitions) >= TRANSITIONS_KEPT:
                self._transitions.clear()
            self._transitions[key] = self._step
        return self._step

    def step(self, dt: float) -> None:
        """Integrate the finger for dt seconds in substeps, on floats: the finger's mass,
        spring and damping exactly (`_transition`), the cable forces and the friction held
        over each substep. An explicit integrator (semi-implicit Euler at 0.5 ms) made the
        sampled wall look stable at twice the stiffness Colgate's bound allows."""
        n = max(1, math.ceil(dt / self.substep - 1e-9))
        h = round(dt / n, STEP_DIGITS)
        p00, p01, p10, p11, g0, g1 = self._transition(h)
        x, v = list(self._x), list(self._v)
        t1, t2, t3 = self.applied_n
        k, fc = self.k, self.friction
        for _ in range(n):
            goal = self._held if self._held is not None else self.target(self.t + h)
            self.t += h
            u = pose_frame(self.geometry, x[0], max(x[1], 1e-3), x[2])[3:]
            # dL_i/dt = -u_i·v (eq. 9); transmission friction resists the cable's motion.
            felt = []
            for i, ti in enumerate((t1, t2, t3)):
                rate = -(u[3 * i] * v[0] + u[3 * i + 1] * v[1] + u[3 * i + 2] * v[2])
                felt.append(max(ti + fc * math.tanh(rate / 0.005), 0.0))
            for j in range(3):
                force = u[j] * felt[0] + u[3 + j] * felt[1] + u[6 + j] * felt[2] + k * goal[j]
                x[j], v[j] = (
                    p00 * x[j] + p01 * v[j] + g0 * force,
                    p10 * x[j] + p11 * v[j] + g1 * force,
                )
            if x[1] < 0.01:  # the finger cannot pass the base plane
                x[1], v[1] = 0.01, max(v[1], 0.0)
        self._x, self._v = x, v

    @property
    def lengths(self) -> np.ndarray:
        return inverse_kinematics(self.geometry, self.x)

    @property
    def counts(self) -> tuple[int, int, int]:
        """The encoder counts of the finger's cable lengths (`HardwareSpec.counts_from_lengths`
        on floats: the emulator reads them at the firmware's rate)."""
        x, y, z = self._x
        lx, lz = self.geometry.lx, self.geometry.lz
        lengths = (
            math.sqrt((x + lx) ** 2 + y * y + z * z),
            math.sqrt(x * x + y * y + z * z),
            math.sqrt(x * x + y * y + (z + lz) ** 2),
        )
        step = self.hardware.metres_per_count
        h = self.home
        return tuple(round((lengths[i] - h[i]) / step) for i in range(3))  # type: ignore[return-value]


class SimulatedDevice(HapticDevice):
    """A TCHI simulated in-process: the servo loop advances its world by one period a tick."""

    def __init__(
        self,
        geometry: Geometry,
        hardware: HardwareSpec,
        limits: TensionLimits,
        physics: FingerPhysics,
        rate_hz: float = 1000.0,
    ):
        self.geometry, self.hardware, self.physics = geometry, hardware, physics
        self.limits = limits
        self.specs = tchi_specs("simulated TCHI", geometry, hardware, limits, rate_hz)
        self._status = DeviceStatus()
        self._seq = 0
        self._last_command = 0.0

    def open(self) -> None:
        self.physics.set_tensions([self.limits.t_min] * 3)

    def close(self) -> None:
        self.physics.set_tensions([self.limits.t_min] * 3)

    def read(self) -> DeviceSample:
        p = self.physics
        counts = p.counts
        lengths = self.hardware.lengths_from_counts(counts)
        self._seq += 1
        return DeviceSample(
            t=time.monotonic(),
            seq=self._seq,
            counts=counts,
            lengths=tuple(lengths.tolist()),
            applied=p.applied_n,
            status=Status.ENABLED | Status.CALIBRATED,
            faults=Fault.NONE,
            command_age_s=p.t - self._last_command,
        )

    def command(self, tensions: VecLike) -> None:
        self.physics.set_tensions(tensions)
        self._last_command = self.physics.t

    @property
    def status(self) -> DeviceStatus:
        return self._status

    def advance(self, dt: float) -> None:
        self.physics.step(dt)

    def configure(
        self, hardware: HardwareSpec, limits: TensionLimits
    ) -> tuple[HardwareSpec, TensionLimits, str]:
        """The simulated mechanism takes any hardware (its pulleys and encoders are the new
        ones) and the limits its motors allow (`HapticDevice.configure`)."""
        hardware, limits, why = super().configure(hardware, limits)
        self.physics.hardware, self.physics.limits = hardware, limits
        return hardware, limits, why

    def set_target(self, position: VecLike | None) -> None:
        self.physics.hold_target(position)

    def set_geometry(self, geometry: Geometry) -> None:
        self.geometry = self.physics.geometry = geometry

    def place_finger(self, position: VecLike) -> None:
        self.physics.x = position
        self.physics.v = (0.0, 0.0, 0.0)


def scene_target(
    script: str, scene: Scene, *, speed: float = 0.05, rate_hz: float = 1000.0
) -> Callable[[float], Vec3]:
    """The simulated user's target motion for a script in a scene: t (s) -> position (m).

    ``palpate`` is the scripted palpation of the scene's (first) device on its back
    (`finger_palpation`: every site, or its side's in step with the other side's finger),
    repeated for as long as the device runs; the other scripts are those of
    `scripted_target`, from the scene's start.
    """
    if script != "palpate":
        return scripted_target(script, scene.start, speed=speed)
    if scene.anatomy is None:
        raise DeviceError("the palpate script needs a scene with the back")
    trajectory = finger_palpation(scene.anatomy, scene.devices[0], rate_hz=rate_hz)
    return scripted_target("trajectory", scene.start, trajectory=trajectory, repeat=True)


def check_simulated(uri: DeviceURI) -> None:
    """Check a ``sim`` URI's options (the script and its speed, m/s)."""
    script = uri.options.get("script", "hold")
    if script not in SCRIPTS:
        raise uri.fail(f"unknown script {script!r}: use {', '.join(SCRIPTS)}")
    uri.number("speed", 0.05, "m/s")


def scene_physics(
    scene: Scene, script: str, *, speed: float = 0.05, rate_hz: float = 1000.0
) -> FingerPhysics:
    """The simulated finger of a scene's device, its user following ``script``
    (`scene_target`): the scene's points are the world's, the finger moves in the device's
    frame {0} (`Scene.placement`)."""
    g, hw, lim = scene.geometry, scene.hardware, scene.limits
    target = scene_target(script, scene, speed=speed, rate_hz=rate_hz)
    start, placement = scene.start, scene.placement
    if not placement.identity:
        start = placement.to_device(start)
        world_target = target
        target = lambda t: placement.point_to_device(world_target(t))  # noqa: E731
    return FingerPhysics(g, hw, lim, start, target)


def open_simulated(uri: DeviceURI, scene: Scene, rate_hz: float) -> HapticDevice:
    """The ``sim`` device for a scene: the simulated finger follows the URI's script."""
    script = uri.options.get("script", "hold")
    physics = scene_physics(scene, script, speed=uri.number("speed", 0.05, "m/s"), rate_hz=rate_hz)
    return SimulatedDevice(scene.geometry, scene.hardware, scene.limits, physics, rate_hz)


@dataclass(frozen=True)
class FollowingRun:
    """What `simulate_following` gives: every tick's rendered step (in the world), the ghost
    and the hand's aim at each tick, (N, 3) m, and the guide (its impulses asked and rendered)."""

    steps: list[HapticStep]
    ghost: np.ndarray
    aim: np.ndarray
    guide: Guide
    hand_n_per_m: float

    def distance_m(self) -> float:
        """The mean distance from the fingertip to the ghost over the run, m."""
        x = np.array([s.position for s in self.steps])
        return float(np.mean(np.linalg.norm(x - self.ghost, axis=1)))

    def corrected_share(self) -> float:
        """The share of the student's own error the guidance took away, as rendered: two
        springs on the finger, the hand's towards its aim and the guidance's towards the ghost,
        hold it k_g / (k_g + k_hand) of the way to the ghost, times the share of the guidance's
        impulse the cables rendered (0 without guidance)."""
        k = self.guide.gain_n_per_m
        share = self.guide.share
        if k <= 0 or share is None:
            return 0.0
        return k / (k + self.hand_n_per_m) * share


def simulate_following(
    scene: Scene,
    guide: Guide,
    intent: Callable[[float], Vec3],
    *,
    hand_n_per_m: float = HAND_N_PER_M,
    tick_s: float = 1e-3,
) -> FollowingRun:
    """A simulated student follows ``guide``'s ghost on the simulated device of ``scene`` (its
    first device), through the servo loop, until the ghost reaches the end of the path.

    Args:
        intent: t (s from the start) -> where the student's hand aims, m (its own idea of the
            expert's path); the hand is a spring of ``hand_n_per_m`` (N/m) towards it, damped
            at 0.7 of critical with the finger's mass.
        guide: the ghost and the guidance pull (`Guide`; gain 0: the ghost only).
        tick_s: the servo period, s.
    """
    start = intent(0.0)
    physics = FingerPhysics(
        scene.geometry,
        scene.hardware,
        scene.limits,
        start,
        intent,
        finger_stiffness=hand_n_per_m,
        finger_damping=1.4 * math.sqrt(hand_n_per_m * FINGER_MASS_KG),
    )
    device = SimulatedDevice(scene.geometry, scene.hardware, scene.limits, physics)
    loop = ServoLoop(device, scene, realtime=False, ramp_s=0.05)
    loop.pipeline.reset(start)
    loop.device.open()
    loop.set_guide(guide)
    stage = dict.fromkeys(STAGES, 0.0)
    steps, ghost, aim = [], [], []
    n = math.ceil(guide.duration_s / tick_s) + 1
    for i in range(n):
        t = i * tick_s
        loop.tick(t, stage)
        if loop.state is None:
            continue
        steps.append(loop.state.step)
        ghost.append(guide.last_ghost)
        aim.append(intent(t))
    loop.device.close()
    return FollowingRun(steps, np.array(ghost), np.array(aim), guide, hand_n_per_m)
