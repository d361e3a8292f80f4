"""stable-baselines3 on the parallel env: one shared policy drives every robot.

:class:`AgentVecEnv` (in-process) and :class:`SubprocAgentVecEnv` (one worker process per
sub-env, talking over ``multiprocessing`` pipes) turn ``K`` PettingZoo parallel envs of ``N``
robots into one SB3 ``VecEnv`` of ``K * N`` slots: slot ``k * N + j`` is robot ``j`` of
sub-env ``k``. Every robot is a sample of the same shared policy (parameter sharing); its
role is already in its observation.

What SuperSuit's ``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` lose and this
adapter keeps:

* seeds: ``VecEnv.seed(s)`` gives sub-env ``k`` the seed ``s + k``, passed unchanged to its
  next ``env.reset``; auto-resets then pass ``seed=None`` so the env's own stream goes on,
  which makes whole multi-episode rollouts reproducible;
* time limits: a truncated episode reaches SB3 as ``infos[i]["TimeLimit.truncated"] = True``
  (SB3 then bootstraps from the value of ``infos[i]["terminal_observation"]``);
* terminal observations: kept in ``infos[i]["terminal_observation"]`` before the auto-reset.

The adapter relies on the env's rule that all agents of a V terminate and truncate on the
same step (:meth:`vform_env.env.VFormationEnv.step`) and checks it on every step.

:class:`SB3Policy` wraps a saved SB3 model as a :class:`vform_model.policy.Policy`
(``reset()``, ``act(observations, infos)``); the model's own SB3 ``predict`` stays on
``SB3Policy.model``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper

from baselines.safe_load import load_sb3
from baselines.train_record import action_convention
from vform_env.infos import REWARD_KEYS
from vform_env.rewards import LEARNING_TERMS

__all__ = [
    "ACTION_CONVENTIONS",
    "ALGORITHMS",
    "DEFAULT_INFO_KEYS",
    "IMITATION_ALGOS",
    "AgentSlots",
    "AgentVecEnv",
    "SB3Policy",
    "SubprocAgentVecEnv",
    "check_model_spaces",
    "make_vec_env",
    "unit_box",
]

# Only these env info entries cross to SB3 (the reward's terms, flat ``reward_<term>``
# scalars, and the step's new contacts): the full infos (obstacle cells, reference segments)
# would be pickled through the pipes on every step for nothing.
DEFAULT_INFO_KEYS = (*REWARD_KEYS, *(f"reward_{t}" for t in LEARNING_TERMS), "collisions")

ACTION_CONVENTIONS = ("absolute", "normalised")
"""What a model's actions are (``train.json``'s ``actions``): ``"absolute"``, commands in the
env's units; ``"normalised"``, fractions of the env's action box (``[-1, 1]^3``, multiplied by
``[v_max, v_max, w_max]`` before they are sent), so one policy means the same on a map at
another length scale. A model without the record is ``"absolute"`` (those written before)."""


def unit_box(box: spaces.Box) -> spaces.Box:
    """``[-1, 1]`` of ``box``'s shape: a normalised action space."""
    return spaces.Box(-1.0, 1.0, box.shape, dtype=np.float32)


IMITATION_ALGOS = ("bc", "dagger")
"""Trained by imitation of the DMPC (:mod:`baselines.imitation`); saved as PPO models."""
# What loads each kind's model.zip: a bc / dagger model is a PPO model whose actor was
# trained by imitation.
ALGORITHMS = {"ppo": PPO, "sac": SAC, "bc": PPO, "dagger": PPO}

EnvFn = Callable[[], Any]


