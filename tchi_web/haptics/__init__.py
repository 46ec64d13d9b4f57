"""Layer 2: haptic rendering on meshes, surfaces and tissue (trimesh and numpy).

The public names are re-exported here; each lives in one module: `mesh` (loading, cleaning,
the mesh index and the proxy's compiled kernel), `render` (the proxy, walls, tissue, regions),
`objects` (scene object types and their registry), `scene` (scene files and the haptic
pipeline), `anatomy` (the bundled back) and `trajectory` (fingertip paths).
"""

from tchi_web.haptics.anatomy import LEVELS, Anatomy, generate_back, load_back
from tchi_web.haptics.mesh import MeshError, MeshIndex, MeshReport, clean_mesh, load_mesh
from tchi_web.haptics.objects import (
    OBJECT_TYPES,
    REQUIRED,
    Drawable,
    LoadContext,
    SceneObject,
    SceneTable,
    register_object,
)
from tchi_web.haptics.render import (
    Contact,
    Corner,
    Friction,
    Material,
    PlaneWall,
    ProxyMesh,
    Ramp,
    Region,
    Tissue,
)
from tchi_web.haptics.scene import SCENES, HapticPipeline, HapticStep, Scene, SceneError, load_scene
from tchi_web.haptics.trajectory import TrajectoryError, palpation_trajectory, read_trajectory

__all__ = [
    "LEVELS",
    "OBJECT_TYPES",
    "REQUIRED",
    "SCENES",
    "Anatomy",
    "Contact",
    "Corner",
    "Drawable",
    "Friction",
    "HapticPipeline",
    "HapticStep",
    "LoadContext",
    "Material",
    "MeshError",
    "MeshIndex",
    "MeshReport",
    "PlaneWall",
    "ProxyMesh",
    "Ramp",
    "Region",
    "Scene",
    "SceneError",
    "SceneObject",
    "SceneTable",
    "Tissue",
    "TrajectoryError",
    "clean_mesh",
    "generate_back",
    "load_back",
    "load_mesh",
    "load_scene",
    "palpation_trajectory",
    "read_trajectory",
    "register_object",
]
