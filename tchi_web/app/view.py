"""The 3D scene of the app: the device, its forces and the objects, drawn with viser.

Node names (tests and scripts rely on them):

``/tchi/base``            base triangle B1B2B3 (heavy blue), labels B1-B3 and the frame {0}
``/tchi/cables``          the three cables, coloured by tension from t_min (blue) to t_max (red);
                          a cable at t_min is grey, one at t_max magenta
``/tchi/fingertip``       the thimble at P
``/tchi/target``          (simulated devices) the user's hand: drag it to move the finger
``/tchi/tetrahedron``     translucent B1B2B3P: the forces the cables can make point into it
``/tchi/force/desired``   desired force (orange) and ``/tchi/force/rendered`` rendered force
                          (green), at `FORCE_SCALE_M_PER_N`
``/tchi/projection``      the line from P along the desired force to the plane y = 0 and the
                          point P_int, green inside the base triangle, red outside (Figs. 4-5)
``/tchi/force_set``       the available force parallelepiped at P, scaled, with its inscribed ball
``/scene/<name>``         the objects (``/scene/back``, ``/scene/spine``, walls, user meshes);
                          ``/scene/regions`` the compliance regions (hidden unless shown)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import viser

from tchi_web.core import ForceCheck, ForceSet, Geometry, TensionLimits
from tchi_web.haptics.scene import Scene

__all__ = ["FORCE_SCALE_M_PER_N", "Display", "SceneView"]

FORCE_SCALE_M_PER_N = 0.02
"""Forces are drawn 2 cm per newton."""

BLUE = (30, 70, 200)
ORANGE = (255, 140, 0)
GREEN = (20, 170, 60)
RED = (220, 30, 30)
GREY = (150, 150, 150)
MAGENTA = (220, 0, 220)
SKIN = (200, 140, 112)
BONE = (238, 232, 214)
ROLE_COLOURS = {"skin": SKIN, "inner": BONE, "surface": (170, 190, 210), "wall": (160, 170, 200)}
"""Colours of the objects' drawables by role (`tchi_web.haptics.objects.Drawable`)."""


@dataclass(frozen=True)
class Display:
    """Everything the 3D scene shows at one instant (SI units)."""

    position: np.ndarray
    desired: np.ndarray
    rendered: np.ndarray
    tensions: np.ndarray
    check: ForceCheck | None
    force_set: ForceSet | None


def tension_colour(t: float, limits: TensionLimits) -> tuple[int, int, int]:
    """Blue at t_min to red at t_max; grey when slack at t_min, magenta when saturated."""
    span = limits.t_max - limits.t_min
    if t <= limits.t_min + 1e-6 * max(span, 1.0):
        return GREY
    if t >= limits.t_max - 1e-6 * max(span, 1.0):
        return MAGENTA
    s = (t - limits.t_min) / span
    return (int(40 + 215 * s), int(90 * (1 - s)), int(230 * (1 - s)))


_BOX_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1]


