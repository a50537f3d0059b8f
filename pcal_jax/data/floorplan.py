"""Navigable floors: a few rooms joined by doorways (an apartment or an office floor).

``make_floorplan(seed, *, style="target")`` builds a :class:`Floorplan`: an
:class:`~pcal_jax.data.scenes.IndoorScene` (so ``render_panorama`` shades it as any
procedural room) whose plan is a rectangle cut into a grid of rooms (2 × 2 or 3 × 2) by
interior walls; every pair of rooms of a spanning tree of the grid shares a doorway, other
neighbours share one with probability 0.5. The outer walls are closed. The pieces are the
ones of ``scenes.py``: its builder, palettes, wall slabs, furniture placement and lights;
each room has its own floor and wall materials, furniture and ceiling lights.

Geometry (metres, world frame z up, floor at z = 0): outer wall slabs stand just outside the
building's rectangle; an interior wall is a slab of thickness ``scenes.WALL`` centred on the
line between two rooms, so the rooms' rectangles (``Floorplan.rooms``) end at its faces; a
doorway is a gap in it with a lintel above the door height (≥ 2 m, above any obstacle band a
ground robot cares about). Every solid is a closed box or cylinder standing on the floor or
hanging from the ceiling, i.e. a vertical prism, so a horizontal section of each watertight
body is its footprint at that height.
"""

from __future__ import annotations

from typing import List, NamedTuple, Tuple

import numpy as np

from pcal_jax.data.scenes import (
    FIXTURE_DEPTH,
    LIGHT_DROP,
    STYLES,
    WALL,
    IndoorScene,
    SceneStyle,
    SceneBuilder,
    grid_centres,
    Palette,
    place_furniture,
    union_area,
    wall_with_door,
)

__all__ = ["Floorplan", "make_floorplan", "ROOM_GRIDS"]

ROOM_GRIDS = ((2, 2), (3, 2))  # rooms along x × along y
_DOOR_WIDTH = (0.85, 1.1)
_DOOR_HEIGHT = (2.0, 2.2)


class Floorplan(NamedTuple):
    """A floor of rooms.

    scene: the :class:`IndoorScene` (mesh, materials, lights); its ``floor_rects`` are the
      rooms followed by the doorways' floor (their union is where one can stand).
    rooms: (R, 4) float64 ``(xmin, ymin, xmax, ymax)`` of each room's floor.
    doors: (D, 4) float64 footprints of the doorways (the gap through the wall).
    door_rooms: (D, 2) int64 the two rooms each doorway joins.
    """

    scene: IndoorScene
    rooms: np.ndarray
    doors: np.ndarray
    door_rooms: np.ndarray


def _rng(seed: int, style: str) -> np.random.Generator:
    # A stream of its own: floor plan k is not procedural room k.
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xF1002, sum(map(ord, style))])


def _splits(rng, total: float, parts: int, low: float) -> np.ndarray:
    """Cut [0, total] into ``parts`` pieces each at least ``low`` long -> edges (parts + 1,)."""
    spare = total - parts * low
    weights = rng.dirichlet(np.full(parts, 3.0))
    return np.concatenate([[0.0], np.cumsum(low + spare * weights)])


def _spanning_doors(rng, nx: int, ny: int) -> List[Tuple[int, int]]:
    """Room pairs (grid neighbours) that get a doorway: a random spanning tree, plus extras."""
    index = lambda i, j: i * ny + j  # noqa: E731
    edges = [(index(i, j), index(i + 1, j)) for i in range(nx - 1) for j in range(ny)]
    edges += [(index(i, j), index(i, j + 1)) for i in range(nx) for j in range(ny - 1)]
    order = rng.permutation(len(edges))
    parent = list(range(nx * ny))

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a

    chosen = []
    for k in order:  # Kruskal on random weights: a uniform-ish random spanning tree
        a, b = edges[k]
        if root(a) != root(b):
            parent[root(a)] = root(b)
            chosen.append(edges[k])
        elif rng.random() < 0.5:
            chosen.append(edges[k])
    return sorted(chosen)


