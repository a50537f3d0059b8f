"""Exploration with a classical frontier agent on the agent's own estimated map (Table B.1 (a)).

Each step the agent (a) renders the panorama at its *true* pose, (b) gets a depth panorama
from the method under test (``depth_fn``), (c) fuses it into its occupancy map at its
*odometry* pose (``occupancy.update``), (d) chooses an action on that estimated map, and
(e) moves: collisions are checked against the TRUE mesh (``agent.move`` with a
``CollisionChecker``), never against the estimated map. The policy (Yamauchi 1997, "A
frontier-based approach for autonomous exploration"), in small pure functions:

* :func:`frontier_cells`: known-free cells with an unknown 4-neighbour;
* :func:`frontier_clusters`: their 8-connected components, small ones dropped;
* :func:`planning_costs`: a cost per cell on the free *and* unknown cells (unknown is
  optimistic, as Active Neural SLAM's planner treats it), ∞ within the agent's radius (+ a
  margin) of an occupied cell or of a cell where the agent bumped into something, and a soft
  penalty near obstacles;
* :func:`plan`: one ``skimage.graph.MCP_Geometric`` Dijkstra from the agent's cell; the target
  is the cheapest reachable frontier cell (the current target is kept while it is still a
  frontier cell and reachable, so replanning every step does not dither), the path its
  traceback;
* :func:`action_toward`: turn toward a point ``lookahead`` metres down the path when more than
  half a turn off, else forward;
* :func:`bump_cells`: after a collision the cells just ahead are marked as obstacles on the
  agent's own collision map (ANS's planner does the same): the estimated map missed them.

A reached target's neighbourhood is dropped from later choices (a frontier no viewpoint can
close, e.g. the floor under a table, would otherwise hold the agent).

*Recovery* when no frontier is reachable: the estimated map may be wrong — a network's short
floor depth puts phantom obstacles (an end point above the band's floor) all round its first
view, which seals it with no frontier at all (the default source network on floor plan 0:
no move in 300 steps). The agent then trusts its map less: it plans again with the map's
obstacles passable at ``stuck_cost`` per metre (bumps stay impassable) toward the cheapest
unknown cell next to a known one, and drives on until the mesh stops it — each such stop is a
collision and a bump cell. With nothing left even so, it turns in place.

**Explored area**, as Active Neural SLAM measures it (its ``exploration_env``: the explored
map — what the *sensor* footprint covered at the true poses — times the ground-truth
explorable map): :func:`explored_on_truth` fuses the *true* depth at the *true* poses the agent
visited and counts the known-free cells that are true free floor (the truth's ``inside`` and
not ``occupied``), in m². So a method cannot gain area by hallucinating free space (depth that
overshoots a wall carves free cells behind it in its own map), and cannot lose it by a map
that drifted: the measure is of where its policy took the camera. The estimated map's
known-free area is reported beside it (``metrics.explored_area``) as a diagnostic.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Callable, List, NamedTuple, Optional, Tuple

import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from pcal_jax import validate
from pcal_jax.data.render import render_panorama
from pcal_jax.tasks.mapping import occupancy
from pcal_jax.tasks.mapping.agent import (
    FORWARD,
    LEFT,
    RIGHT,
    AgentConfig,
    CollisionChecker,
    Trajectory,
    _wrap,
    heading,
    move,
    odometry_step,
)
from pcal_jax.tasks.mapping.episode import yaw_rotation
from pcal_jax.tasks.mapping.grid import GridSpec

__all__ = ["ExploreConfig", "frontier_cells", "frontier_clusters", "planning_costs", "plan", "action_toward",
           "bump_cells", "FrontierAgent", "PanoramaCache", "Exploration", "explore", "explored_on_truth"]

UNKNOWN = 0.5  # tri_state's values: 1 occupied, 0 free, 0.5 unknown


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """The frontier agent's knobs (metres unless said).

    margin: clearance beyond the agent's radius that planning keeps from an occupied cell.
    unknown_cost: cost per metre through an unknown cell (a free cell costs 1).
    wall_distance, wall_weight: ``+ wall_weight · max(0, wall_distance − clearance)`` per metre
      near obstacles (keeps paths off walls, where an underestimated depth hides them).
    min_frontier: frontier clusters of fewer cells are ignored (noise in the map).
    replan_every: steps between replans (1 = every step); a bump or a lost target replans at once.
    lookahead: how far down the path the agent steers toward.
    reach: a target within this distance counts as reached; its neighbourhood of ``reach``
      is then dropped from later targets.
    bump_length: how far ahead of the body a bump marks cells as obstacles.
    stuck_cost: cost per metre through the estimated map's obstacles in the recovery plan
      (no reachable frontier); bumped cells stay impassable.
    """

    margin: float = 0.05
    unknown_cost: float = 1.0
    wall_distance: float = 0.5
    wall_weight: float = 2.0
    min_frontier: int = 3
    replan_every: int = 1
    lookahead: float = 0.3
    reach: float = 0.35
    bump_length: float = 0.2
    stuck_cost: float = 20.0

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value."""
        for name in ("unknown_cost", "lookahead", "reach", "bump_length", "stuck_cost"):
            validate.number(f"ExploreConfig.{name}", getattr(self, name), positive=True)
        for name in ("margin", "wall_distance", "wall_weight"):
            validate.number(f"ExploreConfig.{name}", getattr(self, name), low=0)
        for name in ("min_frontier", "replan_every"):
            validate.number(f"ExploreConfig.{name}", getattr(self, name), integer=True, positive=True)


