"""DMPCConfig: Table 1 defaults, strict overrides, validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controllers import DMPCConfig
from controllers.config import PARAM_NAMES, SOLVERS
from controllers.sqp import METHODS
from vform_model.validation import shown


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
def test_unknown_key_raises_naming_it_and_the_key_meant(build):
    with pytest.raises(
        ValueError, match=r"unknown DMPCConfig key 'horizen' \(did you mean 'horizon'\?\)"
    ):
        build()
    with pytest.raises(ValueError, match="horizen") as info:  # nothing close: every key listed
        DMPCConfig.from_dict({"horizen": 4, "qqq": 1})
    assert "safety_radius" in str(info.value)


def test_the_config_offers_exactly_the_generic_solvers_backends():
    assert SOLVERS is METHODS
    for solver in SOLVERS:
        assert DMPCConfig(solver=solver).solver == solver


def test_replace_and_round_trip():
    cfg = DMPCConfig().replace(horizon=8, solver="slsqp")
    assert (cfg.horizon, cfg.solver) == (8, "slsqp")
    assert DMPCConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [
        ("safety_radius", 2.5, "safety_radius must be greater than obstacle_radius=2.5"),
        ("safety_radius", 2.0, "safety_radius must be greater than obstacle_radius=2.5"),
        ("separation_safety_radius", 0.8, "separation_safety_radius must be greater than"),
        ("horizon", 0, "horizon must be an integer >= 1"),
        ("horizon", 2.5, "horizon must be an integer"),
        ("horizon", True, "horizon must be an integer"),
        ("horizon", 1001, "horizon must be <= 1000"),
        ("max_iterations", 0, "max_iterations must be an integer >= 1"),
        ("max_obstacles", -1, "max_obstacles must be an integer >= 0"),
        ("formation_weight", -1.0, "formation_weight must be a finite number >= 0"),
        ("consensus_heading_weight", -0.1, "consensus_heading_weight must be"),
        ("effort_weight", -1e-3, "effort_weight must be"),
        ("barrier_weight", float("nan"), "barrier_weight must be a finite number"),
        ("collision_cost", 10**400, "collision_cost must be a finite number"),
        ("terminal_weight", (1.0, 2.0), "terminal_weight must be 3 numbers"),
        ("terminal_weight", (1.0, -2.0, 3.0), "terminal_weight[1] must be"),
        ("dt", 0.0, "dt must be a finite number > 0"),
        ("v_max", -1.0, "v_max must be a finite number > 0"),
        ("rho_clip", 0.0, "rho_clip must be"),
        ("rho_clip", 0.6, "rho_clip must be in (0, 0.5)"),
        ("barrier_smoothing_rho", 1e-12, "barrier_smoothing_rho must be in (rho_clip=1e-09, 1)"),
        ("solver", "fmincon", "solver must be one of ('sqp', 'slsqp', 'slsqp-fd')"),
        ("hessian", "sr1", "hessian must be one of"),
        ("second_layer_formation", "literal", "second_layer_formation must be one of"),
        ("consensus_neighbours", "out", "consensus_neighbours must be one of"),
    ],
)
def test_invalid_values_raise_naming_the_field_and_the_value(field, value, named):
    with pytest.raises(ValueError) as info:
        DMPCConfig().replace(**{field: value})
    message = str(info.value)
    assert message.startswith(named), message
    bad = -2.0 if field == "terminal_weight" and len(value) == 3 else value
    assert message.endswith(f", got {shown(bad)}"), message
    assert "\n" not in message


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
