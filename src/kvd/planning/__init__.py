"""Path planning on a vessel mask: normalized distance transform (NDT) and BDA-star."""

from kvd.planning.bda_star import (
    BDAStarPlanner,
    PlannedPath,
    PlannerConfig,
    plan_path,
    resample_polyline,
)
from kvd.planning.geodesic import geodesic_distance_field
from kvd.planning.mask import PlanningError, as_vessel_mask
from kvd.planning.ndt import (
    NDT_METHODS,
    boundary_distance,
    local_thickness,
    normalized_distance_transform,
)

__all__ = [
    "NDT_METHODS",
    "BDAStarPlanner",
    "PlannedPath",
    "PlannerConfig",
    "PlanningError",
    "as_vessel_mask",
    "boundary_distance",
    "geodesic_distance_field",
    "local_thickness",
    "normalized_distance_transform",
    "plan_path",
    "resample_polyline",
]
