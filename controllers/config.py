"""Configuration of the DMPC-SQP controller (paper Table 1).

Every default below is the paper's Table 1 value unless its field doc says otherwise. The
dataclass is frozen; :meth:`DMPCConfig.replace` and :meth:`DMPCConfig.from_dict` reject
unknown keys instead of silently ignoring them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from controllers.sqp import METHODS
from vform_model.validation import check_keys, is_int, is_real, require

__all__ = ["MAX_HORIZON", "PARAM_NAMES", "SOLVERS", "DMPCConfig"]

# The DMPC's backends are exactly the generic solver's (controllers.sqp.minimize_box).
SOLVERS = METHODS
HESSIANS = ("bfgs", "gauss-newton", "bfgs-identity")
SECOND_LAYER_MODES = ("virtual_leader", "none")
NEIGHBOUR_MODES = ("in", "undirected")

# Real-valued fields by the sign they need (the relations between fields are checked in
# DMPCConfig.__post_init__).
_NON_NEGATIVE = (
    "moving_margin",
    "formation_weight",
    "formation_heading_weight",
    "consensus_distance_weight",
    "consensus_heading_weight",
    "effort_weight",
    "barrier_weight",
    "collision_cost",
    "separation_weight",
)
_POSITIVE = (
    "dt",
    "robot_radius",
    "obstacle_radius",
    "safety_radius",
    "obstacle_filter_radius",
    "separation_radius",
    "separation_safety_radius",
    "rho_clip",
    "barrier_smoothing_rho",
    "v_max",
    "w_max",
    "optimality_tolerance",
    "step_tolerance",
)

# Order of the packed cost-parameter vector handed to the compiled cost (controllers.cost).
PARAM_NAMES = (
    "dt",
    "formation_weight",
    "formation_heading_weight",
    "consensus_distance_weight",
    "consensus_heading_weight",
    "effort_weight",
    "terminal_weight_x",
    "terminal_weight_y",
    "terminal_weight_theta",
    "obstacle_radius",
    "safety_radius",
    "barrier_weight",
    "collision_cost",
    "rho_clip",
    "barrier_smoothing_rho",
    "separation_radius",
    "separation_safety_radius",
    "separation_weight",
    "effort_turn_weight",
)

MAX_HORIZON = 1000

# The length scale (``DMPCConfig.length_scale``): fields multiplied by S (lengths), by S
# (speeds), by 1 / S^2 (weights of squared lengths), when left at the paper's value. Angles,
# turn rates, the weights of dimensionless and angular terms, the horizon, dt and the solver
# settings do not scale. The first two entries of terminal_weight (x, y) scale like the
# squared-length weights, its third (theta) does not; effort_weight weighs |v|^2 and scales,
# the turn rate keeps its weight (effort_turn_weight, set to the unscaled value).
SCALED_LENGTHS = (
    "obstacle_radius",
    "safety_radius",
    "obstacle_filter_radius",
    "separation_radius",
    "separation_safety_radius",
    "robot_radius",
    "moving_margin",
)
SCALED_SPEEDS = ("v_max",)
SCALED_INVERSE_SQUARE = ("formation_weight", "consensus_distance_weight", "effort_weight")


@dataclass(frozen=True)
class DMPCConfig:
    """Parameters of one robot's local DMPC problem and of its solver.

    Two points where the paper is ambiguous are switches here:

    * ``second_layer_formation``: eq. (7) sets ``J_form = 0`` for a follower whose neighbour
      set does not contain "the leader", yet the title and section 4.1.1 say every follower
      tracks its *virtual* leader. ``"virtual_leader"`` (default) makes each follower track
      the offset slot of its parent (its virtual leader) with the formation term;
      ``"none"`` is the paper-literal reading where only the physical leader's children have
      a formation term and deeper followers rely on consensus and the terminal cost.
    * ``consensus_neighbours``: eq. (8) sums over ``N_i`` without saying whether edges are
      directed. ``"in"`` (default) uses the robots robot ``i`` receives from (``a_ij = 1``);
      ``"undirected"`` also uses the robots it sends to (this needs their predictions from
      the previous cycle in a Gauss-Seidel sweep).

    Attributes:
        horizon: Prediction horizon ``H`` [steps], in ``[1, MAX_HORIZON]`` = [1, 1000].
        dt: Sampling time ``T_s`` of the Euler prediction model [s].
        formation_weight: ``lambda_f`` of eq. (7), weight on the squared distance to the
            (virtual) leader's offset slot [1/m^2]; Table 1's "formation/position tracking
            weight" (50).
        formation_heading_weight: Weight on the squared wrapped heading error to the
            anchor's heading [1/rad^2]; Table 1's "heading tracking weight" (30).
        consensus_distance_weight: ``lambda_d`` of eq. (8), on ``(||p_i - p_j|| - d_ref)^2``
            [1/m^2].
        consensus_heading_weight: ``lambda_theta`` of eq. (8), on the squared wrapped heading
            difference to each neighbour [1/rad^2].
        effort_weight: ``lambda_v`` of eq. (10), on ``||v||^2`` [s^2/m^2] (the turn rate's
            too unless ``effort_turn_weight`` is set).
        effort_turn_weight: Weight on ``w^2`` in the effort term [s^2/rad^2]; ``None``: the
            paper's single ``lambda_v`` for the three inputs.
        terminal_weight: Diagonal of ``Q_f`` in eq. (11), ``(x, y, theta)``
            [1/m^2, 1/m^2, 1/rad^2].
        obstacle_radius: ``r_obs``: inside it the barrier is the constant collision cost
            [map units].
        safety_radius: ``r_safe``: beyond it the barrier is zero; must exceed
            ``obstacle_radius`` [map units]. Table 1: ``r_obs + 1.5``.
        obstacle_filter_radius: ``r_filter``: obstacle cells farther than this from the
            robot's measured position are ignored [map units].
        max_obstacles: ``K_near``: at most this many nearest cells enter the cost.
        barrier_weight: ``mu_barr`` of section 4.1.3 [cost units].
        collision_cost: Constant cost inside ``r_obs`` (the ``10^6`` plateau) [cost units].
        rho_clip: ``rho`` is clipped to ``[rho_clip, 1 - rho_clip]`` (paper: 1e-9).
        barrier_smoothing_rho: ``rho_0`` of the solver-internal barrier: below it ``-log``
            is continued by its second-order Taylor polynomial so the merit keeps a gradient
            into ``d < r_obs`` (not in the paper; must lie in ``(rho_clip, 1)``).
        separation_weight: Weight of the robot-robot separation barrier [cost units]. Not in
            the paper, whose cost has no term between robots that do not communicate; without
            it, siblings of the V squeezed together by an obstacle collide. 0 turns it off
            (the paper-literal cost).
        separation_radius: Centre distance to another robot where the separation barrier's
            ``-log`` would diverge (two robot radii plus a margin) [map units]; the barrier is
            continued quadratically below ``rho = 0.1`` so it stays finite and keeps pushing.
        separation_safety_radius: Beyond this centre distance another robot costs nothing;
            must exceed ``separation_radius`` and stay below the V's spacing [map units].
        v_max: Box bound on ``|vx|`` and ``|vy|`` [m/s]. Table 1 gives a box, eq. (13) a
            norm; we use Table 1's box.
        w_max: Bound on ``|w|`` [rad/s].
        solver: ``"sqp"`` (compiled box SQP, default), ``"slsqp"`` (SciPy SLSQP with the
            analytic gradient) or ``"slsqp-fd"`` (SLSQP with finite differences on the
            paper's cost: the paper's fmincon recipe).
        hessian: Hessian model of ``"sqp"``: ``"bfgs"`` (damped BFGS, as the paper, started
            from the Gauss-Newton model at the warm start instead of fmincon's identity:
            within 5 iterations the identity start leaves some problems >10 % above the
            optimum), ``"gauss-newton"`` (Gauss-Newton model at every iterate) or
            ``"bfgs-identity"`` (fmincon's identity start, Shanno-Phua scaled).
        max_iterations: Maximum SQP iterations per solve (all backends).
        optimality_tolerance: Stop when the projected gradient's inf-norm is below this.
        step_tolerance: Stop when a step's inf-norm is below this [input units].
        second_layer_formation: ``"virtual_leader"`` or ``"none"``; see above.
        consensus_neighbours: ``"in"`` or ``"undirected"``; see above.
        robot_radius: The robots' disc radius [map units]: a moving obstacle of radius
            ``R`` enters the separation barrier as a robot ``R - robot_radius`` larger, so
            the barrier keeps the same gap to its surface as to another robot's.
        moving_margin: Extra gap the separation barrier keeps to a moving obstacle's surface,
            beyond the one it keeps to another robot's: a disc neither communicates nor
            yields, and its constant-velocity prediction is only as good as its path is
            straight [map units], ``>= 0``.
        length_scale: Multiplies the paper's lengths and speeds, and divides the weights of
            squared lengths by its square (:data:`SCALED_LENGTHS`, :data:`SCALED_SPEEDS`,
            :data:`SCALED_INVERSE_SQUARE`), for every such field left at its default: the
            paper's controller for robots ``S`` times the paper's size (``vform_env.config``
            says how to pick S). 1: the paper's units.
        silence_timeout: A follower whose virtual leader's latest message is older than this
            stops tracking it and holds where it is (barriers kept: a safe stop) until a
            fresh message arrives; younger messages are used propagated by their age, so
            it holds its slot by prediction meanwhile [steps], ``>= 0``.
    """

    horizon: int = 5
    dt: float = 0.1
    formation_weight: float = 50.0
    formation_heading_weight: float = 30.0
    consensus_distance_weight: float = 50.0
    consensus_heading_weight: float = 30.0
    effort_weight: float = 0.1
    effort_turn_weight: float | None = None
    terminal_weight: tuple[float, float, float] = (20.0, 20.0, 2.0)
    obstacle_radius: float = 2.5
    safety_radius: float = 4.0
    obstacle_filter_radius: float = 6.0
    max_obstacles: int = 60
    barrier_weight: float = 8.0
    collision_cost: float = 1e6
    rho_clip: float = 1e-9
    barrier_smoothing_rho: float = 1e-3
    separation_weight: float = 8.0
    separation_radius: float = 0.8
    separation_safety_radius: float = 1.6
    v_max: float = 1.0
    w_max: float = math.pi / 4
    solver: str = "sqp"
    hessian: str = "bfgs"
    max_iterations: int = 5
    optimality_tolerance: float = 5e-3
    step_tolerance: float = 1e-4
    second_layer_formation: str = "virtual_leader"
    consensus_neighbours: str = "in"
    robot_radius: float = 0.3
    moving_margin: float = 0.5
    silence_timeout: int = 10
    length_scale: float = 1.0

    def __post_init__(self) -> None:
        scale = self.length_scale
        require("length_scale", is_real(scale) and 1e-6 <= scale <= 1e6, "in [1e-6, 1e6]", scale)
        if scale != 1.0:
            self._apply_length_scale(float(scale))
        turn = self.effort_turn_weight
        require(
            "effort_turn_weight",
            turn is None or (is_real(turn) and turn >= 0),
            "None or a finite number >= 0",
            turn,
        )
        for name, minimum in (
            ("horizon", 1),
            ("max_iterations", 1),
            ("max_obstacles", 0),
            ("silence_timeout", 0),
        ):
            value = getattr(self, name)
            require(name, is_int(value) and value >= minimum, f"an integer >= {minimum}", value)
        # The env hands out at most 1000 reference rows (its MAX_REFERENCE_HORIZON), and each
        # robot's problem has 3 H variables: a longer horizon is a typo, not an experiment.
        require("horizon", self.horizon <= MAX_HORIZON, f"<= {MAX_HORIZON}", self.horizon)
        for name in _NON_NEGATIVE:
            value = getattr(self, name)
            require(name, is_real(value) and value >= 0, "a finite number >= 0", value)
        for name in _POSITIVE:
            value = getattr(self, name)
            require(name, is_real(value) and value > 0, "a finite number > 0", value)
        require(
            "safety_radius",
            self.safety_radius > self.obstacle_radius,
            f"greater than obstacle_radius={self.obstacle_radius}",
            self.safety_radius,
        )
        require(
            "separation_safety_radius",
            self.separation_safety_radius > self.separation_radius,
            f"greater than separation_radius={self.separation_radius}",
            self.separation_safety_radius,
        )
        tw = self.terminal_weight
        require(
            "terminal_weight",
            isinstance(tw, tuple | list | np.ndarray) and len(tw) == 3,
            "3 numbers (x, y, theta)",
            tw,
        )
        for k, value in enumerate(tw):
            require(
                f"terminal_weight[{k}]",
                is_real(value) and value >= 0,
                "a finite number >= 0",
                value,
            )
        object.__setattr__(self, "terminal_weight", tuple(float(v) for v in tw))
        require("rho_clip", self.rho_clip < 0.5, "in (0, 0.5)", self.rho_clip)
        require(
            "barrier_smoothing_rho",
            self.rho_clip < self.barrier_smoothing_rho < 1.0,
            f"in (rho_clip={self.rho_clip}, 1)",
            self.barrier_smoothing_rho,
        )
        for name, allowed in (
            ("solver", SOLVERS),
            ("hessian", HESSIANS),
            ("second_layer_formation", SECOND_LAYER_MODES),
            ("consensus_neighbours", NEIGHBOUR_MODES),
        ):
            value = getattr(self, name)
            require(name, isinstance(value, str) and value in allowed, f"one of {allowed}", value)

    def _apply_length_scale(self, scale: float) -> None:
        """Scales every field left at the paper's value (see :data:`SCALED_LENGTHS`)."""
        defaults = {f.name: f.default for f in dataclasses.fields(DMPCConfig)}

        def scaled(name: str, factor: float) -> None:
            value = getattr(self, name)
            if is_real(value) and value == defaults[name]:
                object.__setattr__(self, name, value * factor)

        if self.effort_turn_weight is None and self.effort_weight == defaults["effort_weight"]:
            object.__setattr__(self, "effort_turn_weight", self.effort_weight)
        for name in (*SCALED_LENGTHS, *SCALED_SPEEDS):
            scaled(name, scale)
        for name in SCALED_INVERSE_SQUARE:
            scaled(name, 1.0 / scale**2)
        tw = self.terminal_weight
        if isinstance(tw, tuple) and tw == defaults["terminal_weight"]:
            factor = 1.0 / scale**2
            object.__setattr__(self, "terminal_weight", (tw[0] * factor, tw[1] * factor, tw[2]))

    @classmethod
    def scaled(cls, length_scale: float, **overrides: Any) -> DMPCConfig:
        """The paper's controller at ``length_scale``, explicit ``overrides`` winning."""
        return cls.from_dict({**overrides, "length_scale": length_scale})

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> DMPCConfig:
        """Builds a config from a mapping of overrides on top of the defaults.

        Raises:
            ValueError: On an unknown key (naming it and listing the valid ones) or an
                invalid value.
        """
        check_keys("DMPCConfig key", _FIELD_NAMES, values)
        return cls(**dict(values))

    def replace(self, **overrides: Any) -> DMPCConfig:
        """Returns a copy with some fields changed; unknown names raise ``ValueError``."""
        check_keys("DMPCConfig key", _FIELD_NAMES, overrides)
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (``from_dict(to_dict())`` round-trips)."""
        return dataclasses.asdict(self)

    @property
    def num_variables(self) -> int:
        """Length ``3 H`` of the decision vector."""
        return 3 * self.horizon

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds of the stacked decision vector ``[vx0, vy0, w0, vx1, ...]``.

        Returns:
            ``(lower, upper)``, each a fresh ``(3 H,)`` float64 array.
        """
        upper = np.tile([self.v_max, self.v_max, self.w_max], self.horizon).astype(np.float64)
        return -upper, upper

    def cost_parameters(self) -> np.ndarray:
        """The numeric cost parameters packed in :data:`PARAM_NAMES` order (a fresh array)."""
        return self._packed_parameters.copy()

    @cached_property
    def _packed_parameters(self) -> np.ndarray:
        # Cached because the controller packs it for every robot at every step; never handed
        # out without copying so the cache cannot be corrupted.
        values = {name: getattr(self, name, None) for name in PARAM_NAMES}
        values["terminal_weight_x"], values["terminal_weight_y"] = self.terminal_weight[:2]
        values["terminal_weight_theta"] = self.terminal_weight[2]
        if self.effort_turn_weight is None:
            values["effort_turn_weight"] = self.effort_weight
        return np.array([float(values[name]) for name in PARAM_NAMES], dtype=np.float64)

    @cached_property
    def _bounds_cache(self) -> tuple[np.ndarray, np.ndarray]:
        return self.bounds()


# Computed once the class exists: the keys from_dict and replace accept.
_FIELD_NAMES = tuple(f.name for f in dataclasses.fields(DMPCConfig))
