"""Train PPO, APPO or SAC with RLlib's new API stack (``vform train --backend rllib``).

RLlib drives the PettingZoo parallel env itself, through its own
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``: every robot maps to one
RLModule, ``"shared"`` (parameter sharing; the role is in the observation), trained by a
Learner on what ``num_env_runners`` EnvRunner actors sample (``0``: the driver samples).
Ray starts in this process (``ray.init(address="local", num_cpus=...,
include_dashboard=False)``), or joins a running cluster with ``address`` (``"auto"``, or
``HOST:PORT``), whose nodes must have vform installed as here.

:func:`train_rllib` leaves in ``out_dir`` the run folder of the SB3 path
(:mod:`baselines.train`), with an RLlib checkpoint where SB3 has ``model.zip``:

* ``checkpoint/`` — the final Algorithm checkpoint (``algo.save_to_path``); its RLModule is
  ``checkpoint/learner_group/learner/rl_module/shared``; ``vform compare --policy
  rllib:DIR`` loads it (:mod:`baselines.rllib_policy`);
* ``train.json`` — the SB3 path's keys where they apply (algo, scenario or suite with
  content hashes, timesteps, seed, wall time, env overrides, ``env_options`` as
  :func:`baselines.provenance.env_options` resolves them, hyperparameters, versions,
  command), with ``"backend": "rllib"`` and the Ray settings;
* ``checkpoints/`` — ``ALGO_<steps>_steps/`` every ``checkpoint_every`` agent transitions;
* ``tb/`` — TensorBoard scalars of every training iteration, keyed by agent transitions.

Timesteps and batch sizes count *agent* transitions (RLlib's ``count_steps_by=
"agent_steps"``), as on the SB3 path. Training runs whole iterations, so it stops at the
first iteration that reaches ``timesteps`` (``num_timesteps`` records where). The rewards
are the env's own, unscaled (see :func:`~baselines.rllib_hyperparameters.
default_hyperparameters` for what that asks of PPO).

Everything is checked before Ray starts or ``out_dir`` is created, in the SB3 path's order
(what in ``out_dir`` may be replaced: :func:`baselines.train_output.check_training_output`);
a failed check leaves nothing behind. The final checkpoint is saved into a hidden folder and
renamed to ``checkpoint/`` when complete, ``train.json`` is written atomically after it, and
with ``overwrite`` the earlier training is only set aside while this one runs (put back if
it fails or is interrupted, deleted once the new one is written:
:class:`baselines.train_output.TrainingWrite`).
"""

from __future__ import annotations

import logging
import os
import platform
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import pettingzoo
import ray
import torch
from ray.rllib.algorithms.algorithm_config import AlgorithmConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    NUM_MODULE_STEPS_SAMPLED_LIFETIME,
)
from ray.tune.registry import register_env
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import vform_env
from baselines.rllib_hyperparameters import (
    ALGORITHMS,
    check_hyperparameters,
    default_hyperparameters,
    split,
)
from baselines.train_output import (
    CHECKPOINT,
    TrainingOutput,
    TrainingWrite,
    check_training_output,
)
from baselines.training_envs import DEFAULT_MAX_STEPS, EnvFactory, resolve_tasks, training_options
from vform_env.suites import SuiteEntry
from vform_io.paths import check_writable_folder

__all__ = [
    "ALGORITHMS",
    "CHECKPOINT",
    "ENV_NAME",
    "MODULE_ID",
    "RLlibTrainResult",
    "build_config",
    "make_env",
    "rllib_logs",
    "train_rllib",
]

MODULE_ID = "shared"
"""The one RLModule every robot maps to."""
ENV_NAME = "vform_parallel"
"""The name :func:`make_env` is registered under with Ray's env registry."""
# CHECKPOINT ("checkpoint", from baselines.train_output): the final Algorithm checkpoint's
# folder in the run folder.
# The learner runs in the driver, like SB3's; see baselines.train.DEFAULT_TORCH_THREADS.
DEFAULT_TORCH_THREADS = 1


def make_env(env_config) -> ParallelPettingZooEnv:
    """Ray's env creator: one training env of ``env_config["factory"]`` (an
    :class:`~baselines.training_envs.EnvFactory`), in RLlib's PettingZoo wrapper. Env ``v``
    of the ``r``-th sampling runner starts its task cycle at entry ``r * num_envs + v`` (the
    SB3 path's "sub-env k starts at entry k"); remote runners are numbered from 1, the
    driver's (which samples when there are none) is 0."""
    factory: EnvFactory = env_config["factory"]
    runner = max(getattr(env_config, "worker_index", 0) - 1, 0)
    vector = getattr(env_config, "vector_index", 0)
    start = runner * int(env_config.get("num_envs", 1)) + vector
    return ParallelPettingZooEnv(
        EnvFactory(factory.tasks, factory.overrides, factory.max_steps, start=start)()
    )


