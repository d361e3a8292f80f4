"""A trained RLlib model as a policy (``rllib:PATH`` in ``vform run`` / ``vform compare``).

``PATH`` is a ``vform train --backend rllib`` run folder (its final ``checkpoint/``), an
Algorithm checkpoint folder (``DIR/checkpoint`` or ``DIR/checkpoints/ppo_<n>_steps``), or an
RLModule's own checkpoint folder. The shared RLModule is loaded with
``RLModule.from_checkpoint``; :meth:`RLlibPolicy.act` answers every agent present with one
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
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModule
from ray.rllib.utils.spaces.space_utils import unsquash_action

from baselines.provenance import check_env_options, warn_provenance
from baselines.rllib import CHECKPOINT, MODULE_ID, rllib_logs
from baselines.sb3 import check_model_spaces

__all__ = ["RLlibPolicy", "load_rllib", "resolve_checkpoint"]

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


def _load_module(folder: Path, name: str) -> RLModule:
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


class RLlibPolicy:
    """An RLModule as a :class:`vform_eval.rollout.Policy` (deterministic actions).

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
) -> RLlibPolicy:
    """The RLlib model at ``path`` as a policy for ``envs[0]``, after checking it against
    every env of ``envs`` (its ``train.json`` env options, then the spaces); each warning is
    given once however many envs share it. The signature is
    :func:`baselines.provenance.load_trained`'s (``kind`` is ``"rllib"``).

    Raises:
        FileNotFoundError: No checkpoint at ``path``.
        EnvMismatchError: The run's training env options differ from an env's.
        ValueError: Not a loadable RLModule, or its spaces differ from an env's.
    """
    name = f"{kind}:{path}" if name is None else name
    anchor, folder = resolve_checkpoint(path)
    messages: list[str] = []
    for env in envs:
        for message in check_env_options(name, anchor, env, allow_mismatch):
            if message not in messages:
                messages.append(message)
    module = _load_module(folder, name)
    policy = RLlibPolicy.bind(module, envs[0], kind, name)
    for env in envs[1:]:
        RLlibPolicy.bind(module, env, kind, name)
    warn_provenance(messages)
    return policy