class _SlotWorker:
    """Drives one parallel env for the adapter; the same code runs in-process or in a worker.

    Args:
        env: A PettingZoo ``ParallelEnv`` whose agents all end their episode together.
        info_keys: Env info entries copied into each slot's info dict.
    """

    def __init__(self, env, info_keys: Sequence[str], normalise_actions: bool = False) -> None:
        self.env = env
        self.agents = list(env.possible_agents)
        self.info_keys = tuple(info_keys)
        self.normalise_actions = normalise_actions

    def handle(self, command: str, data: Any) -> Any:
        if command == "step":
            return self.step(data)
        if command == "reset":
            return self.reset(*data)
        if command == "spec":
            first = self.agents[0]
            action_space = self.env.action_space(first)
            return (
                self.agents,
                self.env.observation_space(first),
                unit_box(action_space) if self.normalise_actions else action_space,
                getattr(self.env, "render_mode", None),
            )
        if command == "get_attr":
            return getattr(self.env, data)
        if command == "set_attr":
            return setattr(self.env, *data)
        if command == "env_method":
            name, args, kwargs = data
            return getattr(self.env, name)(*args, **kwargs)
        if command == "render":
            return self.env.render()
        if command == "close":
            return self.env.close()
        raise ValueError(f"unknown worker command {command!r}")

    def _stack(self, observations: dict) -> np.ndarray:
        return np.stack([observations[a] for a in self.agents]).astype(np.float32, copy=False)

    def _infos(self, infos: dict) -> list[dict]:
        return [
            {key: infos[a][key] for key in self.info_keys if key in infos[a]} for a in self.agents
        ]

    def reset(self, seed: int | None, options: dict | None) -> tuple[np.ndarray, list[dict]]:
        observations, infos = self.env.reset(seed=seed, options=options or None)
        return self._stack(observations), self._infos(infos)

    def step(self, actions: np.ndarray) -> tuple:
        if self.normalise_actions:  # the env's own box: a task cycle's may change it
            actions = actions * self.env.action_space(self.agents[0]).high.astype(np.float64)
        commands = dict(zip(self.agents, actions, strict=True))
        observations, rewards, terminations, truncations, infos = self.env.step(commands)
        ended = {bool(terminations[a]) for a in self.agents}
        cut = {bool(truncations[a]) for a in self.agents}
        if len(ended) != 1 or len(cut) != 1:
            raise RuntimeError(
                "agents ended their episode on different steps "
                f"(terminations {terminations}, truncations {truncations}): the adapter "
                "needs every agent of a V to terminate and truncate together"
            )
        terminated, truncated = ended.pop(), cut.pop()
        done = terminated or truncated
        if not done and list(self.env.agents) != self.agents:
            raise RuntimeError(f"agents left mid-episode: {self.env.agents} of {self.agents}")
        obs = self._stack(observations)
        slot_infos = self._infos(infos)
        reward = np.array([rewards[a] for a in self.agents], dtype=np.float32)
        reset_infos = None
        if done:
            for j, info in enumerate(slot_infos):
                info["terminal_observation"] = obs[j]
                info["TimeLimit.truncated"] = truncated and not terminated
            obs, reset_infos = self.reset(None, None)
        return obs, reward, np.full(len(self.agents), done), slot_infos, reset_infos


def _worker_loop(
    remote, parent_remote, env_fn: CloudpickleWrapper, info_keys, normalise_actions
) -> None:
    parent_remote.close()
    # The first message is the env's spec, or why it could not be built.
    try:
        worker = _SlotWorker(env_fn.var(), info_keys, normalise_actions)
        remote.send(("ok", worker.handle("spec", None)))
    except Exception:
        remote.send(("error", traceback.format_exc()))
        remote.close()
        return
    while True:
        try:
            command, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            result = worker.handle(command, data)
        except Exception:
            remote.send(("error", traceback.format_exc()))
        else:
            remote.send(("ok", result))
        if command == "close":
            break
    remote.close()


class _LocalPipe:
    """A pipe end whose far side is a worker in this process (the in-process variant)."""

    def __init__(self, env_fn: EnvFn, info_keys: Sequence[str], normalise: bool = False) -> None:
        self.worker = _SlotWorker(env_fn(), info_keys, normalise)
        self._reply: Any = None

    def send(self, message: tuple[str, Any]) -> None:
        self._reply = ("ok", self.worker.handle(*message))

    def recv(self) -> tuple[str, Any]:
        reply, self._reply = self._reply, None
        return reply


class AgentSlots:
    """What the agent-slot ``VecEnv`` s share (this one's and :mod:`baselines.sb3_vector`'s):
    slot ``k * N + j`` is robot ``j`` of sub-env ``k``, and the seeds are per sub-env."""

    num_envs: int
    num_agents: int

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Sub-env ``k`` gets ``seed + k`` at its next reset (every slot of it reports that)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, np.iinfo(np.uint32).max))
        self._seeds = [seed + i // self.num_agents for i in range(self.num_envs)]
        return list(self._seeds)

    def _get_indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int | np.integer):
            return [int(indices)]
        return [int(i) for i in indices]


