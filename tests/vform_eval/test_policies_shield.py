"""``+shield`` on policy specs: parsing, one-line errors, the factory's wrapping (the DMPC's
config at the env's scale), the saved kinds ``bc`` / ``dagger``, and ``vform run`` end to
end."""

from __future__ import annotations

import json

import numpy as np
import pytest

import vform_env
from baselines import kinds
from baselines.classic import PotentialFieldPolicy, RandomPolicy
from controllers.policy import DMPCPolicy
from controllers.shield import ShieldedPolicy
from vform_cli.main import main
from vform_eval.policies import (
    POLICY_NAMES,
    SAVED_KINDS,
    TRAINED_KINDS,
    PolicyFactory,
    PolicySpec,
    make_policy,
)
from vform_eval.sweep_folder import cell_file_name


@pytest.mark.parametrize(
    ("text", "kind", "path", "architecture", "short"),
    [
        ("random+shield", "random", None, None, "random+shield"),
        ("pf+shield", "pf", None, None, "pf+shield"),
        (" dmpc-flat+shield ", "dmpc", None, "dmpc-flat", "dmpc-flat+shield"),
        ("ppo:runs/ppo_open/model.zip+shield", "ppo", "runs/ppo_open/model.zip", None, None),
        ("bc:runs/bc_paper/model.zip+shield", "bc", "runs/bc_paper/model.zip", None, None),
    ],
)
def test_a_shield_suffix_parses_on_any_spec(text, kind, path, architecture, short):
    spec = PolicySpec.parse(text)
    assert spec.shield and spec.uses_dmpc
    assert (spec.kind, spec.path, spec.architecture) == (kind, path, architecture)
    assert spec.text == text.strip() and spec.text.endswith("+shield")
    assert spec.inner == PolicySpec.parse(text.strip()[: -len("+shield")])
    assert not spec.inner.shield and spec.inner.inner == spec.inner
    if short is None:
        short = f"{kind}:{path.split('/')[1]}+shield"
    assert spec.short_name == short


def test_plain_specs_are_unchanged():
    for text in ("random", "pf", "dmpc", "cmpc"):
        spec = PolicySpec.parse(text)
        assert not spec.shield and spec.inner is spec and spec.short_name == text
    assert PolicySpec.parse("dmpc").uses_dmpc and not PolicySpec.parse("pf").uses_dmpc
    # A path may hold a '+': only a trailing +shield is a suffix.
    assert PolicySpec.parse("ppo:runs/a+b/model.zip").path == "runs/a+b/model.zip"
    assert any(name.endswith("+shield") for name in POLICY_NAMES)


def test_bc_and_dagger_are_saved_kinds():
    assert {"bc", "dagger"} <= set(TRAINED_KINDS) <= set(SAVED_KINDS)
    for kind in ("bc", "dagger"):
        spec = PolicySpec.parse(f"{kind}:runs/x/model.zip")
        assert spec.trained and spec.kind == kind and kinds.SAVED[kind] is kinds.SAVED["ppo"]
        with pytest.raises(ValueError, match=f"give the saved model as {kind}:PATH"):
            PolicySpec.parse(kind)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("random+shield+shield", r"\+shield is given twice"),
        ("ppo:m.zip+shield+shield", r"\+shield is given twice"),
        ("random+foo", r"unknown suffix '\+foo'.*random\+shield"),
        ("random+shield+foo", r"unknown suffix '\+foo'"),
        ("+shield", "unknown policy"),
        ("ppo+shield", "give the saved model as ppo:PATH"),
        ("pf:x+shield", "pf takes no path"),
    ],
)
def test_bad_shield_specs_are_one_line_errors(text, message):
    with pytest.raises(ValueError, match=message) as info:
        PolicySpec.parse(text)
    assert "\n" not in str(info.value)


def test_the_factory_wraps_the_inner_policy_with_the_dmpc_config_for_the_env():
    env = vform_env.parallel_env("open", max_steps=5)
    big = vform_env.parallel_env("open", max_steps=5, length_scale=2.0)
    factory = PolicyFactory(["random+shield", "pf+shield", "dmpc"], [env, big])
    for inner, spec in ((RandomPolicy, "random+shield"), (PotentialFieldPolicy, "pf+shield")):
        policy = factory.make(spec, env, seed=3)
        assert isinstance(policy, ShieldedPolicy) and isinstance(policy.inner, inner)
        assert policy.team.config.length_scale == 1.0
    scaled = factory.make("random+shield", big, seed=3)
    assert scaled.team.config.length_scale == 2.0
    assert scaled.team.config.obstacle_radius == factory.config_for(big).obstacle_radius
    assert scaled.inner.seed == 3
    assert isinstance(make_policy("dmpc+shield", env).inner, DMPCPolicy)
    # The shield's own iteration budget; the rest of the DMPC's config as the DMPC's.
    shielded = factory.make("random+shield", env)
    assert shielded.team.config.replace(max_iterations=5) == factory.config_for(env)


def test_a_dmpc_option_reaches_the_shield():
    env = vform_env.parallel_env("open", max_steps=5)
    policy = make_policy("random+shield", env, dmpc={"safety_radius": 3.5})
    assert policy.team.config.safety_radius == 3.5


def test_vform_run_with_a_shielded_policy(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "--scenario", "paper", "--policy", "random+shield"]
    assert main([*args, "--max-steps", "40", "--quiet", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["collisions"] == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["policy"] == "random+shield"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["solver"]["mean_solve_s"] > 0  # the shield's solves, as Table 3 reads them
    with np.load(out / "run.npz") as data:
        assert np.all(np.isfinite(data["solve_time"])) and data["commands"].shape == (40, 5, 3)


def test_a_saved_model_behind_the_shield_is_loaded_once(monkeypatch):
    loads, binds = [], []

    class Bound:
        def reset(self):
            pass

        def act(self, observations, infos):
            return {agent: np.zeros(3, dtype=np.float32) for agent in infos}

    class Loaded:
        model = "the model"

        def for_env(self, env, name):
            binds.append((self.model, name))
            return Bound()

    saved = {**kinds.SAVED, "dagger": lambda *args: loads.append(args) or Loaded()}
    monkeypatch.setattr(kinds, "SAVED", saved)
    env = vform_env.parallel_env("open", max_steps=5)
    specs = ["dagger:runs/d/model.zip", "dagger:runs/d/model.zip+shield"]
    factory = PolicyFactory(specs, [env])
    assert len(loads) == 1 and loads[0][:2] == ("dagger", "runs/d/model.zip")
    policy = factory.make(specs[1], env)
    assert isinstance(policy, ShieldedPolicy) and isinstance(policy.inner, Bound)
    assert binds == [("the model", "dagger:runs/d/model.zip")]


def test_vform_run_passes_dmpc_options_to_the_shield(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["run", "--scenario", "open", "--policy", "random+shield", "--max-steps", "5", "--quiet"]
    assert main([*args, "--dmpc", "safety_radius=3.5", "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["dmpc"]["safety_radius"] == 3.5 and meta["solver"] == "sqp"


def test_every_policy_of_a_sweep_has_its_own_cell_files():
    names = ["dmpc", "dmpc-jacobi", "random", "random+shield", "pf+shield"]
    files = {cell_file_name(name, {"comm_loss": 0.1}, 0) for name in names}
    assert len(files) == len(names)
    assert cell_file_name("dmpc", {"comm_loss": 0.1}, 0).startswith("dmpc__")
