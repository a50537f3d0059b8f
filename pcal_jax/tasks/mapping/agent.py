"""A Habitat-like agent on a floor plan: actions, collisions against the true mesh, odometry.

* Actions (:data:`ACTIONS`): ``forward`` (0.25 m), ``left`` / ``right`` (±30° about z; left
  is counter-clockwise). A pose is ``(x, y, yaw)``; the agent faces ``(−sin yaw, cos yaw)``,
  the camera's centre column (``occupancy``).
* Collisions: the agent is a vertical cylinder of ``radius``; its obstacles are the sections
  of the true mesh's watertight bodies in the band ``[body_low, body_high]``
  (``truth.footprint``), never the estimated map. A forward move is checked at ``substeps``
  points along it; if any is closer than ``radius`` to an obstacle the agent does not move
  and the step counts as a collision (turning in place never collides).
* Odometry: each action's true relative motion plus Gaussian noise (``forward_sigma`` along
  and across the heading for a forward move, ``yaw_sigma_deg`` on every action), integrated
  from the true start pose: the poses the mapper gets drift as a wheel odometer's do.
* The recording policy (step 1 of issue 21, the fixed-trajectory task): :func:`tour_path`
  plans a tour of every room (a depth-first walk of the door graph, through each room's most
  open point) on the *true* free space with ``skimage.graph.MCP_Geometric``, and
  :func:`follow` turns it into actions (turn toward a point ``lookahead`` metres down the
  path when more than half a turn off, else forward; after a collision, turn left and try
  forward once from there). It is a
  scripted, privileged tour, not a perception-driven agent — every method replays it.
"""

from __future__ import annotations

import dataclasses
from typing import List, NamedTuple, Tuple

import numpy as np
from scipy import ndimage

from pcal_jax import validate
from pcal_jax.tasks.mapping import truth
from pcal_jax.tasks.mapping.grid import grid_for_bounds

__all__ = ["ACTIONS", "AgentConfig", "Trajectory", "heading", "move", "CollisionChecker", "odometry_poses",
           "odometry_step", "open_point", "tour_path", "follow"]

ACTIONS = ("forward", "left", "right")
FORWARD, LEFT, RIGHT = range(3)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """forward (m) and turn (deg) per action; the body's radius and height band (m); collision
    substeps per forward move; odometry noise (m along, m across, deg per action)."""

    forward: float = 0.25
    turn_deg: float = 30.0
    radius: float = 0.18
    body_low: float = 0.05
    body_high: float = 1.5
    substeps: int = 5
    forward_sigma: Tuple[float, float] = (0.01, 0.005)
    yaw_sigma_deg: float = 0.3

    def __post_init__(self):
        """Types and ranges of every checked field (``validate``): InvalidValue naming it."""
        for name in ("forward", "turn_deg", "radius"):
            validate.number(f"AgentConfig.{name}", getattr(self, name), positive=True)
        validate.number("AgentConfig.substeps", self.substeps, integer=True, positive=True)
        for i, sigma in enumerate(self.forward_sigma):
            validate.number(f"AgentConfig.forward_sigma[{i}]", sigma, low=0)
        validate.number("AgentConfig.yaw_sigma_deg", self.yaw_sigma_deg, low=0)


class Trajectory(NamedTuple):
    """poses (T, 3) true ``(x, y, yaw)``; odometry (T, 3) the noisy integrated poses;
    actions (T − 1,) int64 (action t leads from pose t to t + 1); collisions (T − 1,) bool."""

    poses: np.ndarray
    odometry: np.ndarray
    actions: np.ndarray
    collisions: np.ndarray


def heading(yaw) -> np.ndarray:
    """Unit facing direction(s) (..., 2) of yaw (...)."""
    yaw = np.asarray(yaw, np.float64)
    return np.stack([-np.sin(yaw), np.cos(yaw)], axis=-1)


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