class SceneView:
    """Builds the static nodes once and updates the moving ones from a `Display`."""

    def __init__(
        self,
        server: viser.ViserServer,
        scene: Scene,
        *,
        draggable: bool,
        show_force_set: bool = True,
    ):
        self.server = server
        self.scene_api = server.scene
        self.scene = scene
        self.skin: viser.MeshHandle | None = None
        self.extras: dict[str, viser.MeshHandle] = {}
        api = self.scene_api
        # The base is up: a TCHI above a patient lying prone, the back facing the base.
        api.set_up_direction("-y")
        g = scene.geometry
        # The camera frames the whole base triangle left of the GUI panel, whatever its size,
        # looking up at it from below the patient's right side.
        centre = np.array([-0.62 * g.lx, 0.2, -0.28 * g.lz])
        size = max(g.lx, g.lz) / 1.2
        server.initial_camera.look_at = tuple(centre)
        server.initial_camera.position = tuple(centre + size * np.array([0.75, -0.95, 0.75]))
        self._draw_objects()
        self._draw_base(scene.geometry)
        p = scene.start
        self.fingertip = api.add_icosphere(
            "/tchi/fingertip", radius=0.008, color=(255, 200, 40), position=p
        )
        self.cables = api.add_line_segments(
            "/tchi/cables", self._cable_points(p), np.array([[GREY] * 2] * 3), thickness=0.004
        )
        self.tetrahedron = api.add_mesh_simple(
            "/tchi/tetrahedron",
            self._tetra_vertices(p),
            np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]]),
            color=(60, 100, 230),
            opacity=0.10,
            side="double",
            cast_shadow=False,
            receive_shadow=False,
        )
        zero = np.array([[p, p]])
        api.add_frame("/tchi/force", show_axes=False)
        self.desired = api.add_arrows(
            "/tchi/force/desired",
            zero,
            ORANGE,
            shaft_radius=0.003,
            head_radius=0.008,
            head_length=0.02,
        )
        self.rendered = api.add_arrows(
            "/tchi/force/rendered",
            zero,
            GREEN,
            shaft_radius=0.003,
            head_radius=0.008,
            head_length=0.02,
        )
        api.add_frame("/tchi/projection", show_axes=False)
        self.projection_line = api.add_line_segments(
            "/tchi/projection/line", zero, np.array([[RED, RED]]), thickness=0.002
        )
        self.projection_point = api.add_icosphere(
            "/tchi/projection/point", radius=0.01, color=RED, position=(p[0], 0.0, p[2])
        )
        api.add_frame("/tchi/force_set", show_axes=False)
        self.force_set_edges = api.add_line_segments(
            "/tchi/force_set/edges",
            np.repeat(zero, len(_BOX_EDGES), axis=0),
            np.array([[(90, 90, 220)] * 2] * len(_BOX_EDGES)),
            thickness=0.0015,
        )
        self.force_set_ball = api.add_icosphere(
            "/tchi/force_set/ball", radius=0.001, color=(90, 200, 255), opacity=0.35
        )
        self.force_set_edges.visible = self.force_set_ball.visible = show_force_set
        self.target = None
        if draggable:
            self.target = api.add_transform_controls(
                "/tchi/target", scale=0.08, disable_rotations=True, position=p
            )

    # ------------------------------------------------------------------ static
    def _draw_base(self, g: Geometry) -> None:
        api = self.scene_api
        self.base = api.add_line_segments(
            "/tchi/base", self._base_points(g), np.array([[BLUE] * 2] * 3), thickness=0.012
        )
        self.labels = [
            api.add_label(f"/tchi/base/B{i + 1}", f"B{i + 1}", position=tuple(point))
            for i, point in enumerate(g.base_points)
        ]
        api.add_frame("/tchi/base/frame", axes_length=0.08, axes_radius=0.0025)
        api.add_label("/tchi/base/frame/label", "{0}", position=(0.03, 0.03, 0.03))

    @staticmethod
    def _base_points(g: Geometry) -> np.ndarray:
        b = g.base_points
        return np.array([[b[0], b[1]], [b[1], b[2]], [b[2], b[0]]])

    def set_geometry(self, g: Geometry) -> None:
        """Move the base to new Lx, Lz (the nodes are updated, never re-created)."""
        self.base.points = self._base_points(g)
        for label, point in zip(self.labels, g.base_points, strict=True):
            label.position = tuple(point)

    def _draw_objects(self) -> None:
        """Every object's drawables (`SceneObject.drawables`), styled by their role."""
        api = self.scene_api
        for obj in self.scene.objects:
            for d in obj.drawables(self.scene.geometry):
                handle = api.add_mesh_simple(
                    f"/scene/{d.name}",
                    d.vertices,
                    d.faces,
                    color=ROLE_COLOURS[d.role],
                    opacity=0.5 if d.role == "wall" else None,
                    side="double" if d.role == "wall" else "front",
                    cast_shadow=False,
                    receive_shadow=False,
                    visible=d.role != "inner",
                )
                if d.role == "skin":
                    self.skin = handle
                elif d.role == "inner":  # the spine: seen through the skin only
                    self.extras[d.name] = handle
        if self.scene.regions:
            api.add_frame("/scene/regions", show_axes=False, visible=self.scene.show_regions)
            for k, region in enumerate(self.scene.regions):
                api.add_icosphere(
                    f"/scene/regions/{k}",
                    radius=region.radius,
                    color=(250, 60, 60),
                    opacity=0.35,
                    position=region.centre,
                )

    def show_force_set(self, shown: bool) -> None:
        """Show or hide the available force set."""
        self.force_set_edges.visible = self.force_set_ball.visible = shown

    def see_through(self, on: bool) -> None:
        """Make the skin translucent and show what lies under it (the spine), or not."""
        if self.skin is not None:
            self.skin.opacity = 0.35 if on else None
        for mesh in self.extras.values():
            mesh.visible = on

    # ----------------------------------------------------------------- dynamic
    def _cable_points(self, p: np.ndarray) -> np.ndarray:
        return np.array([[p, b] for b in self.scene.geometry.base_points])

    def _tetra_vertices(self, p: np.ndarray) -> np.ndarray:
        return np.vstack([self.scene.geometry.base_points, p])

    def update(self, d: Display) -> None:
        """Move every dynamic node to the display state (call inside ``server.atomic()``).

        Only what changed is sent: colours and hidden nodes cost nothing while they stay put.
        """
        p, limits = d.position, self.scene.limits
        s = FORCE_SCALE_M_PER_N
        self.fingertip.position = p
        self.cables.points = self._cable_points(p)
        colours = np.array([[tension_colour(t, limits)] * 2 for t in d.tensions], dtype=np.uint8)
        if not np.array_equal(colours, self.cables.colors):
            self.cables.colors = colours
        self.tetrahedron.vertices = self._tetra_vertices(p)
        self.desired.points = np.array([[p, p + s * d.desired]])
        self.rendered.points = np.array([[p, p + s * d.rendered]])
        check = d.check
        visible = check is not None and bool(np.any(d.desired)) and np.isfinite(check.L)
        if self.projection_line.visible != visible:
            self.projection_line.visible = self.projection_point.visible = visible
        if visible and check is not None:
            end = check.projection_point
            colour = GREEN if check.projection_feasible else RED
            self.projection_line.points = np.array([[p, end]])
            self.projection_point.position = end
            if tuple(self.projection_point.color) != colour:
                self.projection_line.colors = np.array([[colour, colour]])
                self.projection_point.color = colour
        if d.force_set is not None and self.force_set_edges.visible:
            v = p + s * d.force_set.vertices
            self.force_set_edges.points = np.array([[v[a], v[b]] for a, b in _BOX_EDGES])
            self.force_set_ball.position = p + s * d.force_set.centre
            self.force_set_ball.radius = max(s * d.force_set.inscribed_radius, 1e-4)
