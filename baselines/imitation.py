"""The DMPC as teacher: behaviour cloning and DAgger (``vform train --algo bc | dagger``).

One policy shared by every robot, like PPO's here: each robot's observation to its command.
The student is an SB3 PPO model (``MlpPolicy``, PPO's default nets), and only its actor —
the Gaussian's mean, the deterministic action ``predict`` returns — is trained, by Adam on
the mean squared error between that mean and the DMPC's command for the same robot in the
same state, in the action space's units ([map units / s]^2 and [rad / s]^2, averaged over
the three entries). The labels come from :class:`baselines.imitation_data.Collector`: the
training tasks' envs, as ``vform train`` builds them, each with its DMPC, which labels
every state visited.

* ``bc``: one round; the DMPC drives and labels ``timesteps`` transitions; the student is
  fitted for ``epochs`` passes over them.
* ``dagger``: ``rounds`` rounds of ``timesteps / rounds`` new transitions each. In round
  ``i`` a robot's applied command is the DMPC's with probability ``beta_decay ** i`` (round
  0: always, behaviour cloning's data), else the current student's; the DMPC labels every
  state all the same; the new states join all earlier ones, and the student (warm, the
  same optimiser) is fitted for ``epochs`` passes over the whole aggregate.
* ``noise`` (both, default 0.2): where the DMPC drives, the command it applies (never its
  label) is jittered by Gaussian noise of that std, as a fraction of the action bound
  (DART), so the data hold its corrections from the states a slightly wrong student drifts
  into; on ``paper`` these are the V's sharp turns, where the wings pass within a robot
  diameter of each other.

Observations are the env's own, unnormalised: ``vform train``'s PPO normalises rewards
only (:func:`baselines.training_envs.make_training_env`), so a model here carries no
observation statistics, ``SB3Policy`` drives it on raw observations like any PPO model, and
``vform train --algo ppo --init DIR`` (:func:`load_init`, :func:`start_from`) starts PPO
from exactly the weights trained here, the action mean and ``log_std`` included (the value
net stays the untrained one the student was built with: imitation does not learn values).

The output folder is the one ``vform train`` writes (:mod:`baselines.train_output`):
``model.zip`` (``PPO.load`` loads it; ``vform run --policy bc:DIR/model.zip``) and
``train.json`` (algo ``bc`` / ``dagger``, tasks, env options checked at evaluation by
:mod:`baselines.provenance`, hyperparameters, the teacher's settings, and under
``imitation.rounds`` each round's data and losses: the student's loss on the round's new
states *before* fitting them, which for DAgger is its error on the states it drives itself
into, and each epoch's mean loss). There are no checkpoints and no TensorBoard logs.
"""

from __future__ import annotations

import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO
from tqdm import tqdm

import vform_env
from baselines.hyperparameters import check_hyperparameters, default_hyperparameters
from baselines.imitation_data import Collector, Dataset
from baselines.provenance import check_init_options, warn_provenance
from baselines.safe_load import load_sb3
from baselines.sb3 import ALGORITHMS, IMITATION_ALGOS
from baselines.train_output import MODEL, TrainingWrite, check_training_output
from baselines.training_envs import resolve_tasks, training_options
from vform_io.paths import check_writable_folder

__all__ = [
    "IMITATION_ALGOS",
    "ImitationResult",
    "Student",
    "load_init",
    "start_from",
    "train_imitation",
]


class _Spaces(gymnasium.Env):
    """An env of the given spaces that is never stepped: what SB3 needs to build a model."""

    def __init__(self, observation_space, action_space) -> None:
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, dtype=np.float32), {}

    def step(self, action):
        raise RuntimeError("the imitation student's model env is never stepped")


