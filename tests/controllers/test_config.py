"""DMPCConfig: Table 1 defaults, strict overrides, validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controllers import DMPCConfig
from controllers.config import PARAM_NAMES


def test_defaults_are_table_1():
    cfg = DMPCConfig()
    assert cfg.horizon == 5
    assert cfg.dt == 0.1
    assert cfg.formation_weight == 50.0
    assert cfg.formation_heading_weight == 30.0
    assert cfg.consensus_distance_weight == 50.0
    assert cfg.consensus_heading_weight == 30.0
    assert cfg.effort_weight == 0.1
    assert cfg.terminal_weight == (20.0, 20.0, 2.0)
    assert cfg.obstacle_radius == 2.5
    assert cfg.safety_radius == cfg.obstacle_radius + 1.5
    assert cfg.obstacle_filter_radius == 6.0
    assert cfg.max_obstacles == 60
    assert cfg.barrier_weight == 8.0
    assert cfg.collision_cost == 1e6
    assert cfg.rho_clip == 1e-9
    assert cfg.v_max == 1.0
    assert cfg.w_max == math.pi / 4
    assert cfg.max_iterations == 5
    assert cfg.optimality_tolerance == 5e-3
    assert cfg.step_tolerance == 1e-4
    assert (cfg.solver, cfg.hessian) == ("sqp", "bfgs")
    assert cfg.second_layer_formation == "virtual_leader"
    assert cfg.consensus_neighbours == "in"


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DMPCConfig().horizon = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    "build",
    [
        lambda: DMPCConfig().replace(horizen=4),
        lambda: DMPCConfig.from_dict({"horizon": 4, "horizen": 4}),
    ],
)
def test_unknown_key_raises_naming_it_and_listing_valid_keys(build):
    with pytest.raises(ValueError, match="horizen") as info:
        build()
    assert "safety_radius" in str(info.value)


def test_replace_and_round_trip():
    cfg = DMPCConfig().replace(horizon=8, solver="slsqp")
    assert (cfg.horizon, cfg.solver) == (8, "slsqp")
    assert DMPCConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("safety_radius", 2.5),
        ("safety_radius", 2.0),
        ("horizon", 0),
        ("horizon", 2.5),
        ("horizon", True),
        ("max_iterations", 0),
        ("formation_weight", -1.0),
        ("consensus_heading_weight", -0.1),
        ("effort_weight", -1e-3),
        ("barrier_weight", float("nan")),
        ("terminal_weight", (1.0, 2.0)),
        ("terminal_weight", (1.0, -2.0, 3.0)),
        ("dt", 0.0),
        ("v_max", -1.0),
        ("rho_clip", 0.0),
        ("rho_clip", 0.6),
        ("barrier_smoothing_rho", 1e-12),
        ("solver", "fmincon"),
        ("hessian", "sr1"),
        ("second_layer_formation", "literal"),
        ("consensus_neighbours", "out"),
    ],
)
def test_invalid_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field.split("[")[0]):
        DMPCConfig().replace(**{field: value})


def test_bounds_are_the_input_box():
    cfg = DMPCConfig(horizon=3)
    lower, upper = cfg.bounds()
    assert lower.shape == upper.shape == (9,)
    np.testing.assert_array_equal(upper, np.tile([1.0, 1.0, math.pi / 4], 3))
    np.testing.assert_array_equal(lower, -upper)
    lower[:] = 0.0  # a fresh copy each time
    assert cfg.bounds()[0][0] == -1.0


def test_cost_parameters_follow_param_names():
    cfg = DMPCConfig(terminal_weight=(1.0, 2.0, 3.0), barrier_weight=7.0)
    params = cfg.cost_parameters()
    assert params.shape == (len(PARAM_NAMES),)
    named = dict(zip(PARAM_NAMES, params, strict=True))
    assert named["barrier_weight"] == 7.0
    assert (named["terminal_weight_x"], named["terminal_weight_y"]) == (1.0, 2.0)
    assert named["terminal_weight_theta"] == 3.0
    assert named["safety_radius"] == cfg.safety_radius
    params[0] = -1.0  # callers get a copy, the cached vector stays intact
    assert cfg.cost_parameters()[0] == cfg.dt
