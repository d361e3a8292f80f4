"""Train PPO or SAC with one policy shared by every robot (``vform train``).

(``bc`` and ``dagger``, the DMPC as teacher, are :mod:`baselines.imitation`'s, reached
through :func:`train` as well; ``init`` starts PPO from such a model's policy.)

:func:`train` builds ``n_envs`` sub-envs behind the agent-slot adapter of
:mod:`baselines.sb3`, learns for ``timesteps`` *agent* transitions (one robot for one
control step; an env step of N robots is N of them), and leaves in ``out_dir``:

* ``model.zip`` — the trained model (``vform compare --policy ppo:DIR/model.zip``);
* ``train.json`` — algorithm, scenario or suite (with content hashes), timesteps, seed,
  wall time, env overrides, ``env_options`` (every :class:`vform_env.EnvConfig` field of the
  training envs as resolved, a list where a suite's scenarios differ: what
  :func:`baselines.provenance.load_trained` checks an evaluation env against),
  hyperparameters, torch threads, library versions (after a resume, the earlier run's
  summary is kept under ``previous``);
* ``tb/`` — TensorBoard logs (``tensorboard --logdir DIR/tb``);
* ``checkpoints/`` — periodic checkpoints (:class:`~stable_baselines3.common.callbacks.
  CheckpointCallback`; SAC's also keep the replay buffer) to resume from.

The training envs are the current env version's (``vform_env.parallel_env``: VFormation-v2,
the learning reward and v2 observations) under the options given. Episodes are capped at
:data:`DEFAULT_MAX_STEPS` control steps (50 s) by default and
:data:`~baselines.training_envs.DEFAULT_RANDOM_START` of them start at a random point of
their path (the env option ``random_start``, unless given): a whole scenario runs 1900-3100
steps, and short episodes from anywhere on it give many more starts per budget and see all
of it, while truncation is passed to SB3 as a time limit so values are bootstrapped, not cut
to zero. Rewards are the env's own (:class:`vform_env.EnvConfig` weights). The learning
reward's are bounded and of order one, and reach SB3 as they are; the paper's (``--set
reward=paper``) are divided by a running estimate of the return's standard deviation
(``VecNormalize``, rewards only), since they span five orders of magnitude. PPO and SAC act
in normalised actions (fractions of each env's action box, ``train.json``'s ``actions``:
:data:`baselines.sb3.ACTION_CONVENTIONS`), so one policy means the same on maps at other
length scales. With a suite, each sub-env cycles through the suite's scenarios, one episode
each, sub-env ``k`` starting at entry ``k``.

Everything is checked before the first worker starts or ``out_dir`` is created: the
hyperparameters (:mod:`baselines.hyperparameters`), the env options against every
training scenario, that ``out_dir`` can be written and what in it may be replaced
(:func:`baselines.train_output.check_training_output`: only what ``vform train`` wrote, a
``train.json`` of another's or a symbolic link never), and, with ``resume``, that no
hyperparameter given differs from the checkpoint's (a resumed run keeps them). A failed
check leaves nothing behind. ``model.zip`` and ``train.json`` are written under hidden
names and renamed in when complete; with ``overwrite`` the earlier training (model,
``train.json``, ``tb/``, ``checkpoints/``) is set aside when training starts, put back if it
fails or is interrupted, and deleted once the new one is written
(:class:`baselines.train_output.TrainingWrite`).
"""

from __future__ import annotations

import importlib.util
import json
import platform
import re
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.vec_env import VecNormalize
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import vform_env
from baselines.hyperparameters import (
    KNOWN_ALGOS,
    MAPPO,
    check_hyperparameters,
    check_resume_hyperparameters,
    check_rollout,
    default_hyperparameters,
    fit_batch,
)
from baselines.imitation import load_init, start_from, train_imitation
from baselines.safe_load import (
    PICKLE_RISK,
    load_normalisation,
    load_pickled_normalisation,
    load_pickled_replay_buffer,
    load_sb3,
    save_normalisation,
)
from baselines.sb3 import ALGORITHMS, IMITATION_ALGOS
from baselines.train_output import MODEL, TrainingOutput, TrainingWrite, check_training_output
from baselines.train_record import action_convention
from baselines.train_stats import TrainingStats
from baselines.training_envs import (
    DEFAULT_MAX_STEPS,
    DEFAULT_RANDOM_START,
    TaskCycle,
    make_training_env,
    resolve_tasks,
    training_options,
    training_vector_env,
)
from baselines.training_shield import TrainingShield
from vform_env.suites import SuiteEntry
from vform_io.paths import check_writable_folder

