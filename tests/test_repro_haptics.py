"""Reproductions of known proxy defects (``../shared/repro/haptics``, copied to
``tests/data/repro``), run as the reproductions say: ``tchi-web simulate --scene S --trajectory
T --out O``. Each failed before issue 14."""

import csv
import math

import pytest
from conftest import ROOT

from tchi_web.haptics.mesh import ON_FACE_M
from tchi_web.haptics.scene import load_scene

REPRO = ROOT / "tests" / "data" / "repro"


@pytest.mark.parametrize("trajectory", ["plate_pop.csv", "plate_ok.csv"])
def test_a_touch_down_just_inside_the_plate_does_not_pop_through(cli, tmp_path, trajectory):
    """The second sample lands 5e-11 m (plate_pop) or 1e-9 m (plate_ok) inside the 1 mm plate's
    face: the finger must meet it, -5.0 N at 10 mm deep (500 N/m), the proxy on the face."""
    out = tmp_path / "out.csv"
    run = cli(
        "simulate",
        "--scene",
        str(REPRO / "plate_pop.toml"),
        "--trajectory",
        str(REPRO / trajectory),
        "--out",
        str(out),
    )
    assert run.rc == 0, run.err
    rows = list(csv.DictReader(out.open()))
    last = rows[-1]
    assert int(last["in_contact"]) == 1
    assert float(last["fd_y"]) == pytest.approx(-5.0, abs=1e-9)
    # never further inside than the tolerance that counts a point as on the face
    assert all(float(r["proxy_y"]) <= 0.35 + ON_FACE_M for r in rows)


@pytest.mark.parametrize("inside_m", [1e-12, 5e-12, 5e-11, 9e-10, 1e-9, 1e-6])
def test_any_landing_depth_inside_the_face_is_caught(inside_m):
    scene = load_scene(REPRO / "plate_pop.toml")
    renderer = scene.objects[0].renderer
    renderer.reset((-0.35, 0.349, -0.35))
    for y in (0.349, 0.35 + inside_m, 0.3505, 0.36):
        contact = renderer.step((-0.35, y, -0.35))
    assert contact.in_contact and contact.force[1] == pytest.approx(-5.0, abs=1e-9)
    assert contact.proxy[1] == pytest.approx(0.35, abs=1e-12)


def simulate(cli, tmp_path, scene: str, trajectory: str) -> list[dict[str, str]]:
    out = tmp_path / "out.csv"
    run = cli(
        "simulate",
        "--scene",
        str(REPRO / scene),
        "--trajectory",
        str(REPRO / trajectory),
        "--out",
        str(out),
    )
    assert run.rc == 0, run.err
    return list(csv.DictReader(out.open()))


@pytest.mark.parametrize("trajectory", ["two_boxes_z-30.csv", "two_boxes_z0.csv"])
def test_a_slide_along_the_slab_is_stopped_by_the_box_standing_on_it(cli, tmp_path, trajectory):
    """Two meshes in one file (a box on a slab): sliding on the slab into the box's wall, the
    proxy stops in the inner corner: (-2.5, -2.5, 0) N at 5 mm into each (500 N/m), the proxy on
    the slab's top (y = 0.34 m) and on the box's wall (x = -0.35147 m), never inside the box."""
    rows = simulate(cli, tmp_path, "two_boxes.toml", trajectory)
    last = rows[-1]
    force = [float(last[k]) for k in ("fd_x", "fd_y", "fd_z")]
    assert force == pytest.approx([-2.5, -2.5, 0.0], abs=1e-9)
    wall_x = -0.351471862576143
    assert float(last["proxy_x"]) == pytest.approx(wall_x, abs=1e-9)
    assert float(last["proxy_y"]) == pytest.approx(0.34, abs=1e-9)
    assert all(float(r["proxy_x"]) <= wall_x + 1e-9 for r in rows)


def test_the_proxy_does_not_float_off_the_sphere(cli, tmp_path):
    """A cast starting on a vertex or edge of the sphere used to hold two convex faces as a
    concave pair: 0.144 mm off the surface, 2.581 N. Now the proxy is the nearest point of the
    surface it walked to: the force is k x the distance to the faceted sphere within 0.5 mN
    (a facet holding the proxy may be 0.4 µm farther than the nearest one) and the proxy is on
    the facets."""
    import trimesh

    rows = simulate(cli, tmp_path, "sphere_float.toml", "sphere_float.csv")
    sphere = trimesh.load(REPRO / "sphere.ply", force="mesh")
    sphere.apply_translation((-0.351471862576143, 0.35, -0.351471862576143))
    touching = [r for r in rows if int(r["in_contact"])]
    assert len(touching) == 4
    x = [[float(r[k]) for k in "xyz"] for r in touching]
    proxies = [[float(r[f"proxy_{k}"]) for k in "xyz"] for r in touching]
    _, exact, _ = trimesh.proximity.closest_point(sphere, x)
    _, off, _ = trimesh.proximity.closest_point(sphere, proxies)
    force = [math.hypot(*(float(r[k]) for k in ("fd_x", "fd_y", "fd_z"))) for r in touching]
    assert force == pytest.approx(list(500.0 * exact), abs=5e-4)
    assert force[-1] == pytest.approx(2.4995, abs=1e-4)  # was 2.581 N
    assert max(off) < 1e-9