def make_floorplan(seed: int, *, style="target", layout: Tuple[int, int] | None = None) -> Floorplan:
    """Build one floor of rooms, deterministically from ``(seed, style, layout)``.

    Args:
      seed: any non-negative integer.
      style: ``"source"``, ``"target"`` or a ``SceneStyle`` (palettes, clutter, light).
      layout: rooms ``(along x, along y)``, one of :data:`ROOM_GRIDS`; None draws one.

    Returns:
      A :class:`Floorplan`. Rooms are 2.6–5.5 m a side, the ceiling 2.5–2.9 m.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"make_floorplan seed must be a non-negative integer, got {seed!r}")
    if isinstance(style, SceneStyle):
        style_obj = style
    elif isinstance(style, str) and style in STYLES:
        style_obj = STYLES[style]
    else:
        raise ValueError(f"make_floorplan style must be one of {sorted(STYLES)} or a SceneStyle, got {style!r}")
    rng = _rng(int(seed), style_obj.name)
    if layout is None:
        layout = ROOM_GRIDS[int(rng.integers(len(ROOM_GRIDS)))]
    if tuple(layout) not in ROOM_GRIDS:
        raise ValueError(f"make_floorplan layout must be one of {ROOM_GRIDS}, got {layout!r}")
    nx, ny = layout
    builder = SceneBuilder()
    palette = Palette(style_obj, rng, builder)

    width = float(rng.uniform(3.4, 4.6) * nx)
    depth = float(rng.uniform(3.4, 4.6) * ny)
    ceiling = float(rng.uniform(2.5, 2.9))
    xs = _splits(rng, width, nx, 2.6) - width / 2
    ys = _splits(rng, depth, ny, 2.6) - depth / 2
    half = WALL / 2
    rooms = []  # room (i, j) at index i * ny + j; rectangles end at the interior walls' faces
    for i in range(nx):
        for j in range(ny):
            rooms.append((xs[i] + (half if i > 0 else 0.0), ys[j] + (half if j > 0 else 0.0),
                          xs[i + 1] - (half if i < nx - 1 else 0.0), ys[j + 1] - (half if j < ny - 1 else 0.0)))
    rooms = np.asarray(rooms, dtype=np.float64)

    wall_mat = palette.draw(style_obj.wall_colors, style_obj.wall_textures)
    ceiling_mat = palette.draw(style_obj.ceiling_colors, style_obj.ceiling_textures)
    x0, x1, y0, y1 = xs[0], xs[-1], ys[0], ys[-1]
    builder.box((x0, y0, ceiling), (x1, y1, ceiling + WALL), ceiling_mat)
    for r in rooms:  # a floor material per room (and per doorway, below)
        builder.box((r[0], r[1], -WALL), (r[2], r[3], 0.0), palette.draw(style_obj.floor_colors, style_obj.floor_textures))
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]  # CCW: slabs stand outside each edge
    for e in range(4):
        wall_with_door(builder, np.array(corners[e]), np.array(corners[(e + 1) % 4]), ceiling, None, 0.0,
                        wall_mat, wall_mat, wall_mat, 0.0, [])

    door_h = float(rng.uniform(*_DOOR_HEIGHT))
    doors, door_rooms, blocked = [], [], []
    pairs = set(_spanning_doors(rng, nx, ny))
    # Interior walls: one slab per shared side of two grid neighbours, with a gap where a door is.
    for a in range(nx * ny):
        for b in range(a + 1, nx * ny):
            ia, ja, ib, jb = a // ny, a % ny, b // ny, b % ny
            if abs(ia - ib) + abs(ja - jb) != 1:
                continue
            along_y = ia != ib  # the wall runs along y at x = xs[max(ia, ib)]
            if along_y:
                c, lo, hi = xs[max(ia, ib)], ys[ja], ys[ja + 1]
            else:
                c, lo, hi = ys[max(ja, jb)], xs[ia], xs[ia + 1]
            # The slab spans the whole side (closing the T junctions); a door keeps 0.35 m off the corners.
            gap = None
            if (a, b) in pairs:
                w = float(rng.uniform(*_DOOR_WIDTH))
                s = float(rng.uniform(lo + half + 0.35, hi - half - 0.35 - w))
                gap = (s, s + w)
            floor_mat = palette.draw(style_obj.floor_colors, style_obj.floor_textures)
            _interior_wall(builder, along_y, c, lo - half, hi + half, gap, ceiling, door_h, wall_mat, floor_mat)
            if gap is not None:
                s, e = gap
                if along_y:
                    doors.append((c - half, s, c + half, e))
                    blocked.append((c - half - 0.9, s, c + half + 0.9, e))
                else:
                    doors.append((s, c - half, e, c + half))
                    blocked.append((s, c - half - 0.9, e, c + half + 0.9))
                door_rooms.append((a, b))

    obstacles: list[tuple] = []
    furniture_mats = [palette.draw(style_obj.furniture_colors, style_obj.furniture_textures) for _ in range(5)]
    for r in rooms:
        area = union_area(r[None])
        n_items = int(min(6, rng.poisson(style_obj.furniture_density * area) + 1))
        placed = 0
        for _ in range(n_items * 25):
            if placed >= n_items:
                break
            if place_furniture(builder, rng, "medium", r[None], obstacles, blocked, furniture_mats, ceiling):
                placed += 1

    fixture_mat = builder.material(0, (1.0, 1.0, 1.0), (1.0, 1.0, 1.0), 1.0, 0.0, 0, emissive=True)
    light_rgb = np.asarray(style_obj.light_color, dtype=np.float64)
    lights, colors = [], []
    for r in rooms:  # one to two ceiling fixtures per room
        for lx in grid_centres(r[0], r[2], style_obj.light_spacing):
            for ly in grid_centres(r[1], r[3], style_obj.light_spacing * 1.5):
                builder.box((lx - 0.15, ly - 0.15, ceiling - FIXTURE_DEPTH), (lx + 0.15, ly + 0.15, ceiling), fixture_mat)
                lights.append((lx, ly, ceiling - LIGHT_DROP))
                colors.append(light_rgb * rng.uniform(*style_obj.light_power) * rng.uniform(0.9, 1.1, 3).clip(0, 1.1))
    # A floor point sees the lights of its own room: share power as scenes.py does for ~2 lights.
    colors = np.asarray(colors) * (min(1.0, 2.0 / max(1, len(colors) / len(rooms))) ** 0.5)
    ambient = light_rgb * rng.uniform(*style_obj.ambient)

    mesh, face_material, materials = builder.build(0)
    doors = np.asarray(doors, dtype=np.float64).reshape(-1, 4)
    scene = IndoorScene(
        mesh=mesh,
        face_material=face_material,
        materials=materials,
        light_positions=np.asarray(lights, dtype=np.float64).reshape(-1, 3),
        light_colors=np.asarray(colors, dtype=np.float64).reshape(-1, 3),
        ambient=np.asarray(ambient, dtype=np.float64),
        floor_rects=np.concatenate([rooms, doors]),
        obstacles=np.asarray(obstacles, dtype=np.float64).reshape(-1, 4),
        ceiling=ceiling,
        size="medium",
        style=style_obj.name,
        seed=int(seed),
    )
    return Floorplan(scene, rooms, doors, np.asarray(door_rooms, dtype=np.int64).reshape(-1, 2))


def _interior_wall(builder: SceneBuilder, along_y: bool, c: float, lo: float, hi: float, gap, ceiling: float,
                   door_h: float, wall_mat: int, floor_mat: int) -> None:
    """A slab of thickness WALL centred on x = c (``along_y``) or y = c, spanning [lo, hi] along
    the wall, with an optional doorway ``gap = (start, end)``: a lintel above ``door_h`` and a
    floor piece in the gap."""
    half = WALL / 2

    def box(a0: float, a1: float, z0: float, z1: float, mat: int) -> None:
        if along_y:
            builder.box((c - half, a0, z0), (c + half, a1, z1), mat)
        else:
            builder.box((a0, c - half, z0), (a1, c + half, z1), mat)

    if gap is None:
        box(lo, hi, 0.0, ceiling, wall_mat)
        return
    s, e = gap
    box(lo, s, 0.0, ceiling, wall_mat)
    box(e, hi, 0.0, ceiling, wall_mat)
    box(s, e, door_h, ceiling, wall_mat)
    box(s, e, -WALL, 0.0, floor_mat)

