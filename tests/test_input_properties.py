"""Hypothesis at the edges: for any generated input, the moving-obstacle parser, the failure
spec, the seed and grid parsers of the command line and ``vform report``'s loader either
accept it or refuse it with one line of ``ValueError`` (argparse's ``ArgumentTypeError``
for the flags), never another exception, a hang or a write outside the output folder."""

from __future__ import annotations

import argparse
import io

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import vform_env
from baselines.classic import PotentialFieldPolicy
from vform_cli.sweep_cmd import grid_axis, seed_list
from vform_env.config import failure_strings
from vform_env.moving import load_moving, parse_moving
from vform_eval.record import RunFormatError
from vform_eval.rollout import record_episode
from vform_eval.run_folder import load_run, save_run

# Scalars a YAML or JSON file can hold, and nested lists and maps of them.
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(st.text(max_size=6), st.integers(-3, 3)), inner, max_size=4),
    ),
    max_leaves=20,
)
_FIELDS = st.fixed_dictionaries(
    {},
    optional={
        "radius": _SCALARS,
        "speed": _SCALARS,
        "waypoints": _VALUES,
        "mode": st.one_of(st.sampled_from(["bounce", "loop", "once"]), _SCALARS),
        "start_delay": _SCALARS,
    },
)


def _one_line(exc: BaseException) -> None:
    assert "\n" not in str(exc), str(exc)


@settings(max_examples=300, deadline=None)
@given(st.one_of(_VALUES, st.lists(_FIELDS, max_size=4), st.fixed_dictionaries(
    {"moving_obstacles": st.lists(_FIELDS, max_size=3)})))  # fmt: skip
def test_any_moving_obstacle_data_parses_or_is_one_line(data):
    try:
        obstacles = parse_moving(data, "f.yaml")
    except ValueError as exc:
        _one_line(exc)
    else:
        for obstacle in obstacles:
            assert np.isfinite(obstacle.waypoints).all() and obstacle.radius > 0


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.text(max_size=200))
def test_any_moving_file_text_loads_or_is_one_line(tmp_path, text):
    path = tmp_path / "moving.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_moving(path)
    except ValueError as exc:
        _one_line(exc)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=40), st.lists(st.text(max_size=20), max_size=3), _SCALARS))
def test_any_failure_spec_is_accepted_in_form_or_one_line(value):
    try:
        entries = failure_strings(value)
    except ValueError as exc:
        _one_line(exc)
    else:
        for entry in entries:
            assert entry.isascii() and entry.startswith("robot_")


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="0123456789-,  x", max_size=30))
def test_any_seed_list_parses_or_is_one_line(text):
    try:
        seeds = seed_list(text)
    except argparse.ArgumentTypeError as exc:
        _one_line(exc)
    else:
        assert len(seeds) == len(set(seeds)) and all(s >= 0 for s in seeds)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_any_grid_axis_parses_or_is_one_line(text):
    try:
        key, values = grid_axis(text)
    except argparse.ArgumentTypeError as exc:
        _one_line(exc)
    else:
        assert key and values


@pytest.fixture(scope="module")
def good_npz(tmp_path_factory) -> bytes:
    env = vform_env.parallel_env("open", max_steps=5, noise=False)
    out = tmp_path_factory.mktemp("prop") / "run"
    save_run(record_episode(env, PotentialFieldPolicy(env), seed=0), out, figures=False)
    return (out / "run.npz").read_bytes()


def _rewritten(raw: bytes, key: str, value) -> bytes:
    arrays = dict(np.load(io.BytesIO(raw)))
    arrays[key] = np.asarray(value)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.sampled_from(["poses", "t", "solve_time", "grid", "goal", "collisions", "leader"]),
    st.one_of(_SCALARS, st.lists(st.floats(), max_size=5)),
    st.integers(min_value=0, max_value=10**6),
    st.booleans(),
)
def test_any_damaged_run_npz_loads_or_is_one_line(tmp_path, good_npz, key, value, where, flip):
    folder = tmp_path / "run"
    folder.mkdir(exist_ok=True)
    try:
        raw = _rewritten(good_npz, key, value)
    except (ValueError, TypeError):
        raw = good_npz
    if flip:
        damaged = bytearray(raw)
        damaged[where % len(damaged)] ^= 0x5A
        raw = bytes(damaged)
    (folder / "run.npz").write_bytes(raw)
    try:
        load_run(folder)
    except RunFormatError as exc:
        _one_line(exc)
    assert sorted(p.name for p in folder.iterdir()) == ["run.npz"]  # reading writes nothing


def test_the_parsers_accept_what_is_valid(tmp_path, good_npz):
    """The properties above are not vacuous: a valid input of each kind is accepted."""
    assert len(parse_moving([{"radius": 1, "speed": 1, "waypoints": [[0, 0]]}])) == 1
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump([{"radius": 1, "speed": 1, "waypoints": [[0, 0], [2, 1]]}]))
    assert len(load_moving(path)) == 1
    assert failure_strings("robot_1@2:stop") == ("robot_1@2:stop",)
    assert seed_list("0-2,5") == [0, 1, 2, 5]
    assert grid_axis("noise=true,false") == ("noise", [True, False])
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.npz").write_bytes(good_npz)
    assert load_run(tmp_path / "run").poses.shape[1] == 5