def _check_image(image, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"{name} expects a map image (nx, ny) (tri_state: 1 / 0 / 0.5), got shape {image.shape}")
    return image


def frontier_cells(image: np.ndarray) -> np.ndarray:
    """Frontier cells (nx, ny) bool of a map image (nx, ny) (1 occupied, 0 free, 0.5 unknown):
    free cells with at least one unknown 4-neighbour (cells off the grid are not unknown)."""
    image = _check_image(image, "frontier_cells")
    unknown = image == UNKNOWN
    near = np.zeros_like(unknown)
    near[1:] |= unknown[:-1]
    near[:-1] |= unknown[1:]
    near[:, 1:] |= unknown[:, :-1]
    near[:, :-1] |= unknown[:, 1:]
    return (image == 0.0) & near


def frontier_clusters(frontier: np.ndarray, min_size: int) -> np.ndarray:
    """Labels (nx, ny) int32 of the 8-connected components of ``frontier`` (nx, ny) bool with at
    least ``min_size`` cells, numbered 1, 2, ...; 0 elsewhere."""
    labels, count = ndimage.label(np.asarray(frontier, bool), structure=np.ones((3, 3), bool))
    if count == 0:
        return labels.astype(np.int32)
    sizes = np.bincount(labels.ravel())
    keep = sizes >= min_size
    keep[0] = False
    renumber = np.zeros(count + 1, np.int32)
    renumber[keep] = np.arange(1, keep.sum() + 1)
    return renumber[labels]


def planning_costs(image: np.ndarray, spec: GridSpec, *, radius: float, config: ExploreConfig,
                   blocked: Optional[np.ndarray] = None, start: Optional[Tuple[int, int]] = None,
                   distrust: bool = False) -> np.ndarray:
    """Cost per metre (nx, ny) float64 of crossing each cell; ``inf`` = not traversable.

    Args:
      image: the estimated map (nx, ny): 1 occupied, 0 free, 0.5 unknown.
      radius: the agent's radius; cells whose centre lies within ``radius + config.margin`` of
        an occupied (or ``blocked``) cell's centre are not traversable.
      blocked: optional (nx, ny) bool, extra obstacles (the agent's bump map).
      start: the agent's cell; it and the cells within ``radius`` of it that are not obstacles
        themselves stay traversable, so a map that puts an obstacle too close to the agent does
        not trap it.
      distrust: the recovery plan: cells the map's obstacles make untraversable cost
        ``config.stuck_cost`` instead (``blocked`` cells and their inflation stay ``inf``).
    """
    image = _check_image(image, "planning_costs")
    if image.shape != spec.shape:
        raise ValueError(f"planning_costs: map shape {image.shape} is not the grid's {spec.shape}")
    obstacle = image == 1.0
    if blocked is not None:
        obstacle = obstacle | np.asarray(blocked, bool)
    clearance = ndimage.distance_transform_edt(~obstacle) * spec.cell if obstacle.any() else \
        np.full(spec.shape, np.inf)
    costs = np.where(image == UNKNOWN, config.unknown_cost, 1.0)
    costs = costs + config.wall_weight * np.maximum(0.0, config.wall_distance - clearance)
    costs = np.where(clearance > radius + config.margin, costs, np.inf)
    if distrust:
        hard = np.asarray(blocked, bool) if blocked is not None else np.zeros(spec.shape, bool)
        hard_clear = ndimage.distance_transform_edt(~hard) * spec.cell if hard.any() else np.full(spec.shape, np.inf)
        costs = np.where(~np.isfinite(costs) & (hard_clear > radius + config.margin), config.stuck_cost, costs)
    if start is not None:
        i, j = start
        centres = spec.centres()
        near = np.linalg.norm(centres - centres[i, j], axis=-1) <= radius
        costs = np.where(near & ~obstacle & ~np.isfinite(costs), 1.0 + config.wall_weight * config.wall_distance,
                         costs)
        if not np.isfinite(costs[i, j]):
            costs[i, j] = 1.0 + config.wall_weight * config.wall_distance
    return costs


