"""Every failure a user can cause on the command line: one line on stderr, exit status 2 (130
for Ctrl-C), no traceback, and nothing half-written left behind.

The tests run as root here, for whom ``chmod`` denies nothing: permission, read-only and
full-disk failures are raised where vform writes (monkeypatched), and the rest use paths
that fail for root too (a file where a folder must be, a folder where a file must be).
"""

from __future__ import annotations

import errno
import importlib
import json
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import file_tree as _hashes

from vform_cli import plan_cmd, run_cmd
from vform_cli.main import build_parser, main
from vform_eval import run_folder

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--scenario", "open", "--policy", "pf", "--max-steps", "3", "--quiet"]


def _one_line(capsys, code: int, expected: int = 2) -> str:
    err = capsys.readouterr().err.strip()
    assert code == expected, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def _vform(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vform_cli.main", *args],
        capture_output=True,
        text=True,
        cwd=kwargs.pop("cwd", ROOT),
        timeout=300,
        **kwargs,
    )


def test_out_that_is_a_file_in_a_real_process(tmp_path):
    (tmp_path / "taken").write_text("mine\n")
    result = _vform("run", *SHORT, "--out", str(tmp_path / "taken"))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"vform run: error: refusing to write {tmp_path / 'taken'}: it is a file, not a run folder"
    ]
    assert (tmp_path / "taken").read_text() == "mine\n"


def test_report_of_a_missing_folder_in_a_real_process(tmp_path):
    result = _vform("report", str(tmp_path / "nowhere"))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "not found" in result.stderr


RANDOM = ["--scenario", "open", "--policy", "random", "--max-steps", "1000000"]


def test_ctrl_c_during_the_episode(tmp_path):
    # A random policy never reaches the goal: the episode runs until interrupted.
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "vform_cli.main", "run", *RANDOM, "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        # A test runner started in the background (as CI may be) inherits SIGINT ignored, and
        # so would the child, which then rightly keeps ignoring it: give it the default that a
        # terminal gives `vform`, so that Python installs its KeyboardInterrupt handler.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    seen = b""
    while b"step" not in seen:  # the progress bar: the episode is running
        chunk = process.stderr.read1(256)
        assert chunk, "vform run ended before the interrupt"
        seen += chunk
    process.send_signal(signal.SIGINT)
    _, rest = process.communicate(timeout=120)
    assert process.returncode == 130
    lines = rest.decode().replace("\r", "\n").strip().splitlines()
    assert lines[-1] == "vform run: interrupted"
    assert b"Traceback" not in seen + rest
    assert list(tmp_path.iterdir()) == []


def _fail_while_writing(monkeypatch, exc: BaseException) -> None:
    def broken(*args, **kwargs):
        raise exc

    monkeypatch.setattr(run_folder, "plot_errors", broken)


@pytest.mark.parametrize(
    ("exc", "message"),
    [
        (OSError(errno.ENOSPC, "No space left on device", "x.png"), "x.png: No space left"),
        (OSError(errno.EROFS, "Read-only file system", "x.png"), "x.png: Read-only file system"),
        (PermissionError(errno.EACCES, "Permission denied", "x.png"), "x.png: Permission denied"),
        (OSError(errno.EIO, "Input/output error"), "Input/output error"),
    ],
    ids=["full", "read-only", "denied", "io"],
)
def test_a_filesystem_failure_while_writing(tmp_path, capsys, monkeypatch, exc, message):
    _fail_while_writing(monkeypatch, exc)
    err = _one_line(capsys, main(["run", *SHORT, "--out", str(tmp_path / "run")]))
    assert err.startswith("vform run: error: ") and message in err
    assert list(tmp_path.iterdir()) == []  # no folder, no hidden partial


