"""A trained RLlib model as a policy (``rllib:PATH`` in ``vform run`` / ``vform compare``).

``PATH`` is a ``vform train --backend rllib`` run folder (its final ``checkpoint/``), an
Algorithm checkpoint folder (``DIR/checkpoint`` or ``DIR/checkpoints/ppo_<n>_steps``), or an
RLModule's own checkpoint folder.

No code of the checkpoint runs. RLlib's own ``RLModule.from_checkpoint`` unpickles the
folder's ``class_and_ctor_args.pkl`` (which names the class to build and may name any
function) and its ``module_state.pkl``; vform instead rebuilds the module it trained —
the algorithm's default RLModule for the env's spaces, with the network of the run's
``train.json`` (:func:`rebuild_module`) — and fills in only its weights, read from
``module_state.pkl`` with an unpickler that builds numpy arrays and nothing else
(:func:`baselines.safe_load.load_array_pickle`), checked name by name and shape by shape.
A checkpoint without a vform ``train.json`` (or of a module vform does not build) is
refused, unless ``trust_pickle`` lets RLlib unpickle it (``--trust-pickle``: for a
checkpoint you made or trust).

:meth:`RLlibPolicy.act` answers every agent present with one
batched ``forward_inference`` and the deterministic action of the module's inference
distribution, then maps it to the env's command bounds with ``unsquash_action``, which is
what RLlib's env runners did during training (``normalize_actions=True``, the default that
:mod:`baselines.rllib_hyperparameters` keeps fixed).

Before loading, the run's ``train.json`` env options are checked against every env the
model will drive (:func:`baselines.provenance.check_env_options`), as for SB3 models.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis import TargetNetworkAPI
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.spaces.space_utils import unsquash_action

from baselines.provenance import check_envs_options, warn_provenance
from baselines.rllib import CHECKPOINT, MODULE_ID, rllib_logs
from baselines.rllib_hyperparameters import ALGORITHMS, split
from baselines.safe_load import PICKLE_RISK, UnsafeModelError, load_array_pickle
from baselines.sb3 import check_model_spaces
from baselines.train_record import training_summary

__all__ = ["RLlibPolicy", "load_rllib", "rebuild_module", "resolve_checkpoint"]

_MODULE_IN_ALGORITHM = Path("learner_group", "learner", "rl_module")


def resolve_checkpoint(path: str | Path) -> tuple[Path, Path]:
    """``(anchor, module)`` for ``PATH``: the folder whose ``train.json`` (beside it, or one
    up from ``checkpoints/``) tells the provenance, and the RLModule checkpoint to load.

    Raises:
        FileNotFoundError: ``path`` is none of a run folder, an Algorithm checkpoint or an
            RLModule checkpoint.
    """
    path = Path(path)
    if (path / CHECKPOINT / "rllib_checkpoint.json").is_file():
        path = path / CHECKPOINT
    if (path / "rllib_checkpoint.json").is_file() and (path / _MODULE_IN_ALGORITHM).is_dir():
        return path, path / _MODULE_IN_ALGORITHM
    if (path / "class_and_ctor_args.pkl").is_file():
        return path, path
    raise FileNotFoundError(
        f"rllib checkpoint {path} not found (give a vform train --backend rllib folder, an "
        "Algorithm checkpoint or an RLModule checkpoint)"
    )


def _unpickled_module(folder: Path, name: str) -> RLModule:
    """RLlib's own restore, which unpickles the checkpoint (``trust_pickle`` only)."""
    try:
        # Restoring logs RLlib's own deprecation of how it restores, at WARNING.
        with rllib_logs(verbose=False):
            module = RLModule.from_checkpoint(str(folder.resolve()))
    except Exception as exc:
        raise ValueError(f"{name}: {folder} is not a loadable RLModule ({exc})") from None
    if isinstance(module, MultiRLModule):
        ids = list(module.keys())
        if MODULE_ID not in ids and len(ids) != 1:
            raise ValueError(f"{name}: no {MODULE_ID!r} module in {folder} (it has {ids})")
        module = module[MODULE_ID if MODULE_ID in ids else ids[0]]
    return module


def rebuild_module(algo: str, hyperparameters: dict, env) -> RLModule:
    """The RLModule ``vform train --backend rllib --algo ALGO`` trains for ``env`` (its first
    agent's spaces), untrained: the algorithm's default module with the network
    hyperparameters of ``hyperparameters`` (RLlib's names, as ``train.json`` records them).

    Raises:
        ValueError: An algorithm vform does not train with RLlib, or hyperparameters that
            are not a dict.
    """
    if algo not in ALGORITHMS:
        raise ValueError(f"algo {algo!r} is not one of {', '.join(ALGORITHMS)}")
    if not isinstance(hyperparameters, dict):
        raise ValueError("hyperparameters must be a JSON object")
    base = getattr(env, "unwrapped", env)
    agent = base.possible_agents[0]
    config = ALGORITHMS[algo]().rl_module(model_config=split(hyperparameters)[1])
    spec = config.get_default_rl_module_spec()
    spec.observation_space = base.observation_space(agent)
    spec.action_space = base.action_space(agent)
    spec.model_config = config.model_config
    with rllib_logs(verbose=False):
        module = spec.build()
        if isinstance(module, TargetNetworkAPI):
            # APPO's and SAC's checkpoints hold the target nets the learner made as well.
            module.make_target_networks()
    return module


def _state_file(folder: Path) -> Path:
    """The shared module's weights in an RLModule checkpoint folder (a MultiRLModule's
    holds the module in a subfolder named by its id)."""
    single = folder / MODULE_ID if (folder / MODULE_ID).is_dir() else folder
    return single / "module_state.pkl"


