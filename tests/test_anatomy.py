"""The bundled back and spine: proportions, placement, landmarks, reproducibility."""

import numpy as np
import pytest

from tchi_web import Geometry, TensionLimits, feasible_forces
from tchi_web.haptics.anatomy import LEVELS, generate_back
from tchi_web.haptics.mesh import MeshIndex


@pytest.fixture(scope="module")
def back(back_scene):
    """The bundled back's anatomy (the shared scene's)."""
    return back_scene.anatomy


def test_triangle_count_and_levels(back):
    # The README's figures: 52,576 skin and 97,920 spine triangles (the generator is
    # deterministic).
    assert (len(back.skin.faces), len(back.spine.faces)) == (52_576, 97_920)
    assert list(back.landmarks) == list(LEVELS)
    assert LEVELS[0] == "C7" and LEVELS[12] == "T12" and LEVELS[-1] == "L5" and len(LEVELS) == 18


def test_spine_proportions(back):
    c7 = np.array(back.landmarks["C7"]["bone"])
    l5 = np.array(back.landmarks["L5"]["bone"])
    assert np.linalg.norm(l5 - c7) == pytest.approx(0.46, abs=0.0005)  # the README's 0.46 m
    for label, mark in back.landmarks.items():
        bone, skin, normal = (np.array(mark[k]) for k in ("bone", "skin", "normal"))
        depth = np.linalg.norm(skin - bone)
        assert 0.0066 <= depth <= 0.00875, (label, depth)  # the README's 6.6-8.7 mm
        assert np.linalg.norm(normal) == pytest.approx(1.0)
        assert normal[1] < -0.8, label  # outward, towards the base
        assert np.dot(skin - bone, normal) > 0.95 * depth  # the skin point is above the bone


def test_skin_faces_the_base_inside_the_triangle(back):
    v = back.skin.vertices
    assert v[:, 1].min() == pytest.approx(0.256, abs=5e-4)  # the README's y = 0.256-0.352 m
    assert v[:, 1].max() == pytest.approx(0.352, abs=5e-4)
    g = Geometry(back.parameters.lx, back.parameters.lz)
    inside = (v[:, 0] < 0) & (v[:, 2] < 0) & (v[:, 2] > -g.lz / g.lx * v[:, 0] - g.lz)
    assert inside.all()
    assert back.skin.face_normals[:, 1].mean() < -0.8


def test_curves_and_muscles_shape_the_skin(back):
    normal_dir = np.array([0.0, -1.0, 0.0])
    height = {k: float(np.dot(back.landmarks[k]["skin"], normal_dir)) for k in LEVELS}
    # Thoracic kyphosis bulges towards the base; lumbar lordosis is a hollow.
    assert height["T6"] - height["C7"] > 0.005 and height["T6"] - height["L4"] > 0.015
    # Paraspinal muscles stand proud of the spinous groove at the candidate sites.
    for level in ("T6", "T10"):
        for side in ("left", "right"):
            site = back.sites[f"{level} {side}"]["skin"]
            assert np.dot(site, normal_dir) > height[level] + 0.004


def test_twelve_thoracic_candidate_sites(back):
    assert len(back.sites) == 12
    for name, site in back.sites.items():
        level, side = name.split()
        assert level.startswith("T") and side in ("left", "right")
        assert np.array(site["normal"])[1] < -0.8


def test_tissue_is_thin_over_the_spinous_processes(back):
    index = MeshIndex(back.skin.vertices, back.skin.faces)
    depth = back.tissue_depth
    assert depth.shape == (len(back.skin.vertices),)
    for label in ("T4", "T8", "L2"):
        skin = np.array(back.landmarks[label]["skin"])
        nearest = np.argmin(np.linalg.norm(index.vertices - skin, axis=1))
        assert depth[nearest] < 0.012
    assert depth.max() == pytest.approx(back.parameters.max_tissue_depth)


def test_most_contact_forces_are_renderable_where_students_palpate(back):
    g = Geometry(back.parameters.lx, back.parameters.lz)
    index = MeshIndex(back.skin.vertices, back.skin.faces)
    ok = feasible_forces(g, index.vertices, 2.0 * index.vertex_normals, TensionLimits(0.22, 16.6))
    sites = np.array([s["skin"] for s in back.sites.values()])
    near_sites = np.min(np.linalg.norm(index.vertices[:, None] - sites[None], axis=2), axis=1)
    assert ok[near_sites < 0.03].mean() > 0.9
    assert ok.mean() == pytest.approx(0.76, abs=0.005)  # the README's 76% of the skin


@pytest.mark.slow
def test_generation_reproduces_the_committed_assets(back):
    fresh = generate_back(back.parameters)
    np.testing.assert_allclose(fresh.skin.vertices, back.skin.vertices, atol=1e-9)
    np.testing.assert_array_equal(fresh.skin.faces, back.skin.faces)
    np.testing.assert_allclose(fresh.spine.vertices, back.spine.vertices, atol=1e-9)
    np.testing.assert_allclose(fresh.tissue_depth, back.tissue_depth, atol=1e-6)
    assert fresh.landmarks["T6"]["bone"] == pytest.approx(back.landmarks["T6"]["bone"])


def test_left_and_right_are_the_patients(back):
    """Anatomically the patient's left is (into the body) x (down the spine): for a person lying
    prone, seen from behind with the head up, it is on the viewer's left."""
    down = np.array(back.landmarks["L5"]["skin"]) - np.array(back.landmarks["C7"]["skin"])
    for level in ("T2", "T4", "T6", "T8", "T10", "T12"):
        into = -np.array(back.landmarks[level]["normal"])
        left = np.cross(into, down)
        across = (
            np.array(back.sites[f"{level} left"]["skin"]) - back.sites[f"{level} right"]["skin"]
        )
        assert np.dot(across, left) > 0.9 * np.linalg.norm(across) * np.linalg.norm(left)
    marks = back.torso.marks
    assert np.dot(marks["left"] - marks["right"], left) > 0
