"""Ground-truth floor plans from a scene mesh (needs the optional ``shapely``: ``[navigation]``).

Slicing the combined mesh of a room at some height gives the outline of everything the plane
cuts, room walls included, and filling that outline fills the whole room (DESIGN.md §9). So
each watertight body (``mesh.split(only_watertight=True)``: a wall slab, a cabinet, a table
leg) is sliced on its own at heights inside both its z-extent and the band, its sections'
filled polygons are united (``shapely.ops.unary_union``), and the union is rasterised at the
grid's cell centres. Every solid of the procedural scenes is a vertical prism, so any height
inside the overlap gives its footprint; several heights also cover other shapes.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import trimesh

from pcal_jax.tasks.mapping.grid import GridSpec

__all__ = ["footprint", "rasterise", "TrueMap", "true_map"]


def _shapely():
    try:
        import shapely  # lazy: the optional [navigation] extra; the core imports without it
        import shapely.ops  # lazy: the optional [navigation] extra
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError("ground-truth floor plans need shapely: pip install -e '.[navigation]'") from error
    return shapely


def footprint(mesh: trimesh.Trimesh, low: float, high: float, *, levels: int = 3) -> Any:
    """Union (a shapely geometry, world xy) of the sections of every watertight body of ``mesh``
    that reaches into the height band ``[low, high]``, each sliced at ``levels`` heights spread
    over the band ∩ its z-extent."""
    shapely = _shapely()
    if not low < high:
        raise ValueError(f"footprint needs low < high, got {low}, {high}")
    polygons = []
    for body in mesh.split(only_watertight=True):
        z0, z1 = max(body.bounds[0, 2], low), min(body.bounds[1, 2], high)
        if z1 <= z0:
            continue
        for z in np.linspace(z0, z1, levels + 2)[1:-1]:
            section = body.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
            if section is None:
                continue
            to_plane = np.eye(4)
            to_plane[2, 3] = -z  # keeps world x, y as the plane's coordinates
            planar, _ = section.to_2D(to_2D=to_plane)
            polygons.extend(planar.polygons_full)
    return shapely.ops.unary_union(polygons)


def rasterise(geometry: Any, spec: GridSpec) -> np.ndarray:
    """Which cell centres (nx, ny) bool lie inside ``geometry``."""
    shapely = _shapely()
    centres = spec.centres()
    return np.asarray(shapely.contains_xy(geometry, centres[..., 0], centres[..., 1]), bool)


class TrueMap(NamedTuple):
    """occupied (nx, ny) bool: an obstacle at the cell centre; inside (nx, ny) bool: the cell
    centre is on the building's footprint (floor or obstacle); obstacle_area, floor_area: the
    polygons' exact areas (m²)."""

    occupied: np.ndarray
    inside: np.ndarray
    obstacle_area: float
    floor_area: float

    def image(self) -> np.ndarray:
        """(nx, ny) float32: 1 occupied, 0 free."""
        return self.occupied.astype(np.float32)


def true_map(mesh: trimesh.Trimesh, spec: GridSpec, low: float, high: float) -> TrueMap:
    """The rasterised floor plan of ``mesh`` on ``spec`` for the obstacle band [low, high]
    (the floor: bodies below z = 0, sliced at their mid-height)."""
    shapely = _shapely()
    obstacles = footprint(mesh, low, high)
    floor = footprint(mesh, float(mesh.bounds[0, 2]) - 1.0, 0.0, levels=1)
    building = shapely.ops.unary_union([obstacles, floor])
    return TrueMap(rasterise(obstacles, spec), rasterise(building, spec), float(obstacles.area),
                   float(floor.difference(obstacles).area))