__all__ = [
    "DEFAULT_MAX_STEPS",
    "DEFAULT_N_ENVS",
    "DEFAULT_TORCH_THREADS",
    "TaskCycle",
    "TrainResult",
    "check_hyperparameters",
    "default_hyperparameters",
    "train",
]

# The learner's intra-op threads. Its 64x64 nets gain ~3 % from a second thread (one PPO
# update, 2 sub-envs: 0.20 s vs 0.195 s on the 2-core machine), but a thread on a busy core
# stalls every op: with torch's default count and one core taken, in-process PPO ran at
# 247 transitions/s against 4,926 with one thread; `vform train --vec inproc` on 2 cores
# at a load average of 4-5, 10k transitions: 1,360-3,570/s with 1 thread, 180-340/s with 2.
# The other cores are the env workers'.
DEFAULT_TORCH_THREADS = 1
# Sub-envs of one in-process vector env: 4 per task of the 16-entry standard suite, so that
# those on one task are sensed in one batch (vform_env.batched), and rollouts of 64 steps
# fill PPO's minibatches of 4096 five times over.
DEFAULT_N_ENVS = 64
_CHECKPOINT = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")
REWARD_SCALINGS = ("auto", "running-std", "none")
"""``vform train --reward-scaling``: how rewards reach PPO and SAC (:func:`train`)."""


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


def _beside(checkpoint: Path, what: str, extension: str = "pkl") -> Path | None:
    """The ``replay_buffer`` or ``vecnormalize`` file saved with the checkpoint."""
    match = _CHECKPOINT.match(checkpoint.name)
    if match is None:
        return None
    path = checkpoint.with_name(f"{match['prefix']}_{what}_{match['steps']}_steps.{extension}")
    return path if path.is_file() else None


class _Checkpoints(CheckpointCallback):
    """SB3's checkpoints, with the reward statistics as JSON (``*_vecnormalize_*.json``,
    :func:`~baselines.safe_load.save_normalisation`) instead of SB3's pickle, so that
    ``--resume`` reads them as data."""

    def _on_step(self) -> bool:
        super()._on_step()
        normaliser = self.model.get_vec_normalize_env()
        if self.n_calls % self.save_freq == 0 and normaliser is not None:
            save_normalisation(normaliser, self._checkpoint_path("vecnormalize_", "json"))
        return True


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
    }


