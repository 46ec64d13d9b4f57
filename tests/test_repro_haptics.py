"""Reproductions of known proxy defects (``../shared/repro/haptics``, copied to
``tests/data/repro``): each must pass. Issue 14 holds the ones not yet fixed."""

import csv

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