class CollisionChecker:
    """Clearance queries against the obstacle footprint of a true mesh (shapely)."""

    def __init__(self, mesh, config: AgentConfig):
        self.config = config
        self.obstacles = truth.footprint(mesh, config.body_low, config.body_high)
        self._shapely = truth._shapely()
        self._shapely.prepare(self.obstacles)

    def collides(self, xy: np.ndarray) -> np.ndarray:
        """Whether a body of the agent's radius at each point (N, 2) would touch an obstacle -> (N,)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        points = self._shapely.points(xy)
        return np.asarray(self._shapely.dwithin(self.obstacles, points, self.config.radius), bool)


def move(pose: np.ndarray, action: int, checker: CollisionChecker) -> Tuple[np.ndarray, bool]:
    """The true pose after ``action`` from ``pose`` (3,), and whether it collided."""
    cfg = checker.config
    x, y, yaw = (float(v) for v in pose)
    if action == LEFT:
        return np.array([x, y, _wrap(yaw + np.radians(cfg.turn_deg))]), False
    if action == RIGHT:
        return np.array([x, y, _wrap(yaw - np.radians(cfg.turn_deg))]), False
    if action != FORWARD:
        raise ValueError(f"move: unknown action {action!r}; actions are 0..{len(ACTIONS) - 1} = {ACTIONS}")
    path = np.array([x, y]) + np.outer(np.arange(1, cfg.substeps + 1) / cfg.substeps, heading(yaw) * cfg.forward)
    if checker.collides(path).any():
        return np.array([x, y, yaw]), True
    return np.array([path[-1, 0], path[-1, 1], yaw]), False


def odometry_poses(poses: np.ndarray, actions: np.ndarray, config: AgentConfig, *, seed: int) -> np.ndarray:
    """Noisy dead-reckoned poses (T, 3) from true poses (T, 3) and the actions (T − 1,)."""
    rng = np.random.default_rng(seed)
    poses = np.asarray(poses, np.float64)
    out = [poses[0].copy()]
    for t in range(len(poses) - 1):
        out.append(odometry_step(out[-1], poses[t], poses[t + 1], int(actions[t]), config, rng))
    return np.stack(out)


def odometry_step(previous: np.ndarray, before: np.ndarray, after: np.ndarray, action: int, config: AgentConfig,
                  rng: np.random.Generator) -> np.ndarray:
    """One step of :func:`odometry_poses`: the odometry pose (3,) after the true move
    ``before`` -> ``after`` (3,) by ``action``, from the previous odometry pose (3,), drawing its
    noise from ``rng`` (two normals for a forward move, then one for the turn)."""
    # The true motion in the agent's frame (forward, left, turn).
    d = np.asarray(after[:2], np.float64) - before[:2]
    along, across = d @ heading(before[2]), d @ heading(before[2] + np.pi / 2)
    turn = _wrap(after[2] - before[2])
    if action == FORWARD:
        along += rng.normal(0.0, config.forward_sigma[0])
        across += rng.normal(0.0, config.forward_sigma[1])
    turn += rng.normal(0.0, np.radians(config.yaw_sigma_deg))
    step = along * heading(previous[2]) + across * heading(previous[2] + np.pi / 2)
    return np.array([previous[0] + step[0], previous[1] + step[1], _wrap(previous[2] + turn)])


def _room_order(num_rooms: int, door_rooms: np.ndarray, start: int = 0) -> List[int]:
    """A depth-first walk of the door graph from ``start`` that returns along the tree's
    edges (an Euler tour of the DFS tree): every room, each revisit on the way back."""
    neighbours = {r: sorted({int(b) for a, b in door_rooms if a == r} | {int(a) for a, b in door_rooms if b == r})
                  for r in range(num_rooms)}
    seen, walk = {start}, [start]

    def visit(r):
        for n in neighbours[r]:
            if n not in seen:
                seen.add(n)
                walk.append(n)
                visit(n)
                walk.append(r)

    visit(start)
    return walk


def _open_cells(rooms: np.ndarray, checker: CollisionChecker, cell: float, margin: float):
    """The true clearance (m) from the obstacle footprint on a grid of ``cell`` over the rooms
    (R, 4), and each room's most open cell: (GridSpec, clearance (nx, ny), [(i, j)] * R)."""
    shapely = truth._shapely()
    lo, hi = rooms[:, :2].min(axis=0), rooms[:, 2:].max(axis=0)
    spec = grid_for_bounds(lo, hi, cell, margin=2 * cell)
    centres = spec.centres()
    blocked = np.asarray(shapely.contains_xy(checker.obstacles, centres[..., 0], centres[..., 1]), bool)
    clearance = ndimage.distance_transform_edt(~blocked) * cell
    ok = clearance > checker.config.radius + margin
    goals = []
    for r in rooms:
        inside = ok & (centres[..., 0] > r[0]) & (centres[..., 0] < r[2]) & (centres[..., 1] > r[1]) & (centres[..., 1] < r[3])
        if not inside.any():
            raise ValueError(f"room {r.tolist()} has no cell with clearance > radius + margin = "
                             f"{checker.config.radius + margin:.2f} m")
        goals.append(np.unravel_index(np.argmax(np.where(inside, clearance, -1.0)), spec.shape))
    return spec, clearance, goals


