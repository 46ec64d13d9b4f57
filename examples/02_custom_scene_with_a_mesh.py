"""A custom scene with a user mesh: write a mesh and a scene file, load them, press on the mesh.

Makes a 4 cm ball with trimesh and saves it as an STL file beside a scene file that names it
(``[[objects]] type = "mesh"``), loads the scene (every key is validated), and pushes the
fingertip 10 mm into the ball through the haptic pipeline: the god-object proxy stays on the
surface, the force is stiffness x depth along the normal, then filtered by the feasibility
check into cable tensions.

Run: python examples/02_custom_scene_with_a_mesh.py [--folder DIR]
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from tchi_web.haptics import HapticPipeline, load_scene

SCENE = """
title = "A ball on a stick"
[device]
lx = 0.8
lz = 0.9
[rendering]
stiffness = 500.0   # N/m
damping = 0.0
[[objects]]
type = "mesh"
name = "ball"
path = "ball.stl"
scale = 0.001       # the file is in millimetres
offset = [-0.35, 0.40, -0.30]
[fingertip]
start = [-0.35, 0.30, -0.30]
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=None, help="where to write the files")
    args = parser.parse_args()
    folder = args.folder or Path(tempfile.mkdtemp())
    trimesh.creation.icosphere(subdivisions=4, radius=40.0).export(folder / "ball.stl")  # mm
    (folder / "ball.toml").write_text(SCENE)
    scene = load_scene(folder / "ball.toml")
    print(f"{scene.title}: {scene.triangles} triangles, start {scene.start} m")
    pipeline = HapticPipeline(scene)
    pipeline.reset(scene.start)
    for k, y in enumerate(np.arange(0.30, 0.3701, 0.001)):  # to 10 mm inside the ball's face
        step = pipeline.step(k * 0.001, (-0.35, float(y), -0.30))
    print(f"in contact: {step.in_contact}, depth {1e3 * step.depth:.1f} mm")
    print(
        "desired force", np.round(step.desired, 2), "N; rendered", np.round(step.rendered, 2), "N"
    )
    print("tensions", np.round(step.tensions, 2), "N (inside the limits)")


if __name__ == "__main__":
    main()