def plan(costs: np.ndarray, start: Tuple[int, int], candidates: np.ndarray, *,
         keep: Optional[Tuple[int, int]] = None) -> Tuple[Optional[Tuple[int, int]], Optional[np.ndarray]]:
    """The cheapest reachable candidate cell from ``start`` and the path to it.

    Args:
      costs: (nx, ny) from :func:`planning_costs` (``inf`` = not traversable; ``start`` finite).
      start: the agent's cell (i, j).
      candidates: (nx, ny) bool, the cells that may be targets (e.g. frontier clusters).
      keep: the current target: kept if it is still a candidate and reachable.

    Returns:
      ``(goal, path)``: goal (i, j) and path (N, 2) int64 cells from ``start`` to ``goal``
      (8-connected, by ``MCP_Geometric``); ``(None, None)`` when no candidate is reachable.
    """
    from skimage.graph import MCP_Geometric  # lazy: skimage.graph pulls in scipy.sparse.csgraph

    costs = np.asarray(costs, np.float64)
    candidates = np.asarray(candidates, bool)
    if candidates.shape != costs.shape:
        raise ValueError(f"plan: candidates {candidates.shape} and costs {costs.shape} differ in shape")
    start = (int(start[0]), int(start[1]))
    if not (0 <= start[0] < costs.shape[0] and 0 <= start[1] < costs.shape[1]) or not np.isfinite(costs[start]):
        raise ValueError(f"plan: start {start} must be a traversable cell of the {costs.shape} grid")
    mcp = MCP_Geometric(costs)
    cumulative, _ = mcp.find_costs([start])
    reachable = candidates & np.isfinite(cumulative) & np.isfinite(costs)
    if not reachable.any():
        return None, None
    if keep is not None and reachable[keep[0], keep[1]]:
        goal = (int(keep[0]), int(keep[1]))
    else:
        flat = np.where(reachable, cumulative, np.inf)
        goal = tuple(int(v) for v in np.unravel_index(np.argmin(flat), flat.shape))
    return goal, np.asarray(mcp.traceback(goal), np.int64).reshape(-1, 2)


def action_toward(pose: np.ndarray, path: np.ndarray, *, turn_deg: float, lookahead: float) -> int:
    """The action (``agent.ACTIONS`` index) that follows ``path`` (N, 2) world points from ``pose``
    (3,) ``(x, y, yaw)``: steer toward the first path point at least ``lookahead`` beyond the
    path point nearest the agent (the last one if none is); turn when more than half a turn off."""
    path = np.asarray(path, np.float64).reshape(-1, 2)
    if len(path) == 0:
        raise ValueError("action_toward needs a path of at least one point")
    nearest = int(np.argmin(np.linalg.norm(path - pose[:2], axis=1)))
    ahead = np.linalg.norm(path[nearest:] - pose[:2], axis=1)
    far = np.flatnonzero(ahead >= lookahead)
    target = path[nearest + far[0]] if len(far) else path[-1]
    direction = target - pose[:2]
    if np.linalg.norm(direction) < 1e-9:
        return FORWARD
    error = _wrap(np.arctan2(direction[1], direction[0]) - (pose[2] + np.pi / 2))
    if abs(error) > np.radians(turn_deg) / 2 + 1e-6:
        return LEFT if error > 0 else RIGHT
    return FORWARD


