"""B copies of the V formation env as one array-native gymnasium vector env.

``VectorVFormationEnv(scenario, num_envs=B, **options)`` takes the parallel env's scenario
and options (:mod:`vform_env.env`; the current version's, :mod:`vform_env.vform_v2`, unless
the options say otherwise: ``reward="paper", observation="v1"`` is VFormation-v1) and speaks
gymnasium 1.x's ``VectorEnv`` API with the robots as a second batch axis:

* ``reset(seed=..., options=None) -> (obs, infos)``, ``step(actions) -> (obs, rewards,
  terminations, truncations, infos)``;
* ``actions`` ``(B, N, 3)`` body-frame commands (``single_action_space`` is the ``(N, 3)``
  box of every robot's bounds); observations ``(B, N, obs_dim)`` float32; rewards,
  terminations and truncations ``(B, N)``;
* ``infos``: ``{key: (B, N, *shape)}`` for every key of the parallel env's infos table, same
  dtype (``env.info_layout``): no per-agent dicts. Every key is present for every env on
  every step, so there are no gymnasium ``_key`` masks.

Env ``b`` is exactly a parallel env of the same scenario and options: with
``reset(seed=s)`` env ``b`` is reset with seed ``s + b`` (a list gives each its own; ``None``
leaves each generator's stream running), and every later step's observations, rewards,
terminations, truncations and infos are bit-identical to those of that parallel env driven
with the same actions (``tests/vform_env/test_vector_env.py`` checks it, failures and a
lossy channel included). Each env moves by its own
:meth:`vform_env.env.VFormationEnv._move` (its pymunk world); the common case (ideal
channel, no sensor dropout, no moving obstacles sensed, no robot failed) is then sensed for
all envs at once by :mod:`vform_env.batched`, one compiled pass over the batch, and every
other env by its own :meth:`~vform_env.perception.Perception._sense`; both write straight
into this env's batch arrays, which are allocated once, and give the same bits.

**Autoreset** (``autoreset_mode``, gymnasium's :class:`gymnasium.vector.AutoresetMode`):

* ``NEXT_STEP`` (the default, gymnasium's): the step that ends env ``b``'s episode returns
  its last observation; the next ``step()`` ignores env ``b``'s actions, resets it (seed
  ``None``: its streams go on) and returns the reset observation with rewards 0 and
  terminations / truncations ``False``;
* ``SAME_STEP``: the ending step resets env ``b`` at once and returns the reset observation;
  the last one is in ``infos["final_obs"]`` ``(B, N, obs_dim)``, its infos in
  ``infos["final_info"]`` (``{key: (B, N, ...)}``) and its global state in
  ``infos["final_state"]`` ``(B, 6 N)``, valid where ``infos["_final_obs"]`` ``(B,)`` is
  ``True`` (dense arrays, not gymnasium's object arrays: numbers only);
* ``DISABLED``: stepping an ended env raises; call ``reset()``.

**Failures** (the ``failures`` option): a failed robot keeps its rows. From the step it
fails on, ``terminations[b, i]`` is ``True``; its later rewards are 0 and its actions are
ignored (the parallel env drops it from its dicts instead). The episode ends, for every
robot, when the V reaches its goal or time runs out.

:meth:`VectorVFormationEnv.state` is every env's ``state()``, ``(B, 6 N)`` (a centralised
critic's input).

Copies: with ``copy=True`` (the default, like gymnasium's ``SyncVectorEnv``) the arrays
returned are the caller's; with ``copy=False`` they are this env's buffers, overwritten by
the next call (no allocation per step).

Rendering is not offered: render a parallel env.
"""

from __future__ import annotations

import copy
import numbers
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from vform_env import vform_v2
from vform_env.actions import check_seed
from vform_env.batched import BatchSensing
from vform_env.env import VFormationEnv
from vform_env.scenario import Scenario

__all__ = ["MAX_NUM_ENVS", "VectorVFormationEnv", "copy_env"]

