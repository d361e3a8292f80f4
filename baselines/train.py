"""Train PPO or SAC with one policy shared by every robot (``vform train``).

:func:`train` builds ``n_envs`` sub-envs behind the agent-slot adapter of
:mod:`baselines.sb3`, learns for ``timesteps`` *agent* transitions (one robot for one
control step; an env step of N robots is N of them), and leaves in ``out_dir``:

* ``model.zip`` — the trained model (``vform compare --policies ppo:DIR/model.zip``);
* ``train.json`` — algorithm, scenario or suite (with content hashes), timesteps, seed,
  wall time, env overrides, ``env_options`` (every :class:`vform_env.EnvConfig` field of the
  training envs as resolved, a list where a suite's scenarios differ: what
  :func:`baselines.provenance.make_policy` checks an evaluation env against),
  hyperparameters, torch threads, library versions (after a resume, the earlier run's
  summary is kept under ``previous``);
* ``tb/`` — TensorBoard logs (``tensorboard --logdir DIR/tb``);
* ``checkpoints/`` — periodic checkpoints (:class:`~stable_baselines3.common.callbacks.
  CheckpointCallback`; SAC's also keep the replay buffer) to resume from.

Episodes are capped at :data:`DEFAULT_MAX_STEPS` control steps (50 s) by default: a whole
scenario runs 1900-3100 steps, and shorter episodes give many more starts per budget, while
truncation is passed to SB3 as a time limit so values are bootstrapped, not cut to zero.
Rewards are the env's own (:class:`vform_env.EnvConfig` weights), so the RL baselines
optimise the stage cost the DMPC minimises; for learning they are divided by a running
estimate of the return's standard deviation (``VecNormalize``, rewards only), since a
leader that lags behind its reference costs the squared lag every step and the raw values
span five orders of magnitude. With a suite, each sub-env cycles through the
suite's scenarios, one episode each, sub-env ``k`` starting at entry ``k``.

Everything is checked before the first worker starts or ``out_dir`` is created: the
hyperparameters (:mod:`baselines.hyperparameters`), the env options against every
training scenario, that ``out_dir`` can be written, and, with ``resume``, that no
hyperparameter given differs from the checkpoint's (a resumed run keeps them). A failed
check leaves nothing behind.
"""

from __future__ import annotations

import importlib.util
import json
import platform
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import stable_baselines3
import torch
from pettingzoo import ParallelEnv
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
from tqdm import tqdm

import vform_env
from baselines.hyperparameters import (
    check_hyperparameters,
    check_resume_hyperparameters,
    check_rollout,
    default_hyperparameters,
)
from baselines.provenance import env_options
from baselines.sb3 import ALGORITHMS, make_vec_env
from vform_env import scenarios, suites
from vform_env.suites import SuiteEntry
from vform_io.paths import check_writable_folder

__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_TORCH_THREADS",
    "TaskCycle",
    "TrainResult",
    "check_hyperparameters",
    "default_hyperparameters",
    "train",
]

DEFAULT_MAX_STEPS = 500
# The learner's intra-op threads. Its 64x64 nets gain ~3 % from a second thread (one PPO
# update, 2 sub-envs: 0.20 s vs 0.195 s on the 2-core machine), but a thread on a busy core
# stalls every op: with torch's default count and one core taken, in-process PPO ran at
# 247 transitions/s against 4,926 with one thread; `vform train --vec inproc` on 2 cores
# at a load average of 4-5, 10k transitions: 1,360-3,570/s with 1 thread, 180-340/s with 2.
# The other cores are the env workers'.
DEFAULT_TORCH_THREADS = 1
_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")


