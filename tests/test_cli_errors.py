"""Every command that writes files, given a usage error found late (a bad rate, scene, device,
range, size or port): one line on stderr that names the bad value, exit 2, and no file or
folder left behind."""

import pytest

from tchi_web.haptics.scene import SCENES

WALL = str(SCENES / "wall.toml")
BACK = str(SCENES / "back.toml")
REC = ["--recordings", "{tmp}/rec"]
TRAIN = ["--store", "sqlite:///{tmp}/s.db", *REC]

# what the line names, and the command ("{tmp}": the test's own folder)
CASES = {
    "run: a bad rate": ("--rate", ["run", "--scene", WALL, "--rate", "0", "--out", "{tmp}/a.tchi"]),
    "run: a bad fault limit": (
        "--fault-limit", ["run", "--scene", WALL, "--fault-limit", "-1", "--out", "{tmp}/a.csv"],
    ),
    "run: no such scene": (
        "none.toml", ["run", "--scene", "{tmp}/none.toml", "--out", "{tmp}/a.tchi"],
    ),
    "run: a bad device": (
        "usb", ["run", "--scene", WALL, "--device", "usb://x", "--out", "{tmp}/a.tchi"],
    ),
    "simulate: no such trajectory": (
        "none.csv",
        ["simulate", "--scene", WALL, "--trajectory", "{tmp}/none.csv", "--out", "{tmp}/a.csv"],
    ),
    "simulate: a bad rate": (
        "--rate", ["simulate", "--scene", BACK, "--rate", "5", "--out", "{tmp}/a.tchi"],
    ),
    "export: a range past the end": (
        "--from", ["export", "{tmp}/in/short.tchi", "--from", "99", "--csv", "{tmp}/a.csv"],
    ),
    "serve: a bad size to keep": (
        "--keep-size", ["serve", "--scene", WALL, *REC, "--keep-size", "lots"],
    ),
    "serve: a bad age to keep": (
        "--keep-days", ["serve", "--scene", WALL, *REC, "--keep-days", "0"],
    ),
    "serve: no such scene": (
        "none.toml", ["serve", "--scene", "{tmp}/none.toml", *REC],
    ),
    "train: no such scene": ("none.toml", ["train", "--scene", "{tmp}/none.toml", *TRAIN]),
    "train: a bad port": ("--port", ["train", "--scene", WALL, "--port", "0", *TRAIN]),
    "train: a bad device": ("usb", ["train", "--scene", WALL, "--device", "usb://x", *TRAIN]),
}  # fmt: skip


@pytest.mark.parametrize("case", list(CASES))
def test_a_usage_error_is_one_line_and_leaves_nothing_behind(case, cli, cli_here, tmp_path):
    """Each command as `tchi_web.cli.main` runs it, in this process (`cli_here`); the one
    recording the export case reads is made by a real ``tchi-web run``."""
    named, command = CASES[case]
    if case.startswith("export"):
        (tmp_path / "in").mkdir()
        short = f"{tmp_path}/in/short.tchi"
        made = cli("run", "--scene", WALL, "--duration", "0.2", "--out", short)
        assert made.rc == 0, made.err
    before = sorted(tmp_path.rglob("*"))
    run = cli_here(*(a.format(tmp=tmp_path) for a in command))
    assert run.rc == 2, (run.rc, run.err)
    (line,) = run.err.strip().splitlines()
    assert named in line
    assert sorted(tmp_path.rglob("*")) == before