def _rebuilt_module(folder: Path, anchor: Path, env, name: str) -> RLModule:
    """The module of ``anchor``'s ``train.json``, rebuilt, with the weights of ``folder``
    read as data; nothing in the checkpoint is unpickled as code."""
    hint = f"{PICKLE_RISK} (it unpickles the checkpoint's class_and_ctor_args.pkl)"
    summary_path, summary = training_summary(anchor)
    if summary is None:
        raise UnsafeModelError(
            f"{name}: no train.json of vform train beside {anchor}, so the module it holds is "
            f"known only from its pickles; RLlib's own restore is {hint}"
        )
    try:
        module = rebuild_module(summary.get("algo"), summary.get("hyperparameters"), env)
    except ValueError as exc:
        raise UnsafeModelError(
            f"{name}: {summary_path} does not name a module vform builds ({exc}); RLlib's "
            f"own restore is {hint}"
        ) from None
    state_file = _state_file(folder)
    state = load_array_pickle(state_file)
    expected = {key: tuple(value.shape) for key, value in module.state_dict().items()}
    if not isinstance(state, dict):
        raise UnsafeModelError(f"{name}: {state_file} is not a dict of weights")
    found = {key: tuple(np.shape(value)) for key, value in state.items()}
    if found != expected:
        differ = sorted(set(found) ^ set(expected)) or [
            key for key in expected if found[key] != expected[key]
        ]
        key = differ[0]
        raise ValueError(
            f"{name}: the weights in {state_file} do not fit the {summary['algo']} module of "
            f"{summary_path} for this env ({key}: {found.get(key, 'missing')} in the file, "
            f"{expected.get(key, 'none')} expected)"
        )
    module.set_state(state)
    module.eval()
    return module


class RLlibPolicy:
    """An RLModule as a :class:`vform_model.policy.Policy` (deterministic actions).

    Args:
        module: The loaded single-agent RLModule every robot shares.
        agents: The env's agent names, in order.
        action_space: The env's (Box) action space, which the module's actions in
            ``[-1, 1]`` are unsquashed to.
    """

    def __init__(self, module: RLModule, agents: Sequence[str], action_space) -> None:
        self.model = module
        self.agents = list(agents)
        self.action_space = action_space

    @classmethod
    def bind(cls, module: RLModule, env, kind: str = "rllib", name: str = "the model"):
        """The policy of a loaded ``module`` for ``env``, after checking the spaces.

        Raises:
            ValueError: The module's observation or action shape differs from the env's.
        """
        base = getattr(env, "unwrapped", env)
        check_model_spaces(base, module.observation_space, module.action_space, name)
        agent = base.possible_agents[0]
        return cls(module, base.possible_agents, base.action_space(agent))

    def for_env(self, env, name: str = "the model") -> RLlibPolicy:
        """The same module as a fresh policy for ``env`` (checked like :meth:`bind`)."""
        return type(self).bind(self.model, env, "rllib", name)

    def reset(self) -> None:
        """Feed-forward policies keep no state between steps."""

    def act(self, observations: dict, infos: dict) -> dict[str, np.ndarray]:
        present = [a for a in self.agents if a in observations]
        if not present:
            return {}
        matrix = np.stack([np.asarray(observations[a], dtype=np.float32) for a in present])
        with torch.no_grad():
            out = self.model.forward_inference({Columns.OBS: torch.from_numpy(matrix)})
            if Columns.ACTIONS in out:
                actions = out[Columns.ACTIONS]
            else:
                dist_cls = self.model.get_inference_action_dist_cls()
                dist = dist_cls.from_logits(out[Columns.ACTION_DIST_INPUTS]).to_deterministic()
                actions = dist.sample()
        commands = unsquash_action(actions.numpy(), self.action_space)
        return {a: np.asarray(commands[i], dtype=np.float32) for i, a in enumerate(present)}


def load_rllib(
    kind: str,
    path: str | Path,
    envs: Sequence,
    allow_mismatch: bool = False,
    name: str | None = None,
    trust_pickle: bool = False,
) -> RLlibPolicy:
    """The RLlib model at ``path`` as a policy for ``envs[0]``, after checking it against
    every env of ``envs`` (its ``train.json`` env options, then the spaces); each warning is
    given once however many envs share it. The signature is
    :func:`baselines.provenance.load_trained`'s (``kind`` is ``"rllib"``).

    The module is rebuilt from the run's ``train.json`` and only its weights are read
    (module docstring); ``trust_pickle`` lets RLlib unpickle the checkpoint instead (for a
    checkpoint without a vform ``train.json``).

    Raises:
        FileNotFoundError: No checkpoint at ``path``.
        EnvMismatchError: The run's training env options differ from an env's.
        UnsafeModelError: (a ``ValueError``) Loading it would unpickle code and
            ``trust_pickle`` is False, or its weights file holds anything but arrays.
        ValueError: Not a loadable RLModule, or its spaces or weights differ from an env's.
    """
    name = f"{kind}:{path}" if name is None else name
    anchor, folder = resolve_checkpoint(path)
    messages = check_envs_options(name, anchor, envs, allow_mismatch)
    if trust_pickle:
        module = _unpickled_module(folder, name)
    else:
        module = _rebuilt_module(folder, anchor, envs[0], name)
    policy = RLlibPolicy.bind(module, envs[0], kind, name)
    for env in envs[1:]:
        RLlibPolicy.bind(module, env, kind, name)
    warn_provenance(messages)
    return policy