class TaskCycle(ParallelEnv):
    """Several parallel envs with the same agents and spaces, one episode each in turn.

    ``reset(seed=s)`` starts the next env's episode with seed ``s`` and seeds a stream from
    which every later ``reset(seed=None)`` draws its env's seed, so a seeded cycle replays.

    Args:
        envs: The envs to cycle over.
        start: Index of the first env.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "vform_task_cycle",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(self, envs: Sequence[ParallelEnv], start: int = 0) -> None:
        if not envs:
            raise ValueError("TaskCycle needs at least one env")
        first = envs[0]
        for env in envs[1:]:
            if list(env.possible_agents) != list(first.possible_agents):
                raise ValueError("every env of a TaskCycle must have the same agents")
        self.envs = list(envs)
        self.possible_agents = list(first.possible_agents)
        self.render_mode = None
        self._next = start % len(self.envs)
        self.current = self.envs[self._next]
        self._seeds: np.random.Generator | None = None

    @property
    def agents(self) -> list[str]:
        return self.current.agents

    def observation_space(self, agent: str):
        return self.current.observation_space(agent)

    def action_space(self, agent: str):
        return self.current.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.current = self.envs[self._next]
        self._next = (self._next + 1) % len(self.envs)
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        elif self._seeds is not None:
            seed = int(self._seeds.integers(2**31 - 1))
        return self.current.reset(seed=seed, options=options)

    def step(self, actions: dict):
        return self.current.step(actions)

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass(frozen=True)
class EnvFactory:
    """Builds one training sub-env (picklable, so it can be built in a worker process).

    Attributes:
        tasks: The scenarios, as suite entries (the hash is checked at build time).
        overrides: :class:`vform_env.EnvConfig` overrides for every task.
        max_steps: Episode cap (``None``: each task's own length).
        start: Index of the sub-env's first task.
    """

    tasks: tuple[SuiteEntry, ...]
    overrides: dict = field(default_factory=dict)
    max_steps: int | None = DEFAULT_MAX_STEPS
    start: int = 0

    def __call__(self) -> ParallelEnv:
        envs = []
        for task in self.tasks:
            caps = [m for m in (task.max_steps, self.max_steps) if m is not None]
            overrides = {**self.overrides, "max_steps": min(caps) if caps else None}
            envs.append(vform_env.parallel_env(suites.build(task), **overrides))
        return envs[0] if len(envs) == 1 else TaskCycle(envs, self.start)


def resolve_tasks(scenario_or_suite: str, seed: int) -> tuple[str, str, tuple[SuiteEntry, ...]]:
    """``("scenario" | "suite", name, entries)`` for a scenario name, a suite name or
    ``suite:NAME``. A single scenario is built with ``seed`` (like ``vform run``)."""
    kind, _, rest = scenario_or_suite.partition(":")
    if rest and kind == "suite":
        return "suite", rest, tuple(suites.suite(rest))
    if rest and kind == "scenario":
        scenario_or_suite = rest
    elif rest:
        raise ValueError(f"expected a scenario, a suite or suite:NAME, got {scenario_or_suite!r}")
    if scenario_or_suite in scenarios.names():
        scenario = scenarios.get_scenario(scenario_or_suite, seed)
        entry = SuiteEntry(scenario_or_suite, seed, scenario.content_hash(), None)
        return "scenario", scenario_or_suite, (entry,)
    if scenario_or_suite in suites.suite_names():
        return "suite", scenario_or_suite, tuple(suites.suite(scenario_or_suite))
    raise ValueError(
        f"unknown scenario or suite {scenario_or_suite!r}; scenarios: "
        f"{', '.join(scenarios.names())}; suites: {', '.join(suites.suite_names())}"
    )


def make_training_env(
    tasks: Sequence[SuiteEntry],
    n_envs: int,
    overrides: dict | None = None,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    processes: bool | None = None,
    gamma: float = 0.99,
) -> VecNormalize:
    """The agent-slot ``VecEnv`` of ``n_envs`` sub-envs over ``tasks``, monitored (episode
    returns in the raw reward) and with rewards scaled by their running return deviation.

    Only rewards are normalised, never observations, so a trained model needs no saved
    statistics to act: ``SB3Policy`` feeds it raw observations.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    fns = [
        EnvFactory(tuple(tasks), dict(overrides or {}), max_steps, start=k) for k in range(n_envs)
    ]
    monitored = VecMonitor(make_vec_env(fns, processes))
    return VecNormalize(monitored, norm_obs=False, norm_reward=True, gamma=gamma)


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over agent transitions (SB3's own needs ``rich`` as well)."""

    def _on_training_start(self) -> None:
        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.bar = tqdm(total=total, unit="step", desc=f"training {type(self.model).__name__}")

    def _on_step(self) -> bool:
        # The last rollout overshoots the budget by up to one batch: stop the bar at 100 %.
        self.bar.update(min(self.training_env.num_envs, self.bar.total - self.bar.n))
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


@dataclass
class TrainResult:
    """What :func:`train` produced.

    Attributes:
        model: The trained SB3 model.
        model_path: ``out_dir/model.zip``.
        summary: The content of ``train.json``.
    """

    model: Any
    model_path: Path
    summary: dict


def _beside(checkpoint: Path, what: str) -> Path | None:
    """The ``replay_buffer`` or ``vecnormalize`` file CheckpointCallback saved with it."""
    match = _CHECKPOINT.match(checkpoint.name)
    if match is None:
        return None
    path = checkpoint.with_name(f"{match['prefix']}_{what}_{match['steps']}_steps.pkl")
    return path if path.is_file() else None


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
    }


def _training_options(
    tasks: Sequence[SuiteEntry], overrides: dict, max_steps: int | None
) -> dict[str, Any]:
    """The resolved env options of the training tasks (:func:`~baselines.provenance.
    env_options`), a list of the values where tasks differ. Building each task's env here
    also fails on a scenario the overrides cannot be flown on before any worker starts."""
    per_task = []
    for task in tasks:
        env = EnvFactory((task,), overrides, max_steps)()
        per_task.append(env_options(env))
        env.close()
    robots = sorted({options["num_robots"] for options in per_task})
    if len(robots) > 1:
        raise ValueError(
            f"the training scenarios fly V's of {robots} robots: one shared policy needs the "
            "same number in every one (set num_robots)"
        )
    merged = {}
    for name in per_task[0]:
        values = []
        for options in per_task:
            if options[name] not in values:
                values.append(options[name])
        merged[name] = values[0] if len(values) == 1 else values
    return merged


def _load_checkpoint(cls, resume: Path, env, algo: str, tb: str, verbose: int):
    statistics = _beside(resume, "vecnormalize")
    if statistics is not None:
        env = VecNormalize.load(str(statistics), env.venv)
    try:
        model = cls.load(resume, env=env, device="cpu", tensorboard_log=tb, verbose=verbose)
    except Exception as exc:
        raise ValueError(f"{resume} is not a loadable {algo.upper()} checkpoint ({exc})") from None
    buffer = _beside(resume, "replay_buffer")
    if buffer is not None and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(buffer)
    return model, env


def train(
    algo: str,
    scenario_or_suite: str,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    n_envs: int = 2,
    resume: str | Path | None = None,
    *,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    overrides: dict | None = None,
    hyperparameters: dict | None = None,
    checkpoint_every: int = 50_000,
    processes: bool | None = None,
    torch_threads: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str | None = None,
    verbose: int = 0,
) -> TrainResult:
    """Trains ``algo`` on a scenario or a suite and saves it in ``out_dir``.

    Args:
        algo: ``"ppo"`` or ``"sac"``.
        scenario_or_suite: A scenario name (built with ``seed``), a suite name, or
            ``suite:NAME``.
        timesteps: Total agent transitions to reach; when resuming, training continues from
            the checkpoint's count up to this total.
        seed: Seed of the model, the sub-envs' first resets (sub-env ``k``: ``seed + k``)
            and a single scenario's build.
        out_dir: Folder for ``model.zip``, ``train.json``, ``tb/``, ``checkpoints/``;
            created only once every check has passed.
        n_envs: Sub-envs (each contributes one slot per robot).
        resume: A checkpoint (or model) ``.zip`` to continue from; the run keeps that model's
            hyperparameters (a ``hyperparameters`` entry that differs from them is an
            error), its reward statistics, and a SAC checkpoint's replay buffer.
        max_steps: Training episode cap in control steps (``None``: whole scenarios).
        overrides: Other :class:`vform_env.EnvConfig` overrides (e.g. reward weights).
        hyperparameters: Updates to :func:`default_hyperparameters`, checked by
            :func:`~baselines.hyperparameters.check_hyperparameters`.
        checkpoint_every: Agent transitions between checkpoints.
        processes: Sub-envs in worker processes; default: when ``n_envs > 1`` and there are
            more cores than sub-envs.
        torch_threads: torch's intra-op threads, set for this process with
            ``torch.set_num_threads`` when training starts (and left so);
            ``None``: :data:`DEFAULT_TORCH_THREADS`.
        progress: Show a progress bar.
        overwrite: Replace an existing ``out_dir/model.zip`` (only one that ``vform
            train`` wrote: a ``train.json`` lies beside it).
        command: The command line, recorded in ``train.json``.
        verbose: SB3 verbosity.

    Raises:
        ValueError: Unknown algorithm, scenario, suite or hyperparameter; a bad
            hyperparameter value or size; a ``hyperparameters`` entry that differs from the
            ``resume`` checkpoint's; an ``out_dir`` that cannot be written.
        FileExistsError: ``out_dir/model.zip`` exists (without ``resume`` or ``overwrite``).
        FileNotFoundError: ``resume`` does not exist.
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")
    for name, value, low in (
        ("timesteps", timesteps, 1),
        ("n_envs", n_envs, 1),
        ("checkpoint_every", checkpoint_every, 1),
        ("torch_threads", DEFAULT_TORCH_THREADS if torch_threads is None else torch_threads, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    threads = DEFAULT_TORCH_THREADS if torch_threads is None else int(torch_threads)
    overrides = dict(overrides or {})
    if "max_steps" in overrides:
        raise ValueError("give the episode cap as max_steps=..., not as an env override")
    vform_env.EnvConfig.from_overrides(overrides)  # fail on a typo before any scenario build
    given = check_hyperparameters(algo, dict(hyperparameters or {}))
    params = default_hyperparameters(algo) | given
    out_dir = Path(out_dir)
    check_writable_folder(out_dir)
    model_path = out_dir / "model.zip"
    if model_path.exists() and resume is None and not overwrite:
        raise FileExistsError(f"{model_path} already exists (pass --overwrite or --resume)")
    if model_path.exists() and not (out_dir / "train.json").is_file():
        raise ValueError(
            f"refusing to replace {model_path}: vform train did not write it (no train.json "
            "beside it)"
        )
    if resume is not None and not Path(resume).is_file():
        raise FileNotFoundError(f"checkpoint {resume} not found")
    source, name, tasks = resolve_tasks(scenario_or_suite, seed)
    options = _training_options(tasks, overrides, max_steps)
    if resume is None:
        check_rollout(algo, params, n_envs * options["num_robots"], n_envs)

    torch.set_num_threads(threads)
    start = time.perf_counter()
    env = make_training_env(tasks, n_envs, overrides, max_steps, processes, params["gamma"])
    try:
        cls = ALGORITHMS[algo]
        tb = str(out_dir / "tb")
        if resume is None:
            try:
                model = cls(
                    "MlpPolicy",
                    env,
                    seed=seed,
                    tensorboard_log=tb,
                    verbose=verbose,
                    device="cpu",
                    **params,
                )
            except (TypeError, ValueError, AssertionError) as exc:
                raise ValueError(f"bad {algo} hyperparameters {sorted(given)}: {exc}") from None
        else:
            model, env = _load_checkpoint(cls, Path(resume), env, algo, tb, verbose)
            # Fresh but reproducible randomness for the continuation.
            model.set_random_seed(seed + model.num_timesteps)
            check_resume_hyperparameters(model, given, Path(resume))
            check_rollout(algo, vars(model), env.num_envs, n_envs)
        resumed_from = model.num_timesteps
        # Only now, every check passed: a refused run leaves no folder behind.
        out_dir.mkdir(parents=True, exist_ok=True)
        callbacks = [
            CheckpointCallback(
                save_freq=max(checkpoint_every // env.num_envs, 1),
                save_path=str(out_dir / "checkpoints"),
                name_prefix=algo,
                save_replay_buffer=algo == "sac",
                save_vecnormalize=True,
            )
        ]
        use_rich = progress and importlib.util.find_spec("rich") is not None
        if progress and not use_rich:
            callbacks.append(TqdmCallback())
        remaining = timesteps - model.num_timesteps
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=CallbackList(callbacks),
                reset_num_timesteps=resume is None,
                tb_log_name=algo,
                progress_bar=use_rich,
            )
        model.save(model_path)
    finally:
        env.close()
    wall = time.perf_counter() - start
    previous = out_dir / "train.json"
    summary = {
        "algo": algo,
        "source": source,
        "scenario": name if source == "scenario" else None,
        "suite": name if source == "suite" else None,
        "tasks": [asdict(task) for task in tasks],
        "timesteps": int(timesteps),
        "num_timesteps": int(model.num_timesteps),
        "resumed_from": str(resume) if resume is not None else None,
        "resumed_at_timesteps": int(resumed_from) if resume is not None else None,
        "seed": int(seed),
        "n_envs": int(n_envs),
        "num_agents": int(env.num_envs // n_envs),
        "max_steps": max_steps,
        "env_overrides": overrides,
        "env_options": options,
        "hyperparameters": params if resume is None else None,
        "torch_threads": threads,
        "wall_time_s": round(wall, 3),
        "versions": _versions(),
        "command": command,
    }
    if resume is not None and previous.is_file():
        summary["previous"] = json.loads(previous.read_text())
    # default=repr: an API caller's objects (an action noise) are recorded by their repr.
    (out_dir / "train.json").write_text(json.dumps(summary, indent=2, default=repr) + "\n")
    return TrainResult(model, model_path, summary)
