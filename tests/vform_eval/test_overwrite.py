"""``--overwrite`` never costs a user a file: what is refused, the swap, stale partials.

Every refusal is checked against a tree of unrelated files hashed before and after (every
file under the test's folder, hidden ones included), and the episode is made to fail if it
starts: a refusal must come before any work. The clean-up of what killed runs left touches
only what provably is vform's: folders named like vform's hidden folders but not made by
it (no marker, a name of another form, an aside that is not a marked run folder) survive
byte-identical.
"""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import file_tree as _tree

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_cli import run_cmd
from vform_cli.main import main
from vform_eval import safe_output
from vform_eval.rollout import record_episode
from vform_eval.run_folder import load_run, save_run
from vform_eval.safe_output import (
    MARKER_KEY,
    OutputFolderError,
    check_output_folder,
    check_writable_folder,
    clean_stale,
    staging_folder,
    swap_in,
)
from vform_io import paths
from vform_io.paths import STAGING_MARKER


def _user_files(folder: Path) -> Path:
    """A folder of someone's own files, one of them named like a run-folder file."""
    (folder / "notes").mkdir(parents=True)
    (folder / "thesis.tex").write_text("\\section{Results}\n")
    (folder / "metrics.json").write_text('{"mine": true}\n')
    (folder / "notes" / "data.bin").write_bytes(bytes(range(256)) * 4)
    (folder / ".hidden").write_text("dotfile\n")
    return folder


@pytest.fixture(scope="module")
def record():
    env = vform_env.parallel_env("open", max_steps=5, noise=False)
    return record_episode(env, PotentialFieldPolicy(env), seed=0)


@pytest.fixture()
def no_episode(monkeypatch):
    """Makes `vform run` fail loudly if it ever gets as far as the episode."""

    def started(*args, **kwargs):
        raise AssertionError("the episode started before the output folder was checked")

    monkeypatch.setattr(run_cmd, "record_episode", started)


def _run_args(out: str) -> list[str]:
    return [
        "run",
        "--scenario",
        "open",
        "--policy",
        "pf",
        "--max-steps",
        "3",
        "--quiet",
        "--out",
        out,
    ]


def _refused(capsys, out: str, message: str) -> None:
    code = main([*_run_args(out), "--overwrite"])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and message in err, err
    assert "Traceback" not in err


@pytest.fixture()
def layout(tmp_path, monkeypatch):
    """tmp/home (HOME), tmp/work/user/deep (the current directory), each full of files."""
    home = _user_files(tmp_path / "home")
    monkeypatch.setenv("HOME", str(home))
    user = _user_files(tmp_path / "work" / "user")
    deep = _user_files(user / "deep")
    monkeypatch.chdir(deep)
    _user_files(tmp_path / "other")
    (tmp_path / "a_file.txt").write_text("not a folder\n")
    (tmp_path / "link").symlink_to(tmp_path / "other", target_is_directory=True)
    return tmp_path


@pytest.mark.parametrize(
    ("out", "message"),
    [
        (".", "it is the current directory"),
        ("..", "it is a parent of the current directory"),
        ("../..", "it is a parent of the current directory"),
        ("{tmp}/work", "it is a parent of the current directory"),
        ("{tmp}/work/user/deep/notes/..", "it is the current directory"),
        ("{tmp}/home", "it is the home directory"),
        ("{tmp}", "it is a parent of the"),
        ("{tmp}/link", "it is a symbolic link"),
        ("{tmp}/other", "it is not a vform run folder"),
        ("{tmp}/a_file.txt", "it is a file"),
        ("/", "it is the filesystem root"),
    ],
)
def test_overwrite_refuses_anything_but_a_run_folder(layout, capsys, no_episode, out, message):
    before = _tree(layout)
    _refused(capsys, out.format(tmp=layout), message)
    assert _tree(layout) == before


