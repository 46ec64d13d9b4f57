"""``tchi-web solve`` run as a real process."""

import pytest

EX3 = ["solve", "--lx", "0.8", "--lz", "0.9", "--lengths", "0.4", "0.6", "1.0"]


def test_solve_json_example_3(cli):
    run = cli(*EX3, "--force", "-0.3", "-0.9", "-0.2", "--t-min", "0", "--json")
    assert run.rc == 0, run.err
    out = run.json()
    for key in (
        "position",
        "lengths",
        "jacobian",
        "determinant",
        "tensions",
        "L",
        "x0",
        "z0",
        "feasible",
        "projection_feasible",
        "mapped",
    ):
        assert key in out
    assert out["position"] == pytest.approx([-0.525, 0.27469, -0.09444], abs=1e-5)
    assert [round(t, 3) for t in out["tensions"]] == [1.010, 0.111, 0.566]
    assert out["feasible"] is True and out["projection_feasible"] is True
    assert set(out["mapped"]) >= {"force", "tensions", "strategy", "error"}
    assert out["mapped"]["error"] == 0.0


def test_solve_infeasible_is_a_normal_answer(cli):
    run = cli(*EX3, "--force", "-0.5", "-1.0", "-0.5", "--strategy", "clamp", "--json")
    assert run.rc == 0
    out = run.json()
    assert out["feasible"] is False and out["projection_feasible"] is False
    assert out["mapped"]["strategy"] == "clamp" and min(out["mapped"]["tensions"]) == 0.22


def test_solve_text_from_position(cli):
    run = cli("solve", "--position", "-0.3", "0.35", "-0.2", "--force", "0", "-2", "0")
    assert run.rc == 0
    assert "tensions T" in run.out and "paper verdict" in run.out and "mapped (nearest)" in run.out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["solve", "--lengths", "0.1", "0.1", "0.1"], "unreachable"),
        (["solve", "--position", "-0.3", "0", "-0.2"], "base plane"),
        (["solve", "--position", "x", "0.3", "0"], "not a number"),
        (["solve", "--position", "0", "0.3", "nan"], "not a finite number"),
        (["solve", "--lengths", "0.4", "0.6", "1", "--t-min", "-1"], "t_min"),
        (["solve", "--lengths", "0.4", "0.6", "1", "--t-min", "3", "--t-max", "2"], "t_max"),
        (["solve", "--lx", "0", "--lengths", "0.4", "0.6", "1"], "lx"),
        (["solve", "--lengths", "0.4", "0.6", "1", "--strategy", "push"], "strategy"),
        (["solve"], "required"),
        ([], "required"),
    ],
)
def test_solve_bad_input_is_one_line_and_exit_2(cli, args, needle):
    run = cli(*args)
    assert run.rc == 2
    assert run.out == ""
    lines = run.err.strip().splitlines()
    assert len(lines) == 1, run.err
    assert needle in lines[0]
    assert "Traceback" not in run.err
