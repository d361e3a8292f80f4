"""Videos of recorded runs (``vform run --video``), streamed: each frame is rendered when
the encoder asks for it and handed on at once (to ffmpeg's stdin for an mp4; as one GIF
frame of the renderer's fixed palette otherwise), so a long run never sits in memory as a
video.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from PIL import GifImagePlugin, Image

from vform_env.render import PALETTE, Renderer
from vform_eval.record import EpisodeRecord

__all__ = ["run_frames", "write_run_video", "write_video"]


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
    palette.putpalette(
        [int(c) for colour in PALETTE for c in colour] + [0] * (768 - 3 * len(PALETTE))
    )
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


def run_frames(record: EpisodeRecord, every: int = 5) -> Iterator[np.ndarray]:
    """The frames of a recorded run, every ``every``-th step, rendered one at a time: the
    moving obstacles where they were, a failed robot grey from its failure on (not drawn
    once it was removed from the world)."""
    renderer = Renderer(record.grid, record.reference[:, :2], max_pixels=600)
    failed_at = np.asarray(record.failed_at)
    removed = np.asarray(record.failure_mode) == "remove"
    for k in range(0, len(record.poses), every):
        failed = (failed_at >= 0) & (failed_at <= k)
        yield renderer.frame(
            record.poses[k],
            record.targets[k],
            record.robot_radius,
            moving=record.moving_obstacles[k],
            moving_radius=record.moving_obstacle_radius,
            failed=failed,
            hidden=failed & removed,
        )


def write_run_video(stem: str | Path, record: EpisodeRecord, every: int = 5) -> Path:
    """``STEM.mp4`` when ffmpeg is on the PATH, else ``STEM.gif``: every 5th step at 20
    frames per second (ten times real time)."""
    return write_video(run_frames(record, every), stem, fps=20)