def test_refusal_without_overwrite_and_symlink_to_a_run_folder(layout, record, capsys, no_episode):
    run = layout / "runs" / "real"
    save_run(record, run)
    (layout / "runs" / "alias").symlink_to(run, target_is_directory=True)
    before = _tree(layout)
    code = main(_run_args(str(run)))
    assert code == 2 and "already exists (pass --overwrite" in capsys.readouterr().err
    _refused(capsys, str(layout / "runs" / "alias"), "symbolic link")
    assert _tree(layout) == before


@pytest.mark.parametrize(
    ("tamper", "message"),
    [
        (lambda f: (f / "my_notes.txt").write_text("mine\n"), "my_notes.txt"),
        (lambda f: (f / "plots").mkdir(), "plots"),
        (lambda f: (f / "meta.json").write_text('{"scenario": "open"}'), "not a vform run"),
        (lambda f: (f / "meta.json").write_text("[1, 2]"), "not a vform run"),
        (lambda f: (f / "meta.json").unlink(), "not a vform run"),
        (
            lambda f: (
                (f / "trajectories.png").unlink()
                or (f / "trajectories.png").symlink_to(f / "run.npz")
            ),
            "trajectories.png",
        ),
    ],
)
def test_a_run_folder_with_someone_elses_files_is_not_replaced(
    tmp_path, record, capsys, no_episode, tamper, message
):
    run = tmp_path / "run"
    save_run(record, run)
    tamper(run)
    before = _tree(tmp_path)
    _refused(capsys, str(run), message)
    with pytest.raises(OutputFolderError, match=re.escape(message)):
        save_run(record, run, overwrite=True)
    assert _tree(tmp_path) == before


def test_replacing_a_run_folder_is_a_swap(tmp_path, record, monkeypatch):
    run = tmp_path / "run"
    save_run(record, run)
    assert json.loads((run / "meta.json").read_text())[MARKER_KEY] == 1
    renames = []
    real_rename = os.rename

    def spy(src, dst):
        renames.append((Path(src).name, Path(dst).name, Path(dst).parent == tmp_path))
        real_rename(src, dst)

    monkeypatch.setattr(safe_output.os, "rename", spy)
    record.meta["seed"] = 12345
    try:
        save_run(record, run, overwrite=True)
    finally:
        record.meta["seed"] = 0
    (old, aside, same_parent), (staging, final, _) = renames
    assert old == "run" and aside.startswith(".run.old-") and same_parent
    assert staging.startswith(".run.partial-") and final == "run"
    assert json.loads((run / "meta.json").read_text())["seed"] == 12345
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # the old one is gone


def test_a_failed_swap_puts_the_old_folder_back(tmp_path, record, monkeypatch):
    run = tmp_path / "run"
    save_run(record, run)
    before = _tree(tmp_path)
    real_rename = os.rename

    def failing(src, dst):
        if Path(src).name.startswith(".run.partial-"):
            raise OSError(errno.EIO, "Input/output error", str(src))
        real_rename(src, dst)

    monkeypatch.setattr(safe_output.os, "rename", failing)
    with pytest.raises(OSError, match="Input/output"):
        save_run(record, run, overwrite=True)
    assert _tree(tmp_path) == before


def test_the_folder_is_checked_again_at_the_swap(tmp_path, record):
    # Someone drops a file into the old run folder while the new episode runs.
    run = tmp_path / "run"
    save_run(record, run)
    out = check_output_folder(run, overwrite=True)
    staging = staging_folder(out)
    (run / "added_meanwhile.txt").write_text("mine\n")
    with pytest.raises(OutputFolderError, match=re.escape("added_meanwhile.txt")):
        swap_in(staging, out, overwrite=True)
    assert (run / "added_meanwhile.txt").read_text() == "mine\n"


def test_a_run_folder_from_before_the_marker_is_recognised(tmp_path, record):
    run = tmp_path / "old"
    save_run(record, run)
    meta = json.loads((run / "meta.json").read_text())
    del meta[MARKER_KEY]  # what releases before the marker wrote
    (run / "meta.json").write_text(json.dumps(meta))
    assert check_output_folder(run, overwrite=True) == run
    save_run(record, run, overwrite=True)
    assert MARKER_KEY in json.loads((run / "meta.json").read_text())
    # The same meta.json beside a run.npz that is not an archive is not ours.
    (run / "meta.json").write_text(json.dumps(meta))
    (run / "run.npz").write_text("my own notes\n")
    with pytest.raises(OutputFolderError, match="not a vform run folder"):
        check_output_folder(run, overwrite=True)


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