def bump_cells(pose: np.ndarray, spec: GridSpec, *, radius: float, length: float) -> np.ndarray:
    """Cells (nx, ny) bool whose centres lie in the box just ahead of a body of ``radius`` at
    ``pose`` (3,): ``radius ≤ along ≤ radius + length``, ``|across| ≤ radius``."""
    centres = spec.centres() - np.asarray(pose[:2], np.float64)
    along = centres @ heading(pose[2])
    across = centres @ heading(pose[2] + np.pi / 2)
    return (along >= radius) & (along <= radius + length) & (np.abs(across) <= radius)


def _unknown_edge(image: np.ndarray) -> np.ndarray:
    """Unknown cells (nx, ny) bool with a known (free or occupied) 4-neighbour."""
    known = image != UNKNOWN
    near = np.zeros_like(known)
    near[1:] |= known[:-1]
    near[:-1] |= known[1:]
    near[:, 1:] |= known[:, :-1]
    near[:, :-1] |= known[:, 1:]
    return ~known & near


class FrontierAgent:
    """The policy's state across steps: its bump map, current target and path, dropped cells.

    ``act(image, pose, bumped)``: the estimated map image (nx, ny), the agent's *odometry* pose
    (3,), whether the last forward move collided -> an action index.
    """

    def __init__(self, spec: GridSpec, agent: AgentConfig, config: ExploreConfig = ExploreConfig()):
        self.spec, self.agent, self.config = spec, agent, config
        self.bumps = np.zeros(spec.shape, bool)
        self.dropped = np.zeros(spec.shape, bool)
        self.goal: Optional[Tuple[int, int]] = None
        self.path: Optional[np.ndarray] = None
        self.since_plan = 0
        self.centres = spec.centres()

    def _cell(self, pose) -> Tuple[int, int]:
        i, j = self.spec.cell_of(np.asarray(pose[:2]))
        return int(np.clip(i, 0, self.spec.shape[0] - 1)), int(np.clip(j, 0, self.spec.shape[1] - 1))

    def act(self, image: np.ndarray, pose: np.ndarray, bumped: bool) -> int:
        cfg = self.config
        pose = np.asarray(pose, np.float64)
        if bumped:
            self.bumps |= bump_cells(pose, self.spec, radius=self.agent.radius, length=cfg.bump_length)
        if self.goal is not None and np.linalg.norm(self.centres[self.goal] - pose[:2]) <= cfg.reach:
            self.dropped |= np.linalg.norm(self.centres - self.centres[self.goal], axis=-1) <= cfg.reach
            self.goal = None
        if bumped or self.goal is None or self.path is None or self.since_plan >= cfg.replan_every:
            start = self._cell(pose)
            costs = planning_costs(image, self.spec, radius=self.agent.radius, config=cfg, blocked=self.bumps,
                                   start=start)
            candidates = (frontier_clusters(frontier_cells(image), cfg.min_frontier) > 0) & ~self.dropped
            self.goal, cells = plan(costs, start, candidates, keep=self.goal)
            if cells is None:  # recovery: the map may be wrong, cross its obstacles toward the unknown
                costs = planning_costs(image, self.spec, radius=self.agent.radius, config=cfg, blocked=self.bumps,
                                       start=start, distrust=True)
                self.goal, cells = plan(costs, start, _unknown_edge(image) & ~self.dropped & ~self.bumps)
            self.path = None if cells is None else self.centres[cells[:, 0], cells[:, 1]]
            self.since_plan = 0
        self.since_plan += 1
        if self.path is None:
            return LEFT  # nothing reachable left to explore: look around
        return action_toward(pose, self.path, turn_deg=self.agent.turn_deg, lookahead=cfg.lookahead)


