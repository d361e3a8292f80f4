"""Your own policy beside the DMPC: a class defined outside vform, named as
``package.module:Name`` or by an entry point, runs and is scored like vform's own."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

import vform_env
from vform_cli.main import main
from vform_eval.compare import compare
from vform_eval.policies import PolicySpec, make_policy
from vform_model.policy import Policy

SOURCE = """
import numpy as np

from baselines.classic import PotentialFieldPolicy

SEEDS = []


class Still:
    def __init__(self, env):
        self.agents = env.possible_agents

    def reset(self):
        pass

    def act(self, observations, infos):
        return {agent: np.zeros(3, np.float32) for agent in observations}


class Seeded(Still):
    def __init__(self, env, seed=0):
        super().__init__(env)
        SEEDS.append(seed)


def like_pf(env):
    return PotentialFieldPolicy(env)


def not_a_policy(env):
    return 42
"""


@pytest.fixture
def package(tmp_path, monkeypatch):
    """``outside_pkg``, importable, with a dist-info registering ``still-here`` in the
    ``vform.policies`` entry-point group (as ``pip install`` of a package would)."""
    root = tmp_path / "site"
    (root / "outside_pkg").mkdir(parents=True)
    (root / "outside_pkg" / "__init__.py").write_text(textwrap.dedent(SOURCE))
    info = root / "outside_pkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: outside-pkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[vform.policies]\nstill-here = outside_pkg:Still\n")
    monkeypatch.syspath_prepend(str(root))
    yield root
    import sys

    sys.modules.pop("outside_pkg", None)


def test_specs_of_your_own_policies_parse_without_importing_them():
    spec = PolicySpec.parse("mypkg.module:MyPolicy+shield")
    assert (spec.kind, spec.target, spec.shield) == ("python", "mypkg.module:MyPolicy", True)
    assert spec.inner.text == "mypkg.module:MyPolicy"
    for bad in ("mypkg.module:", "my-pkg:Policy", "no-such-policy"):
        with pytest.raises(ValueError, match="unknown policy"):
            PolicySpec.parse(bad)


def test_a_class_from_outside_vform_drives_the_env(package):
    env = vform_env.parallel_env("open", max_steps=5)
    policy = make_policy("outside_pkg:Still", env)
    assert isinstance(policy, Policy)
    observations, infos = env.reset(seed=0)
    actions = policy.act(observations, infos)
    assert set(actions) == set(env.agents)
    seeded = make_policy("outside_pkg:Seeded", env, seed=7)  # takes a seed: given one
    assert seeded.act(observations, infos).keys() == actions.keys()
    import outside_pkg

    assert outside_pkg.SEEDS == [7]


def test_it_is_scored_by_the_same_path_as_vforms_own(package, tmp_path):
    # A factory that returns vform's potential field scores exactly what `pf` scores.
    out = tmp_path / "cmp"
    policies = "pf,outside_pkg:like_pf,still-here"
    argv = ["compare", "--suite", "smoke", "--policy", policies, "--episodes", "1",
            "--max-steps", "8", "--out", str(out), "--no-plots", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    saved = json.loads((out / "comparison.json").read_text())
    rows = {p: [r for r in saved["rows"] if r["policy"] == p] for p in saved["policies"]}
    assert set(rows) == {"pf", "outside_pkg:like_pf", "still-here"}
    numbers = lambda r: {  # noqa: E731  (what is scored; not the wall time it took)
        k: v
        for k, v in r.items()
        if isinstance(v, float | int) and not k.endswith("time_per_step_s")
    }
    assert [numbers(r) for r in rows["pf"]] == [numbers(r) for r in rows["outside_pkg:like_pf"]]
    assert all(r["mean_pos_error"] > 0 for r in rows["still-here"])


def test_run_and_sweep_take_them_too(package, tmp_path):
    run = tmp_path / "run"
    args = ["run", "--scenario", "open", "--policy", "still-here", "--max-steps", "4", "--quiet"]
    assert main([*args, "--out", str(run)]) == 0
    assert json.loads((run / "meta.json").read_text())["policy"] == "still-here"
    with np.load(run / "run.npz") as data:
        assert not data["commands"].any()  # the class's zeros, as commanded
    sweep = ["sweep", "--scenario", "open", "--max-steps", "4", "--quiet", "--no-plots",
             "--grid", "sigma_pos=0,0.01", "--policy", "outside_pkg:Still",
             "--out", str(tmp_path / "sweep")]  # fmt: skip
    assert main(sweep) == 0


def test_the_python_api_takes_the_class_itself(package):
    import outside_pkg

    result = compare("smoke", [outside_pkg.Still], episodes=1, max_steps=4)
    assert result["policies"] == ["outside_pkg:Still"]
    with pytest.raises(ValueError, match="built policy"):
        PolicySpec.parse(outside_pkg.Still(vform_env.parallel_env("open")))


@pytest.mark.parametrize(
    ("policy", "message"),
    [
        ("outside_pkg:Missing", "outside_pkg has no Missing"),
        ("no_such_pkg_here.module:Policy", "cannot import no_such_pkg_here.module"),
        ("outside_pkg:not_a_policy", "gave a int, which has no reset() and act"),
    ],
)
def test_a_bad_policy_of_your_own_is_a_one_line_error(package, tmp_path, capsys, policy, message):
    args = ["run", "--scenario", "open", "--policy", policy, "--max-steps", "2", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err and len(err.splitlines()) == 1
