"""Every bad input on the command line is one line on stderr and exit status 2: argparse's own
errors, repeated keys, sizes too large to allocate, and memory the machine does not have."""

from __future__ import annotations

import pytest
from support import one_line as _one_line

from vform_cli import run_cmd
from vform_cli.main import main


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "--max-steps", "abc", "--out", "x"], "vform run: error: argument --max-steps"),
        (["run"], "the following arguments are required: --out"),
        (["bogus"], "invalid choice: 'bogus'"),
        (["compare", "--episodes", "0", "--out", "x"], "argument --episodes"),
        (["train", "--algo", "dqn", "--out", "x"], "argument --algo"),
    ],
)
def test_argparse_errors_are_one_line(capsys, argv, expected):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    _one_line(capsys, exit_.value.code, expected)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--scenario", "open", "--max-steps", "3", "--set", "v_max=1", "--set", "v_max=2"],
        [
            "compare",
            "--suite",
            "smoke",
            "--policy",
            "pf",
            "--set",
            "noise=true",
            "--set",
            "noise=false",
        ],
    ],
)
def test_a_key_given_twice_is_refused_not_last_wins(capsys, tmp_path, argv):
    expected = "--set v_max" if argv[0] == "run" else "--set noise"
    _one_line(capsys, main([*argv, "--out", str(tmp_path / "o")]), expected)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("hp", "expected"),
    [
        ("buffer_size=1e13", "buffer_size"),
        ("n_steps=100000000000000", "n_steps"),
        ("policy_kwargs={'net_arch':[100000000000]}", "net_arch"),
    ],
)
def test_sizes_that_cannot_be_allocated_are_refused_before_training(capsys, tmp_path, hp, expected):
    algo = "sac" if "buffer" in hp else "ppo"
    argv = ["train", "--algo", algo, "--scenario", "open", "--timesteps", "100", "--hp", hp]
    _one_line(capsys, main([*argv, "--out", str(tmp_path / "t")]), expected)
    assert not (tmp_path / "t").exists()


def test_a_formation_too_wide_for_any_map_is_refused_before_allocating(capsys, tmp_path):
    argv = ["run", "--scenario", "open", "--set", "spacing=1e6", "--max-steps", "3"]
    _one_line(capsys, main([*argv, "--out", str(tmp_path / "r")]), "over the map size limit")


def test_memory_the_machine_lacks_is_one_line(capsys, tmp_path, monkeypatch):
    def huge(*args, **kwargs):
        raise MemoryError("Unable to allocate 1.56 PiB for an array with shape (10**13,)")

    monkeypatch.setattr(run_cmd, "record_episode", huge)
    argv = ["run", "--scenario", "open", "--max-steps", "3", "--out", str(tmp_path / "r")]
    _one_line(capsys, main(argv), "Unable to allocate 1.56 PiB")
    assert not (tmp_path / "r").exists()