class PanoramaCache:
    """Renders (RGB uint8 (H, W, 3), true range (H, W) float32) at a true pose (3,), remembering
    the last ``capacity`` poses (exact moves revisit poses: agents of different methods share
    their first steps and often their paths)."""

    def __init__(self, scene, *, height: int, width: int, camera_height: float, supersample: int = 1,
                 capacity: int = 4096):
        self.scene, self.height, self.width = scene, height, width
        self.camera_height, self.supersample, self.capacity = camera_height, supersample, capacity
        self._store: "OrderedDict[tuple, tuple]" = OrderedDict()
        self.hits = self.misses = 0

    def __call__(self, pose) -> Tuple[np.ndarray, np.ndarray]:
        key = tuple(np.round(np.asarray(pose, np.float64), 6).tolist())
        if key in self._store:
            self._store.move_to_end(key)
            self.hits += 1
            return self._store[key]
        rgb, depth = render_panorama(self.scene, np.array([pose[0], pose[1], self.camera_height]), height=self.height,
                                     width=self.width, rotation=yaw_rotation(pose[2]), supersample=self.supersample)
        value = (np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8), depth)
        self._store[key] = value
        if len(self._store) > self.capacity:
            self._store.popitem(last=False)
        self.misses += 1
        return value


class Exploration(NamedTuple):
    """One exploration episode of T poses.

    trajectory: true poses, odometry, actions, collisions (:class:`agent.Trajectory`).
    images (T, H, W, 3) uint8 and depths (T, H, W) float32: the panoramas and true range at
    the true poses. predicted (T, H, W) float32: the depth the agent mapped with.
    goals (T, 2) float64: the frontier target (world xy) chosen at each step, NaN when none.
    """

    trajectory: Trajectory
    images: np.ndarray
    depths: np.ndarray
    predicted: np.ndarray
    goals: np.ndarray


DepthFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def explore(render: Callable, checker: CollisionChecker, start: np.ndarray, depth_fn: DepthFn, *, steps: int,
            spec: GridSpec, mapper: occupancy.MapperConfig, config: ExploreConfig = ExploreConfig(),
            odometry_seed: int = 0, prefix: Optional[Exploration] = None,
            progress: Optional[Callable[[int, int], None]] = None) -> Tuple[Exploration, occupancy.MapState]:
    """Run the frontier agent for ``steps`` poses (``steps − 1`` actions).

    Args:
      render: ``render(true_pose (3,)) -> (rgb uint8 (H, W, 3), range (H, W))``, e.g. a
        :class:`PanoramaCache`.
      checker: collisions against the true mesh. start: the true start pose (3,).
      depth_fn: ``depth_fn(images (B, H, W, 3) uint8, true_depths (B, H, W)) -> (B, H, W)``
        range: the method's depth (a network ignores the second argument; the ground-truth
        reference returns it).
      prefix: the first steps already run (e.g. by the uncalibrated network before a method
        calibrates on their frames): kept as they are, their frames re-mapped with ``depth_fn``
        (batched) while the policy replays its choices on that map (its target, bumps and
        dropped cells carry on), then the agent goes on from the prefix's last pose. Odometry
        noise is replayed from ``odometry_seed``: with the prefix's own ``depth_fn`` the result
        is the uninterrupted run's.
      progress: optional ``progress(done, total)`` after each pose.

    Returns:
      ``(Exploration, MapState)``: the episode and the agent's final estimated map (odometry frame).
    """
    if steps < 1:
        raise ValueError(f"explore: steps must be >= 1, got {steps}")
    agent_cfg = checker.config
    rng = np.random.default_rng(odometry_seed)
    policy = FrontierAgent(spec, agent_cfg, config)
    state = occupancy.empty_map(spec, mapper)
    poses: List[np.ndarray] = []
    odometry: List[np.ndarray] = []
    actions: List[int] = []
    collisions: List[bool] = []
    images: List[np.ndarray] = []
    depths: List[np.ndarray] = []
    predicted: List[np.ndarray] = []
    goals: List[np.ndarray] = []

    if prefix is not None and len(prefix.trajectory.poses):
        n = min(len(prefix.trajectory.poses), steps)
        t = prefix.trajectory
        pred = np.asarray(depth_fn(prefix.images[:n], prefix.depths[:n]), np.float32)
        odo = [np.asarray(t.poses[0], np.float64)]
        for k in range(n - 1):  # replays the noise draws, so the rng continues where the prefix's did
            odo.append(odometry_step(odo[-1], t.poses[k], t.poses[k + 1], int(t.actions[k]), agent_cfg, rng))
        for k in range(n):
            state = occupancy.update(state, jnp.asarray(pred[k]), jnp.asarray(odo[k], jnp.float32), spec, mapper)
            if k < n - 1:  # the policy lives through the prefix on the re-made map (its actions are the prefix's)
                policy.act(occupancy.tri_state(state), odo[k], bool(t.collisions[k - 1]) if k > 0 else False)
        poses, odometry = [np.asarray(p, np.float64) for p in t.poses[:n]], odo
        actions, collisions = [int(a) for a in t.actions[:n - 1]], [bool(c) for c in t.collisions[:n - 1]]
        images, depths, predicted = list(prefix.images[:n]), list(prefix.depths[:n]), list(pred)
        goals = [np.asarray(g, np.float64) for g in prefix.goals[:n - 1]]
        if progress is not None:
            progress(n, steps)
    else:
        pose = np.array([start[0], start[1], start[2]], np.float64)
        if checker.collides(pose[None, :2])[0]:
            raise ValueError(f"explore: the start {pose[:2].tolist()} is within the agent's radius of an obstacle")
        rgb, depth = render(pose)
        pred = np.asarray(depth_fn(rgb[None], depth[None]), np.float32)[0]
        state = occupancy.update(state, jnp.asarray(pred), jnp.asarray(pose, jnp.float32), spec, mapper)
        poses, odometry, images, depths, predicted = [pose], [pose.copy()], [rgb], [depth], [pred]
        if progress is not None:
            progress(1, steps)
    while len(poses) < steps:
        action = policy.act(occupancy.tri_state(state), odometry[-1], bool(collisions[-1]) if collisions else False)
        goals.append(np.full(2, np.nan) if policy.goal is None else policy.centres[policy.goal])
        pose, bumped = move(poses[-1], action, checker)
        odometry.append(odometry_step(odometry[-1], poses[-1], pose, action, agent_cfg, rng))
        poses.append(pose)
        actions.append(action)
        collisions.append(bumped)
        rgb, depth = render(pose)
        pred = np.asarray(depth_fn(rgb[None], depth[None]), np.float32)[0]
        state = occupancy.update(state, jnp.asarray(pred), jnp.asarray(odometry[-1], jnp.float32), spec, mapper)
        images.append(rgb)
        depths.append(depth)
        predicted.append(pred)
        if progress is not None:
            progress(len(poses), steps)
    goals.append(np.full(2, np.nan))  # no choice is made at the last pose
    trajectory = Trajectory(np.stack(poses), np.stack(odometry), np.asarray(actions, np.int64).reshape(-1),
                            np.asarray(collisions, bool).reshape(-1))
    return Exploration(trajectory, np.stack(images), np.stack(depths), np.stack(predicted), np.stack(goals)), state


def explored_on_truth(depths: np.ndarray, poses: np.ndarray, spec: GridSpec, mapper: occupancy.MapperConfig,
                      free: np.ndarray) -> float:
    """Active Neural SLAM's explored area (m²): the cells (nx, ny) that the true depth (T, H, W)
    seen from the true poses (T, 3) marks known-free, and that are true free floor ``free``
    (nx, ny) bool (``truth.inside & ~truth.occupied``)."""
    depths = np.asarray(depths, np.float32)
    poses = np.asarray(poses, np.float32)
    if depths.ndim != 3 or poses.shape != (len(depths), 3):
        raise ValueError(f"explored_on_truth expects depths (T, H, W) and poses (T, 3), got {depths.shape}, {poses.shape}")
    free = np.asarray(free, bool)
    if free.shape != spec.shape:
        raise ValueError(f"explored_on_truth: free map {free.shape} is not the grid's {spec.shape}")
    state = occupancy.empty_map(spec, mapper)
    for depth, pose in zip(depths, poses):  # the compiled one-step update: no new trace per T
        state = occupancy.update(state, jnp.asarray(depth), jnp.asarray(pose), spec, mapper)
    seen = occupancy.tri_state(state) == 0.0
    return float(np.count_nonzero(seen & free) * spec.cell_area)
