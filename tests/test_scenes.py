"""Scene files, user meshes, and the inspect and simulate commands."""

import csv

import numpy as np
import pytest
import trimesh

from tchi_web.devices.recording import CSV_COLUMNS
from tchi_web.haptics.mesh import MeshError, load_mesh
from tchi_web.haptics.scene import SCENES, HapticPipeline, SceneError, load_scene

WALL = (SCENES / "wall.toml").read_text()


@pytest.mark.parametrize("path", sorted(SCENES.glob("*.toml")), ids=lambda p: p.name)
def test_every_bundled_scene_loads(path):
    scene = load_scene(path)
    assert scene.start[1] > 0
    if scene.demo_force is None:
        assert scene.objects and scene.limits.t_min == pytest.approx(0.22)
    else:  # the paper's examples: free space, no minimum tension, the paper's pose
        assert not scene.objects and scene.limits.t_min == 0.0 and scene.caption
        assert scene.start == pytest.approx([-0.525, 0.27469, -0.094444], abs=1e-5)


def write(tmp_path, text, name="scene.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (WALL + "\nbogus = 1\n", "bogus: unknown key"),
        (WALL.replace("lx = 0.8", "lx = 0.8\nlzz = 1"), "device.lzz: unknown key"),
        (WALL.replace("lx = 0.8", 'lx = "wide"'), "device.lx: must be a number"),
        (WALL.replace("lx = 0.8", "lx = -0.8"), "device.lx: must be > 0"),
        (WALL.replace("t_min = 0.22", "t_min = -1"), "limits.t_min: must be >= 0"),
        (WALL.replace("t_min = 0.22", "t_min = 0.22\nt_max = 99"), "more than the motors allow"),
        (WALL.replace('strategy = "nearest"', 'strategy = "push"'), "rendering.strategy"),
        (WALL.replace('type = "plane"', 'type = "blob"'), "objects[0].type"),
        (WALL.replace("normal = [0.0, -1.0, 0.0]", "normal = [0, 0]"), "objects[0].normal"),
        (WALL.replace("normal = [0.0, -1.0, 0.0]", "normal = [0, 0, 0]"), "zero vector"),
        (WALL.replace("max_force = 8.0", "max_force = 0"), "max_force: must be > 0"),
        (WALL.replace("[0.0, 0.40, 0.0]", "[0.0, nan, 0.0]"), "must be finite"),
        (WALL.replace("start = [-0.35, 0.30, -0.30]", "start = [0, -0.1, 0]"), "y > 0"),
        (WALL.replace("start = [-0.35, 0.30, -0.30]", 'start = "T6"'), "unknown landmark"),
        ("[fingertip]\nlengths = [0.1, 0.1, 0.1]\n", "fingertip.lengths: cable lengths"),
        ("title = [\n", "not valid TOML"),
        (WALL + '\n[[compliance]]\nsite = "T6 left"\nfactor = 2\n', "no back"),
    ],
)
def test_bad_scenes_name_the_file_key_and_problem(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(SceneError) as err:
        load_scene(path)
    message = str(err.value)
    assert message.startswith(str(path)) and needle in message


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "nope.toml")


def test_bad_compliance_site(tmp_path):
    text = (SCENES / "back.toml").read_text()
    path = write(tmp_path, text + '\n[[compliance]]\nsite = "T99 left"\nfactor = 2\n')
    with pytest.raises(SceneError, match=r"compliance\[0\].site: unknown site"):
        load_scene(path)


def mesh_scene(tmp_path, mesh_file, extra=""):
    return write(
        tmp_path,
        f"""
[[objects]]
type = "mesh"
name = "thing"
path = "{mesh_file}"
{extra}
[fingertip]
start = [-0.3, 0.2, -0.3]
""",
    )