class Student:
    """A PPO model whose actor is fitted to the DMPC's commands.

    Args:
        observation_space, action_space: The training envs' (the model's spaces).
        params: The imitation hyperparameters (:func:`~baselines.hyperparameters.
            default_hyperparameters` of ``bc`` / ``dagger``).
        seed: Seeds the model's initial weights and the minibatch order.

    Raises:
        ValueError: ``policy_kwargs`` that SB3's ``MlpPolicy`` refuses.
    """

    def __init__(self, observation_space, action_space, params: dict, seed: int) -> None:
        ppo = default_hyperparameters("ppo") | {"policy_kwargs": params["policy_kwargs"]}
        try:
            self.model = PPO(
                "MlpPolicy",
                _Spaces(observation_space, action_space),
                seed=seed,
                device="cpu",
                **ppo,
            )
        except (TypeError, ValueError, AssertionError) as exc:
            raise ValueError(
                f"bad imitation policy_kwargs {params['policy_kwargs']}: {exc}"
            ) from None
        policy = self.model.policy
        # The actor: the pi layers and the mean's head (the features are a flatten).
        self.parameters = [
            *policy.pi_features_extractor.parameters(),
            *policy.mlp_extractor.policy_net.parameters(),
            *policy.action_net.parameters(),
        ]
        self.optimizer = torch.optim.Adam(self.parameters, lr=params["learning_rate"])
        self.batch_size = int(params["batch_size"])
        self.generator = torch.Generator().manual_seed(int(seed))

    def mean(self, observations: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean for ``observations`` (before ``predict``'s clipping)."""
        return self.model.policy.get_distribution(observations).mode()

    def act(self, observations: np.ndarray) -> np.ndarray:
        """What the saved model does: ``predict(deterministic=True)``, clipped to the box."""
        actions, _ = self.model.predict(observations, deterministic=True)
        return np.asarray(actions, dtype=np.float32)

    def loss(self, observations: np.ndarray, labels: np.ndarray) -> float:
        """Mean squared error of the actions :meth:`act` gives against ``labels``."""
        if len(labels) == 0:
            return float("nan")
        return float(np.mean((self.act(observations) - labels) ** 2))

    def fit(self, observations: np.ndarray, labels: np.ndarray, epochs: int) -> list[float]:
        """``epochs`` passes of minibatch Adam over the rows; each epoch's mean loss (MSE of
        the mean, unclipped: the labels lie in the box, so it bounds the clipped error)."""
        obs, target = torch.as_tensor(observations), torch.as_tensor(labels)
        policy = self.model.policy
        policy.set_training_mode(True)
        losses = []
        for _ in range(epochs):
            order = torch.randperm(len(target), generator=self.generator)
            total = 0.0
            for start in range(0, len(order), self.batch_size):
                rows = order[start : start + self.batch_size]
                loss = torch.mean((self.mean(obs[rows]) - target[rows]) ** 2)
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                total += float(loss.detach()) * len(rows)
            losses.append(total / len(order))
        policy.set_training_mode(False)
        return losses


@dataclass
class ImitationResult:
    """What :func:`train_imitation` produced: the student's model, ``out_dir/model.zip``,
    and the content of ``train.json``."""

    model: Any
    model_path: Path
    summary: dict


def _check(algo, timesteps, torch_threads, overrides, hyperparameters) -> tuple[dict, dict, int]:
    """The checks that need no scenario: ``(overrides, params, threads)``."""
    if algo not in IMITATION_ALGOS:
        raise ValueError(f"unknown imitation algorithm {algo!r}; choose from bc, dagger")
    threads = 1 if torch_threads is None else torch_threads
    for name, value in (("timesteps", timesteps), ("torch_threads", threads)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be a whole number >= 1, got {value!r}")
    overrides = dict(overrides or {})
    if "max_steps" in overrides:
        raise ValueError("give the episode cap as max_steps=..., not as an env override")
    vform_env.EnvConfig.from_overrides(overrides)
    params = default_hyperparameters(algo) | check_hyperparameters(
        algo, dict(hyperparameters or {})
    )
    rounds = params.get("rounds", 1)
    if timesteps < rounds:
        raise ValueError(
            f"timesteps={timesteps} is fewer than rounds={rounds}: every round labels at "
            "least one transition"
        )
    return overrides, params, int(threads)


def _say(progress: bool, text: str) -> None:
    """A line between the progress bars, on stderr (stdout is the CLI's JSON summary)."""
    if progress:
        tqdm.write(text, file=sys.stderr)


def train_imitation(
    algo: str,
    scenario_or_suite: str | Sequence | Callable,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    *,
    max_steps: int | None = None,
    overrides: dict | None = None,
    hyperparameters: dict | None = None,
    torch_threads: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str | None = None,
) -> ImitationResult:
    """Trains a student by ``bc`` or ``dagger`` on a scenario or suite, into ``out_dir``.

    Args:
        algo: ``"bc"`` or ``"dagger"``.
        scenario_or_suite: A scenario name (built with ``seed``), a suite name,
            ``suite:NAME``, or entries with their scenario built, or a function returning
            them (a user's map: :func:`baselines.training_envs.resolve_tasks`).
        timesteps: The budget of labelled robot transitions, over all rounds.
        seed: Seed of the student, the minibatches, the mixture, a single scenario's build;
            episode ``e`` is reset with ``seed + e``.
        out_dir: Folder for ``model.zip`` and ``train.json``; written only at the end.
        max_steps: Episode cap in control steps; ``None`` (the default): whole scenarios,
            so the student sees every part of every route (labels are cheap, and there is
            no value to bootstrap that short episodes would help).
        overrides: Other :class:`vform_env.EnvConfig` overrides.
        hyperparameters: Updates to ``default_hyperparameters(algo)``.
        torch_threads: torch's intra-op threads (default 1), set with
            ``torch.set_num_threads``.
        progress: Progress bars, and a line per round.
        overwrite: Replace a training vform wrote in ``out_dir``.
        command: The command line, recorded in ``train.json``.

    Raises:
        ValueError: A bad algorithm, budget, thread count, override, hyperparameter,
            scenario or suite, a DMPC that does not fit a task's env, or an ``out_dir``
            that cannot be written or holds what may not be replaced.
        FileExistsError: ``out_dir`` holds a training (without ``overwrite``).
    """
    overrides, params, threads = _check(algo, timesteps, torch_threads, overrides, hyperparameters)
    out_dir = Path(out_dir)
    check_writable_folder(out_dir)
    output = check_training_output(out_dir, "sb3", overwrite, False)
    source, name, tasks = resolve_tasks(scenario_or_suite, seed)
    options = training_options(tasks, overrides, max_steps)
    torch.set_num_threads(threads)
    start = time.perf_counter()
    collector = Collector(tasks, overrides, max_steps, seed)
    student = Student(collector.observation_space, collector.action_space, params, seed)
    rounds = int(params.get("rounds", 1))
    data, records = Dataset(), []
    for index in range(rounds):
        beta = float(params.get("beta_decay", 1.0)) ** index
        share = timesteps // rounds + (timesteps % rounds if index == rounds - 1 else 0)
        tick = time.perf_counter()
        batch = collector.collect(
            share,
            student.act if beta < 1.0 else None,
            beta,
            np.random.default_rng([seed, index]),
            progress,
            f"round {index + 1}/{rounds}: labelling",
            float(params.get("noise", 0.0)),
        )
        before = student.loss(batch.observations, batch.labels)
        data.add(batch, index)
        losses = student.fit(*data.arrays(), params["epochs"])
        record = {
            "round": index,
            "beta": beta,
            **batch.stats(),
            "dataset": len(data),
            "loss_before": before,
            "loss": losses[-1],
            "epoch_losses": losses,
            "wall_time_s": round(time.perf_counter() - tick, 3),
        }
        records.append(record)
        _say(
            progress,
            f"round {index + 1}/{rounds}: beta {beta:.2f}, {len(batch)} new states "
            f"(dataset {len(data)}), {batch.goals} goals in {batch.episodes} episodes, "
            f"{batch.collisions} collisions; loss on them {before:.4g} before, "
            f"{losses[0]:.4g} -> {losses[-1]:.4g} over {len(losses)} epochs",
        )
    wall = time.perf_counter() - start
    summary = _summary(
        algo,
        params,
        threads,
        source,
        name,
        tasks,
        timesteps,
        len(data),
        seed,
        options["num_robots"],
    )
    summary |= {
        "max_steps": max_steps,
        "env_overrides": overrides,
        "env_options": options,
        "wall_time_s": round(wall, 3),
        "command": command,
        "imitation": {
            "teacher": {"policy": "dmpc", "config": collector.teacher_config},
            "loss": "mean squared error of the action mean against the DMPC's command",
            "rounds": records,
        },
    }
    write = TrainingWrite(output)
    try:
        write.start()
        path = write.install_model(student.model.save)
        write.write_summary(summary)
    except BaseException:
        write.abort()
        raise
    write.finish()
    return ImitationResult(student.model, path.parent / MODEL, summary)


def _summary(algo, params, threads, source, name, tasks, timesteps, labelled, seed, num_agents):
    """``train.json``'s keys that every ``vform train`` writes (``baselines.train_output.
    SUMMARY_KEYS``), for an imitation."""
    return {
        "algo": algo,
        "backend": "sb3",
        "source": source,
        "scenario": name if source in ("scenario", "map") else None,
        "suite": name if source == "suite" else None,
        "tasks": [task.as_dict() for task in tasks],
        "timesteps": int(timesteps),
        "num_timesteps": int(labelled),
        "resumed_from": None,
        "resumed_at_timesteps": None,
        "seed": int(seed),
        "n_envs": 1,
        "num_agents": int(num_agents),
        "hyperparameters": params,
        "torch_threads": threads,
        "versions": {
            "python": platform.python_version(),
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
        },
    }


def load_init(
    init: str | Path, options: dict, given: dict, params: dict, trust_pickle: bool = False
):
    """``(model, file, params)`` of ``vform train --init``: the PPO model at ``init`` (a
    ``.zip`` or a training folder), checked against the training's env ``options``
    (:func:`~baselines.provenance.check_init_options`) and the hyperparameters ``given``;
    ``params`` with the model's ``policy_kwargs`` (the nets must be the same to copy). The
    file is read without unpickling anything (:func:`baselines.safe_load.load_sb3`) unless
    ``trust_pickle``.

    Raises:
        FileNotFoundError: No model at ``init``.
        EnvMismatchError: Its ``train.json`` records other env options.
        ValueError: Not a loadable PPO model, or ``policy_kwargs`` given that differ.
    """
    path = Path(init)
    path = path / MODEL if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"init model {path} not found")
    warn_provenance(check_init_options(f"init {path}", path, options))
    if not trust_pickle:
        model = load_sb3(ALGORITHMS["ppo"], path, device="cpu")  # nothing in it unpickled
    else:
        try:
            model = ALGORITHMS["ppo"].load(path, device="cpu")
        except Exception as exc:
            raise ValueError(f"{path} is not a loadable PPO model ({exc})") from None
    kwargs = dict(model.policy_kwargs)
    if "policy_kwargs" in given and given["policy_kwargs"] != kwargs:
        raise ValueError(
            f"--init {path} has policy_kwargs {kwargs}, the run is given "
            f"{given['policy_kwargs']}: drop --hp policy_kwargs (the run takes the model's)"
        )
    return model, path, params | {"policy_kwargs": kwargs}


def start_from(model, init, path: Path, env) -> None:
    """Copies ``init``'s policy weights (actor, action mean, ``log_std``, value net) into the
    new PPO ``model`` on ``env``.

    Raises:
        ValueError: Observation or action shapes that differ from ``env``'s, or nets that
            do not fit.
    """
    for what, mine, theirs in (
        ("observation", env.observation_space, init.observation_space),
        ("action", env.action_space, init.action_space),
    ):
        if mine.shape != theirs.shape:
            raise ValueError(
                f"--init {path}: its {what} shape {theirs.shape} differs from the training "
                f"env's {mine.shape}"
            )
    try:
        model.policy.load_state_dict(init.policy.state_dict())
    except RuntimeError as exc:
        raise ValueError(f"--init {path}: its policy does not fit this PPO ({exc})") from None
