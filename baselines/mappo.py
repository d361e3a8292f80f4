"""MAPPO: PPO with a shared actor per robot and a centralised critic on the env's state.

``vform train --algo mappo`` trains it (:func:`train_mappo`), ``mappo:DIR/model.zip`` drives
it in ``vform run`` / ``compare`` / ``sweep`` (:func:`load_mappo`). It is built from TorchRL's
multi-agent parts, the ones BenchMARL's MAPPO is made of (BenchMARL itself pins a TorchRL
older than the ``clients`` extra's, and PyPI's torchvision, which it requires, does not
import beside the CPU torch build, so it cannot share a venv with the rest):

* the actor: one :class:`torchrl.modules.MultiAgentMLP` shared by every robot
  (``share_params``, not centralised) from the robot's own observation to the mean of a
  Gaussian (:class:`~torchrl.modules.IndependentNormal`) over normalised actions (fractions
  of the env's action box: ``train.json``'s ``actions`` is ``"normalised"``), with a
  state-independent scale; the sample is clipped to the box before it is sent, and the
  unclipped sample is what the loss scores, as SB3's PPO does. (A ``TanhNormal`` was tried
  first: its mean grew until tanh saturated, the commands stuck at the box's corners and
  10 M transitions ended at 2 goals and 140,000 contacts; ``spec.json``'s ``distribution``
  says which one a saved actor is);
* the critic: a shared :class:`~torchrl.modules.MultiAgentMLP` from the robot's observation
  and the env's global state (``state()``: every robot's true pose and target, positions in
  the arena's half-widths about its centre, headings in pi) to the robot's value: MAPPO's
  "agent-specific global state" (Yu et al. 2022). It needs the state, so it only trains;
  the policy acts on observations alone (centralised training, decentralised execution);
* :class:`~torchrl.objectives.ClipPPOLoss` and its GAE (:class:`~torchrl.objectives.value.GAE`),
  per robot (each its own reward and value), advantages normalised per minibatch.

Data come from the same in-process vector env as ``vform train --algo ppo`` (same tasks,
episode cap, random starts and rewards: :func:`baselines.training_envs.training_vector_env`),
``SAME_STEP`` autoreset: a truncated step bootstraps from its final observation and state,
a terminated one (the goal) does not. ``model.zip`` holds the actor's weights as a numpy
``.npz`` (no pickle: loading runs no code) and ``spec.json``; ``tb/`` the TensorBoard logs
(losses, explained variance, the training envs' contacts and goals).
"""

from __future__ import annotations

import functools
import json
import math
import time
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tensordict.nn.distributions import AddStateIndependentNormalScale
from torch import nn
from torch.utils.tensorboard import SummaryWriter
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal, MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss
from tqdm import tqdm

from baselines.provenance import check_envs_options, warn_provenance
from baselines.sb3 import check_model_spaces
from baselines.train_record import model_file
from vform_env.vector import VectorVFormationEnv
from vform_io.paths import write_file_atomically

__all__ = [
    "MAPPOPolicy",
    "collect",
    "load_mappo",
    "mappo_learn",
]

_SPEC = "spec.json"
_WEIGHTS = "actor.npz"


def _mlp(inputs: int, outputs: int, agents: int, arch: Sequence[int]) -> MultiAgentMLP:
    return MultiAgentMLP(
        inputs,
        outputs,
        agents,
        centralized=False,
        share_params=True,
        depth=len(arch),
        num_cells=list(arch),
        activation_class=nn.Tanh,
    )


class _Critic(nn.Module):
    """The value of each robot from its observation and the global state."""

    def __init__(self, obs: int, state: int, agents: int, arch: Sequence[int]) -> None:
        super().__init__()
        self.net = _mlp(obs + state, 1, agents, arch)

    def forward(self, observation: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([observation, state], dim=-1))