MAX_NUM_ENVS = 65_536
"""The most envs one vector env holds: each is a pymunk world of its own, and this many is
already far more than one process steps in useful time (refused before any is built)."""


class VectorVFormationEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` parallel envs of one scenario as a vector env (module docstring).

    Args:
        scenario: A registry name or a :class:`vform_env.Scenario`.
        num_envs: B, the number of envs, in ``[1, MAX_NUM_ENVS]``.
        autoreset_mode: A :class:`gymnasium.vector.AutoresetMode` or its value.
        copy: Return copies of the observation / info arrays (else this env's buffers).
        **options: The parallel env's options (:class:`vform_env.EnvConfig` fields).

    Raises:
        ValueError: ``num_envs`` out of range, an unknown autoreset mode, or bad options (the
            parallel env's one-line errors).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "vform_v1_vector",
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        scenario: str | Scenario = "paper",
        num_envs: int = 8,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        copy: bool = True,
        **options: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not 1 <= num_envs <= MAX_NUM_ENVS:
            raise ValueError(f"num_envs must be in [1, {MAX_NUM_ENVS:,}], got {num_envs:,}")
        self.autoreset_mode = _mode(autoreset_mode)
        first = vform_v2.parallel_env(scenario, **options)
        # Copies share the scenario, map and reference (planned once) and own their state;
        # each gets fresh generators, so unseeded resets do not replay one another.
        slots = [[first]] + [[copy_env(first)] for _ in range(int(num_envs) - 1)]
        self._setup(slots, copy)

    @classmethod
    def cycling(
        cls,
        slots: Sequence[Sequence[VFormationEnv]],
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        copy: bool = True,
    ) -> VectorVFormationEnv:
        """A vector env whose env ``b`` flies ``slots[b]``'s envs one episode each in turn
        (several scenarios of a suite, say), like ``baselines.training_envs.TaskCycle``:
        ``reset(seed=s)`` starts the first with seed s and seeds a stream from which each
        later reset of that slot draws its env's seed. A slot of one env is a plain env.
        Every env must have the same robots, observation size and info layout; each clips
        actions to its own bounds, and ``single_action_space`` is the smallest box holding
        every env's.

        Raises:
            ValueError: No slots, an empty slot, or envs that differ in shape.
        """
        self = cls.__new__(cls)
        self.autoreset_mode = _mode(autoreset_mode)
        self._setup([list(slot) for slot in slots], copy)
        return self

    def _setup(self, slots: list[list[VFormationEnv]], copy: bool) -> None:
        if not slots or not all(slots):
            raise ValueError("a vector env needs at least one env in every slot")
        first = slots[0][0]
        for slot in slots:
            for env in slot:
                if (
                    env.possible_agents != first.possible_agents
                    or env.obs_size != first.obs_size
                    or env.info_layout != first.info_layout
                ):
                    raise ValueError(
                        "every env of a vector env must have the same robots, observation "
                        "size and info layout"
                    )
        self.metadata = {
            **self.metadata,
            "name": f"{first.metadata['name']}_vector",
            "autoreset_mode": self.autoreset_mode,
        }
        self._slots = slots
        self._next = [0] * len(slots)
        self._streams: list[np.random.Generator | None] = [None] * len(slots)
        self.envs = [slot[0] for slot in slots]
        self.num_envs = len(self.envs)
        self.copy = copy
        self.render_mode = None
        self.possible_agents = list(first.possible_agents)
        n = self.num_robots = len(self.possible_agents)
        # Each env clips to its own bounds (a cycling slot's scenarios may differ: a map at
        # another length scale); the space is the smallest box holding every env's.
        every = [env for slot in slots for env in slot]
        low = np.min([env._spaces.action_low for env in every], axis=0)
        high = np.max([env._spaces.action_high for env in every], axis=0)
        self.single_action_space = spaces.Box(
            np.tile(low, (n, 1)).astype(np.float32), np.tile(high, (n, 1)).astype(np.float32)
        )
        obs = first.observation_space(self.possible_agents[0])
        self.single_observation_space = spaces.Box(
            np.tile(obs.low, (n, 1)), np.tile(obs.high, (n, 1)), dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.info_layout = first.info_layout
        b = self.num_envs
        self._obs = np.zeros((b, n, first.obs_size), dtype=np.float32)
        self._rewards = np.zeros((b, n))
        self._terminations = np.zeros((b, n), dtype=bool)
        self._truncations = np.zeros((b, n), dtype=bool)
        self._infos = first._info_builder.allocate((b,))
        self._views = [{key: array[k] for key, array in self._infos.items()} for k in range(b)]
        self._ended = np.zeros(b, dtype=bool)  # NEXT_STEP: reset on the next step
        # The common case is sensed at once for all envs on one task (vform_env.batched): one
        # BatchSensing per task, row k of it for slot k's env of that task (a slot cycles
        # over distinct tasks, so no two envs share a row); None: sensed one by one.
        self._batches: list[BatchSensing] = []
        self._batch_of: dict[int, BatchSensing | None] = {}
        for k, slot in enumerate(slots):
            for env in slot:
                self._batch_of[id(env)] = self._adopt(env, k)
        # Copies of one env (no cycling): every env's actions clipped at once.
        self._batch = self._batches[0] if len(self._batches) == 1 and len(slots[0]) == 1 else None
        self._started = False
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            self._final_obs = np.zeros_like(self._obs)
            self._final_info = {key: np.zeros_like(a) for key, a in self._infos.items()}
            self._final_state = np.zeros((b, *first.state_space.shape), dtype=np.float32)
            self._final_mask = np.zeros(b, dtype=bool)

    # -- gymnasium VectorEnv API --------------------------------------------------------
    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets every env: ``seed`` s gives env ``b`` the seed ``s + b``, a sequence one
        seed each (``None`` entries keep that env's streams); a seed that is not an int in
        ``[0, 2**63 - 1]`` is refused. ``options`` must be ``None`` or empty: the parallel
        env's ``start_time`` names one env's start, not ``B`` of them.

        Raises:
            ValueError: A bad seed (naming the env), or options given.
        """
        if options:
            raise ValueError(
                f"the vector env takes no reset options, got {sorted(map(str, options))}"
                if isinstance(options, dict)
                else f"reset options must be None, got {type(options).__name__}"
            )
        for k, value in enumerate(self._seeds(seed)):
            self._reset_one(k, value)
        self._rewards[:] = 0.0
        self._terminations[:] = False
        self._truncations[:] = False
        self._ended[:] = False
        self._started = True
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            self._final_mask[:] = False
        return self._out(self._obs), self._info_out()

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One control step of every env on ``actions`` ``(B, N, 3)`` (module docstring)."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        commands = self._commands(actions)
        same_step = self.autoreset_mode is AutoresetMode.SAME_STEP
        if same_step:
            self._final_mask[:] = False
        batched: dict[int, list[tuple[int, VFormationEnv, np.ndarray, np.ndarray]]] = {}
        if self._batch is not None:  # every env's clipping at once (same action bounds)
            clipped = np.minimum(
                np.maximum(commands, self._batch.action_low), self._batch.action_high
            )
            was_clipped = (clipped != commands).any(axis=2)
        for k, env in enumerate(self.envs):
            if self._ended[k]:
                if self.autoreset_mode is AutoresetMode.DISABLED:
                    raise RuntimeError(f"env {k}'s episode has ended: call reset() first")
                self._reset_one(k, None)
                self._rewards[k] = 0.0
                self._terminations[k] = False
                self._truncations[k] = False
                self._ended[k] = False
                continue
            row = commands[k]
            batch = self._batch_of[id(env)]
            if env._failed_names:  # the parallel env sends a failed robot 0, whatever it got
                row = np.where(env.world.failed[:, None], 0.0, row)
                result = env._advance(row, self._views[k], self._obs[k])
            elif batch is not None:
                if self._batch is not None:
                    clipped_row, clipped_any = clipped[k], was_clipped[k]
                else:  # each task its own bounds
                    clipped_row = np.minimum(np.maximum(row, batch.action_low), batch.action_high)
                    clipped_any = (clipped_row != row).any(axis=1)
                new, clipped_k, failed_now = env._move(row, clipped_row, clipped_any)
                if not failed_now:  # sensed below, with the others on its task
                    batched.setdefault(id(batch), []).append((k, env, new, clipped_k))
                    continue
                terms = env._sense(new, clipped_k, self._views[k], self._obs[k])
                result = env._conclude(terms, failed_now)
            else:
                result = env._advance(row, self._views[k], self._obs[k])
            self._finish(k, env, *result[:3], same_step)
        for group in batched.values():
            ks = [k for k, _, _, _ in group]
            envs = [env for _, env, _, _ in group]
            terms = self._batch_of[id(envs[0])].sense(
                envs,
                slice(None) if len(ks) == self.num_envs else np.array(ks),
                np.stack([env._true_poses for env in envs]),
                np.stack([env._commands for env in envs]),
                np.stack([new for _, _, new, _ in group]),
                np.stack([clipped for _, _, _, clipped in group]),
                self._obs,
                self._infos,
            )
            for j, (k, env, _, _) in enumerate(group):
                self._finish(k, env, *env._conclude(terms[j], [])[:3], same_step)
        infos = self._info_out()
        if same_step:
            infos["final_obs"] = self._out(self._final_obs)
            infos["final_info"] = (
                {key: a.copy() for key, a in self._final_info.items()}
                if self.copy
                else self._final_info
            )
            infos["final_state"] = self._final_state.copy()
            infos["_final_obs"] = self._final_mask.copy()
        return (
            self._out(self._obs),
            self._rewards.copy(),
            self._terminations.copy(),
            self._truncations.copy(),
            infos,
        )

    def _finish(
        self,
        k: int,
        env: VFormationEnv,
        reward: np.ndarray,
        done: bool,
        truncated: bool,
        same_step: bool,
    ) -> None:
        """Env ``k``'s rewards and flags for the step it just took; an ended episode is reset
        now (``SAME_STEP``) or marked for the next step."""
        if not env._failed_names:  # no robot has failed: the common case
            self._rewards[k] = reward
            self._terminations[k] = done
            self._truncations[k] = truncated and not done
        else:
            # A robot failed before this step gets nothing; one failing on it, its reward.
            self._rewards[k] = np.where(env.failed_at >= 0, 0.0, reward)
            fresh = env.failed_at == env.steps
            self._rewards[k, fresh] = reward[fresh]
            gone = env.failed_at >= 0
            self._terminations[k] = done | gone
            self._truncations[k] = truncated and not done
            self._truncations[k, gone] = False
        if done or truncated:
            if same_step:
                self._final_obs[k] = self._obs[k]
                self._final_state[k] = env.state()
                for key, array in self._final_info.items():
                    array[k] = self._infos[key][k]
                self._final_mask[k] = True
                self._reset_one(k, None)
            else:
                self._ended[k] = True

    def state(self) -> np.ndarray:
        """``(B, 6 N)`` float32: every env's global state (:meth:`VFormationEnv.state`: true
        poses, then targets) now."""
        return np.stack([env.state() for env in self.envs])

    def close_extras(self, **kwargs: Any) -> None:
        for slot in getattr(self, "_slots", ()):  # () when __init__ refused its arguments
            for env in slot:
                env.close()

    # -- internals ------------------------------------------------------------------------
    def _adopt(self, env: VFormationEnv, k: int) -> BatchSensing | None:
        """The batch that senses ``env`` (slot ``k``'s) with the others on its task, a new
        one if none shares its task; ``None`` if it is never in the common case."""
        for batch in self._batches:
            if batch.adopt(env, k):
                return batch
        batch = BatchSensing(env, self.num_envs)
        if not batch.adopt(env, k):
            return None
        self._batches.append(batch)
        return batch

    def _seeds(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        """Each env's seed, every one checked (:func:`vform_env.actions.check_seed`)."""
        b = self.num_envs
        if isinstance(seed, numbers.Integral) and not isinstance(seed, bool | np.bool_):
            check_seed(seed)
            check_seed(int(seed) + b - 1, f"reset(seed={int(seed)}) for env {b - 1}")
        elif seed is not None and (
            isinstance(seed, str | bytes) or not isinstance(seed, Sequence | np.ndarray)
        ):
            raise ValueError(
                f"reset(seed=...): an int, a sequence of {b} ints or None, or None; got "
                f"{type(seed).__name__} {seed!r:.40}"
            )
        elif seed is not None:
            for k, value in enumerate(seed):
                check_seed(value, f"reset(seed=...) for env {k}")
        return self._seed_list(seed)

    def _seed_list(self, seed: int | Sequence[int | None] | None) -> list[int | None]:
        b = self.num_envs
        if seed is None:
            return [None] * b
        if isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            return [int(seed) + k for k in range(b)]
        seeds = list(seed)
        if len(seeds) != b:
            raise ValueError(f"reset(seed=...) needs {b} seeds (one per env), got {len(seeds)}")
        return seeds

    def _reset_one(self, k: int, seed: int | None) -> None:
        slot = self._slots[k]
        env = self.envs[k] = slot[self._next[k]]
        if len(slot) > 1:  # TaskCycle's rule: the next env, seeded from the slot's stream
            self._next[k] = (self._next[k] + 1) % len(slot)
            if seed is not None:
                self._streams[k] = np.random.default_rng(seed)
            elif self._streams[k] is not None:
                seed = int(self._streams[k].integers(2**31 - 1))
        env._restart(seed)
        n = self.num_robots
        env._sense(np.zeros(n, dtype=np.int64), np.zeros(n, bool), self._views[k], self._obs[k])

    def _commands(self, actions: Any) -> np.ndarray:
        """``(B, N, 3)`` float64 commands; one-line errors name the env and the robot."""
        shape = (self.num_envs, self.num_robots, 3)
        if isinstance(actions, np.ma.MaskedArray):
            raise ValueError(
                "actions: a masked array (its mask would be ignored); pass a plain one"
            )
        array = np.asarray(actions)
        if array.shape != shape:
            raise ValueError(f"actions must have shape {shape}, got {array.shape}")
        if array.dtype.kind not in "fiu":
            raise ValueError(f"actions must be real numbers, got dtype {array.dtype}")
        commands = array.astype(np.float64)
        bad = ~np.isfinite(commands).all(axis=2)
        if bad.any():
            k, i = map(int, np.argwhere(bad)[0])
            raise ValueError(
                f"env {k}, {self.possible_agents[i]}: action contains NaN or inf "
                f"(or is too large for a float): {array[k, i].tolist()}"
            )
        return commands

    def _out(self, array: np.ndarray) -> np.ndarray:
        return array.copy() if self.copy else array

    def _info_out(self) -> dict[str, Any]:
        if self.copy:
            return {key: array.copy() for key, array in self._infos.items()}
        return dict(self._infos)


def _mode(value: AutoresetMode | str) -> AutoresetMode:
    try:
        return AutoresetMode(value)
    except ValueError:
        modes = ", ".join(m.value for m in AutoresetMode)
        raise ValueError(f"unknown autoreset_mode {value!r}; choose {modes}") from None


def copy_env(env: VFormationEnv) -> VFormationEnv:
    """An independent copy of an env (sharing its scenario, map and reference) with fresh,
    unseeded generators: what a vector env's extra envs are."""
    clone = copy.deepcopy(env)
    clone._rng = np.random.default_rng()
    clone._channel_rng = np.random.default_rng()
    return clone
