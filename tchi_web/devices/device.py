"""The generic haptic device interface, its specifications record, and the simulated device.

In the spirit of CHAI3D's generic haptic device: every device (simulated, live over UDP or a
serial line, replayed from a recording) is opened, calibrated, read for timestamped samples
(encoder counts -> cable lengths -> fingertip position by forward kinematics, eq. 4) and
commanded three tensions; it publishes a `DeviceSpecs` record and a status with faults.

`FingerPhysics` is the simulated world behind the simulated device and the emulator: a user's
fingertip (a mass held by a spring-damper towards a target: a dragged point, a trajectory or a
script) pulled by three cables through motors with gear, pulley and friction, read by quantised
encoders.

The simulated device's URI is ``sim`` (options ``?script=hold|push|palpate&speed=M_PER_S``); the
scheme registry (`tchi_web.devices.registry`) holds the others.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tchi_web.core import (
    Geometry,
    HardwareSpec,
    TensionLimits,
    VecLike,
    available_force_set,
    inverse_kinematics,
)
from tchi_web.core.model import pose_frame
from tchi_web.devices.protocol import Fault, LinkStats, Status
from tchi_web.devices.registry import DeviceError, DeviceURI, register_device
from tchi_web.haptics.scene import Scene
from tchi_web.haptics.trajectory import palpation_trajectory

__all__ = [
    "SCRIPTS",
    "DeviceSample",
    "DeviceSpecs",
    "DeviceStatus",
    "FingerPhysics",
    "HapticDevice",
    "SimulatedDevice",
    "scene_target",
    "scripted_target",
]

Vec = tuple[float, float, float]
SCRIPTS = ("hold", "push", "palpate")
"""What the simulated user does: hold still, the paper's Figure 7 push, palpate the back."""
WORKSPACE_MARGIN_M = 0.1
"""The workspace box of `tchi_specs` reaches this far past the base triangle in x and z, m."""
WORKSPACE_Y_M = (0.05, 0.55)
"""Its depth in front of the base, m: from just off the base plane to beyond the back."""


@dataclass(frozen=True, kw_only=True)
class DeviceSpecs:
    """What a device can do (SI units).

    Attributes:
        name: model or transport.
        limits: cable tension range, N.
        max_force_n: largest force along the workspace axis (-y, towards the base) the cables
            can render at the workspace centre, N.
        damping_n_s_per_m: physical damping of the mechanism, N·s/m.
        max_stiffness_n_per_m: largest virtual stiffness that stays passive at the loop rate,
            K < 2 b / T (Colgate), N/m.
        rate_hz: servo rate the figures assume.
        workspace_min_m, workspace_max_m: corners of the workspace box, m.
    """

    name: str
    limits: TensionLimits
    max_force_n: float
    damping_n_s_per_m: float
    max_stiffness_n_per_m: float
    rate_hz: float
    workspace_min_m: Vec
    workspace_max_m: Vec


def tchi_specs(
    name: str,
    geometry: Geometry,
    hardware: HardwareSpec,
    limits: TensionLimits,
    rate_hz: float = 1000.0,
    damping: float = 0.5,
) -> DeviceSpecs:
    """The specs of a TCHI of this geometry and hardware.

    The workspace box reaches `WORKSPACE_MARGIN_M` past the base triangle in x and z and spans
    `WORKSPACE_Y_M` in front of it; the force figures are taken at its centre.
    """
    m = WORKSPACE_MARGIN_M
    lo = (-geometry.lx - m, WORKSPACE_Y_M[0], -geometry.lz - m)
    hi = (m, WORKSPACE_Y_M[1], m)
    centre = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2)
    fs = available_force_set(geometry, centre, limits)
    w = np.linalg.solve(fs.jacobian, [0.0, -1.0, 0.0])  # tensions per newton along -y
    max_force = float(limits.t_max / w.max()) if np.all(w > 0) else 0.0
    return DeviceSpecs(
        name=name,
        limits=limits,
        max_force_n=max_force,
        damping_n_s_per_m=damping,
        max_stiffness_n_per_m=2.0 * damping * rate_hz,
        rate_hz=rate_hz,
        workspace_min_m=lo,
        workspace_max_m=hi,
    )


@dataclass(frozen=True, slots=True)
class DeviceSample:
    """One reading of a device.

    Attributes:
        t: host time of arrival, s (time.monotonic()).
        seq: device sequence number.
        counts: encoder counts.
        lengths: cable lengths from the counts, m (the servo loop turns them into the
            fingertip position by forward kinematics).
        applied: tensions the device reports applying, N.
        status, faults: device flags.
        command_age_s: how long ago the device got its last valid command, s.
    """

    t: float
    seq: int
    counts: tuple[int, int, int]
    lengths: Vec
    applied: Vec
    status: Status
    faults: Fault
    command_age_s: float = 0.0