ROOT = Path(__file__).resolve().parents[2]


def _fake_partial(parent: Path, name: str, files: dict[str, bytes]) -> Path:
    folder = parent / name
    folder.mkdir()
    for file, data in files.items():
        (folder / file).write_bytes(data)
    return folder


def _partials_of_a_dead_run(parent: Path, names: list[str], files: dict[str, bytes]) -> list[Path]:
    """Staging folders made by staging_folder in a process that then died (killed mid-run)."""
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from vform_eval.safe_output import staging_folder\n"
        "for name in sys.argv[2:]:\n"
        "    staging = staging_folder(Path(sys.argv[1]) / name)\n"
        f"    for file, data in {files!r}.items():\n"
        "        (staging / file).write_bytes(data)\n"
        "    print(staging)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, str(parent), *names],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
        check=True,
    )
    return [Path(line) for line in result.stdout.split()]


def test_staging_folder_is_marked_and_the_marker_never_reaches_the_run(tmp_path, record):
    staging = staging_folder(tmp_path / "run")
    match = re.fullmatch(rf"\.run\.partial-{os.getpid()}-(?P<token>[0-9a-f]{{8}})", staging.name)
    assert match, staging.name
    marker = json.loads((staging / STAGING_MARKER).read_text())
    assert marker == {
        "vform_staging": 1,
        "kind": "partial",
        "pid": os.getpid(),
        "token": match["token"],
    }
    save_run(record, tmp_path / "a")
    save_run(record, tmp_path / "a", overwrite=True)
    assert STAGING_MARKER not in {p.name for p in (tmp_path / "a").iterdir()}
    assert check_output_folder(tmp_path / "a", overwrite=True) == tmp_path / "a"


def test_stale_partials_are_cleaned_only_when_they_are_vforms(tmp_path, record):
    dead, alive = _dead_pid(), os.getpid()
    run_files = {"run.npz": b"PK\x03\x04half", "table2.md": b"# Table 2"}
    # Made by vform (staging_folder, marker first) in a process that is gone.
    ours = _partials_of_a_dead_run(tmp_path, ["run", "other"], run_files)
    ours += _partials_of_a_dead_run(tmp_path, ["cmp"], {})  # killed at once
    assert len(ours) == 3 and all((p / STAGING_MARKER).is_file() for p in ours)
    wrong_token = _partials_of_a_dead_run(tmp_path, ["x"], run_files)[0]
    marker = json.loads((wrong_token / STAGING_MARKER).read_text())
    (wrong_token / STAGING_MARKER).write_text(json.dumps(marker | {"token": "00000000"}))
    linked = _partials_of_a_dead_run(tmp_path, ["y"], {})[0]
    (linked / STAGING_MARKER).rename(tmp_path / "marker_copy")
    (linked / STAGING_MARKER).symlink_to(tmp_path / "marker_copy")
    keep = [
        wrong_token,
        linked,
        # Releases before the marker, or someone's own: names of vform's form, no marker.
        _fake_partial(tmp_path, f".run.partial-{dead}-abcd1234", run_files),
        _fake_partial(tmp_path, f".other.partial-{dead}-zz_9zz9z", {}),
        _fake_partial(tmp_path, ".run.partial-q1w2e3r4", run_files),  # no PID
        _fake_partial(tmp_path, ".notes.partial-20240101", {"table2.md": b"mine\n"}),
        _fake_partial(tmp_path, f".run.partial-{dead}-k1k1k1k1", {"mine.txt": b"mine"}),
        _fake_partial(tmp_path, f".run.partial-{alive}-a1a1a1a1", run_files),  # still running
        _fake_partial(tmp_path, f".run.partial-{dead}-TOOLONGNAME", run_files),
        _fake_partial(tmp_path, ".partial-abcd1234", run_files),
        _fake_partial(tmp_path, "run.partial-abcd1234", run_files),
        _fake_partial(tmp_path, f".run.old-{dead}-0a0a0a0a", run_files),  # an aside, not a run
    ]
    # A marker copied into someone's folder of another name does not make it vform's.
    (keep[-1] / STAGING_MARKER).write_bytes((ours[0] / STAGING_MARKER).read_bytes())
    (tmp_path / f".x.partial-{dead}-ffffffff").write_text("a file, not a folder")
    (tmp_path / f".y.partial-{dead}-eeeeeeee").symlink_to(keep[0], target_is_directory=True)
    kept = {p.name: _tree(p) for p in keep}
    save_run(record, tmp_path / "new")
    assert not any(os.path.lexists(p) for p in ours)
    assert {p.name: _tree(p) for p in keep} == kept
    assert (tmp_path / f".x.partial-{dead}-ffffffff").is_file()
    assert (tmp_path / f".y.partial-{dead}-eeeeeeee").is_symlink()


