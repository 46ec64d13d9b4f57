"""Force mapping and the available force set."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, lsq_linear
from scipy.spatial import ConvexHull

from tchi_web import (
    FORCE_LIMIT_N,
    STRATEGIES,
    Geometry,
    SingularPoseError,
    TensionLimits,
    available_force_set,
    cable_tensions,
    check_force,
    forward_kinematics,
    map_force,
    statics_jacobian,
)

PAPER = Geometry(0.8, 0.9)
LIMITS = TensionLimits(0.22, 16.6)
POSE = forward_kinematics(PAPER, (0.4, 0.6, 1.0))

coord = st.floats(-1.5, 1.5, allow_nan=False)
positive_y = st.floats(0.02, 1.5, allow_nan=False)
component = st.floats(-60.0, 60.0, allow_nan=False)
any_finite = st.floats(allow_nan=False, allow_infinity=False)
limits_st = st.tuples(st.floats(0.0, 5.0), st.floats(0.01, 30.0)).map(
    lambda tt: TensionLimits(tt[0], tt[0] + tt[1])
)


def reference_nearest(A, f, limits):
    """Independent reference: scipy's bounded-variable least squares."""
    res = lsq_linear(A, f, bounds=(limits.t_min, limits.t_max), method="bvls", tol=1e-14)
    return res.x


def objective(A, t, f):
    return float(np.linalg.norm(A @ t - f))


@settings(max_examples=300)
@given(coord, positive_y, coord, component, component, component, limits_st)
def test_nearest_is_optimal_against_scipy(x, y, z, fx, fy, fz, limits):
    p = (x, y, z)
    A = statics_jacobian(PAPER, p)
    assume(np.linalg.cond(A) < 1e4)
    f = np.array([fx, fy, fz])
    mapped = map_force(PAPER, p, f, limits, "nearest")
    ref = reference_nearest(A, f, limits)
    assert objective(A, mapped.tensions, f) <= objective(A, ref, f) + 1e-9 * (1 + np.abs(f).max())
    # Strict convexity: the minimiser is unique, so the tensions agree too.
    np.testing.assert_allclose(mapped.tensions, ref, atol=1e-6 * (1 + np.abs(f).max()))
    assert mapped.error == pytest.approx(objective(A, mapped.tensions, f), abs=1e-9)


def test_nearest_beats_every_vertex_edge_and_face_sample():
    """Brute force over a dense sampling of the tension box surface."""
    rng = np.random.default_rng(7)
    A = statics_jacobian(PAPER, POSE)
    grid = np.linspace(LIMITS.t_min, LIMITS.t_max, 41)
    surface = []
    for i, bound in itertools.product(range(3), (LIMITS.t_min, LIMITS.t_max)):
        a, b = np.meshgrid(grid, grid)
        t = np.empty((a.size, 3))
        t[:, i] = bound
        t[:, [k for k in range(3) if k != i]] = np.column_stack([a.ravel(), b.ravel()])
        surface.append(t)
    surface = np.concatenate(surface)
    for _ in range(50):
        f = rng.normal(scale=20.0, size=3)
        mapped = map_force(PAPER, POSE, f, LIMITS, "nearest")
        if mapped.feasible:
            continue
        best_sampled = np.min(np.linalg.norm(surface @ A.T - f, axis=1))
        assert mapped.error <= best_sampled + 1e-9


@settings(max_examples=500)
@given(
    coord,
    st.floats(-1.5, 1.5).filter(lambda v: abs(v) >= 1e-6),
    coord,
    any_finite,
    any_finite,
    any_finite,
    limits_st,
    st.sampled_from(STRATEGIES),
)
def test_tensions_always_within_limits(x, y, z, fx, fy, fz, limits, strategy):
    p = (x, y, z)
    try:
        mapped = map_force(PAPER, p, (fx, fy, fz), limits, strategy)
    except SingularPoseError:
        assume(False)  # P on a base point: no cable direction
    t = mapped.tensions
    assert np.all(np.isfinite(t))
    assert np.all(t >= limits.t_min) and np.all(t <= limits.t_max)
    np.testing.assert_allclose(
        mapped.force, statics_jacobian(PAPER, p) @ t, atol=1e-9 * (1 + limits.t_max)
    )


def test_feasible_force_passes_unchanged():
    f = (-3.0, -9.0, -2.0)
    assert check_force(PAPER, POSE, f, LIMITS).feasible
    for strategy in STRATEGIES:
        mapped = map_force(PAPER, POSE, f, LIMITS, strategy)
        assert mapped.feasible and mapped.error == 0.0
        np.testing.assert_allclose(mapped.force, f)
        np.testing.assert_allclose(mapped.tensions, cable_tensions(PAPER, POSE, f))