def _actor(obs: int, agents: int, params: dict) -> tuple[nn.Sequential, ProbabilisticActor]:
    net = nn.Sequential(
        _mlp(obs, 3, agents, params["net_arch"]),
        AddStateIndependentNormalScale(3, init_value=float(params["log_std_init"])),
    )
    module = TensorDictModule(
        net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")]
    )
    actor = ProbabilisticActor(
        module,
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[("agents", "action")],
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )
    return net, actor


def scaled_state(
    state: np.ndarray, arenas: Sequence[tuple[float, float, float, float]]
) -> np.ndarray:
    """The critic's view of ``state()`` ``(B, 6 N)``: positions in half-widths of each env's
    arena about its centre, headings in pi, so every entry is in ``[-1, 1]`` (the state is
    clipped to the arena)."""
    bounds = np.array(arenas, dtype=np.float64)  # (B, 4): x0, x1, y0, y1
    centre = np.stack([(bounds[:, 0] + bounds[:, 1]) / 2, (bounds[:, 2] + bounds[:, 3]) / 2], 1)
    half = np.stack([(bounds[:, 1] - bounds[:, 0]) / 2, (bounds[:, 3] - bounds[:, 2]) / 2], 1)
    poses = state.reshape(len(state), -1, 3).astype(np.float64)
    out = np.empty_like(poses)
    out[..., :2] = (poses[..., :2] - centre[:, None, :]) / half[:, None, :]
    out[..., 2] = poses[..., 2] / np.pi
    return np.clip(out, -1.0, 1.0).reshape(state.shape).astype(np.float32)


@dataclass
class Rollout:
    """One rollout of ``T`` steps of every env, as :class:`ClipPPOLoss` reads it, and what
    the training envs did meanwhile (contacts begun, episodes ended, goals)."""

    data: TensorDict
    contacts: int
    episodes: int
    goals: int


def collect(
    vector: VectorVFormationEnv,
    actor: ProbabilisticActor,
    steps: int,
    observation: np.ndarray,
    infos: dict,
    fresh: np.ndarray,
    action_filter=None,
) -> tuple[Rollout, np.ndarray, dict, np.ndarray]:
    """``steps`` steps of every env of ``vector`` (``SAME_STEP``) with ``actor`` sampling,
    its commands through ``action_filter`` (the training shield) if given; returns the
    rollout and the observation, infos and fresh-episode flags it ends on."""
    b, n = vector.num_envs, vector.num_robots
    agent = vector.possible_agents[0]
    keys = (
        "obs",
        "state",
        "action",
        "log_prob",
        "reward",
        "next_obs",
        "next_state",
        "term",
        "done",
    )
    rows: dict[str, list] = {key: [] for key in keys}
    contacts = episodes = goals = 0
    arenas = [env.arena for env in vector.envs]
    state = scaled_state(vector.state(), arenas)
    for _ in range(steps):
        td = TensorDict({"agents": {"observation": torch.from_numpy(observation)}}, batch_size=[b])
        # Sampled, not the mean: TorchRL's actors act deterministically unless told (their
        # default interaction type), and a rollout of means gives PPO a zero gradient (every
        # sample's d log pi / d loc is (a - loc) / scale^2 = 0).
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            actor(td)
        action = td["agents", "action"].numpy()
        bounds = np.stack([env.action_space(agent).high for env in vector.envs])
        commands = np.clip(action, -1.0, 1.0) * bounds[:, None, :].astype(np.float64)
        if action_filter is not None:
            commands = action_filter(vector, commands, observation, infos, fresh)
        nxt, reward, terminated, truncated, infos = vector.step(commands)
        ended = infos["_final_obs"]
        fresh = ended
        next_obs = np.where(ended[:, None, None], infos["final_obs"], nxt)
        # An ended env's final state is in the arena of the task it ended (a cycling slot
        # has moved on to its next one): every next state in the arenas of the step's start.
        raw_next = np.where(ended[:, None], infos["final_state"], vector.state())
        next_state = scaled_state(raw_next, arenas)
        rows["obs"].append(observation)
        rows["state"].append(state)
        rows["action"].append(action)
        rows["log_prob"].append(td["agents", "action_log_prob"].numpy())
        rows["reward"].append(reward.astype(np.float32))
        rows["next_obs"].append(next_obs)
        rows["next_state"].append(next_state)
        rows["term"].append(terminated)
        rows["done"].append(terminated | truncated | ended[:, None])
        contacts += int(
            np.where(ended[:, None], infos["final_info"]["collisions"], infos["collisions"]).sum()
        )
        episodes += int(ended.sum())
        goals += int((ended & ~truncated.any(axis=1)).sum())
        observation = nxt
        arenas = [env.arena for env in vector.envs]
        state = scaled_state(vector.state(), arenas)
    arrays = {key: np.stack(value, axis=1) for key, value in rows.items()}  # (B, T, ...)
    tiled = lambda s: torch.from_numpy(np.repeat(s[:, :, None, :], n, axis=2))  # noqa: E731
    data = TensorDict(
        {
            "agents": {
                "observation": torch.from_numpy(arrays["obs"]),
                "state": tiled(arrays["state"]),
                "action": torch.from_numpy(arrays["action"]),
                "action_log_prob": torch.from_numpy(arrays["log_prob"]),
            },
            "next": {
                "agents": {
                    "observation": torch.from_numpy(arrays["next_obs"]),
                    "state": tiled(arrays["next_state"]),
                    "reward": torch.from_numpy(arrays["reward"])[..., None],
                    "terminated": torch.from_numpy(arrays["term"])[..., None],
                    "done": torch.from_numpy(arrays["done"])[..., None],
                }
            },
        },
        batch_size=[b, steps],
    )
    infos = {key: value for key, value in infos.items() if key in vector.info_layout}
    return Rollout(data, contacts, episodes, goals), observation, infos, fresh


