"""A World's obstacle boxes: occupied cells merged into rectangles, as pymunk shapes pooled per map.

:func:`merge_cells` covers the occupied cells with rectangles and :func:`obstacle_boxes`
gives their corners (computed once per map, kept with the :class:`GridMap`).
:func:`take` hands a :class:`vform_env.world.World` a set of box shapes: a free one from the
map's pool, or a new one. When the World is dropped its shapes leave its space and go back to
the pool for the next World on that map. A pymunk shape is ~4 objects for Python's garbage
collector and holds a handle to itself, so only a full collection can free it: building
~8,400 fresh boxes per reset (a 1674 x 1006 warehouse scan at 0.03 m) made ~34,000 objects
that set off a full collection every other reset, a 60-90 ms pause in the middle of some
later step. Shapes go into a space in the same order whether fresh or reused, so they get the
same ids and the physics is bit-identical (Chipmunk recomputes a shape's bounding box and id
when it is added; nothing of a space stays with a shape that leaves it).

With :mod:`vform_env.world` and :mod:`vform_env.chipmunk`, the only modules that touch pymunk.
"""

from __future__ import annotations

import weakref

import numpy as np
import pymunk

from vform_env.gridmap import GridMap

__all__ = ["ObstacleShapes", "build_shapes", "merge_cells", "obstacle_boxes", "take"]

# Free obstacle shape sets are kept with their GridMap under this name, at most _POOL_SIZE of
# them: as many as Worlds on one map were dropped while others lived (an env's reset builds its
# new World before it drops the old one: two sets then serve it for ever).
_POOL_KEY = "world.obstacle_shape_pool"
_POOL_SIZE = 4


def merge_cells(occupancy: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Covers the occupied cells with axis-aligned rectangles of cells.

    Runs of occupied cells along each row are merged first, then identical runs in
    consecutive rows are stacked.

    Args:
        occupancy: ``(rows, cols)`` bool grid.

    Returns:
        Rectangles ``(row0, col0, row1, col1)``, inclusive-exclusive, disjoint, covering
        exactly the occupied cells.
    """
    grid = np.asarray(occupancy, dtype=bool)
    padded = np.zeros((grid.shape[0], grid.shape[1] + 2), dtype=np.int8)
    padded[:, 1:-1] = grid
    edges = np.diff(padded, axis=1)
    open_runs: dict[tuple[int, int], int] = {}
    rectangles: list[tuple[int, int, int, int]] = []
    for row in range(grid.shape[0]):
        starts = np.flatnonzero(edges[row] == 1)
        ends = np.flatnonzero(edges[row] == -1)
        runs = set(zip(starts.tolist(), ends.tolist(), strict=True))
        for run in list(open_runs):
            if run not in runs:
                rectangles.append((open_runs.pop(run), run[0], row, run[1]))
        for run in runs:
            open_runs.setdefault(run, row)
    for run, row0 in open_runs.items():
        rectangles.append((row0, run[0], grid.shape[0], run[1]))
    return sorted(rectangles)


class ObstacleShapes:
    """One World's obstacle shapes: a static body, its box shapes, and the space they are in.

    Held by the World and by its finalizer (which must not hold the World), so that a World
    that is dropped takes its shapes out of its space and leaves them to the next World on the
    same map (:func:`take`).
    """

    __slots__ = ("body", "shapes", "space")

    def __init__(self, body: pymunk.Body, shapes: list[pymunk.Poly]) -> None:
        self.body, self.shapes = body, shapes
        self.space: pymunk.Space | None = None

    def move_to(self, space: pymunk.Space | None) -> None:
        """Takes the shapes out of their space and, unless ``space`` is ``None``, into it."""
        if self.space is not None:  # a shape belongs to one space at a time
            self.space.remove(self.body, *self.shapes)
        self.space = space
        if space is not None:
            space.add(self.body, *self.shapes)


def _give_back(pool: list, obstacles: ObstacleShapes) -> None:
    """A dropped World's finalizer: its shapes leave its space and wait in the map's pool."""
    obstacles.move_to(None)
    if len(pool) < _POOL_SIZE:
        pool.append(obstacles)


def take(owner: object, grid: GridMap, boxes, collision_type: int) -> ObstacleShapes:
    """A free set of ``grid``'s obstacle shapes from its pool (or a new one, built from
    ``boxes``), given back to the pool when ``owner`` is dropped."""
    pool = grid.derived(_POOL_KEY, list)
    try:
        obstacles = pool.pop()
    except IndexError:
        obstacles = ObstacleShapes(*build_shapes(boxes, collision_type))
    weakref.finalize(owner, _give_back, pool, obstacles).atexit = False
    return obstacles


def build_shapes(boxes, collision_type: int) -> tuple[pymunk.Body, list[pymunk.Poly]]:
    """A static body and one frictionless, inelastic box shape per corner list on it.

    The body stands where a space's own static body does (at the origin, unrotated), so
    contacts are computed exactly as with that one. Friction and elasticity are pymunk's
    defaults, 0, and left unset: two fewer calls per box. Nothing of a space stays with a
    shape that leaves it (Chipmunk recomputes its bounding box and gives it a new id when
    it is added), so a shape reused from the pool is as good as a fresh one.
    """
    body = pymunk.Body(body_type=pymunk.Body.STATIC)
    shapes = [pymunk.Poly(body, corners) for corners in boxes]
    for shape in shapes:
        shape.collision_type = collision_type
    return body, shapes


def _morton(rectangle: tuple[int, int, int, int]) -> int:
    """The Z-order (Morton) key of a rectangle's centre cell: its row and column bits
    interleaved, so that rectangles near each other on the map get near keys."""
    row, col = (rectangle[0] + rectangle[2]) // 2, (rectangle[1] + rectangle[3]) // 2
    key = 0
    for bit in range(32):
        key |= ((col >> bit) & 1) << (2 * bit) | ((row >> bit) & 1) << (2 * bit + 1)
    return key


def obstacle_boxes(grid: GridMap) -> tuple[tuple[tuple[float, float], ...], ...]:
    """The corners of one box per merged rectangle of occupied cells, in Z-order.

    Chipmunk puts static shapes into a bounding-box tree in the order they are added, and
    does not rebalance it. Row by row (``merge_cells``'s order), the 8,376 boxes of a 1674 x
    1006 warehouse scan made a tree whose queries cost 7.7 us per control step more than on
    the paper map (Chipmunk's step, profiled); in Z-order neighbours enter together, and
    that is 2.3 us.
    The order changes no result in the checks run on it (every scenario's robots pushed
    into walls, and ``random`` and ``pf`` on the ``standard`` suite, bit for bit).
    """
    res = grid.resolution
    ox, oy = grid.origin
    boxes = []
    for row0, col0, row1, col1 in sorted(merge_cells(grid.occupancy), key=_morton):
        x0, x1 = ox + col0 * res, ox + col1 * res
        y0, y1 = oy + row0 * res, oy + row1 * res
        boxes.append(((x0, y0), (x1, y0), (x1, y1), (x0, y1)))
    return tuple(boxes)
