"""Planning metrics (the VAD / ST-P3 evaluation protocol): L2 and collision rate, raster and exact protocols."""

from coirl.metrics.planning import PlanningMetrics, eval_agent_mask, horizon_average, planning_errors
from coirl.metrics.raster import ego_footprint_cells, rasterize_agents, raster_collisions, skimage_polygon

__all__ = [
    "PlanningMetrics",
    "ego_footprint_cells",
    "eval_agent_mask",
    "horizon_average",
    "planning_errors",
    "raster_collisions",
    "rasterize_agents",
    "skimage_polygon",
]