@dataclass(frozen=True)
class _Plan:
    """A training run as :func:`_check_and_resolve` left it, before Ray starts."""

    algo: str
    timesteps: int
    seed: int
    out_dir: Path
    n_envs: int
    env_runners: int
    address: str | None
    max_steps: int | None
    overrides: dict
    given: dict
    params: dict
    checkpoint_every: int
    threads: int
    source: str
    name: str
    tasks: tuple[SuiteEntry, ...]
    options: dict
    output: TrainingOutput


@dataclass
class RLlibTrainResult:
    """What :func:`train_rllib` produced.

    Attributes:
        checkpoint: ``out_dir/checkpoint`` (what ``rllib:DIR`` loads).
        summary: The content of ``train.json``.
    """

    checkpoint: Path
    summary: dict


def build_config(
    algo: str,
    params: dict,
    factory: EnvFactory,
    seed: int,
    env_runners: int = 0,
    n_envs: int = 1,
    log_level: str = "ERROR",
) -> AlgorithmConfig:
    """RLlib's config for ``algo`` with ``params`` (already checked) on ``factory``'s envs:
    new API stack, one shared module, agent-step counting, ``env_runners`` remote runners
    of ``n_envs`` envs each. Building it starts nothing."""
    # Ray's registry keeps the creator in its key-value store (flushed on ray.init).
    register_env(ENV_NAME, make_env)
    training, model = split(params)
    return (
        ALGORITHMS[algo]()
        .environment(ENV_NAME, env_config={"factory": factory, "num_envs": n_envs})
        .env_runners(num_env_runners=env_runners, num_envs_per_env_runner=n_envs)
        .learners(num_learners=0)
        .multi_agent(
            policies={MODULE_ID},
            policy_mapping_fn=_shared,
            count_steps_by="agent_steps",
        )
        .training(**training)
        .rl_module(model_config=model)
        # RLlib's loggers in every runner: its new-stack notices at WARNING are noise here.
        .debugging(seed=seed, log_level=log_level)
    )


def _shared(agent_id, episode, **kwargs) -> str:
    return MODULE_ID