class AgentVecEnv(AgentSlots, VecEnv):
    """``K`` parallel envs as one SB3 ``VecEnv`` with a slot per agent, stepped in-process.

    Args:
        env_fns: One callable per sub-env, each returning a PettingZoo ``ParallelEnv``; all
            must have the same number of agents and the same spaces.
        info_keys: Env info entries copied into each slot's info dict.
        normalise_actions: SB3 acts in ``[-1, 1]^3``, each sub-env's fraction of its own
            action box (:data:`ACTION_CONVENTIONS`), instead of in its units.
    """

    def __init__(
        self,
        env_fns: Sequence[EnvFn],
        info_keys: Sequence[str] = DEFAULT_INFO_KEYS,
        normalise_actions: bool = False,
    ):
        self._pipes = [_LocalPipe(fn, info_keys, normalise_actions) for fn in env_fns]
        self._setup([pipe.worker.handle("spec", None) for pipe in self._pipes])

    def _setup(self, specs: list[tuple]) -> None:
        if not specs:
            raise ValueError("need at least one env")
        agents, observation_space, action_space, _ = specs[0]
        # Shapes, not bounds: a task cycle's scenarios may bound actions differently (a map at
        # another length scale), each env clips to its own, and SB3 gets sub-env 0's spaces
        # (as VectorAgentVecEnv does).
        for k, spec in enumerate(specs[1:], start=1):
            if (
                len(spec[0]) != len(agents)
                or spec[1].shape != observation_space.shape
                or spec[2].shape != action_space.shape
            ):
                raise ValueError(
                    f"sub-env {k} differs from sub-env 0 (agents {spec[0]} vs {agents}, or "
                    "its space shapes): all sub-envs must share agents count and shapes"
                )
        self.agents = list(agents)
        self.num_agents = len(agents)
        self.num_sub_envs = len(self._pipes)
        self.waiting = False
        self.closed = False
        super().__init__(self.num_sub_envs * self.num_agents, observation_space, action_space)

    # -- pipes ------------------------------------------------------------------------------
    def _send(self, k: int, command: str, data: Any) -> None:
        self._pipes[k].send((command, data))

    def _recv(self, k: int) -> Any:
        try:
            status, value = self._pipes[k].recv()
        except EOFError:
            raise RuntimeError(f"the worker process of sub-env {k} died") from None
        if status == "error":
            raise RuntimeError(f"sub-env {k} failed:\n{value}")
        return value

    def _call(self, command: str, data: Sequence[Any]) -> list[Any]:
        """Sends ``data[k]`` to sub-env ``k``, for every sub-env, then gathers the replies."""
        for k, item in enumerate(data):
            self._send(k, command, item)
        return [self._recv(k) for k in range(len(data))]

    def _broadcast(self, command: str, data: Any, subs: Iterable[int] | None = None) -> list:
        subs = list(range(len(self._pipes))) if subs is None else list(subs)
        for k in subs:
            self._send(k, command, data)
        return [self._recv(k) for k in subs]

    def _subs(self, indices) -> tuple[list[int], list[int]]:
        """Sub-envs holding the slots ``indices``, and for each slot its sub-env."""
        slots = self._get_indices(indices)
        owners = [i // self.num_agents for i in slots]
        return sorted(set(owners)), owners

    # -- VecEnv API -------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        a = self.num_agents
        data = [(self._seeds[k * a], self._options[k * a]) for k in range(self.num_sub_envs)]
        results = self._call("reset", data)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [info for _, infos in results for info in infos]
        return np.concatenate([obs for obs, _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions).reshape(self.num_sub_envs, self.num_agents, -1)
        for k in range(self.num_sub_envs):
            self._send(k, "step", actions[k])
        self.waiting = True

    def step_wait(self):
        results = [self._recv(k) for k in range(self.num_sub_envs)]
        self.waiting = False
        obs, rewards, dones, infos = [], [], [], []
        for k, (o, r, d, info, reset_infos) in enumerate(results):
            obs.append(o)
            rewards.append(r)
            dones.append(d)
            infos.extend(info)
            if reset_infos is not None:
                a = self.num_agents
                self.reset_infos[k * a : (k + 1) * a] = reset_infos
        return np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for k in range(self.num_sub_envs):
                self._pipes[k].recv()
        self._broadcast("close", None)
        self.closed = True

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        subs, owners = self._subs(indices)
        values = dict(zip(subs, self._broadcast("get_attr", attr_name, subs), strict=True))
        return [values[k] for k in owners]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        subs, _ = self._subs(indices)
        self._broadcast("set_attr", (attr_name, value), subs)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        subs, owners = self._subs(indices)
        calls = self._broadcast("env_method", (method_name, method_args, method_kwargs), subs)
        values = dict(zip(subs, calls, strict=True))
        return [values[k] for k in owners]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        # The sub-envs are PettingZoo envs, never gymnasium wrappers.
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> list[np.ndarray | None]:
        return self._broadcast("render", None)


class SubprocAgentVecEnv(AgentVecEnv):
    """:class:`AgentVecEnv` with each sub-env in its own worker process (for throughput).

    Args:
        env_fns: One picklable callable per sub-env (cloudpickle is used, so lambdas work).
        info_keys: Env info entries copied into each slot's info dict.
        start_method: ``multiprocessing`` start method; default ``forkserver`` where it exists
            (fork is unsafe once torch has started threads), else ``spawn``.
        normalise_actions: As :class:`AgentVecEnv`'s.
    """

    def __init__(
        self,
        env_fns: Sequence[EnvFn],
        info_keys: Sequence[str] = DEFAULT_INFO_KEYS,
        start_method: str | None = None,
        normalise_actions: bool = False,
    ) -> None:
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        if start_method == "forkserver":
            # Workers then fork from a server that has imported SB3, torch and the env once,
            # instead of each importing them anew (seconds per worker). Only a hint: it takes
            # effect when this process starts its forkserver.
            ctx.set_forkserver_preload([__name__])
        self._pipes, self.processes = [], []
        for fn in env_fns:
            remote, work_remote = ctx.Pipe()
            args = (
                work_remote,
                remote,
                CloudpickleWrapper(fn),
                tuple(info_keys),
                normalise_actions,
            )
            # daemon: a crashed trainer must not leave workers behind.
            process = ctx.Process(target=_worker_loop, args=args, daemon=True)
            process.start()
            work_remote.close()
            self._pipes.append(remote)
            self.processes.append(process)
        try:
            self._setup([self._recv(k) for k in range(len(self._pipes))])
        except BaseException:
            self._terminate()
            raise

    def _terminate(self) -> None:
        for process in self.processes:
            if process.is_alive():
                process.terminate()
            process.join()
        for pipe in self._pipes:
            pipe.close()

    def close(self) -> None:
        if getattr(self, "closed", False):
            return
        try:
            super().close()
        finally:
            self._terminate()
            self.closed = True


def make_vec_env(
    env_fns: Sequence[EnvFn],
    processes: bool | None = None,
    info_keys: Sequence[str] = DEFAULT_INFO_KEYS,
    normalise_actions: bool = False,
) -> AgentVecEnv:
    """Worker processes when there are spare cores for them (or as told), else in-process.

    A worker only pays off with a core of its own beside the learner's: on this project's
    2-core machines in-process stepping is faster (``benchmarks/rl_throughput.py``).
    """
    if processes is None:
        processes = len(env_fns) > 1 and (os.cpu_count() or 1) > len(env_fns)
    if processes:
        return SubprocAgentVecEnv(env_fns, info_keys, normalise_actions=normalise_actions)
    return AgentVecEnv(env_fns, info_keys, normalise_actions)


def check_model_spaces(env, observation_space, action_space, name: str) -> None:
    """Refuses a saved model whose observation or action shape (``None``: unknown) differs
    from ``env``'s, naming ``name``: one rule for every kind of saved model."""
    agent = env.possible_agents[0]
    for what, ours, theirs in (
        ("observation", env.observation_space(agent), observation_space),
        ("action", env.action_space(agent), action_space),
    ):
        shape = None if theirs is None else theirs.shape
        if shape != ours.shape:
            raise ValueError(
                f"{name}: the model's {what} shape {shape} differs from the env's "
                f"{ours.shape}; build the env with the overrides in the model's train.json"
            )


class SB3Policy:
    """A trained SB3 model as a policy for :func:`vform_eval.rollout.record_episode`.

    ``act(observations, infos)`` answers all agents present with one batched,
    deterministic ``model.predict`` on their observations (``infos`` are not read). There
    is no ``predict`` of its own: SB3's, with SB3's signature, is ``self.model.predict``.

    Args:
        model: A loaded SB3 model.
        agents: The env's agent names, in order.
        kind: ``"ppo"``, ``"sac"``, ``"bc"`` or ``"dagger"`` (for display).
        scale: ``(3,)`` what the model's actions are multiplied by before they are sent:
            the env's action bounds for a model of normalised actions
            (:data:`ACTION_CONVENTIONS`), ``None`` for absolute ones.
    """

    def __init__(
        self, model, agents: Sequence[str], kind: str = "", scale: np.ndarray | None = None
    ) -> None:
        self.model = model
        self.agents = list(agents)
        self.kind = kind
        self.scale = None if scale is None else np.asarray(scale, dtype=np.float32)
        #: The model's action convention (:data:`ACTION_CONVENTIONS`).
        self.actions = "absolute" if scale is None else "normalised"

    @classmethod
    def load(
        cls,
        kind: str,
        path: str | Path,
        env,
        device: str = "cpu",
        actions: str | None = None,
        trust_pickle: bool = False,
    ) -> SB3Policy:
        """Loads ``path`` (a ``.zip``, or a training folder holding ``model.zip``) for ``env``,
        its actions of the convention ``actions`` (:data:`ACTION_CONVENTIONS`; ``None``: the
        one its ``train.json`` records, :func:`baselines.train_record.action_convention`).
        Nothing in the file is unpickled (:func:`baselines.safe_load.load_sb3`) unless
        ``trust_pickle`` lets SB3 load it its own way.

        Raises:
            UnsafeModelError: (a ``ValueError``) a pickled entry vform cannot rebuild, or
                ``.pth`` members that are not plain weights, and ``trust_pickle`` is False.
            ValueError: Unknown ``kind``, a file that is not such a model, or an observation
                or action space that differs from the env's.
            FileNotFoundError: No model at ``path``.
        """
        if kind not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {kind!r}; choose from {', '.join(ALGORITHMS)}")
        path = Path(path)
        if path.is_dir():
            path = path / "model.zip"
        if not path.is_file():
            raise FileNotFoundError(f"{kind} model {path} not found")
        if not trust_pickle:
            model = load_sb3(ALGORITHMS[kind], path, device=device)
            if actions is None:
                actions = action_convention(path)
            return cls.bind(model, env, kind, str(path), actions)
        try:
            model = ALGORITHMS[kind].load(path, device=device)
        except Exception as exc:
            raise ValueError(f"{path} is not a loadable {kind.upper()} model ({exc})") from exc
        if actions is None:
            actions = action_convention(path)
        return cls.bind(model, env, kind, str(path), actions)

    @classmethod
    def bind(
        cls, model, env, kind: str = "", name: str = "the model", actions: str = "absolute"
    ) -> SB3Policy:
        """The policy of an already loaded ``model`` for ``env``, after checking the spaces;
        ``actions`` is the model's convention (:data:`ACTION_CONVENTIONS`).

        Raises:
            ValueError: The model's observation or action shape differs from the env's, or
                an unknown convention.
        """
        if actions not in ACTION_CONVENTIONS:
            raise ValueError(
                f"{name}: unknown action convention {actions!r} (one of "
                f"{', '.join(ACTION_CONVENTIONS)})"
            )
        base = getattr(env, "unwrapped", env)
        check_model_spaces(base, model.observation_space, model.action_space, name)
        bound = base.action_space(base.possible_agents[0]).high
        return cls(model, base.possible_agents, kind, bound if actions == "normalised" else None)

    def for_env(self, env, name: str = "the model") -> SB3Policy:
        """The same model as a fresh policy for ``env``, with its action convention (checked
        like :meth:`bind`)."""
        return type(self).bind(self.model, env, self.kind, name, self.actions)

    def reset(self) -> None:
        """Feed-forward policies keep no state between steps."""

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        present = [a for a in self.agents if a in observations]
        if not present:
            return {}
        matrix = np.stack([np.asarray(observations[a], dtype=np.float32) for a in present])
        actions, _ = self.model.predict(matrix, deterministic=True)
        if self.scale is not None:
            actions = np.clip(actions, -1.0, 1.0) * self.scale
        return {a: np.asarray(actions[i], dtype=np.float32) for i, a in enumerate(present)}