def test_clamp_clips_the_exact_tensions():
    f = (-0.5, -1.0, -0.5)  # the paper's Example 2
    mapped = map_force(PAPER, POSE, f, LIMITS, "clamp")
    # The paper prints T = (1.206, -0.187, 0.938) N: cable 2 is raised to t_min = 0.22 N.
    np.testing.assert_allclose(mapped.tensions, (1.206, 0.22, 0.938), atol=5e-4)
    assert mapped.saturated == (2,)


def test_scale_is_the_farthest_feasible_point_towards_the_desired_force():
    rng = np.random.default_rng(3)
    fs = available_force_set(PAPER, POSE, LIMITS)
    hits = 0
    for _ in range(200):
        f = fs.bias + rng.normal(scale=15.0, size=3)
        mapped = map_force(PAPER, POSE, f, LIMITS, "scale")
        direction = f - fs.bias
        s = np.dot(mapped.force - fs.bias, direction) / np.dot(direction, direction)
        np.testing.assert_allclose(mapped.force, fs.bias + s * direction, atol=1e-9)
        assert -1e-12 <= s <= 1.0 + 1e-12
        if mapped.feasible:
            assert s == pytest.approx(1.0)
        elif s > 1e-9:
            hits += 1
            beyond = fs.bias + min(1.0, s * 1.001) * direction
            assert not check_force(PAPER, POSE, beyond, LIMITS).feasible
    assert hits > 10


def test_huge_force_is_shortened_not_overflowed():
    mapped = map_force(PAPER, POSE, (0.0, -1e300, 0.0), LIMITS, "nearest")
    reference = map_force(PAPER, POSE, (0.0, -FORCE_LIMIT_N, 0.0), LIMITS, "nearest")
    np.testing.assert_allclose(mapped.tensions, reference.tensions)
    assert math.isfinite(mapped.error)


@pytest.mark.parametrize(
    ("position", "desired", "strategy", "match"),
    [
        (POSE, (math.nan, 0, 0), "nearest", "desired force"),
        (POSE, (0, -math.inf, 0), "clamp", "desired force"),
        ((math.nan, 0.3, 0), (0, -1, 0), "scale", "position"),
        (POSE, (0, -1, 0), "bogus", "strategy"),
    ],
)
def test_bad_mapping_input(position, desired, strategy, match):
    with pytest.raises(ValueError, match=match):
        map_force(PAPER, position, desired, LIMITS, strategy)


def test_mapping_on_the_base_plane_is_an_error():
    with pytest.raises(SingularPoseError):
        map_force(PAPER, (-0.3, 0.0, -0.2), (0, -1, 0), LIMITS)


def test_force_set_vertices_bias_and_margin():
    fs = available_force_set(PAPER, POSE, LIMITS)
    A = statics_jacobian(PAPER, POSE)
    assert fs.vertices.shape == (8, 3)
    np.testing.assert_allclose(fs.bias, A @ np.full(3, LIMITS.t_min))
    np.testing.assert_allclose(fs.vertices[7], A @ np.full(3, LIMITS.t_max))
    np.testing.assert_allclose(fs.vertices[2], A @ [LIMITS.t_min, LIMITS.t_max, LIMITS.t_min])
    assert fs.margin(fs.centre) == pytest.approx(fs.inscribed_radius)
    for v in fs.vertices:
        assert fs.margin(v) == pytest.approx(0.0, abs=1e-9)
    # Margin sign matches feasibility on random forces; vectorised form agrees.
    rng = np.random.default_rng(5)
    forces = fs.centre + rng.normal(scale=10.0, size=(300, 3))
    margins = fs.margin(forces)
    feasible = [check_force(PAPER, POSE, f, LIMITS).feasible for f in forces]
    assert list(margins >= 0) == feasible
    assert 20 < sum(feasible) < 280


def hull_of(fs):
    """An independent description of the force set: scipy's convex hull of its 8 vertices."""
    return ConvexHull(fs.vertices)


def test_margin_is_the_signed_distance_to_the_hull_facets():
    fs = available_force_set(PAPER, POSE, LIMITS)
    hull = hull_of(fs)
    rng = np.random.default_rng(11)
    forces = fs.centre + rng.normal(scale=4.0, size=(400, 3))  # inside and outside
    # Each hull facet's plane: n·f + d <= 0 inside, |n| = 1; the margin is the least slack.
    expected = -np.max(forces @ hull.equations[:, :3].T + hull.equations[:, 3], axis=1)
    np.testing.assert_allclose(fs.margin(forces), expected, atol=1e-9)
    assert (expected > 0).any() and (expected < 0).any()