@dataclass
class DeviceStatus:
    """Link and fault state of a device."""

    link_ok: bool = True
    faults: Fault = Fault.NONE
    message: str = ""
    stats: LinkStats = field(default_factory=LinkStats)


class HapticDevice(ABC):
    """A TCHI the servo loop can drive. Subclass this for new hardware (see `LinkDevice`)."""

    specs: DeviceSpecs
    geometry: Geometry
    hardware: HardwareSpec

    @abstractmethod
    def open(self) -> None:
        """Connect and enable; cables at t_min."""

    @abstractmethod
    def close(self) -> None:
        """Command t_min, disable and disconnect."""

    def calibrate(self) -> None:  # noqa: B027 - optional for devices that home themselves
        """Home: the encoders read zero at the hardware's home cable lengths."""

    @abstractmethod
    def read(self) -> DeviceSample | None:
        """The newest sample (None before the first)."""

    @abstractmethod
    def command(self, tensions: VecLike) -> None:
        """Command three cable tensions, N (the caller keeps them inside the limits)."""

    @property
    @abstractmethod
    def status(self) -> DeviceStatus:
        """Link and fault state."""

    def enable(self) -> None:  # noqa: B027 - only devices that fault need it
        """Clear the device's faults and accept commands again (the loop's recovery)."""

    def advance(self, dt: float) -> None:  # noqa: B027 - only simulated devices have time
        """Let a simulated device's world move on by dt, s (no-op for real devices)."""

    def set_target(self, position: VecLike | None) -> None:  # noqa: B027
        """Where a simulated user's finger wants to be, m, or None to give it back to its
        script (no-op for real devices)."""

    def set_geometry(self, geometry: Geometry) -> None:
        """The base lengths the model uses (a simulated device's mechanism follows)."""
        self.geometry = geometry

    def place_finger(self, position: VecLike) -> None:  # noqa: B027
        """Put a simulated finger at ``position`` (m), at rest (no-op for real devices)."""


# ----------------------------------------------------------------------------- simulation


