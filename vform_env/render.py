"""Drawing the env: a small numpy rasteriser (``rgb_array``) and a pygame window (``human``).

:mod:`vform_eval.video` draws the videos of recorded runs with this :class:`Renderer` and
encodes GIFs with its fixed :data:`PALETTE`.

pygame is imported only for ``render_mode="human"`` (``pip install vform[render]``).
"""

from __future__ import annotations

import numpy as np

from vform_env.gridmap import GridMap

__all__ = ["PALETTE", "Renderer"]

_FREE_COLOUR = np.array([245, 245, 245], dtype=np.uint8)
_OCCUPIED_COLOUR = np.array([30, 30, 30], dtype=np.uint8)
_REFERENCE_COLOUR = np.array([70, 130, 230], dtype=np.uint8)
_TARGET_COLOUR = np.array([120, 200, 120], dtype=np.uint8)
_ROBOT_COLOUR = np.array([220, 60, 50], dtype=np.uint8)
_HEADING_COLOUR = np.array([255, 255, 255], dtype=np.uint8)
_MOVING_COLOUR = np.array([150, 80, 190], dtype=np.uint8)
_FAILED_COLOUR = np.array([140, 140, 140], dtype=np.uint8)
# Every colour a frame holds: a GIF of these frames needs no per-frame palette.
PALETTE = (
    _FREE_COLOUR,
    _OCCUPIED_COLOUR,
    _REFERENCE_COLOUR,
    _TARGET_COLOUR,
    _ROBOT_COLOUR,
    _HEADING_COLOUR,
    _MOVING_COLOUR,
    _FAILED_COLOUR,
)


class Renderer:
    """Draws frames of one map at a fixed scale.

    Args:
        grid: The map.
        reference_path: ``(K, 2)`` world points of the leader's reference.
        max_pixels: Longest side of a frame [px].
    """

    def __init__(self, grid: GridMap, reference_path: np.ndarray, max_pixels: int = 800) -> None:
        self.grid = grid
        rows, cols = grid.shape
        self.scale = max(1, int(max_pixels // max(rows, cols)))  # pixels per cell
        image = np.where(grid.occupancy[..., None], _OCCUPIED_COLOUR, _FREE_COLOUR)
        image = np.repeat(np.repeat(image, self.scale, axis=0), self.scale, axis=1)
        self._background = image[::-1].copy()  # row 0 of the map is at the bottom
        for px, py in self._to_pixels(reference_path):
            self._dot(self._background, px, py, 1, _REFERENCE_COLOUR)
        self._window = None
        self._clock = None

    @property
    def pixels_per_unit(self) -> float:
        return self.scale / self.grid.resolution

    def _to_pixels(self, points: np.ndarray) -> np.ndarray:
        ox, oy = self.grid.origin
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        px = (points[:, 0] - ox) * self.pixels_per_unit
        py = self._background.shape[0] - (points[:, 1] - oy) * self.pixels_per_unit
        return np.column_stack((px, py))

    @staticmethod
    def _dot(image: np.ndarray, px: float, py: float, radius: float, colour: np.ndarray) -> None:
        h, w = image.shape[:2]
        r = int(np.ceil(radius))
        x0, x1 = max(0, int(px) - r), min(w, int(px) + r + 1)
        y0, y1 = max(0, int(py) - r), min(h, int(py) + r + 1)
        if x0 >= x1 or y0 >= y1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        inside = (xx + 0.5 - px) ** 2 + (yy + 0.5 - py) ** 2 <= radius**2
        image[y0:y1, x0:x1][inside] = colour

    def frame(
        self,
        poses: np.ndarray,
        targets: np.ndarray,
        robot_radius: float,
        moving: np.ndarray | None = None,
        moving_radius: np.ndarray | None = None,
        failed: np.ndarray | None = None,
        hidden: np.ndarray | None = None,
    ) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 picture: map, reference, targets, moving obstacles, robots
        with headings.

        Args:
            poses: ``(N, 3)`` robot poses.
            targets: ``(N, 3)`` their targets.
            robot_radius: Disc radius [map units].
            moving: ``(M, 2)`` moving obstacle centres now (``None``: none).
            moving_radius: ``(M,)`` their radii [map units].
            failed: ``(N,)`` bool, robots that failed: drawn grey, without a target.
            hidden: ``(N,)`` bool, robots not drawn at all (removed from the world).
        """
        image = self._background.copy()
        n = len(poses)
        failed = np.zeros(n, bool) if failed is None else np.asarray(failed, dtype=bool)
        hidden = np.zeros(n, bool) if hidden is None else np.asarray(hidden, dtype=bool)
        radius = max(2.0, robot_radius * self.pixels_per_unit)
        for px, py in self._to_pixels(np.asarray(targets)[~failed, :2]):
            self._dot(image, px, py, max(1.5, radius / 3), _TARGET_COLOUR)
        if moving is not None and len(moving):
            sizes = np.asarray(moving_radius, dtype=float) * self.pixels_per_unit
            for (px, py), size in zip(self._to_pixels(moving), sizes, strict=True):
                self._dot(image, px, py, max(2.0, size), _MOVING_COLOUR)
        pixels = self._to_pixels(poses[:, :2])
        for i, ((px, py), theta) in enumerate(zip(pixels, poses[:, 2], strict=True)):
            if hidden[i]:
                continue
            self._dot(image, px, py, radius, _FAILED_COLOUR if failed[i] else _ROBOT_COLOUR)
            tip_x = px + 0.7 * radius * np.cos(theta)
            tip_y = py - 0.7 * radius * np.sin(theta)
            self._dot(image, tip_x, tip_y, max(1.0, radius / 4), _HEADING_COLOUR)
        return image

    def show(self, frame: np.ndarray, fps: int) -> None:
        """Shows a frame in a pygame window (opened on first use)."""
        import pygame

        if self._window is None:
            pygame.init()
            self._window = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
            pygame.display.set_caption("vform")
            self._clock = pygame.time.Clock()
        pygame.event.pump()
        surface = pygame.surfarray.make_surface(frame.transpose(1, 0, 2))
        self._window.blit(surface, (0, 0))
        pygame.display.flip()
        self._clock.tick(fps)

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            self._window = None
