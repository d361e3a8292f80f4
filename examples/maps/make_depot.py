"""Writes ``depot.yaml`` + ``depot.pgm`` here: the sample ROS ``map_server`` map of the README's
own-map recipe, made by this script (no map of anyone else's).

A 12 x 6 m depot at 0.05 m per cell: walls, two shelf blocks leaving a 4 m main aisle, four
pillars. Its origin is ``[-6, -3]`` (the map's centre at the world's), negative as ROS map
origins usually are, so the aisle runs from about ``(-4.8, 0)`` to ``(4.8, 0)``. Too tight for
the paper's robots (clearance 3 m); at ``--scale 0.3`` (robots of radius 0.09 m) it is wide.

    python examples/maps/make_depot.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RESOLUTION = 0.05  # [m per cell]
HERE = Path(__file__).resolve().parent


def cells(metres: float) -> int:
    return round(metres / RESOLUTION)


def depot() -> np.ndarray:
    """Occupied cells, row 0 at the bottom (y up)."""
    occupied = np.zeros((cells(6), cells(12)), dtype=bool)
    occupied[0, :] = occupied[-1, :] = occupied[:, 0] = occupied[:, -1] = True
    occupied[: cells(1), cells(3) : cells(9)] = True
    occupied[cells(5) :, cells(3) : cells(9)] = True
    for x, y in ((2, 1), (2, 5), (10, 1), (10, 5)):
        occupied[cells(y - 0.15) : cells(y + 0.15), cells(x - 0.15) : cells(x + 0.15)] = True
    return occupied


def main() -> None:
    image = np.flipud(np.where(depot(), 0, 254).astype(np.uint8))  # the image's top row first
    rows, cols = image.shape
    (HERE / "depot.pgm").write_bytes(f"P5\n{cols} {rows}\n255\n".encode() + image.tobytes())
    (HERE / "depot.yaml").write_text(
        f"image: depot.pgm\nresolution: {RESOLUTION}\norigin: [-6.0, -3.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )


if __name__ == "__main__":
    main()