def open_point(rooms: np.ndarray, checker: CollisionChecker, room: int = 0, *, cell: float = 0.05,
               margin: float = 0.12) -> np.ndarray:
    """The most open point (2,) of room ``room`` of ``rooms`` (R, 4) on the true free space:
    where :func:`tour_path` starts its tour, and where an exploring agent is spawned."""
    if not 0 <= room < len(rooms):
        raise ValueError(f"open_point: room {room} is not among the {len(rooms)} rooms")
    spec, _, goals = _open_cells(rooms, checker, cell, margin)
    return spec.centres()[goals[room]]


def tour_path(rooms: np.ndarray, door_rooms: np.ndarray, checker: CollisionChecker, *, cell: float = 0.05,
              margin: float = 0.12) -> np.ndarray:
    """A collision-free tour (N, 2) of every room's most open point, in depth-first order.

    Planned on the true free space: cells whose clearance from the obstacle footprint exceeds
    the agent's radius + ``margin``; cost 1 + 2·max(0, 0.6 − clearance) per metre (keeps the
    path off walls), shortest paths by ``MCP_Geometric``.
    """
    from skimage.graph import MCP_Geometric  # lazy: skimage.graph pulls in scipy.sparse.csgraph, only needed here

    spec, clearance, goals = _open_cells(rooms, checker, cell, margin)
    centres = spec.centres()
    ok = clearance > checker.config.radius + margin
    costs = np.where(ok, 1.0 + 2.0 * np.maximum(0.0, 0.6 - clearance), np.inf)
    order = _room_order(len(rooms), door_rooms)
    cells: List[Tuple[int, int]] = [goals[order[0]]]
    for a, b in zip(order[:-1], order[1:]):
        mcp = MCP_Geometric(costs)
        mcp.find_costs([goals[a]], [goals[b]])
        segment = mcp.traceback(goals[b])
        cells.extend(tuple(c) for c in segment[1:])
    return np.array([centres[i, j] for i, j in cells])


def follow(path: np.ndarray, start_yaw: float, checker: CollisionChecker, steps: int, *,
           lookahead: float = 0.3, window: float = 1.5) -> Trajectory:
    """Drive the agent along ``path`` (N, 2) for ``steps`` poses with the discrete actions
    (see the module docstring); at the path's end it runs the path backwards, and so on.
    Returns a :class:`Trajectory` whose ``odometry`` is the true poses (add noise with
    :func:`odometry_poses`)."""
    if steps < 1:
        raise ValueError(f"follow: steps must be >= 1, got {steps}")
    cfg = checker.config
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
        raise ValueError(f"follow: path must be (N >= 2, 2) points, got shape {path.shape}")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    pose = np.array([path[0, 0], path[0, 1], float(start_yaw)])
    poses, actions, collisions = [pose], [], []
    progress, half_turn, bumped, pending = 0.0, np.radians(cfg.turn_deg) / 2 + 1e-6, False, []
    while len(poses) < steps:
        # Progress: the nearest path point at most ``window`` metres beyond the current one.
        near = np.flatnonzero((arc >= progress) & (arc <= progress + window))
        k = near[np.argmin(np.linalg.norm(path[near] - pose[:2], axis=1))]
        progress = arc[k]
        if progress >= arc[-1] - 1e-9:  # the end: go back along the reversed path
            path, progress = path[::-1], 0.0
            arc = arc[-1] - arc[::-1]
            continue
        target = path[np.searchsorted(arc, min(progress + lookahead, arc[-1]))]
        direction = target - pose[:2]
        error = _wrap(np.arctan2(direction[1], direction[0]) - (pose[2] + np.pi / 2))
        if bumped:  # side-step: turn left, then (next step) try forward from there
            action, pending = LEFT, [FORWARD]
        elif pending:
            action = pending.pop()
        elif abs(error) > half_turn:
            action = LEFT if error > 0 else RIGHT
        else:
            action = FORWARD
        pose, bumped = move(pose, action, checker)
        poses.append(pose)
        actions.append(action)
        collisions.append(bumped)
    poses = np.stack(poses)
    return Trajectory(poses, poses.copy(), np.asarray(actions, np.int64), np.asarray(collisions, bool))