def _training_entries(algo: str, resume: Path, given: dict) -> dict:
    """What only ``learn`` reads of a checkpoint and SB3 saves as a pickle with nothing
    readable beside it (SAC's ``train_freq``): the value given (``--hp``), else the one the
    run's ``train.json`` (JSON, beside ``checkpoints/``) records; none known: nothing, and
    :func:`~baselines.safe_load.load_sb3` asks for it by name."""
    if algo != "sac":
        return {}
    if "train_freq" in given:
        return {"train_freq": given["train_freq"]}
    try:
        recorded = json.loads((resume.parent.parent / "train.json").read_text())
        value = recorded["hyperparameters"]["train_freq"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return {}
    if isinstance(value, int) or (isinstance(value, list) and len(value) == 2):
        return {"train_freq": tuple(value) if isinstance(value, list) else value}
    return {}


def _load_checkpoint(
    cls,
    resume: Path,
    env,
    algo: str,
    tb: str,
    verbose: int,
    trust_pickle: bool = False,
    given: dict | None = None,
):
    """The checkpoint ``resume`` on ``env`` (with its reward statistics, JSON, or a legacy
    pickle with ``trust_pickle``), read without unpickling unless ``trust_pickle``
    (:mod:`baselines.safe_load`)."""
    if isinstance(env, VecNormalize):
        statistics = _beside(resume, "vecnormalize", "json")
        legacy = _beside(resume, "vecnormalize")
        if statistics is not None:
            env = load_normalisation(statistics, env.venv)
        elif legacy is not None:
            env = load_pickled_normalisation(legacy, env.venv, trust_pickle)
    kwargs = {"env": env, "device": "cpu", "tensorboard_log": tb, "verbose": verbose}
    if trust_pickle:
        try:
            model = cls.load(resume, **kwargs)
        except Exception as exc:
            raise ValueError(
                f"{resume} is not a loadable {algo.upper()} checkpoint ({exc})"
            ) from None
    else:
        known = _training_entries(algo, resume, given or {})
        model = load_sb3(cls, resume, for_training=True, custom_objects=known, **kwargs)
    buffer = _beside(resume, "replay_buffer")
    if buffer is not None and hasattr(model, "load_replay_buffer"):
        if trust_pickle:
            load_pickled_replay_buffer(model, buffer, trust_pickle)
        else:
            # SB3 pickles replay buffers: without the user's say-so the run goes on without it.
            warnings.warn(
                f"{buffer} not loaded: SB3's replay buffers are pickles, {PICKLE_RISK}; "
                "the run continues with an empty buffer",
                stacklevel=2,
            )
    return model, env


def train(
    algo: str,
    scenario_or_suite: str | Sequence | Callable,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    n_envs: int = DEFAULT_N_ENVS,
    resume: str | Path | None = None,
    *,
    max_steps: int | None = DEFAULT_MAX_STEPS,
    overrides: dict | None = None,
    hyperparameters: dict | None = None,
    checkpoint_every: int = 1_000_000,
    processes: bool | None = None,
    torch_threads: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str | None = None,
    verbose: int = 0,
    init: str | Path | None = None,
    shield: bool = False,
    trust_pickle: bool = False,
    reward_scaling: str = "auto",
) -> TrainResult:
    """Trains ``algo`` on a scenario or a suite and saves it in ``out_dir``.

    ``"bc"`` and ``"dagger"`` (imitation of the DMPC) are trained by
    :func:`baselines.imitation.train_imitation`, given ``scenario_or_suite``, ``timesteps``
    (labelled transitions), ``seed``, ``out_dir``, ``max_steps``, ``overrides``,
    ``hyperparameters``, ``torch_threads``, ``progress``, ``overwrite`` and ``command``; the
    other arguments are the RL algorithms' (``resume`` and ``init`` must stay ``None``).

    Args:
        algo: ``"ppo"`` or ``"sac"`` (or ``"bc"`` / ``"dagger"``, above).
        scenario_or_suite: A scenario name (built with ``seed``), a suite name,
            ``suite:NAME``, or entries with their scenario built, or a function returning
            them (a user's map: :func:`baselines.training_envs.resolve_tasks`).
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
        overrides: Other :class:`vform_env.EnvConfig` overrides (e.g. reward weights);
            ``random_start`` is :data:`~baselines.training_envs.DEFAULT_RANDOM_START` unless
            given.
        hyperparameters: Updates to :func:`default_hyperparameters`, checked by
            :func:`~baselines.hyperparameters.check_hyperparameters`.
        checkpoint_every: Agent transitions between checkpoints.
        processes: Sub-envs in worker processes; default: when ``n_envs > 1`` and there are
            more cores than sub-envs.
        torch_threads: torch's intra-op threads, set for this process with
            ``torch.set_num_threads`` when training starts (and left so);
            ``None``: :data:`DEFAULT_TORCH_THREADS`.
        progress: Show a progress bar.
        overwrite: Replace the training already in ``out_dir`` — ``model.zip``,
            ``train.json``, ``tb/`` and ``checkpoints/``, all of them, and only if ``vform
            train`` wrote them (:func:`~baselines.train_output.check_training_output`); the
            owner's other files in ``out_dir`` stay. Without it (and without ``resume``) a
            folder holding a training is refused.
        command: The command line, recorded in ``train.json``.
        verbose: SB3 verbosity.
        init: A PPO ``.zip`` (or a training folder holding one), typically a ``bc`` or
            ``dagger`` model, whose policy — actor, action mean, ``log_std`` and value net
            — a new PPO model starts from (``algo`` ``"ppo"`` only, not with ``resume``);
            its ``policy_kwargs`` are the run's (an ``--hp policy_kwargs`` that differs is
            an error), and its ``train.json`` env options must match the training's
            (:func:`baselines.provenance.check_init_options`). Nothing else is carried
            over: the models here never normalise observations, so there are no
            statistics to carry.
        shield: Filter the learner's commands through the DMPC's safety shield while it
            trains (:class:`~baselines.training_shield.TrainingShield`; in-process vector
            env only); ``train.json`` counts the contacts and interventions.
        reward_scaling: :data:`REWARD_SCALINGS`: ``"running-std"`` divides the rewards by
            a running estimate of the return's standard deviation (``VecNormalize``,
            rewards only), ``"none"`` passes them as they are, ``"auto"`` scales the paper
            reward's only (ppo and sac).
        trust_pickle: Let SB3 unpickle the ``resume``/``init`` files (and a checkpoint's
            pickled statistics and replay buffer) instead of reading them as data
            (:mod:`baselines.safe_load`): a pickle runs code when loaded.

    Raises:
        ValueError: Unknown algorithm, scenario, suite or hyperparameter; a bad
            hyperparameter value or size; a ``hyperparameters`` entry that differs from the
            ``resume`` checkpoint's; an ``out_dir`` that cannot be written or holds what
            may not be replaced (``OutputFolderError``).
        FileExistsError: ``out_dir`` holds a training (without ``resume`` or ``overwrite``).
        FileNotFoundError: ``resume`` does not exist.
    """
    if algo in IMITATION_ALGOS:
        for given, flag in ((resume, "resume"), (init, "init")):
            if given is not None:
                raise ValueError(f"{flag} is for ppo/sac training, not for {algo} (imitation)")
        result = train_imitation(
            algo,
            scenario_or_suite,
            timesteps,
            seed,
            out_dir,
            max_steps=max_steps,
            overrides=overrides,
            hyperparameters=hyperparameters,
            torch_threads=torch_threads,
            progress=progress,
            overwrite=overwrite,
            command=command,
        )
        return TrainResult(result.model, result.model_path, result.summary)
    plan = _check_and_resolve(
        algo,
        scenario_or_suite,
        timesteps,
        seed,
        out_dir,
        n_envs,
        resume,
        max_steps,
        overrides,
        hyperparameters,
        checkpoint_every,
        torch_threads,
        overwrite,
        init,
        trust_pickle,
        reward_scaling,
    )
    torch.set_num_threads(plan.threads)
    if shield and processes:
        raise ValueError("the training shield filters the in-process vector env: use --vec inproc")
    guard = TrainingShield() if shield else None
    if algo == MAPPO:
        return _train_mappo(plan, n_envs, progress, command, guard)
    start = time.perf_counter()
    write = TrainingWrite(plan.output)
    try:
        env = make_training_env(
            plan.tasks,
            n_envs,
            plan.overrides,
            plan.max_steps,
            processes,
            plan.params["gamma"],
            scale_rewards=plan.scale_rewards,
            normalise_actions=plan.actions == "normalised",
            action_filter=guard,
        )
        try:
            model, env = _build_or_load_model(plan, env, verbose)
            resumed_from = model.num_timesteps
            # Only now, every check passed: a refused run leaves no folder behind.
            write.start()
            stats = _learn(model, plan, env.num_envs, progress)
            write.install_model(model.save)
        finally:
            env.close()
        wall = time.perf_counter() - start
        summary = _summary(
            plan, model.num_timesteps, resumed_from, env.num_envs // n_envs, wall, command
        )
        summary["training_envs"] = stats.summary()
        summary["shield"] = None if guard is None else guard.summary()
        write.write_summary(summary)
    except BaseException:
        write.abort()  # an earlier training set aside (--overwrite) is put back
        raise
    write.finish()
    return TrainResult(model, plan.model_path, summary)


@dataclass(frozen=True)
class _Plan:
    """A training run as :func:`_check_and_resolve` left it, before anything starts."""

    algo: str
    timesteps: int
    seed: int
    out_dir: Path
    model_path: Path
    n_envs: int
    resume: str | Path | None  # as given: train.json records it so
    max_steps: int | None
    overrides: dict  # the env options in force: the given ones over the training defaults
    given: dict  # the hyperparameters given
    params: dict  # the defaults updated with them
    checkpoint_every: int
    threads: int
    source: str  # "scenario", "suite" or "map"
    name: str
    tasks: tuple[SuiteEntry, ...]
    options: dict  # the resolved env options (train.json's env_options)
    output: TrainingOutput  # what in out_dir is replaced or continued
    init: Any = None  # the loaded --init model (its policy starts the new one)
    init_path: Path | None = None  # its file
    given_overrides: dict | None = None  # the env options given (train.json's env_overrides)
    actions: str = "normalised"  # the model's action convention (baselines.sb3)
    scale_rewards: bool = False  # VecNormalize of rewards (the paper reward's)
    trust_pickle: bool = False  # let SB3 unpickle the resume/init files (--trust-pickle)


def _check_and_resolve(
    algo: str,
    scenario_or_suite: str | Sequence | Callable,
    timesteps: int,
    seed: int,
    out_dir: str | Path,
    n_envs: int,
    resume: str | Path | None,
    max_steps: int | None,
    overrides: dict | None,
    hyperparameters: dict | None,
    checkpoint_every: int,
    torch_threads: int | None,
    overwrite: bool,
    init: str | Path | None = None,
    trust_pickle: bool = False,
    reward_scaling: str = "auto",
) -> _Plan:
    """Every check of :func:`train` that needs no worker and writes nothing, in the order
    their errors are reported; resolves the tasks and their env options."""
    if algo not in KNOWN_ALGOS or algo in IMITATION_ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose from {', '.join(KNOWN_ALGOS)}")
    if reward_scaling not in REWARD_SCALINGS:
        raise ValueError(
            f"reward_scaling must be one of {', '.join(REWARD_SCALINGS)}, got {reward_scaling!r}"
        )
    if algo == MAPPO and (resume is not None or init is not None):
        raise ValueError("mappo trains anew: resume and init are for ppo/sac (sb3)")
    if init is not None and (algo != "ppo" or resume is not None):
        raise ValueError(
            "init starts a new PPO training from a saved policy: it needs algo ppo and no resume"
        )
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
    given_overrides = overrides
    overrides = {"random_start": DEFAULT_RANDOM_START, **overrides}
    given = check_hyperparameters(algo, dict(hyperparameters or {}))
    params = default_hyperparameters(algo) | given
    out_dir = Path(out_dir)
    check_writable_folder(out_dir)
    backend = "torchrl" if algo == MAPPO else "sb3"
    output = check_training_output(out_dir, backend, overwrite, resume is not None)
    if resume is not None and not Path(resume).is_file():
        raise FileNotFoundError(f"checkpoint {resume} not found")
    source, name, tasks = resolve_tasks(scenario_or_suite, seed)
    options = training_options(tasks, overrides, max_steps)
    init_model, init_path = None, None
    actions = "normalised"
    if init is not None:
        init_model, init_path, params = load_init(init, options, given, params, trust_pickle)
        actions = action_convention(init_path)
    elif resume is not None:
        actions = action_convention(resume)
    if resume is None:
        params = fit_batch(algo, params, given, n_envs * options["num_robots"])
        check_rollout(algo, params, n_envs * options["num_robots"], n_envs)
    return _Plan(
        algo=algo,
        timesteps=timesteps,
        seed=seed,
        out_dir=out_dir,
        model_path=out_dir / MODEL,
        n_envs=n_envs,
        resume=resume,
        max_steps=max_steps,
        overrides=overrides,
        given=given,
        params=params,
        checkpoint_every=checkpoint_every,
        threads=threads,
        source=source,
        name=name,
        tasks=tasks,
        options=options,
        output=output,
        init=init_model,
        init_path=init_path,
        given_overrides=given_overrides,
        actions=actions,
        scale_rewards=(
            reward_scaling == "running-std"
            or (reward_scaling == "auto" and _reward_of(options) == "paper")
        ),
        trust_pickle=trust_pickle,
    )


def _train_mappo(
    plan: _Plan, n_envs: int, progress: bool, command: str | None, guard=None
) -> TrainResult:
    """MAPPO on the in-process vector env (:mod:`baselines.mappo`), written like the others:
    ``model.zip`` (the actor, no pickle), ``train.json``, ``tb/mappo_1``."""
    # TorchRL is the marl extra's, not the rl extra's: PPO and SAC train without it.
    try:
        from baselines.mappo import mappo_learn, save_actor, training_spec
    except ModuleNotFoundError as exc:
        if exc.name is None or exc.name.split(".")[0] not in ("torchrl", "tensordict"):
            raise
        raise ValueError(f"--algo mappo needs {exc.name}: pip install 'vform[marl]'") from None
    start = time.perf_counter()
    write = TrainingWrite(plan.output)
    try:
        vector = training_vector_env(plan.tasks, n_envs, plan.overrides, plan.max_steps)
        try:
            write.start()
            writer = SummaryWriter(str(plan.out_dir / "tb" / f"{MAPPO}_1"))
            try:
                net, totals = mappo_learn(
                    vector,
                    plan.params,
                    plan.timesteps,
                    plan.seed,
                    writer,
                    progress,
                    guard,
                    checkpoints=(plan.out_dir / "checkpoints", plan.checkpoint_every),
                )
            finally:
                writer.close()
            spec = training_spec(vector, plan.params)
            write.install_model(lambda path: save_actor(Path(path), net, spec))
        finally:
            vector.close()
        wall = time.perf_counter() - start
        summary = _summary(plan, totals["transitions"], 0, vector.num_robots, wall, command)
        summary["training_envs"] = totals
        summary["shield"] = None if guard is None else guard.summary()
        summary["critic"] = "agent-specific global state: observation and state()"
        write.write_summary(summary)
    except BaseException:
        write.abort()
        raise
    write.finish()
    return TrainResult(net, plan.model_path, summary)


def _reward_of(options: dict) -> str:
    """The reward of the training envs (a suite's are all one: the option is not a task's)."""
    reward = options["reward"]
    return reward[0] if isinstance(reward, list) else reward


def _build_or_load_model(plan: _Plan, env: VecNormalize, verbose: int) -> tuple[Any, VecNormalize]:
    """A new model on ``env``, or the ``resume`` checkpoint's (whose reward statistics
    replace ``env``'s: the env it returns is the one to train and close)."""
    cls = ALGORITHMS[plan.algo]
    tb = str(plan.out_dir / "tb")
    if plan.resume is None:
        try:
            model = cls(
                "MlpPolicy",
                env,
                seed=plan.seed,
                tensorboard_log=tb,
                verbose=verbose,
                device="cpu",
                **plan.params,
            )
        except (TypeError, ValueError, AssertionError) as exc:
            raise ValueError(
                f"bad {plan.algo} hyperparameters {sorted(plan.given)}: {exc}"
            ) from None
        if plan.init is not None:
            start_from(model, plan.init, plan.init_path, env)
        return model, env
    model, env = _load_checkpoint(
        cls, Path(plan.resume), env, plan.algo, tb, verbose, plan.trust_pickle, plan.given
    )
    # Fresh but reproducible randomness for the continuation.
    model.set_random_seed(plan.seed + model.num_timesteps)
    check_resume_hyperparameters(model, plan.given, Path(plan.resume))
    check_rollout(plan.algo, vars(model), env.num_envs, plan.n_envs)
    return model, env


def _learn(model, plan: _Plan, num_slots: int, progress: bool) -> TrainingStats:
    """Learns up to ``plan.timesteps`` with the checkpoint, statistics and progress
    callbacks; returns the statistics."""
    stats = TrainingStats(plan.options["num_robots"])
    callbacks = [
        stats,
        _Checkpoints(
            save_freq=max(plan.checkpoint_every // num_slots, 1),
            save_path=str(plan.out_dir / "checkpoints"),
            name_prefix=plan.algo,
            save_replay_buffer=plan.algo == "sac",
            save_vecnormalize=False,
        ),
    ]
    use_rich = progress and importlib.util.find_spec("rich") is not None
    if progress and not use_rich:
        callbacks.append(TqdmCallback())
    remaining = plan.timesteps - model.num_timesteps
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=CallbackList(callbacks),
            reset_num_timesteps=plan.resume is None,
            tb_log_name=plan.algo,
            progress_bar=use_rich,
        )
    return stats


def _summary(
    plan: _Plan,
    num_timesteps: int,
    resumed_from: int,
    num_agents: int,
    wall: float,
    command: str | None,
) -> dict:
    """The content of ``train.json`` (a resumed run keeps the folder's earlier one under
    ``previous``)."""
    resume = plan.resume
    summary = {
        "algo": plan.algo,
        "backend": plan.output.backend,
        "source": plan.source,
        "scenario": plan.name if plan.source in ("scenario", "map") else None,
        "suite": plan.name if plan.source == "suite" else None,
        "tasks": [task.as_dict() for task in plan.tasks],
        "timesteps": int(plan.timesteps),
        "num_timesteps": int(num_timesteps),
        "resumed_from": str(resume) if resume is not None else None,
        "resumed_at_timesteps": int(resumed_from) if resume is not None else None,
        "seed": int(plan.seed),
        "n_envs": int(plan.n_envs),
        "num_agents": int(num_agents),
        "max_steps": plan.max_steps,
        "env_overrides": plan.given_overrides,
        "env_options": plan.options,
        "hyperparameters": plan.params if resume is None else None,
        "torch_threads": plan.threads,
        "actions": plan.actions,
        "reward_scaling": "running return std" if plan.scale_rewards else None,
        "init": None if plan.init_path is None else str(plan.init_path),
        "wall_time_s": round(wall, 3),
        "versions": _versions(),
        "command": command,
    }
    if resume is not None and plan.output.summary is not None:
        summary["previous"] = plan.output.summary
    return summary
