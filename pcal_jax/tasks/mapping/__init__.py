"""Occupancy mapping with panoramic depth (the paper's navigation application, §4.1, A.2, B.2).

An agent on a floor of rooms (``pcal_jax.data.floorplan``) takes Habitat-like actions
(``agent``: forward 0.25 m, turn ±30°, collisions against the true mesh, noisy odometry),
sees a depth panorama per step, and fuses them into a 2-D occupancy grid (``occupancy``:
pure JAX, log-odds, one compiled scan over a trajectory). ``truth`` makes the ground-truth
floor plan from the mesh (needs ``shapely``: ``pip install -e ".[navigation]"``) and
``metrics`` compares maps: Chamfer distance of occupied cells, grid-map PSNR, explored area.
``explore`` is a frontier agent that maps with a method's depth as it goes and plans on its
own estimated map (``skimage.graph.MCP_Geometric``), colliding with the true mesh.

    from pcal_jax.tasks import mapping
    spec = mapping.grid_for_bounds(lo, hi, 0.1)
    state = mapping.fuse(depths, poses, spec, mapping.MapperConfig())   # (T, H, W), (T, 3)
    image = mapping.tri_state(state)                                     # 1 / 0 / 0.5
"""

from pcal_jax.tasks.mapping.agent import (
    ACTIONS,
    AgentConfig,
    CollisionChecker,
    Trajectory,
    follow,
    heading,
    move,
    odometry_poses,
    odometry_step,
    open_point,
    tour_path,
)
from pcal_jax.tasks.mapping.episode import Episode, record_episode, yaw_rotation
from pcal_jax.tasks.mapping.explore import (
    Exploration,
    ExploreConfig,
    FrontierAgent,
    PanoramaCache,
    action_toward,
    bump_cells,
    explore,
    explored_on_truth,
    frontier_cells,
    frontier_clusters,
    plan,
    planning_costs,
)
from pcal_jax.tasks.mapping.grid import GridSpec, grid_for_bounds
from pcal_jax.tasks.mapping.metrics import chamfer, explored_area, occupied_points, psnr
from pcal_jax.tasks.mapping.occupancy import (
    MapperConfig,
    MapState,
    empty_map,
    fuse,
    step_evidence,
    tri_state,
    update,
    update_map,
    world_points,
)
from pcal_jax.tasks.mapping.truth import TrueMap, footprint, rasterise, true_map

__all__ = [
    "ACTIONS", "AgentConfig", "CollisionChecker", "Trajectory", "follow", "heading", "move", "odometry_poses",
    "tour_path", "GridSpec", "grid_for_bounds", "chamfer", "explored_area", "occupied_points", "psnr",
    "MapperConfig", "MapState", "empty_map", "fuse", "step_evidence", "tri_state", "update", "update_map",
    "world_points", "TrueMap", "footprint", "rasterise", "true_map", "Episode", "record_episode", "yaw_rotation",
    "odometry_step", "open_point", "Exploration", "ExploreConfig", "FrontierAgent", "PanoramaCache", "action_toward",
    "bump_cells", "explore", "explored_on_truth", "frontier_cells", "frontier_clusters", "plan", "planning_costs",
]