def _check_and_resolve(
    algo: str,
    scenario_or_suite: str | Sequence | Callable,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    n_envs: int,
    env_runners: int,
    address: str | None,
    max_steps: int | None,
    overrides: dict | None,
    hyperparameters: dict | None,
    checkpoint_every: int,
    torch_threads: int | None,
    overwrite: bool,
) -> _Plan:
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGORITHMS)}")
    threads = DEFAULT_TORCH_THREADS if torch_threads is None else torch_threads
    for name, value, low in (
        ("timesteps", timesteps, 1),
        ("n_envs", n_envs, 1),
        ("env_runners", env_runners, 0),
        ("checkpoint_every", checkpoint_every, 1),
        ("torch_threads", threads, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
            raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ValueError(f"address must be 'auto' or HOST:PORT, got {address!r}")
    overrides = dict(overrides or {})
    if "max_steps" in overrides:
        raise ValueError("give the episode cap as max_steps=..., not as an env override")
    vform_env.EnvConfig.from_overrides(overrides)  # fail on a typo before any scenario build
    given = check_hyperparameters(algo, dict(hyperparameters or {}))
    out_dir = Path(out_dir)
    check_writable_folder(out_dir)
    output = check_training_output(out_dir, "rllib", overwrite)
    source, name, tasks = resolve_tasks(scenario_or_suite, seed)
    options = training_options(tasks, overrides, max_steps)
    return _Plan(
        algo=algo,
        timesteps=int(timesteps),
        seed=int(seed),
        out_dir=out_dir,
        n_envs=int(n_envs),
        env_runners=int(env_runners),
        address=address,
        max_steps=max_steps,
        overrides=overrides,
        given=given,
        params=default_hyperparameters(algo) | given,
        checkpoint_every=int(checkpoint_every),
        threads=int(threads),
        source=source,
        name=name,
        tasks=tasks,
        options=options,
        output=output,
    )


def train_rllib(
    algo: str,
    scenario_or_suite: str | Sequence | Callable,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    *,
    n_envs: int = 1,
    env_runners: int = 0,
    address: str | None = None,
    num_cpus: int | None = None,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    overrides: dict | None = None,
    hyperparameters: dict | None = None,
    checkpoint_every: int = 50_000,
    torch_threads: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str | None = None,
    verbose: bool = False,
) -> RLlibTrainResult:
    """Trains ``algo`` with RLlib on a scenario or a suite and saves it in ``out_dir``.

    Args:
        algo: ``"ppo"``, ``"appo"`` or ``"sac"``.
        scenario_or_suite: A scenario name (built with ``seed``), a suite name,
            ``suite:NAME``, or entries with their scenario built, or a function returning
            them (a user's map: :func:`baselines.training_envs.resolve_tasks`).
        timesteps: Agent transitions to reach (whole iterations: it may overshoot).
        seed: RLlib's seed (``debugging(seed=...)``: module weights and env resets) and a
            single scenario's build.
        out_dir: Folder for ``checkpoint/``, ``train.json``, ``tb/``, ``checkpoints/``.
        n_envs: Envs per EnvRunner (``num_envs_per_env_runner``).
        env_runners: Remote EnvRunner actors (``0``: the driver samples).
        address: A Ray cluster to join (``"auto"`` or ``HOST:PORT``); ``None`` starts Ray
            in this process, unless it is already initialised (then it is used as it is).
        num_cpus: CPUs of a Ray started here (default: this machine's, and at least one
            per runner plus the learner's).
        max_steps: Training episode cap in control steps (``None``: whole scenarios).
        overrides: Other :class:`vform_env.EnvConfig` overrides.
        hyperparameters: Updates to the defaults, in RLlib's names
            (:mod:`baselines.rllib_hyperparameters`).
        checkpoint_every: Agent transitions between checkpoints.
        torch_threads: torch's intra-op threads in this process (the learner's).
        progress: Show a progress bar.
        overwrite: Replace the training already in ``out_dir`` (``checkpoint/``,
            ``train.json``, ``tb/``, ``checkpoints/``; only if ``vform train`` wrote them),
            set aside until this one is written.
        command: The command line, recorded in ``train.json``.
        verbose: Keep RLlib's warnings and info logs.

    Raises:
        ValueError: Unknown algorithm, scenario, suite or hyperparameter; a bad size or
            value; an ``out_dir`` that cannot be written, holds an SB3 model or what may
            not be replaced (``OutputFolderError``).
        FileExistsError: ``out_dir`` holds a training and ``overwrite`` is False.
        ConnectionError: No Ray cluster at ``address``.
    """
    with rllib_logs(verbose):
        return _train_checked(
            _check_and_resolve(
                algo,
                scenario_or_suite,
                timesteps,
                seed,
                out_dir,
                n_envs,
                env_runners,
                address,
                max_steps,
                overrides,
                hyperparameters,
                checkpoint_every,
                torch_threads,
                overwrite,
            ),
            num_cpus,
            progress,
            command,
            verbose,
        )


@contextmanager
def rllib_logs(verbose: bool):
    """RLlib announces the new API stack and its deprecations at WARNING on every config
    check, build and restore (the deprecations through Ray's common logger): kept to errors
    in this process unless ``verbose``, and restored on the way out."""
    loggers = [logging.getLogger(name) for name in ("ray.rllib", "ray._common.deprecation")]
    levels = [logger.level for logger in loggers]
    if not verbose:
        for logger in loggers:
            logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


def _train_checked(
    plan: _Plan, num_cpus: int | None, progress: bool, command: str | None, verbose: bool
) -> RLlibTrainResult:
    """:func:`train_rllib` after its checks: builds the config, starts Ray, trains."""
    factory = EnvFactory(plan.tasks, plan.overrides, plan.max_steps)
    level = "INFO" if verbose else "ERROR"
    config = build_config(
        plan.algo, plan.params, factory, plan.seed, plan.env_runners, plan.n_envs, level
    )
    config.validate()  # RLlib's own checks, still before Ray starts
    torch.set_num_threads(plan.threads)
    start = time.perf_counter()
    write = TrainingWrite(plan.output)
    try:
        started = _start_ray(plan, num_cpus, verbose)
        try:
            steps, iterations = _train(plan, config, progress, write)
        finally:
            if started:
                ray.shutdown()
        wall = time.perf_counter() - start
        summary = _summary(plan, steps, iterations, wall, command)
        write.write_summary(summary)
    except BaseException:
        write.abort()  # an earlier training set aside (--overwrite) is put back
        raise
    write.finish()
    return RLlibTrainResult(plan.out_dir / CHECKPOINT, summary)


def _start_ray(plan: _Plan, num_cpus: int | None, verbose: bool) -> bool:
    """Starts or joins Ray; ``False`` when it was already running (the caller's to stop)."""
    if ray.is_initialized():
        return False
    level = logging.INFO if verbose else logging.ERROR
    if plan.address is not None:
        ray.init(address=plan.address, logging_level=level)
    else:
        cpus = num_cpus or max(os.cpu_count() or 1, plan.env_runners + 1)
        # "local": always a Ray of this process's own; address=None would join whatever
        # cluster RAY_ADDRESS or a `ray start` left in /tmp/ray names, even a dead one.
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level=level)
    return True


def _agent_steps(result: dict, before: int) -> int:
    lifetime = result.get(ENV_RUNNER_RESULTS, {}).get(NUM_MODULE_STEPS_SAMPLED_LIFETIME, {})
    return int(lifetime.get(MODULE_ID, before)) if isinstance(lifetime, dict) else before


def _scalars(result: dict, prefix: str = "") -> dict[str, float]:
    """The finite numbers of a result dict, flattened as ``a/b/c``."""
    found = {}
    for key, value in result.items():
        if key in ("config", "perf") or not isinstance(key, str):
            continue
        if isinstance(value, dict):
            found.update(_scalars(value, f"{prefix}{key}/"))
        elif (
            isinstance(value, int | float | np.number)
            and not isinstance(value, bool)
            and np.isfinite(value)
        ):
            found[f"{prefix}{key}"] = float(value)
    return found


def _train(
    plan: _Plan, config: AlgorithmConfig, progress: bool, write: TrainingWrite
) -> tuple[int, int]:
    """Builds the Algorithm, trains it up to ``plan.timesteps``, saves the checkpoints (the
    final one through ``write``); returns ``(agent transitions, iterations)``."""
    algorithm = config.build_algo()
    steps = iterations = 0
    writer = bar = None
    try:
        # Only now, every check passed and Ray up: a refused run leaves no folder behind.
        # An earlier training (overwrite) is set aside, not deleted, until this one is in.
        write.start()
        writer = SummaryWriter(str(plan.out_dir / "tb" / plan.algo))
        description = f"training {plan.algo} (rllib)"
        bar = tqdm(total=plan.timesteps, unit="step", desc=description, disable=not progress)
        next_checkpoint = plan.checkpoint_every
        while steps < plan.timesteps:
            result = algorithm.train()
            iterations += 1
            new = _agent_steps(result, steps)
            bar.update(min(new, plan.timesteps) - min(steps, plan.timesteps))
            steps = new
            for key, value in _scalars(result).items():
                writer.add_scalar(key, value, steps)
            if next_checkpoint <= steps < plan.timesteps:
                folder = plan.out_dir / "checkpoints" / f"{plan.algo}_{steps}_steps"
                algorithm.save_to_path(str(folder.resolve()))
                next_checkpoint = (steps // plan.checkpoint_every + 1) * plan.checkpoint_every
        write.install_checkpoint(lambda folder: algorithm.save_to_path(str(folder.resolve())))
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        logdir = Path(algorithm.logdir) if getattr(algorithm, "logdir", None) else None
        algorithm.stop()
        # Ray's Trainable makes an empty ~/ray_results/<date> folder per Algorithm: the run
        # folder is where this training writes.
        if logdir is not None and logdir.is_dir() and not any(logdir.iterdir()):
            logdir.rmdir()
    return steps, iterations


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "ray": ray.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "pettingzoo": pettingzoo.__version__,
    }


def _summary(plan: _Plan, steps: int, iterations: int, wall: float, command: str | None) -> dict:
    """The content of ``train.json``."""
    summary = {
        "algo": plan.algo,
        "backend": "rllib",
        "source": plan.source,
        "scenario": plan.name if plan.source in ("scenario", "map") else None,
        "suite": plan.name if plan.source == "suite" else None,
        "tasks": [task.as_dict() for task in plan.tasks],
        "timesteps": plan.timesteps,
        "num_timesteps": int(steps),
        "iterations": int(iterations),
        "resumed_from": None,
        "resumed_at_timesteps": None,
        "seed": plan.seed,
        "n_envs": plan.n_envs,
        "env_runners": plan.env_runners,
        "address": plan.address,
        "num_agents": int(plan.options["num_robots"]),
        "module_id": MODULE_ID,
        "checkpoint": CHECKPOINT,
        "max_steps": plan.max_steps,
        "env_overrides": plan.overrides,
        "env_options": plan.options,
        "hyperparameters": plan.params,
        "torch_threads": plan.threads,
        "wall_time_s": round(wall, 3),
        "versions": _versions(),
        "command": command,
    }
    return summary