def test_inscribed_ball_is_the_largest():
    """Against the Chebyshev centre of the hull: max r with n·c + r <= -d on every facet."""
    fs = available_force_set(PAPER, POSE, LIMITS)
    eq = hull_of(fs).equations
    a_ub = np.column_stack([eq[:, :3], np.ones(len(eq))])
    res = linprog([0, 0, 0, -1], A_ub=a_ub, b_ub=-eq[:, 3], bounds=[(None, None)] * 4)
    assert res.status == 0
    assert fs.inscribed_radius == pytest.approx(res.x[3], rel=1e-9)
    # The set's centre is one of the (many) centres of a largest ball.
    assert np.min(-(eq[:, :3] @ fs.centre + eq[:, 3])) == pytest.approx(res.x[3], rel=1e-9)


def test_nearest_is_exact_where_a_is_badly_conditioned():
    """The issue's example: 2.6 µm off the base plane (cond(A) = 1.7e6). The old solve on
    A^T A took the first active set that passed a fixed KKT tolerance: (8.573, 16.6, 5.609) N,
    residual 2.794e-5 N. Bounded least squares gives (16.6, 3.763, 12.990) N, 1.278e-5 N."""
    p = (-0.9349627898697572, 2.6020864574342013e-06, -1.1715115482395566)
    f = (16.72216287378834, -9.066071864321006e-05, 23.05504442510088)
    mapped = map_force(PAPER, p, f, LIMITS, "nearest")
    np.testing.assert_allclose(mapped.tensions, [16.6, 3.7633739, 12.99018491], rtol=1e-7)
    assert mapped.error == pytest.approx(1.278019981548e-05, rel=1e-9)


near_plane = st.tuples(
    st.floats(-1.5, 0.5), st.floats(1.01e-6, 1e-5), st.floats(-1.5, 0.5)
)  # within 10 µm of the base plane (under 1 µm it is singular)
along_edge = st.tuples(st.floats(2.0, 50.0), st.floats(1e-3, 0.05), st.sampled_from([0, 1, 2]))


@settings(max_examples=300, deadline=None)
@given(
    pose=st.one_of(near_plane, along_edge),
    tensions=st.tuples(*[st.floats(0.0, 20.0)] * 3),
)
def test_nearest_matches_bounded_least_squares_at_any_condition_number(pose, tensions):
    """Poses within 10 µm of the base plane, or far out along a base edge (cond(A) up to about
    1e8), and forces A t just outside the box (t in 0-20 N, the box 0.22-16.6 N), where a
    wrong active set passes a loose KKT test: the residual is bvls's (scipy) within 1e-9 N
    relative, the tensions in the box. (The old solve on A^T A failed 1-2% of such cases.)"""
    if len(pose) == 3 and isinstance(pose[2], int):  # along an edge: far out past B1, B2 or B3
        far, y, edge = pose
        b = PAPER.base_points
        start, end = [(b[0], b[1]), (b[1], b[2]), (b[0], b[2])][edge]
        p = start + far * (end - start)
        p = (float(p[0]), y, float(p[2]))
    else:
        p = pose
    A = statics_jacobian(PAPER, p)
    cond = np.linalg.cond(A)
    assume(cond < 1e9)
    force = A @ np.asarray(tensions)
    mapped = map_force(PAPER, p, force, LIMITS, "nearest")
    assert np.all(mapped.tensions >= LIMITS.t_min) and np.all(mapped.tensions <= LIMITS.t_max)
    ref = lsq_linear(
        A, np.asarray(force), bounds=(LIMITS.t_min, LIMITS.t_max), method="bvls", tol=1e-15
    )
    ours = np.linalg.norm(A @ mapped.tensions - force)
    best = np.linalg.norm(A @ ref.x - force)
    assert ours <= best + 1e-9 * (1.0 + np.linalg.norm(force)), (p, cond, ours, best)


def test_forward_kinematics_takes_lists_of_poses_like_inverse_kinematics():
    from tchi_web import inverse_kinematics

    points = [[-0.3, 0.4, -0.3], [-0.2, 0.5, -0.4]]
    lengths = inverse_kinematics(PAPER, points)
    np.testing.assert_allclose(forward_kinematics(PAPER, lengths.tolist()), points, atol=1e-12)
    assert forward_kinematics(PAPER, lengths).shape == (2, 3)
