"""Action geometry: masks, depth and calibration -> grasp (p, theta) and push (p, d). numpy + OpenCV.

One module per concern: camera (the pinhole model of iga_jax/camera.py, depth support, DepthFrame),
records (the 2-D and 3-D action records, the paper's grasp rule), heightmap (base points, the table
height map), grasp (the `map` grasp rule), push (the push planner). Every public name is here too.

Conventions (docs/ARCHITECTURE.md):
- Pixels and image angles: iga_jax/geometry.py, the one convention for labels and actions
  (counter-clockwise on screen from +u, an axis wrapped to [-90, 90)); the rotated box is there too.
- Camera frame: x right, y down, z forward along the optical axis (OpenCV / RealSense; iga_jax/camera.py).
- Robot base frame: z up. `T_base_camera` (4x4) maps camera-frame points to the base frame.
  A grasp's theta in 3-D is the rotation of the jaw axis about the base z axis.
"""

from __future__ import annotations

from iga_jax.deploy.geometry.camera import (
    DepthFrame,
    Intrinsics,
    base_angle,
    deproject,
    project,
    robust_depth,
    supported_point,
    to_base,
)
from iga_jax.deploy.geometry.grasp import (
    GRASP_BITES_M,
    GRASP_CANDIDATE_ANGLES,
    GRASP_CANDIDATE_SPACING_M,
    GRASP_CANDIDATES,
    GRASP_CLEARANCE_M,
    GRASP_CLEARANCE_WANTED_M,
    GRASP_FRICTION_CONE_DEG,
    GRASP_HEIGHT_TOL_M,
    GRASP_MARGINS_M,
    GRASP_PAD_LINES_FRAC,
    GRASP_REGION_REACH_M,
    GRASP_REGION_STEP_M,
    GRASP_TABLE_CLEARANCE_M,
    JawFit,
    RegionCells,
    antipodal,
    best_point,
    candidate_points,
    fit_jaws,
    grasp_3d_map,
    local_top,
    occupancy_gradient,
    pad_clearance,
    plan_map_grasp,
    plan_region_grasp,
    region_cells,
)
from iga_jax.deploy.geometry.heightmap import (
    HEIGHT_MAP_HALF_M,
    HEIGHT_MAP_RES_M,
    NOISE_SIGMAS,
    TABLE_BAND_M,
    TABLE_FIT_BAND_MIN,
    TABLE_TILT_MIN,
    HeightMap,
    base_points,
    height_map,
    noise_tol,
    table_level,
)
from iga_jax.deploy.geometry.push import (
    NOISY_MAP_M,
    PUSH_APPROACH_SEARCH_M,
    PUSH_CLEARANCE_M,
    PUSH_CONTACT_DEPTH_M,
    PUSH_EDGE_MARGIN_M,
    PUSH_HEIGHT_M,
    PUSH_HEIGHT_STEP_M,
    PUSH_MAP_HALF_M,
    PUSH_NEAR_OFFSET_M,
    PUSH_OBJECT_MIN_M,
    PUSH_OFFSET_HALF_WIDTH_FRAC,
    PUSH_OFFSETS_M,
    PUSH_PALM_CLEARANCE_M,
    PUSH_TURNS_DEG,
    PUSH_VIEW_MARGIN_PX,
    edge_margin,
    plan_push,
    plan_push_turning,
    push_3d_planned,
)
from iga_jax.deploy.geometry.records import grasp_2d, grasp_3d, push_2d, push_3d, rotated_box, unit
from iga_jax.geometry import RotatedBox, normalize_angle

__all__ = [
    "DepthFrame", "GRASP_BITES_M", "GRASP_CANDIDATES", "GRASP_CANDIDATE_ANGLES", "GRASP_CANDIDATE_SPACING_M",
    "GRASP_CLEARANCE_M", "GRASP_CLEARANCE_WANTED_M", "GRASP_FRICTION_CONE_DEG", "GRASP_HEIGHT_TOL_M",
    "GRASP_MARGINS_M", "GRASP_PAD_LINES_FRAC", "GRASP_REGION_REACH_M", "GRASP_REGION_STEP_M",
    "GRASP_TABLE_CLEARANCE_M", "HEIGHT_MAP_HALF_M", "HEIGHT_MAP_RES_M", "HeightMap", "Intrinsics",
    "JawFit", "NOISE_SIGMAS", "NOISY_MAP_M", "PUSH_APPROACH_SEARCH_M", "PUSH_CLEARANCE_M",
    "PUSH_CONTACT_DEPTH_M", "PUSH_EDGE_MARGIN_M", "PUSH_HEIGHT_M", "PUSH_HEIGHT_STEP_M",
    "PUSH_MAP_HALF_M", "PUSH_NEAR_OFFSET_M", "PUSH_OBJECT_MIN_M", "PUSH_OFFSETS_M",
    "PUSH_OFFSET_HALF_WIDTH_FRAC", "PUSH_PALM_CLEARANCE_M", "PUSH_TURNS_DEG", "PUSH_VIEW_MARGIN_PX",
    "RegionCells", "RotatedBox", "TABLE_BAND_M", "TABLE_FIT_BAND_MIN", "TABLE_TILT_MIN", "antipodal",
    "base_angle", "base_points", "best_point", "candidate_points", "deproject", "edge_margin", "fit_jaws",
    "grasp_2d", "grasp_3d", "grasp_3d_map", "height_map", "local_top", "noise_tol", "normalize_angle",
    "occupancy_gradient", "pad_clearance", "plan_map_grasp", "plan_push", "plan_push_turning",
    "plan_region_grasp", "project", "push_2d", "push_3d", "push_3d_planned", "region_cells",
    "robust_depth", "rotated_box", "supported_point", "table_level", "to_base", "unit"
]
