"""Drawing the env: a small numpy rasteriser (``rgb_array``), a pygame window (``human``),
and :func:`write_video`, which streams frames to an mp4 (ffmpeg) or a GIF.

pygame is imported only for ``render_mode="human"`` (``pip install vform[render]``).
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import GifImagePlugin, Image

from vform_env.gridmap import GridMap

__all__ = ["PALETTE", "Renderer", "write_video"]

_FREE = np.array([245, 245, 245], dtype=np.uint8)
_OCCUPIED = np.array([30, 30, 30], dtype=np.uint8)
_REFERENCE = np.array([70, 130, 230], dtype=np.uint8)
_TARGET = np.array([120, 200, 120], dtype=np.uint8)
_ROBOT = np.array([220, 60, 50], dtype=np.uint8)
_HEADING = np.array([255, 255, 255], dtype=np.uint8)
# Every colour a frame holds: a GIF of these frames needs no per-frame palette.
PALETTE = (_FREE, _OCCUPIED, _REFERENCE, _TARGET, _ROBOT, _HEADING)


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
        image = np.where(grid.occupancy[..., None], _OCCUPIED, _FREE)
        image = np.repeat(np.repeat(image, self.scale, axis=0), self.scale, axis=1)
        self._background = image[::-1].copy()  # row 0 of the map is at the bottom
        for px, py in self._to_pixels(reference_path):
            self._dot(self._background, px, py, 1, _REFERENCE)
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

    def frame(self, poses: np.ndarray, targets: np.ndarray, robot_radius: float) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 picture: map, reference, targets, robots with headings."""
        image = self._background.copy()
        radius = max(2.0, robot_radius * self.pixels_per_unit)
        for px, py in self._to_pixels(targets[:, :2]):
            self._dot(image, px, py, max(1.5, radius / 3), _TARGET)
        pixels = self._to_pixels(poses[:, :2])
        for (px, py), theta in zip(pixels, poses[:, 2], strict=True):
            self._dot(image, px, py, radius, _ROBOT)
            tip_x = px + 0.7 * radius * np.cos(theta)
            tip_y = py - 0.7 * radius * np.sin(theta)
            self._dot(image, tip_x, tip_y, max(1.0, radius / 4), _HEADING)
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


def _ffmpeg_command(ffmpeg: str, width: int, height: int, fps: int, path: Path) -> list[str]:
    return [
        ffmpeg,
        "-loglevel",
        "error",
        "-y",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{width}x{height}",
        "-r",
        str(fps),
        "-i",
        "-",
        # H.264 needs even dimensions; pad by at most one pixel.
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        "-pix_fmt",
        "yuv420p",
        str(path),
    ]


def _check_frame(frame: np.ndarray, shape: tuple[int, ...], index: int) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.shape != shape:
        raise ValueError(
            f"video frame {index}: expected uint8 of shape {shape}, got {frame.dtype} "
            f"of shape {frame.shape}"
        )
    return np.ascontiguousarray(frame)


def _write_mp4(ffmpeg: str, frames: Iterable[np.ndarray], path: Path, fps: int) -> None:
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames to write")
    shape = np.shape(first)
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"video frame 0: expected (H, W, 3), got shape {shape}")
    command = _ffmpeg_command(ffmpeg, shape[1], shape[0], fps, path)
    # ffmpeg's messages go to a file: a pipe nobody reads while we write could fill and
    # block both processes.
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen(command, stdin=subprocess.PIPE, stderr=log)
        try:
            # A broken pipe means ffmpeg quit early: its exit status and message say why.
            with contextlib.suppress(BrokenPipeError):
                process.stdin.write(_check_frame(first, shape, 0).data)
                del first  # hold one frame at a time
                for index, frame in enumerate(frames, start=1):
                    process.stdin.write(_check_frame(frame, shape, index).data)
            with contextlib.suppress(BrokenPipeError):
                process.stdin.close()
        except BaseException:
            process.kill()
            process.wait()
            raise
        status = process.wait()
        if status != 0:
            log.seek(0)
            lines = log.read().decode(errors="replace").strip().splitlines()
            detail = lines[-1] if lines else "no message"
            raise OSError(f"ffmpeg failed writing {path} (exit status {status}): {detail}")


def _changed_box(previous: np.ndarray | None, current: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of the pixels that differ (the whole frame for the first)."""
    if previous is None:
        return 0, 0, current.shape[1], current.shape[0]
    rows = np.flatnonzero((previous != current).any(axis=1))
    if not len(rows):
        return 0, 0, 1, 1  # nothing moved: one unchanged pixel keeps the frame's timing
    cols = np.flatnonzero(
        (previous[rows[0] : rows[-1] + 1] != current[rows[0] : rows[-1] + 1]).any(axis=0)
    )
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def _write_gif(frames: Iterable[np.ndarray], path: Path, fps: int) -> None:
    # One fixed palette (the renderer's colours) for every frame, so that each frame is
    # encoded and written as it comes (Pillow's save(append_images=...) keeps them all);
    # like Pillow, only the box that changed since the previous frame is stored.
    palette = Image.new("P", (1, 1))
    palette.putpalette([int(c) for colour in PALETTE for c in colour] + [0] * (768 - 18))
    duration = round(1000 / fps)
    shape, previous = None, None
    with open(path, "wb") as handle:
        for index, frame in enumerate(frames):
            if shape is None:
                shape = np.shape(frame)
                if len(shape) != 3 or shape[2] != 3:
                    raise ValueError(f"video frame 0: expected (H, W, 3), got shape {shape}")
            image = Image.fromarray(_check_frame(frame, shape, index), "RGB")
            image = image.quantize(palette=palette, dither=0)
            indices = np.asarray(image)
            if index == 0:
                header, _ = GifImagePlugin.getheader(image, info={"loop": 0, "duration": duration})
                handle.writelines(header)
            x0, y0, x1, y1 = _changed_box(previous, indices)
            handle.writelines(
                GifImagePlugin.getdata(
                    image.crop((x0, y0, x1, y1)), offset=(x0, y0), duration=duration, disposal=1
                )
            )
            previous = indices
        if shape is None:
            raise ValueError(f"{path}: no frames to write")
        handle.write(b";")  # the GIF trailer


def write_video(frames: Iterable[np.ndarray], stem: str | Path, fps: int = 20) -> Path:
    """Writes ``stem.mp4`` through ffmpeg when it is on the PATH, else ``stem.gif``.

    ``frames`` (``(H, W, 3)`` uint8, all the same size) is consumed lazily and each frame is
    sent to the encoder before the next is asked for, so memory stays at about one frame
    whatever the length (a generator is the intended input). The GIF uses :data:`PALETTE`;
    other colours are mapped to the nearest of it.

    Returns:
        The file written.

    Raises:
        ValueError: No frames, or a frame of another shape or dtype.
        OSError: ffmpeg failed (its last message is quoted), or the file cannot be written.
    """
    stem = Path(stem)
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        path = stem.with_name(stem.name + ".gif")
        _write_gif(frames, path, fps)
    else:
        path = stem.with_name(stem.name + ".mp4")
        _write_mp4(ffmpeg, frames, path, fps)
    return path