def test_user_mesh_in_millimetres_renders(tmp_path):
    box = trimesh.creation.box(extents=(100.0, 20.0, 100.0))  # mm
    box.export(tmp_path / "box.stl")
    scene = load_scene(mesh_scene(tmp_path, "box.stl", "scale = 0.001\noffset = [-0.3, 0.4, -0.3]"))
    assert scene.triangles == 12
    pipeline = HapticPipeline(scene)
    pipeline.reset((-0.3, 0.35, -0.3))
    for y in np.arange(0.35, 0.394, 0.0005):
        step = pipeline.step(y, (-0.3, y, -0.3))
    assert step.in_contact and step.object == "thing"
    assert step.desired[1] < 0 and step.proxy[1] == pytest.approx(0.39, abs=1e-6)


def test_user_meshes_are_cleaned_and_inspect_says_what_was_done(cli, tmp_path):
    """An STL box with a face repeated and a sliver added: its corners are merged (an STL file
    stores each triangle's own), the repeat and the sliver removed; an open sheet is flagged,
    and touched from the side its normal faces only."""
    import json

    box = trimesh.creation.box(extents=(0.1, 0.02, 0.1))
    sliver = [[0, 1, 1]]  # two corners the same: no area
    messy = trimesh.Trimesh(box.vertices, np.vstack([box.faces, box.faces[:1], sliver]))
    messy.export(tmp_path / "box.stl")
    sheet = trimesh.Trimesh(
        [[-0.05, 0, -0.05], [0.05, 0, -0.05], [0.05, 0, 0.05], [-0.05, 0, 0.05]],
        [[0, 2, 1], [0, 3, 2]],
    )  # normals +y
    sheet.export(tmp_path / "sheet.ply")
    scene = write(
        tmp_path,
        """
[[objects]]
type = "mesh"
name = "box"
path = "box.stl"
offset = [-0.3, 0.45, -0.3]
[[objects]]
type = "mesh"
name = "sheet"
path = "sheet.ply"
offset = [-0.3, 0.3, -0.3]
[fingertip]
start = [-0.3, 0.2, -0.3]
""",
    )
    run = cli("inspect", "--scene", str(scene), "--json")
    assert run.rc == 0, run.err
    meshes = {o["name"]: o["mesh"] for o in json.loads(run.out)["objects"]}
    assert meshes["box"]["merged_vertices"] == 3 * 14 - 8  # 14 faces stored, 8 corners
    assert meshes["box"]["duplicate_faces"] == 1 and meshes["box"]["degenerate_faces"] == 1
    assert meshes["box"]["watertight"] and meshes["box"]["summary"].startswith("closed")
    assert not meshes["sheet"]["watertight"] and meshes["sheet"]["open_edges"] == 4
    text = cli("inspect", "--scene", str(scene))
    assert "mesh: NOT watertight (4 open edges): touched from its outside only" in text.out
    loaded = load_scene(scene)
    sheet_renderer = loaded.objects[1].renderer
    for side, sign in (("outside", 1.0), ("behind", -1.0)):
        sheet_renderer.reset((-0.3, 0.3 + sign * 0.01, -0.3))
        for d in np.linspace(0.01, -0.005, 16):
            contact = sheet_renderer.step((-0.3, 0.3 + sign * d, -0.3))
        assert contact.in_contact == (side == "outside")


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda d: (d / "empty.stl").write_bytes(b""), "no triangles|cannot read"),
        (
            lambda d: trimesh.PointCloud(np.random.default_rng(0).random((20, 3))).export(
                d / "points.ply"
            ),
            "no triangles",
        ),
        (
            lambda d: (d / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"),
            "non-finite",
        ),
        (
            lambda d: trimesh.creation.box(extents=(50.0, 50.0, 50.0)).export(d / "huge.stl"),
            "wrong units",
        ),
        (
            lambda d: (d / "junk.stl").write_bytes(b"\x00\x01 definitely not a mesh"),
            "no triangles|cannot read",
        ),
    ],
    ids=["empty", "not-triangles", "non-finite", "absurdly-large", "garbage"],
)
def test_bad_user_meshes(tmp_path, make, needle):
    make(tmp_path)
    name = next(p.name for p in tmp_path.iterdir())
    with pytest.raises(MeshError, match=needle):
        load_mesh(tmp_path / name)
    with pytest.raises(SceneError, match=rf"objects\[0\]\.path: .*({needle})"):
        load_scene(mesh_scene(tmp_path, name))


