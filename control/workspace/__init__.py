"""Workspace of the arm: Monte Carlo samples of the tip — over the bends the chambers reach
(forward kinematics, the paper's set) or over the configurations the arm can hold against
gravity (statics) — their volume (voxel occupancy, and the paper's fitted shells) and a hull
mesh. The methods and their assumptions: docs/architecture.md, "Workspace"."""

from control.workspace.kinematic import (
    bend_ranges_rad,
    in_bend_hexagon,
    kinematic_configurations,
)
from control.workspace.mesh import mesh_contains, surface_mesh, taubin_smooth
from control.workspace.sampling import (
    PairedSamples,
    paired_tip_samples,
    sample_configurations,
    tip_positions,
    tip_samples,
)
from control.workspace.shells import ShellFit, fit_shell, shell_fit_volume, swept_shell_volume
from control.workspace.statics import (
    DEFAULT_BEND_LIMIT_RAD,
    feasible,
    gravity_forces,
    potential_energies,
    pressure_load,
)
from control.workspace.voxels import (
    VoxelGrid,
    closed_occupancy,
    default_voxel_m,
    voxel_grid,
    voxel_volume,
)

__all__ = [
    "DEFAULT_BEND_LIMIT_RAD",
    "PairedSamples",
    "ShellFit",
    "VoxelGrid",
    "bend_ranges_rad",
    "closed_occupancy",
    "default_voxel_m",
    "feasible",
    "fit_shell",
    "gravity_forces",
    "in_bend_hexagon",
    "kinematic_configurations",
    "mesh_contains",
    "paired_tip_samples",
    "potential_energies",
    "pressure_load",
    "sample_configurations",
    "shell_fit_volume",
    "surface_mesh",
    "swept_shell_volume",
    "taubin_smooth",
    "tip_positions",
    "tip_samples",
    "voxel_grid",
    "voxel_volume",
]