def _explained_variance(values: torch.Tensor, targets: torch.Tensor) -> float:
    variance = targets.var()
    return float("nan") if variance == 0 else float(1 - (targets - values).var() / variance)


def mappo_learn(
    vector: VectorVFormationEnv,
    params: dict,
    timesteps: int,
    seed: int,
    writer: SummaryWriter | None = None,
    progress: bool = True,
    action_filter=None,
    checkpoints: tuple[Path, int] | None = None,
) -> tuple[nn.Sequential, dict]:
    """Trains MAPPO on ``vector`` for ``timesteps`` robot transitions; returns the actor's
    network and what the training envs did (``transitions``, ``contacts``, ``episodes``,
    ``goals``). ``checkpoints`` ``(folder, every)`` saves the actor as
    ``mappo_<transitions>_steps.zip`` there each time ``every`` more transitions are done."""
    torch.manual_seed(seed)
    b, n = vector.num_envs, vector.num_robots
    obs_dim = vector.single_observation_space.shape[-1]
    state_dim = 6 * n
    net, actor = _actor(obs_dim, n, params)
    critic = TensorDictModule(
        _Critic(obs_dim, state_dim, n, params["critic_arch"]),
        in_keys=[("agents", "observation"), ("agents", "state")],
        out_keys=[("agents", "state_value")],
    )
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=params["clip_range"],
        entropy_coeff=params["ent_coef"],
        critic_coeff=params["vf_coef"],
        loss_critic_type="l2",
        normalize_advantage=True,
        normalize_advantage_exclude_dims=(-2,),  # per robot: its own advantage scale
    )
    loss.set_keys(
        reward=("agents", "reward"),
        action=("agents", "action"),
        sample_log_prob=("agents", "action_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
        advantage=("agents", "advantage"),
        value_target=("agents", "value_target"),
    )
    loss.make_value_estimator(gamma=params["gamma"], lmbda=params["gae_lambda"])
    optimiser = torch.optim.Adam(loss.parameters(), lr=params["learning_rate"])
    observation, infos = vector.reset(seed=seed)
    fresh = np.ones(vector.num_envs, dtype=bool)
    steps = params["n_steps"]
    per_rollout = b * n * steps
    rollouts = max(1, math.ceil(timesteps / per_rollout))
    minibatch = max(1, params["batch_size"] // n)  # env-steps, each of n robots
    totals = {"transitions": 0, "contacts": 0, "episodes": 0, "goals": 0}
    bar = tqdm(
        total=rollouts * per_rollout, unit="step", desc="training MAPPO", disable=not progress
    )
    for index in range(rollouts):
        rollout, observation, infos, fresh = collect(
            vector, actor, steps, observation, infos, fresh, action_filter
        )
        data = rollout.data
        with torch.no_grad():
            loss.value_estimator(
                data,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        flat = data.reshape(-1)
        for _ in range(params["n_epochs"]):
            # Minibatches of at least `minibatch` env-steps: a remainder of one would give
            # the advantage normalisation a standard deviation of a single value (NaN).
            order = torch.randperm(flat.shape[0])
            for indices in order.tensor_split(max(1, flat.shape[0] // minibatch)):
                batch = flat[indices]
                parts = loss(batch)
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                optimiser.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), params["max_grad_norm"])
                optimiser.step()
        totals["transitions"] += per_rollout
        if checkpoints is not None:
            folder, every = checkpoints
            if totals["transitions"] // every > (totals["transitions"] - per_rollout) // every:
                folder.mkdir(parents=True, exist_ok=True)
                spec = training_spec(vector, params)
                name = f"mappo_{totals['transitions']}_steps.zip"
                save = functools.partial(_save_to, net=net, spec=spec)
                write_file_atomically(folder / name, save)
        totals["contacts"] += rollout.contacts
        totals["episodes"] += rollout.episodes
        totals["goals"] += rollout.goals
        if writer is not None:
            step = totals["transitions"]
            with torch.no_grad():
                values = critic(flat.clone())["agents", "state_value"]
            writer.add_scalar("train/value_loss", parts["loss_critic"].item(), step)
            writer.add_scalar("train/policy_loss", parts["loss_objective"].item(), step)
            writer.add_scalar("train/entropy", parts["entropy"].item(), step)
            writer.add_scalar(
                "train/explained_variance",
                _explained_variance(values, flat["agents", "value_target"]),
                step,
            )
            writer.add_scalar(
                "rollout/reward_mean", float(data["next", "agents", "reward"].mean()), step
            )
            writer.add_scalar("train_env/contacts", rollout.contacts, step)
            writer.add_scalar("train_env/contacts_total", totals["contacts"], step)
            writer.add_scalar("train_env/episodes", rollout.episodes, step)
            if rollout.episodes:
                writer.add_scalar("train_env/goal_rate", rollout.goals / rollout.episodes, step)
        bar.update(per_rollout)
        del index
    bar.close()
    return net, totals


# -- the saved model -------------------------------------------------------------------------
def _save_to(path, *, net: nn.Sequential, spec: dict) -> None:
    save_actor(Path(path), net, spec)


def save_actor(path: Path, net: nn.Sequential, spec: dict) -> None:
    """``model.zip`` at ``path``: the actor's weights as a numpy ``.npz`` and its spec."""
    arrays = {key: value.detach().cpu().numpy() for key, value in net.state_dict().items()}
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(_SPEC, json.dumps(spec, indent=1))
        with archive.open(_WEIGHTS, "w") as handle:
            np.savez(handle, **arrays)


def _read_actor(path: Path, name: str) -> tuple[nn.Sequential, dict]:
    """The actor saved at ``path``, read without unpickling anything."""
    try:
        with zipfile.ZipFile(path) as archive:
            spec = json.loads(archive.read(_SPEC))
            with archive.open(_WEIGHTS) as handle:
                data = np.load(handle, allow_pickle=False)
                weights = {key: torch.from_numpy(np.array(data[key])) for key in data.files}
        if spec.get("distribution", "tanh") not in ("normal", "tanh"):
            raise ValueError(f"distribution {spec['distribution']!r:.40} is not normal or tanh")
        net, _ = _actor(int(spec["observation_size"]), int(spec["num_agents"]), spec["params"])
        net.load_state_dict(weights)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, zipfile.BadZipFile) as exc:
        raise ValueError(
            f"{name}: {path} is not a MAPPO model written by vform train ({exc})"
        ) from None
    return net, spec


def _clip(loc: torch.Tensor) -> torch.Tensor:
    return loc.clamp(-1.0, 1.0)


class MAPPOPolicy:
    """A trained MAPPO actor as a :class:`vform_model.policy.Policy`: every robot's
    deterministic action (the Gaussian's mean clipped to ``[-1, 1]``; ``tanh(loc)`` for an
    actor whose ``spec.json`` says ``"distribution": "tanh"``), scaled to the env's action
    box.

    Args:
        net: The actor's network.
        spec: Its ``spec.json`` (observation size, robots, hyperparameters).
        env: The env it drives (its agents and action box).
    """

    def __init__(self, net: nn.Sequential, spec: dict, env) -> None:
        base = getattr(env, "unwrapped", env)
        self.net, self.spec = net, spec
        self.agents = list(base.possible_agents)
        self.scale = base.action_space(self.agents[0]).high.astype(np.float32)

    def for_env(self, env, name: str = "the model") -> MAPPOPolicy:
        """The same actor as a fresh policy for ``env`` (its spaces checked)."""
        _check_spaces(self.spec, env, name)
        return MAPPOPolicy(self.net, self.spec, env)

    def reset(self) -> None:
        """Feed-forward: nothing to reset."""

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        present = [a for a in self.agents if a in observations]
        if not present:
            return {}
        matrix = np.zeros((len(self.agents), int(self.spec["observation_size"])), np.float32)
        for a in present:
            matrix[self.agents.index(a)] = observations[a]
        with torch.no_grad():
            loc = self.net[0](torch.from_numpy(matrix)[None])[0]
        squash = torch.tanh if self.spec.get("distribution", "tanh") == "tanh" else _clip
        actions = squash(loc).numpy() * self.scale
        return {a: actions[self.agents.index(a)] for a in present}


def _check_spaces(spec: dict, env, name: str) -> None:
    base = getattr(env, "unwrapped", env)
    observation = spaces.Box(-np.inf, np.inf, (int(spec["observation_size"]),))
    check_model_spaces(base, observation, spaces.Box(-1.0, 1.0, (3,)), name)
    if len(base.possible_agents) != int(spec["num_agents"]):
        raise ValueError(
            f"{name}: trained for {spec['num_agents']} robots, the env flies "
            f"{len(base.possible_agents)}"
        )


def load_mappo(
    kind: str,
    path: str | Path,
    envs: Sequence,
    allow_mismatch: bool = False,
    name: str | None = None,
    trust_pickle: bool = False,
) -> MAPPOPolicy:
    """The MAPPO model at ``path`` (a ``model.zip`` or its training folder) as a policy for
    ``envs[0]``, checked against every env (its ``train.json`` env options, then the spaces);
    the signature is :func:`baselines.provenance.load_trained`'s. A MAPPO file holds no
    pickle (:func:`save_actor`), so ``trust_pickle`` changes nothing.

    Raises:
        FileNotFoundError: No model at ``path``.
        EnvMismatchError: The training's env options differ from an env's.
        ValueError: Not a MAPPO model of vform's, or its spaces differ from an env's.
    """
    name = f"{kind}:{path}" if name is None else name
    model = model_file(path)
    if not model.is_file():
        raise FileNotFoundError(f"{kind} model {model} not found")
    messages = check_envs_options(name, model, envs, allow_mismatch)
    net, spec = _read_actor(model, name)
    for env in envs:
        _check_spaces(spec, env, name)
    warn_provenance(messages)
    return MAPPOPolicy(net, spec, envs[0])


def training_spec(vector: VectorVFormationEnv, params: dict) -> dict:
    """What ``spec.json`` records of an actor trained on ``vector``."""
    return {
        "algo": "mappo",
        "observation_size": int(vector.single_observation_space.shape[-1]),
        "num_agents": int(vector.num_robots),
        "distribution": "normal",  # the mean is clipped to the box (an older actor: "tanh")
        "params": params,
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