def test_missing_user_mesh(tmp_path):
    with pytest.raises(SceneError, match="no such mesh file"):
        load_scene(mesh_scene(tmp_path, "missing.obj"))


def test_inspect_json(cli):
    run = cli("inspect", "--scene", str(SCENES / "back.toml"), "--json")
    assert run.rc == 0, run.err
    out = run.json()
    assert out["geometry"] == {"lx": 1.2, "lz": 1.2}
    assert out["limits"]["t_min"] == 0.22 and out["limits"]["t_max"] > 16
    (back,) = out["objects"]
    assert back["type"] == "back" and back["touched_triangles"] == 52_576  # the skin patch
    assert back["drawn_triangles"]["spine"] == 97_920
    assert out["triangles"] == sum(back["drawn_triangles"].values())
    assert len(out["landmarks"]) == 18 and len(out["sites"]) == 12
    for mark in out["landmarks"].values():
        assert set(mark) == {"bone", "skin", "normal"} and len(mark["bone"]) == 3
    assert back["contact_feasible_share"] == pytest.approx(0.76, abs=0.005)  # the README's 76%


def test_inspect_text_and_bad_scene(cli, tmp_path):
    run = cli("inspect", "--scene", str(SCENES / "corner.toml"))
    assert run.rc == 0 and "corner (corner" in run.out
    bad = write(tmp_path, WALL + "\nbogus = 1\n")
    run = cli("inspect", "--scene", str(bad))
    assert run.rc == 2 and len(run.err.strip().splitlines()) == 1 and "bogus" in run.err


def test_simulate_writes_every_row(cli, tmp_path):
    traj = tmp_path / "in.csv"
    t = np.arange(0, 1.0, 0.001)
    rows = np.column_stack([t, np.full_like(t, -0.35), 0.36 + 0.06 * t, np.full_like(t, -0.3)])
    np.savetxt(traj, rows, delimiter=",", header="t,x,y,z", comments="", fmt="%.6f")
    out = tmp_path / "out.csv"
    run = cli(
        "simulate",
        "--scene",
        str(SCENES / "wall.toml"),
        "--trajectory",
        str(traj),
        "--out",
        str(out),
    )
    assert run.rc == 0, run.err
    with out.open() as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == CSV_COLUMNS and len(table) == len(t)
    last = table[-1]
    depth = float(last["y"]) - 0.40
    assert last["in_contact"] == "1" and last["object"] == "wall"
    ramp = min(500 * depth + 5e5 * depth**2, 8.0)  # N; plus 1 N·s/m damping at 0.06 m/s
    assert float(last["fd_y"]) == pytest.approx(-ramp - 1.0 * 0.06, abs=1e-6)
    t_min = 0.22
    for row in table:
        assert min(float(row[k]) for k in ("t1", "t2", "t3")) >= t_min


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("a,b,c,d\n0,0,0.3,0\n", "line 1: the header must be t,x,y,z"),
        ("t,x,y,z\n0,0,0.3,0\n0.001,0,zero,0\n", "line 3: not a number"),
        ("t,x,y,z\n0,0,0.3,0\n0.001,0,0.3\n", "line 3: expected 4 values"),
        ("t,x,y,z\n0,0,0.3,0\n0,0,0.3,0\n", "line 3: time 0.0 s does not increase"),
        ("t,x,y,z\n0,0,inf,0\n", "line 2: values must be finite"),
        ("t,x,y,z\n", "no samples"),
    ],
)
def test_simulate_bad_trajectory_names_the_line(cli, tmp_path, content, needle):
    traj = tmp_path / "bad.csv"
    traj.write_text(content)
    run = cli(
        "simulate",
        "--scene",
        str(SCENES / "wall.toml"),
        "--trajectory",
        str(traj),
        "--out",
        str(tmp_path / "o.csv"),
    )
    assert run.rc == 2 and needle in run.err and len(run.err.strip().splitlines()) == 1
    assert "Traceback" not in run.err