def test_the_reviewers_partial_and_backups_survive_a_run_beside_them(tmp_path, record, capsys):
    # mkdir res/.notes.partial-20240101; echo mine > .../table2.md; cp -r res/myrun
    # res/.myrun.old-backup01; cp -r res/myrun res/.thesis.old-backup01; vform run ...
    res = tmp_path / "res"
    save_run(record, res / "myrun")
    notes = _fake_partial(res, ".notes.partial-20240101", {"table2.md": b"mine\n"})
    for backup in (".myrun.old-backup01", ".thesis.old-backup01", ".a.old-0123abcd"):
        (res / backup).mkdir()
        for file in (res / "myrun").iterdir():
            (res / backup / file.name).write_bytes(file.read_bytes())
    before = _tree(res)
    argv = ["run", "--scenario", "open", "--policy", "random", "--max-steps", "5", "--quiet"]
    assert main([*argv, "--out", str(res / "other")]) == 0
    assert main([*argv, "--out", str(res / "thesis")]) == 0
    capsys.readouterr()
    after = _tree(res)
    assert {k: v for k, v in after.items() if not k.startswith(("other", "thesis"))} == before
    assert (notes / "table2.md").read_text() == "mine\n"
    # `thesis` is the new run, not the backup renamed back.
    assert json.loads((res / "thesis" / "meta.json").read_text())["policy"] == "random"
    assert sorted(p.name for p in res.iterdir() if not p.name.startswith(".")) == [
        "myrun",
        "other",
        "thesis",
    ]


def test_an_aside_left_by_a_killed_swap_is_restored_or_removed(tmp_path, record):
    dead = _dead_pid()
    for name in ("a", "b", "c"):
        save_run(record, tmp_path / name)
    tree_a = _tree(tmp_path / "a")
    # Killed between the two renames: "a" exists only as its aside -> renamed back.
    os.rename(tmp_path / "a", tmp_path / f".a.old-{dead}-0123abcd")
    # Killed after the swap, while deleting the old one: "b" is in place -> the aside goes.
    os.rename(tmp_path / "c", tmp_path / f".b.old-{dead}-4567cdef")
    assert {p.name for p in clean_stale(tmp_path)} == {"a", f".b.old-{dead}-4567cdef"}
    assert _tree(tmp_path / "a") == tree_a
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]
    # The next save to the parent does the same.
    os.rename(tmp_path / "a", tmp_path / f".a.old-{dead}-0123abcd")
    save_run(record, tmp_path / "d")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "d"]