def test_ctrl_c_while_writing_leaves_no_partial(tmp_path, capsys, monkeypatch):
    _fail_while_writing(monkeypatch, KeyboardInterrupt())
    err = _one_line(capsys, main(["run", *SHORT, "--out", str(tmp_path / "run")]), 130)
    assert err == "vform run: interrupted"
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_during_the_episode_via_main(tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_cmd, "record_episode", interrupted)
    _one_line(capsys, main(["run", *SHORT, "--out", str(tmp_path / "a" / "run")]), 130)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("setup", "argv", "message"),
    [
        (
            lambda d: (d / "f").write_text("x"),
            ["run", *SHORT, "--out", "{d}/f"],
            "it is a file, not a run folder",
        ),
        (
            lambda d: (d / "f").write_text("x"),
            ["run", *SHORT, "--out", "{d}/f/run"],
            "{d}/f is not a folder",
        ),
        (lambda d: None, ["report", "{d}/missing"], "{d}/missing/run.npz not found"),
        (
            lambda d: None,
            ["run", "--map", "{d}/none.png", "--start", "1,1", "--goal", "5,5", "--out", "{d}/r"],
            "map file not found",
        ),
        (
            lambda d: (d / "plan.png").mkdir(),
            ["plan", "--scenario", "open", "--out", "{d}/plan.png"],
            "is a folder; --out is the PNG file",
        ),
        (
            lambda d: (d / "p").write_text("x"),
            ["plan", "--scenario", "open", "--out", "{d}/p/plan.png"],
            "{d}/p",
        ),
    ],
    ids=["out-file", "out-under-file", "report-missing", "map-missing", "plan-dir", "plan-file"],
)
def test_bad_paths(tmp_path, capsys, setup, argv, message):
    setup(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    err = _one_line(capsys, main([a.format(d=tmp_path) for a in argv]))
    assert message.format(d=tmp_path) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_report_that_cannot_write_its_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", *SHORT, "--out", str(out)]) == 0
    capsys.readouterr()
    (out / "metrics.json").unlink()
    (out / "metrics.json").mkdir()  # a folder where the report must write a file
    err = _one_line(capsys, main(["report", str(out), "--no-figures"]))
    assert "its metrics.json is a symbolic link or not a regular file" in err


def _env_of(argv: list[str]):
    return run_cmd.build_env(build_parser().parse_args(["run", "--out", "unused", *argv]))


@pytest.mark.parametrize("scenario", ["open", "paper"])
def test_set_num_robots_is_the_same_as_robots(scenario):
    by_flag = _env_of(["--scenario", scenario, "--robots", "9"])
    by_set = _env_of(["--scenario", scenario, "--set", "num_robots=9"])
    for env in (by_flag, by_set):
        assert env.formation.num_robots == 9 == env.scenario.formation.num_robots
    assert by_flag.scenario.content_hash() == by_set.scenario.content_hash()
    assert by_flag.grid.shape == by_set.grid.shape
    assert np.array_equal(by_flag.start_poses, by_set.start_poses)
    assert by_flag.config == by_set.config


def test_formation_options_reach_a_user_map(tmp_path):
    grid = np.zeros((60, 80), dtype=bool)
    np.save(tmp_path / "m.npy", grid)
    env = _env_of(
        [
            *("--map", str(tmp_path / "m.npy"), "--start", "10,30", "--goal", "70,30"),
            *("--set", "num_robots=7", "--set", "spacing=2.5"),
        ]
    )
    assert env.scenario.formation.num_robots == 7 == env.formation.num_robots
    assert env.scenario.formation.spacing == 2.5


def test_set_num_robots_run_equals_robots_run(tmp_path, capsys):
    # open's map grows with the formation: a scenario built for 5 would not fit 30 robots.
    for name, flag in (("flag", ["--robots", "30"]), ("set", ["--set", "num_robots=30"])):
        assert main(["run", *SHORT, *flag, "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    with np.load(tmp_path / "flag" / "run.npz") as a, np.load(tmp_path / "set" / "run.npz") as b:
        assert a["poses"].shape == (4, 30, 3)
        for key in ("poses", "targets", "commands", "grid", "reference"):
            assert np.array_equal(a[key], b[key]), key
    meta = [json.loads((tmp_path / n / "meta.json").read_text()) for n in ("flag", "set")]
    assert meta[0]["num_robots"] == meta[1]["num_robots"] == 30
    assert meta[0]["content_hash"] == meta[1]["content_hash"]
    _one_line(
        capsys,
        main(
            [
                "run",
                *SHORT,
                "--robots",
                "3",
                "--set",
                "num_robots=3",
                "--out",
                str(tmp_path / "twice"),
            ]
        ),
    )


@pytest.mark.parametrize("flag", [[], ["--allow-mismatch"]])
def test_allow_mismatch_reaches_make_policy(tmp_path, capsys, monkeypatch, flag):
    seen = {}

    def spy(spec, env, **kwargs):
        seen.update(kwargs)
        raise ValueError("stop here")

    monkeypatch.setattr(run_cmd, "make_policy", spy)
    _one_line(capsys, main(["run", *SHORT, *flag, "--out", str(tmp_path / "r")]))
    assert seen["allow_mismatch"] is bool(flag)


def test_messages_with_line_breaks_stay_on_one_line(tmp_path, capsys, monkeypatch):
    def multi(*args, **kwargs):
        raise ValueError("first line\n  second line\n")

    monkeypatch.setattr(run_cmd, "make_policy", multi)
    err = _one_line(capsys, main(["run", *SHORT, "--out", str(tmp_path / "r")]))
    assert err == "vform run: error: first line; second line"


PLAN = ["plan", "--scenario", "open", "--out"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plan_never_writes_through_a_symlink(tmp_path, capsys):
    # echo precious > photo.png; ln -s $PWD/photo.png lnk.png; vform plan ... --out lnk.png
    (tmp_path / "photo.png").write_text("precious\n")
    (tmp_path / "lnk.png").symlink_to(tmp_path / "photo.png")
    before = _hashes(tmp_path)
    for extra in ([], ["--overwrite"]):
        err = _one_line(capsys, main([*PLAN, str(tmp_path / "lnk.png"), *extra]))
        assert "it is a symbolic link" in err, err
    assert _hashes(tmp_path) == before


def test_plan_replaces_an_existing_file_only_with_overwrite(tmp_path, capsys):
    out = tmp_path / "plan.png"
    out.write_text("my own figure\n")
    before = _hashes(tmp_path)
    err = _one_line(capsys, main([*PLAN, str(out)]))
    assert "already exists (pass --overwrite" in err, err
    assert _hashes(tmp_path) == before
    assert main([*PLAN, str(out), "--overwrite"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    assert out.read_bytes().startswith(PNG_MAGIC)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask  # not a private temp file's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png"]


@pytest.mark.parametrize("name", ["afile", "plan.jpg", "plan.png.txt"])
def test_plan_needs_a_png_name(tmp_path, capsys, name):
    # `--out afile` printed "wrote afile" while matplotlib wrote afile.png.
    err = _one_line(capsys, main([*PLAN, str(tmp_path / name)]))
    assert "ending in .png" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("exc", "code"),
    [(KeyboardInterrupt(), 130), (OSError(errno.ENOSPC, "No space left on device"), 2)],
    ids=["ctrl-c", "disk-full"],
)
def test_an_interrupted_plan_leaves_no_half_file(tmp_path, capsys, monkeypatch, exc, code):
    out = tmp_path / "plan.png"
    out.write_bytes(PNG_MAGIC + b"the figure of yesterday")
    before = _hashes(tmp_path)

    def half(path, *args, **kwargs):
        Path(path).write_bytes(PNG_MAGIC + b"half")
        raise exc

    monkeypatch.setattr(plan_cmd, "plot_plan", half)
    _one_line(capsys, main([*PLAN, str(out), "--overwrite"]), code)
    assert _hashes(tmp_path) == before
    out.unlink()
    _one_line(capsys, main([*PLAN, str(out)]), code)
    assert list(tmp_path.iterdir()) == []


def test_plan_refuses_an_unexpanded_tilde(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = _one_line(capsys, main([*PLAN, "~/figures/plan.png"]))
    assert "the shell did not expand" in err, err
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_while_the_subcommands_load_is_one_line(capsys, monkeypatch):
    # The subcommands' imports (numpy, numba, pymunk, ...) take the first second or two of
    # every command: an interrupt then is caught like one during the work.
    def interrupted(name, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib, "import_module", interrupted)
    err = _one_line(capsys, main(["compare", "--suite", "smoke", "--out", "unused"]), 130)
    assert err == "vform: interrupted"


def test_a_ctrl_c_inside_a_physics_callback_is_given_again_not_lost(monkeypatch):
    # cffi prints and swallows an exception raised in a C callback (pymunk's collision
    # handlers): the interrupt there is deferred, not raised.
    from types import SimpleNamespace

    from vform_cli import main as program

    started = []

    class Timer:
        def __init__(self, delay, function, args):
            self.call = (delay, function, args)

        def start(self):
            started.append(self.call)

    monkeypatch.setattr(program.threading, "Timer", Timer)

    def frame(filename, back=None):
        return SimpleNamespace(f_code=SimpleNamespace(co_filename=filename), f_back=back)

    inside = frame("/x/vform_env/world.py", frame("/site-packages/pymunk/_callbacks.py"))
    assert program._interrupt(signal.SIGINT, inside) is None
    assert started == [(program._RETRY_S, os.kill, (os.getpid(), signal.SIGINT))]
    with pytest.raises(KeyboardInterrupt):
        program._interrupt(signal.SIGINT, frame("/x/vform_env/env.py", frame("/x/run_cmd.py")))
    assert len(started) == 1
