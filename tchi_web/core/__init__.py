"""Layer 1: the pure numeric model of the TCHI (numpy only, no I/O)."""

from tchi_web.core.errors import ParameterError, TchiError
from tchi_web.core.hardware import HardwareSpec
from tchi_web.core.mapping import FORCE_LIMIT_N, STRATEGIES, MappedForce, Strategy, map_force
from tchi_web.core.model import (
    SINGULAR_TOLERANCE_M,
    ForceCheck,
    ForceSet,
    Geometry,
    SingularPoseError,
    TensionLimits,
    UnreachableError,
    Vec3,
    VecLike,
    available_force_set,
    cable_tensions,
    check_force,
    forward_kinematics,
    inverse_kinematics,
    jacobian_determinant,
    statics_jacobian,
    velocity_jacobian,
)
from tchi_web.core.workspace import WorkspaceMap, evaluate_workspace, feasible_forces, grid_points

__all__ = [
    "FORCE_LIMIT_N",
    "SINGULAR_TOLERANCE_M",
    "STRATEGIES",
    "ForceCheck",
    "ForceSet",
    "Geometry",
    "HardwareSpec",
    "MappedForce",
    "ParameterError",
    "SingularPoseError",
    "Strategy",
    "TchiError",
    "TensionLimits",
    "UnreachableError",
    "Vec3",
    "VecLike",
    "WorkspaceMap",
    "available_force_set",
    "cable_tensions",
    "check_force",
    "evaluate_workspace",
    "feasible_forces",
    "forward_kinematics",
    "grid_points",
    "inverse_kinematics",
    "jacobian_determinant",
    "map_force",
    "statics_jacobian",
    "velocity_jacobian",
]
