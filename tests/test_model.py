"""Kinematics, statics and the paper's feasibility test (eqs. 1-20)."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tchi_web import (
    Geometry,
    SingularPoseError,
    TensionLimits,
    UnreachableError,
    cable_tensions,
    check_force,
    forward_kinematics,
    inverse_kinematics,
    jacobian_determinant,
    statics_jacobian,
    velocity_jacobian,
)

PAPER = Geometry(lx=0.8, lz=0.9)
PAPER_LENGTHS = (0.4, 0.6, 1.0)

# (force, L, x0, z0, tensions, feasible) as printed in the paper's three examples.
EXAMPLES = [
    ((0.1, 1.0, 0.2), -0.282, -0.553, -0.149, (-1.006, -0.313, -0.604), False),
    ((-0.5, -1.0, -0.5), 0.336, -0.662, -0.232, (1.206, -0.187, 0.938), False),
    ((-0.3, -0.9, -0.2), 0.296, -0.617, -0.156, (1.010, 0.111, 0.566), True),
]

coord = st.floats(-1.5, 1.5, allow_nan=False)
positive_y = st.floats(0.02, 1.5, allow_nan=False)
component = st.floats(-50.0, 50.0, allow_nan=False)


def test_paper_pose_from_lengths_uses_the_erratum():
    # reference.md erratum: z is -0.0944, not the printed +0.094.
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    assert p == pytest.approx([-0.525, 0.2747, -0.0944], abs=5e-5)
    assert p[1] == pytest.approx(math.sqrt(0.36 - 0.525**2 - (0.17 / 1.8) ** 2))


@pytest.mark.parametrize(("force", "L", "x0", "z0", "tensions", "feasible"), EXAMPLES)
def test_paper_examples(force, L, x0, z0, tensions, feasible):
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    check = check_force(PAPER, p, force)
    # Tensions to the printed digits exactly.
    assert tuple(np.round(check.tensions, 3)) == tensions
    # The paper's L, x0, z0 were printed from rounded intermediates (y = 0.275 for some,
    # the exact y for others): they agree within one unit of the last printed digit.
    assert check.L == pytest.approx(L, abs=1e-3)
    assert check.x0 == pytest.approx(x0, abs=1e-3)
    assert check.z0 == pytest.approx(z0, abs=1e-3)
    assert check.feasible is feasible
    assert check.projection_feasible is feasible


def test_paper_example_verdict_details():
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    ex1 = check_force(PAPER, p, EXAMPLES[0][0])
    assert ex1.below_min == (1, 2, 3) and ex1.L < 0
    assert "points away" in ex1.reason
    ex2 = check_force(PAPER, p, EXAMPLES[1][0])
    assert ex2.below_min == (2,) and ex2.L > 0
    assert "outside the base triangle" in ex2.reason
    ex3 = check_force(PAPER, p, EXAMPLES[2][0])
    assert ex3.reason == "" and ex3.below_min == ()
    # With the experiment's 0.22 N minimum, cable 2 of Example 3 is too slack.
    ex3_limited = check_force(PAPER, p, EXAMPLES[2][0], TensionLimits(0.22, 16.0))
    assert not ex3_limited.feasible and ex3_limited.below_min == (2,)
    assert ex3_limited.projection_feasible


def test_closed_form_equals_linear_solve_at_paper_pose():
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    A = statics_jacobian(PAPER, p)
    for force, *_ in EXAMPLES:
        np.testing.assert_allclose(cable_tensions(PAPER, p, force), np.linalg.solve(A, force))


def test_jacobian_columns_and_determinant_at_paper_pose():
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    A = statics_jacobian(PAPER, p)
    np.testing.assert_allclose(A[:, 0], (PAPER.base_points[0] - p) / 0.4)
    np.testing.assert_allclose(np.linalg.norm(A, axis=0), 1.0)
    expected = -0.8 * 0.9 * p[1] / (0.4 * 0.6 * 1.0)
    assert jacobian_determinant(PAPER, p) == pytest.approx(expected)
    assert np.linalg.det(A) == pytest.approx(expected)


@given(coord, positive_y, coord)
def test_ik_fk_round_trip(x, y, z):
    p = np.array([x, y, z])
    lengths = inverse_kinematics(PAPER, p)
    np.testing.assert_allclose(forward_kinematics(PAPER, lengths), p, atol=1e-9)


def test_kinematics_vectorised_shapes():
    rng = np.random.default_rng(1)
    p = rng.uniform([-1, 0.1, -1], [0.5, 1, 0.5], size=(50, 3))
    lengths = inverse_kinematics(PAPER, p)
    assert lengths.shape == (50, 3)
    np.testing.assert_allclose(forward_kinematics(PAPER, lengths), p, atol=1e-12)
    assert statics_jacobian(PAPER, p).shape == (50, 3, 3)
    assert jacobian_determinant(PAPER, p).shape == (50,)


@given(coord, positive_y, coord, component, component, component)
def test_tensions_reproduce_the_force(x, y, z, fx, fy, fz):
    p = (x, y, z)
    A = statics_jacobian(PAPER, p)
    assume(np.linalg.cond(A) < 1e6)
    t = cable_tensions(PAPER, p, (fx, fy, fz))
    np.testing.assert_allclose(A @ t, (fx, fy, fz), atol=1e-7 * (1 + np.abs(t).max()))


@given(
    coord,
    st.floats(-1.5, 1.5).filter(lambda y: abs(y) > 1e-3),
    coord,
    st.floats(0.1, 3.0),
    st.floats(0.1, 3.0),
)
def test_determinant_formula(x, y, z, lx, lz):
    g = Geometry(lx, lz)
    p = (x, y, z)
    assume(np.min(inverse_kinematics(g, p)) > 1e-3)
    assert np.linalg.det(statics_jacobian(g, p)) == pytest.approx(
        float(jacobian_determinant(g, p)), rel=1e-9, abs=1e-12
    )


def test_velocity_jacobian_maps_fingertip_velocity_to_cable_rates():
    p = np.array([-0.3, 0.35, -0.2])
    J = velocity_jacobian(PAPER, p)
    np.testing.assert_allclose(J, -statics_jacobian(PAPER, p).T)  # eq. (9)
    h = 1e-7
    numeric = np.column_stack(
        [
            (inverse_kinematics(PAPER, p + h * e) - inverse_kinematics(PAPER, p - h * e)) / (2 * h)
            for e in np.eye(3)
        ]
    )
    np.testing.assert_allclose(J, numeric, atol=1e-7)


@settings(max_examples=400)
@given(coord, positive_y, coord, component, component, component)
def test_paper_projection_verdict_agrees_with_positive_tensions(x, y, z, fx, fy, fz):
    p = (x, y, z)
    assume(np.min(inverse_kinematics(PAPER, p)) > 1e-2)
    f = np.array([fx, fy, fz])
    assume(np.linalg.norm(f) > 1e-3)
    t = cable_tensions(PAPER, p, f)
    # Away from the boundary: no tension within a relative 1e-6 of zero.
    assume(np.min(np.abs(t)) > 1e-6 * (1.0 + np.abs(t).max()))
    check = check_force(PAPER, p, f)
    assert check.projection_feasible == check.feasible == bool(np.all(t > 0))


def test_limits_verdict_lists_cables():
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    limits = TensionLimits(t_min=0.22, t_max=1.1)
    check = check_force(PAPER, p, (-0.5, -1.0, -0.5), limits)
    assert check.below_min == (2,) and check.above_max == (1,)
    assert "above t_max" in check.reason and not check.feasible


def test_zero_force_and_force_parallel_to_the_base_plane():
    p = forward_kinematics(PAPER, PAPER_LENGTHS)
    zero = check_force(PAPER, p, (0.0, 0.0, 0.0))
    assert not zero.feasible and not zero.projection_feasible and math.isnan(zero.L)
    parallel = check_force(PAPER, p, (1.0, 0.0, 0.0))
    assert not parallel.projection_feasible and math.isnan(parallel.x0)


@pytest.mark.parametrize(
    ("lengths", "match"),
    [
        ((0.1, 0.1, 0.1), r"miss each other by 0\.50"),
        ((-0.4, 0.6, 1.0), ">= 0"),
        ((math.nan, 0.6, 1.0), "finite"),
        ((math.inf, 0.6, 1.0), "finite"),
        ((0.4, 0.6), "3 numbers"),
    ],
)
def test_unreachable_lengths(lengths, match):
    with pytest.raises(UnreachableError, match=match):
        forward_kinematics(PAPER, lengths)
    assert issubclass(UnreachableError, ValueError)


def test_rounding_noise_on_the_base_plane_is_accepted():
    lengths = inverse_kinematics(PAPER, (-0.3, 0.0, -0.2)) * (1 - 1e-14)
    p = forward_kinematics(PAPER, lengths)
    assert p[1] == pytest.approx(0.0, abs=1e-6)


def test_singular_pose():
    with pytest.raises(SingularPoseError, match="base plane"):
        cable_tensions(PAPER, (-0.3, 0.0, -0.2), (0, -1, 0))
    with pytest.raises(SingularPoseError):
        check_force(PAPER, (-0.3, 5e-7, -0.2), (0, -1, 0))
    with pytest.raises(SingularPoseError, match="base point"):
        statics_jacobian(PAPER, (0.0, 0.0, 0.0))
    assert issubclass(SingularPoseError, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"lx": 0.0}, "lx"), ({"lx": -1.0}, "lx"), ({"lz": math.nan}, "lz"), ({"lz": math.inf}, "lz")],
)
def test_geometry_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Geometry(**kwargs)


def test_geometry_base_points():
    g = Geometry(lx=0.7, lz=1.1)
    np.testing.assert_array_equal(g.base_points, [[-0.7, 0, 0], [0, 0, 0], [0, 0, -1.1]])
    assert not g.base_points.flags.writeable


@pytest.mark.parametrize(
    ("t_min", "t_max", "field"),
    [
        (-0.1, 1.0, "t_min"),
        (math.nan, 1.0, "t_min"),
        (1.0, 1.0, "t_max"),
        (1.0, 0.5, "t_max"),
        (0.0, math.inf, "t_max"),
    ],
)
def test_limits_validation(t_min, t_max, field):
    with pytest.raises(ValueError, match=field):
        TensionLimits(t_min=t_min, t_max=t_max)


@pytest.mark.parametrize(
    ("position", "force", "field"),
    [
        ((0, math.nan, 0), (0, 1, 0), "position"),
        ((0, 0.3, 0), (0, math.inf, 0), "force"),
        ((0, 0.3), (0, 1, 0), "position"),
        ((0, 0.3, 0), ("a", 1, 0), "force"),
        ((0, 5e3, 0), (0, 1, 0), "position"),
    ],
)
def test_bad_vectors_name_the_field(position, force, field):
    with pytest.raises(ValueError, match=field):
        check_force(PAPER, position, force)
