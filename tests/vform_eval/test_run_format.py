"""What a run folder holds, read back and written out.

A damaged or inconsistent ``run.npz`` gives a ``RunFormatError`` naming the file and the
fault: one family of damage per case (unreadable archives, missing arrays, wrong shapes or
types, values no episode can have), through :func:`load_run` and through ``vform report``.
The video is streamed to its encoder, never held (ffmpeg is not installed here: a stand-in
executable on the PATH plays it).
"""

from __future__ import annotations

import dataclasses
import io
import re
import shutil
import struct
import sys
import weakref
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_cli.main import main
from vform_env import render
from vform_eval import run_folder, video
from vform_eval.record import EpisodeRecord, RunFormatError
from vform_eval.rollout import record_episode
from vform_eval.run_folder import load_run, save_run


@pytest.fixture(scope="module")
def record():
    env = vform_env.parallel_env("cluttered", max_steps=8, noise=False)
    return record_episode(env, PotentialFieldPolicy(env), seed=0)


@pytest.fixture(scope="module")
def good_run(tmp_path_factory, record):
    out = tmp_path_factory.mktemp("format") / "run"
    save_run(record, out)
    return out


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "run.npz") as data:
        return {key: data[key] for key in data.files}


def _copy(good_run: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "damaged"
    folder.mkdir()
    shutil.copy(good_run / "meta.json", folder / "meta.json")
    return folder


def _member_data_offset(raw: bytes, member: str) -> tuple[int, int]:
    """Where ``member``'s compressed bytes start in the archive, and how many there are."""
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        info = archive.getinfo(member)
    # Local file header: 30 fixed bytes, then the name and the (local) extra field.
    name_length, extra_length = struct.unpack(
        "<HH", raw[info.header_offset + 26 : info.header_offset + 30]
    )
    return info.header_offset + 30 + name_length + extra_length, info.compress_size


def _flip_inside(raw: bytes, member: str) -> bytes:
    start, size = _member_data_offset(raw, member)
    damaged = bytearray(raw)
    damaged[start + size // 2] ^= 0x55
    return bytes(damaged)


def _pickled(raw: bytes) -> bytes:
    arrays = dict(np.load(io.BytesIO(raw)))
    arrays["agents"] = np.array([{"name": "robot_0"}], dtype=object)  # needs pickle to load
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("damage", "fault"),
    [
        (lambda raw: b"", "not a readable run.npz"),
        (lambda raw: raw[: len(raw) // 2], "not a readable run.npz"),
        (lambda raw: raw[:100], "not a readable run.npz"),
        (lambda raw: _flip_inside(raw, "poses.npy"), "not a readable run.npz"),
        (lambda raw: _flip_inside(raw, "t.npy"), "not a readable run.npz"),
        (lambda raw: b"just some text, not an archive\n", "not a readable run.npz"),
        (_pickled, "not a readable run.npz"),
    ],
    ids=["empty", "truncated-half", "truncated-header", "flip-poses", "flip-t", "text", "pickle"],
)
def test_an_unreadable_archive(good_run, tmp_path, damage, fault):
    folder = _copy(good_run, tmp_path)
    (folder / "run.npz").write_bytes(damage((good_run / "run.npz").read_bytes()))
    with pytest.raises(RunFormatError, match=re.escape(fault)) as caught:
        load_run(folder)
    assert str(folder / "run.npz") in str(caught.value)


def _set(key, value):
    def change(arrays):
        arrays[key] = value(arrays[key]) if callable(value) else value
        return arrays

    return change


def _at(key, index, value):
    def change(arrays):
        array = arrays[key].copy()
        array[index] = value
        arrays[key] = array
        return arrays

    return change


def _drop(*keys):
    def change(arrays):
        for key in keys:
            del arrays[key]
        return arrays

    return change


def _solver(arrays):
    # What a DMPC run stores: a real solve time for every robot and step.
    arrays["solve_time"] = np.full_like(arrays["solve_time"], 1e-4)
    return arrays


BAD_RECORDS = {
    "missing-poses": (_drop("poses"), "missing array(s) 'poses'"),
    "missing-several": (_drop("t", "extra_obstacles"), "missing array(s) 'extra_obstacles', 't'"),
    "missing-extra": (_drop("extra_obstacles"), "'extra_obstacles'"),
    "missing-grid": (_drop("resolution"), "'resolution'"),
    "short-poses": (_set("poses", lambda a: a[:-1]), "poses has shape (8, 5, 3)"),
    "flat-poses": (_set("poses", lambda a: a.reshape(len(a), -1)), "poses has shape"),
    "commands-2d": (_set("commands", lambda a: a[..., :2]), "commands has shape"),
    "targets-robots": (_set("targets", lambda a: a[:, :4]), "targets has shape"),
    "reference": (_set("reference", lambda a: a[:, :2]), "reference has shape"),
    "solve-shape": (_set("solve_time", lambda a: a.T), "solve_time has shape"),
    "t-2d": (_set("t", lambda a: a[:, None]), "t has shape"),
    "t-empty": (_set("t", np.zeros(0)), "t is empty"),
    "agents-2d": (_set("agents", lambda a: a[None]), "agents must be a list of names"),
    "agents-numbers": (_set("agents", np.arange(5)), "agents must be a list of names"),
    "agents-twice": (_set("agents", np.array(["r"] * 5)), "agents must be distinct"),
    "layer": (_set("layer", lambda a: a[:3]), "layer has shape"),
    "goal": (_set("goal", np.zeros(3)), "goal has shape"),
    "nan-pose": (_at("poses", (3, 1, 0), np.nan), "poses is not finite at index (3, 1, 0)"),
    "inf-measured": (_at("measured", (0, 0, 2), np.inf), "measured is not finite"),
    "nan-target": (_at("targets", (2, 4, 1), np.nan), "targets is not finite"),
    "nan-time": (_at("t", 4, np.nan), "t is not finite"),
    "nan-solve": (lambda a: _at("solve_time", (2, 3), np.nan)(_solver(a)), "solve_time"),
    "negative-solve": (lambda a: _at("solve_time", (0, 0), -1.0)(_solver(a)), "solve_time is"),
    "nan-cycle": (_at("cycle_time", 1, np.nan), "cycle_time is not finite"),
    "negative-act": (_at("act_time", 1, -0.5), "act_time is negative"),
    "negative-collisions": (_at("collisions", (2, 1), -1), "collisions is negative"),
    "float-collisions": (_set("collisions", lambda a: a + 0.5), "collisions must hold integers"),
    "negative-iterations": (_at("iterations", (0, 1), -3), "iterations is negative"),
    "t-repeats": (_at("t", 5, 0.4), "t is not increasing: t[5] = 0.4 after t[4] = 0.4"),
    "t-backwards": (_set("t", lambda a: a[::-1].copy()), "t is not increasing"),
    "text-poses": (_set("poses", lambda a: a.astype(str)), "poses must hold real numbers"),
    "complex-poses": (_set("poses", lambda a: a + 0j), "poses must hold real numbers"),
    "leader-range": (_set("leader", np.int64(7)), "leader must be an index in [0, 4]"),
    "leader-float": (_set("leader", np.float64(2.0)), "leader must be a single int, got 2.0"),
    "radius-array": (_set("robot_radius", np.ones(3)), "robot_radius must be a single float"),
    "radius-zero": (_set("robot_radius", np.float64(0.0)), "robot_radius must be a finite"),
    "tolerance-nan": (_set("goal_tolerance", np.float64(np.nan)), "goal_tolerance"),
    "duration": (_set("reference_duration", np.float64(-1.0)), "reference_duration"),
    "terminated": (_set("terminated", np.int64(3)), "terminated must be a single bool"),
    "grid-3d": (_set("grid", lambda a: a[None]), "grid: occupancy must be"),
    "grid-values": (_set("grid", lambda a: a * 7), "grid must be a bool array"),
    "resolution": (_set("resolution", np.float64(-1.0)), "grid: resolution"),
    "origin": (_set("origin", np.zeros(3)), "origin has shape"),
    "extra-shape": (_set("extra_obstacles", np.zeros((2, 3), dtype=np.int64)), "extra_obstacles"),
    "extra-float": (
        _set("extra_obstacles", np.zeros((1, 4))),
        "extra_obstacles must hold integers",
    ),
}


@pytest.mark.parametrize(("damage", "fault"), BAD_RECORDS.values(), ids=BAD_RECORDS.keys())
def test_an_inconsistent_record(good_run, tmp_path, damage, fault):
    folder = _copy(good_run, tmp_path)
    np.savez_compressed(folder / "run.npz", **damage(_arrays(good_run)))
    with pytest.raises(RunFormatError, match=re.escape(fault)) as caught:
        load_run(folder)
    message = str(caught.value)
    assert message.startswith(f"{folder / 'run.npz'}: ") and "\n" not in message


def test_solve_times_all_nan_or_all_real_are_both_valid(good_run, tmp_path, record):
    # A policy without a solver stores NaN everywhere (record_episode); the DMPC, reals.
    assert np.isnan(record.solve_time).all()
    assert np.isnan(load_run(good_run).solve_time).all()
    folder = _copy(good_run, tmp_path)
    np.savez_compressed(folder / "run.npz", **_solver(_arrays(good_run)))
    assert (load_run(folder).solve_time == 1e-4).all()


@pytest.mark.parametrize(
    ("text", "fault"),
    [("{not json", "not valid JSON"), ("[1, 2]", "expected a JSON object"), (b"\xff\xfe", "JSON")],
)
def test_a_bad_meta_json(good_run, tmp_path, text, fault):
    folder = _copy(good_run, tmp_path)
    shutil.copy(good_run / "run.npz", folder / "run.npz")
    path = folder / "meta.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(RunFormatError, match=re.escape(fault)) as caught:
        load_run(folder)
    assert str(path) in str(caught.value)


@pytest.mark.parametrize(
    ("change", "fault"),
    [
        (lambda r: {"poses": r.poses[:-1]}, "poses has shape"),
        (lambda r: {"commands": r.commands[:, :, :2]}, "commands has shape"),
        (lambda r: {"collisions": -r.collisions - 1}, "collisions is negative"),
        (lambda r: {"t": r.t[::-1]}, "t is not increasing"),
        (lambda r: {"agents": "robot_0"}, "agents must be a list of names"),
        (lambda r: {"grid": r.grid.occupancy}, "grid must be a GridMap"),
    ],
)
def test_a_record_built_from_bad_arrays_is_refused(record, change, fault):
    with pytest.raises(RunFormatError, match=re.escape(fault)):
        dataclasses.replace(record, **change(record))


def test_report_on_damaged_runs_is_one_line_exit_2(good_run, tmp_path, capsys):
    raw = (good_run / "run.npz").read_bytes()
    for name, data in {
        "empty": b"",
        "cut": raw[:-200],
        "flip": _flip_inside(raw, "poses.npy"),
    }.items():
        folder = tmp_path / name
        folder.mkdir()
        (folder / "run.npz").write_bytes(data)
        # Not a run folder of vform's (no meta.json): read only for a report elsewhere.
        out = tmp_path / f"{name}-report"
        assert main(["report", str(folder), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(folder / "run.npz") in err, err
        assert "not a readable run.npz" in err
        assert not (folder / "metrics.json").exists() and not out.exists()
    folder = _copy(good_run, tmp_path)
    np.savez_compressed(folder / "run.npz", **_at("poses", (1, 2, 0), np.nan)(_arrays(good_run)))
    assert main(["report", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    where = folder / "run.npz"
    assert err == f"vform report: error: {where}: poses is not finite at index (1, 2, 0) (nan)"
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "not found" in capsys.readouterr().err


def test_the_good_run_reloads_unchanged(good_run, record):
    loaded = load_run(good_run)
    assert isinstance(loaded, EpisodeRecord) and loaded.extra_obstacles.dtype.kind == "i"
    for key, value in record.arrays().items():
        assert np.array_equal(value, loaded.arrays()[key], equal_nan=value.dtype.kind == "f"), key


def _stub_ffmpeg(folder: Path, body: str) -> Path:
    """A stand-in ffmpeg (none is installed here) on a PATH of its own."""
    folder.mkdir()
    fake = folder / "ffmpeg"
    fake.write_text(f"#!{sys.executable}\nimport sys\nargs = sys.argv[1:]\n{body}")
    fake.chmod(0o755)
    return folder


def _frame(k: int) -> np.ndarray:
    """Frame ``k``: a robot-coloured block moving over the free colour, still every 3rd."""
    frame = np.empty((30, 40, 3), dtype=np.uint8)
    frame[:] = render.PALETTE[0]
    x = (k - k // 3) % 35
    frame[10:14, x : x + 4] = render.PALETTE[4]
    frame[0, 0] = render.PALETTE[k % len(render.PALETTE)] if k % 50 == 0 else render.PALETTE[0]
    return frame


def _tracked_frames(count: int, alive: list, peak: list):
    """Frames made on demand; ``peak[0]`` is the most of them alive at any request."""
    for k in range(count):
        peak[0] = max(peak[0], sum(ref() is not None for ref in alive))
        frame = _frame(k)
        alive.append(weakref.ref(frame))
        yield frame


@pytest.mark.parametrize("encoder", ["gif", "mp4"])
def test_video_frames_are_streamed_not_held(tmp_path, monkeypatch, encoder):
    if encoder == "mp4":
        path = _stub_ffmpeg(
            tmp_path / "bin",
            "w, h = map(int, args[args.index('-s') + 1].split('x'))\n"
            "n = 0\n"
            "while sys.stdin.buffer.read(w * h * 3):\n"
            "    n += 1\n"
            "open(args[-1], 'w').write(str(n))\n",
        )
    else:
        path = tmp_path / "empty"  # no ffmpeg on this PATH
        path.mkdir()
    monkeypatch.setenv("PATH", str(path))
    alive, peak = [], [0]
    written = video.write_video(_tracked_frames(200, alive, peak), tmp_path / "v", fps=20)
    assert written.name == f"v.{encoder}"
    assert len(alive) == 200 and peak[0] <= 2  # the frame being encoded and the one before
    if encoder == "mp4":
        assert written.read_text() == "200"
        return
    with Image.open(written) as gif:
        assert gif.n_frames == 200 and gif.info["loop"] == 0 and gif.info["duration"] == 50
        for k in range(200):  # only the box that changed is stored: decode every frame
            gif.seek(k)
            assert np.array_equal(np.asarray(gif.convert("RGB")), _frame(k)), k


def test_a_failing_encoder_is_one_error_and_leaves_no_folder(tmp_path, monkeypatch, good_run):
    path = _stub_ffmpeg(
        tmp_path / "bin",
        "sys.stdin.buffer.read(10)\nsys.stderr.write('Unknown encoder libx264\\n')\nsys.exit(1)\n",
    )
    monkeypatch.setenv("PATH", str(path))
    record = run_folder.load_run(good_run)
    with pytest.raises(
        OSError,
        match=r"ffmpeg failed writing .*animation\.mp4 \(exit status 1\): Unknown encoder libx264",
    ):
        run_folder.save_run(record, tmp_path / "run", video=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bin"]