def scripted_target(
    script: str,
    start: VecLike,
    *,
    speed: float = 0.05,
    trajectory: tuple[np.ndarray, np.ndarray] | None = None,
    repeat: bool = False,
) -> Callable[[float], Vec]:
    """A target motion for the simulated finger: t (s) -> position (m).

    ``hold``: stay at the start. ``push``: the paper's Figure 7 experiment, moving +y at
    ``speed`` m/s with small unintended x/z motion (2 mm, 1 mm). ``trajectory``: follow
    (t, positions) arrays, holding the last point, or starting again from the first when
    ``repeat`` (for a closed path, such as the palpation session).
    """
    s0: Vec = (float(start[0]), float(start[1]), float(start[2]))
    if script == "hold":
        return lambda t: s0
    if script == "push":

        def push(t: float) -> Vec:
            return (
                s0[0] + 0.002 * math.sin(2.1 * t),
                s0[1] + speed * t,
                s0[2] + 0.001 * math.sin(3.3 * t + 0.5),
            )

        return push
    if script == "trajectory" and trajectory is not None:
        times, points = trajectory
        duration = float(times[-1] - times[0])

        def follow(t: float) -> Vec:
            if repeat and duration > 0.0:
                t = times[0] + (t - times[0]) % duration
            x, y, z = (float(np.interp(t, times, points[:, k])) for k in range(3))
            return x, y, z

        return follow
    raise DeviceError(f"unknown script {script!r}: use hold, push or palpate")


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
        target: Callable[[float], Vec],
        *,
        finger_mass: float = 0.15,
        finger_stiffness: float = 300.0,
        finger_damping: float = 8.0,
        friction_n: float = 0.03,
        substep: float = 5e-4,
    ):
        self.geometry, self.hardware, self.limits = geometry, hardware, limits
        self.x = np.array(start, dtype=float)
        self.v = np.zeros(3)
        self.t = 0.0
        self.target = target
        self.m, self.k, self.b = finger_mass, finger_stiffness, finger_damping
        self.friction = friction_n
        self.substep = substep
        self.applied = np.full(3, limits.t_min)
        self.home = np.asarray(hardware.home_lengths_m)
        self._held: Vec | None = None

    def set_tensions(self, tensions: VecLike) -> bool:
        """Apply commanded tensions, clamped to the mechanism's limits; True if clamped."""
        t = np.asarray(tensions, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            self.applied = np.full(3, self.limits.t_min)
            return True
        clamped = np.clip(t, self.limits.t_min, self.limits.t_max)
        self.applied = clamped
        return bool(np.any(clamped != t))

    def hold_target(self, position: VecLike | None) -> None:
        """Override the scripted target with a fixed point (a drag), or None to release."""
        self._held = (
            None
            if position is None
            else (float(position[0]), float(position[1]), float(position[2]))
        )

    def step(self, dt: float) -> None:
        """Integrate the finger for dt seconds (semi-implicit Euler in substeps, on floats)."""
        n = max(1, math.ceil(dt / self.substep - 1e-9))
        h = dt / n
        x, v = self.x.tolist(), self.v.tolist()
        t1, t2, t3 = self.applied.tolist()
        m, k, b, fc = self.m, self.k, self.b, self.friction
        for _ in range(n):
            self.t += h
            goal = self._held if self._held is not None else self.target(self.t)
            u = pose_frame(self.geometry, x[0], max(x[1], 1e-3), x[2])[3:]
            # dL_i/dt = -u_i·v (eq. 9); transmission friction resists the cable's motion.
            felt = []
            for i, ti in enumerate((t1, t2, t3)):
                rate = -(u[3 * i] * v[0] + u[3 * i + 1] * v[1] + u[3 * i + 2] * v[2])
                felt.append(max(ti + fc * math.tanh(rate / 0.005), 0.0))
            for j in range(3):
                cable = u[j] * felt[0] + u[3 + j] * felt[1] + u[6 + j] * felt[2]
                v[j] += h * (cable + k * (goal[j] - x[j]) - b * v[j]) / m
                x[j] += h * v[j]
            if x[1] < 0.01:  # the finger cannot pass the base plane
                x[1], v[1] = 0.01, max(v[1], 0.0)
        self.x, self.v = np.array(x), np.array(v)

    @property
    def lengths(self) -> np.ndarray:
        return inverse_kinematics(self.geometry, self.x)

    @property
    def counts(self) -> tuple[int, int, int]:
        c = self.hardware.counts_from_lengths(self.lengths)
        return int(c[0]), int(c[1]), int(c[2])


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
        self.specs = tchi_specs("simulated TCHI", geometry, hardware, limits, rate_hz)
        self._status = DeviceStatus()
        self._seq = 0
        self._last_command = 0.0

    def open(self) -> None:
        self.physics.set_tensions([self.specs.limits.t_min] * 3)

    def close(self) -> None:
        self.physics.set_tensions([self.specs.limits.t_min] * 3)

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
            applied=tuple(p.applied.tolist()),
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

    def set_target(self, position: VecLike | None) -> None:
        self.physics.hold_target(position)

    def set_geometry(self, geometry: Geometry) -> None:
        self.geometry = self.physics.geometry = geometry

    def place_finger(self, position: VecLike) -> None:
        self.physics.x = np.array([float(c) for c in position[:3]])
        self.physics.v[:] = 0.0


def scene_target(
    script: str, scene: Scene, *, speed: float = 0.05, rate_hz: float = 1000.0
) -> Callable[[float], Vec]:
    """The simulated user's target motion for a script in a scene: t (s) -> position (m).

    ``palpate`` is the scripted palpation session on the scene's back
    (`palpation_trajectory`), repeated for as long as the device runs; the other scripts are
    those of `scripted_target`, from the scene's start.
    """
    if script != "palpate":
        return scripted_target(script, scene.start, speed=speed)
    if scene.anatomy is None:
        raise DeviceError("the palpate script needs a scene with the back")
    trajectory = palpation_trajectory(scene.anatomy, rate_hz=rate_hz)
    return scripted_target("trajectory", scene.start, trajectory=trajectory, repeat=True)


def _check_simulated(uri: DeviceURI) -> None:
    script = uri.options.get("script", "hold")
    if script not in SCRIPTS:
        raise uri.fail(f"unknown script {script!r}: use {', '.join(SCRIPTS)}")
    uri.number("speed", 0.05, "m/s")


@register_device(
    "sim",
    example="sim[?script=hold|push|palpate&speed=M_PER_S]",
    options=("script", "speed"),
    needs_address=False,
    check=_check_simulated,
)
def _open_simulated(uri: DeviceURI, scene: Scene, rate_hz: float) -> HapticDevice:
    g, hw, lim = scene.geometry, scene.hardware, scene.limits
    script = uri.options.get("script", "hold")
    target = scene_target(script, scene, speed=uri.number("speed", 0.05, "m/s"), rate_hz=rate_hz)
    return SimulatedDevice(g, hw, lim, FingerPhysics(g, hw, lim, scene.start, target), rate_hz)