def test_an_aside_is_touched_only_if_it_is_a_marked_run_folder_of_exact_name(tmp_path, record):
    dead = _dead_pid()
    save_run(record, tmp_path / "src")
    legacy = json.loads((tmp_path / "src" / "meta.json").read_text())
    del legacy[MARKER_KEY]
    names = [
        f".a.old-{dead}-0123ABCD",  # not hex as vform writes it
        f".b.old-{dead}-0123abc",  # 7 digits
        ".c.old-0123abcd",  # no PID
        f".d.old-0{dead}-0123abcd",  # a PID vform does not write
        f".e.old-{dead}-0123abcd",  # a run folder from before the marker
        f".f.old-{dead}-0123abcd",  # with a file of its owner's
    ]
    for name in names:
        (tmp_path / name).mkdir()
        for file in (tmp_path / "src").iterdir():
            (tmp_path / name / file.name).write_bytes(file.read_bytes())
    (tmp_path / names[4] / "meta.json").write_text(json.dumps(legacy))
    (tmp_path / names[5] / "notes.txt").write_text("mine\n")
    before = _tree(tmp_path)
    assert clean_stale(tmp_path) == []
    assert _tree(tmp_path) == before


def test_a_name_too_long_for_its_staging_name_is_refused_before_the_episode(
    tmp_path, capsys, no_episode
):
    before = _tree(tmp_path)
    # Fits the filesystem's 255 bytes, but ".NAME.partial-PID-TOKEN" would not.
    _refused(capsys, str(tmp_path / ("x" * 240)), "give a name of at most")
    _refused(capsys, str(tmp_path / ("y" * 300) / "run"), "more than the")
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("out", ["~/runs/x", "~", "~root/runs/x"])
def test_an_unexpanded_tilde_is_refused(tmp_path, monkeypatch, capsys, no_episode, out):
    monkeypatch.chdir(tmp_path)
    _refused(capsys, out, "which the shell did not expand")
    assert list(tmp_path.iterdir()) == []  # no folder named ~
    with pytest.raises(OutputFolderError, match="did not expand"):
        check_writable_folder(out)
    # A name that merely starts with ~ is a name.
    assert check_output_folder("~no_such_user_here/x") == tmp_path / "~no_such_user_here" / "x"


def test_writability_is_checked_before_the_episode(tmp_path, capsys, no_episode, monkeypatch):
    (tmp_path / "a_file.txt").write_text("x")
    before = _tree(tmp_path)
    # A parent that is a file: refused for root too (chmod-based denial is not, see below).
    code = main(_run_args(str(tmp_path / "a_file.txt" / "deeper" / "run")))
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "is not a folder" in err, err
    # The tests run as root, for whom chmod 0o500 denies nothing: the denial is simulated
    # where vform asks for it, first os.access, then the real probe write.
    real_access = os.access
    monkeypatch.setattr(safe_output.os, "access", lambda path, mode: False)
    code = main(_run_args(str(tmp_path / "new" / "run")))
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "is not writable" in err, err
    monkeypatch.setattr(safe_output.os, "access", real_access)
    for number, text in [(errno.EROFS, "Read-only file system"), (errno.ENOSPC, "No space")]:

        def denied(*args, number=number, **kwargs):
            raise OSError(number, os.strerror(number))

        monkeypatch.setattr(paths.tempfile, "mkstemp", denied)
        code = main(_run_args(str(tmp_path / "run")))
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and text in err, err
    assert _tree(tmp_path) == before


def test_check_writable_folder(tmp_path):
    assert check_writable_folder(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()  # checking creates nothing
    assert check_writable_folder(tmp_path) == tmp_path
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputFolderError, match="is a file"):
        check_writable_folder(tmp_path / "f")
    with pytest.raises(OutputFolderError, match="is not a folder"):
        check_writable_folder(tmp_path / "f" / "g")
    assert [p.name for p in tmp_path.iterdir()] == ["f"]  # no probe file left behind


def test_a_replaced_run_loads_like_the_original(tmp_path, record):
    run = tmp_path / "run"
    save_run(record, run)
    save_run(record, run, overwrite=True)
    loaded = load_run(run)
    assert MARKER_KEY not in loaded.meta  # the marker is the folder's, not the episode's
    assert np.array_equal(loaded.poses, record.poses)
    assert np.array_equal(loaded.extra_obstacles, record.extra_obstacles)
