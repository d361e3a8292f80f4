"""``vform compare --backend ray``: the same rows as the in-process backend, from Ray tasks
that build their own env and policy."""

from __future__ import annotations

import json

import pytest
import ray
import torch
from ray.rllib.algorithms.ppo.ppo_catalog import PPOCatalog
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.core.rl_module.rl_module import RLModuleSpec

import vform_env
from vform_cli.main import main
from vform_env import suites
from vform_eval.compare import compare

# What a worker measures about itself, not about the episode.
TIMINGS = {"compute_time_per_step_s"}


def _without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


@pytest.fixture(scope="module")
def untrained_module(tmp_path_factory):
    """An RLModule checkpoint with random weights (no Ray needed to build it)."""
    env = vform_env.parallel_env("open")
    agent = env.possible_agents[0]
    module = RLModuleSpec(
        module_class=DefaultPPOTorchRLModule,
        catalog_class=PPOCatalog,
        observation_space=env.observation_space(agent),
        action_space=env.action_space(agent),
        model_config={"fcnet_hiddens": [16]},
    ).build()
    path = tmp_path_factory.mktemp("module") / "shared"
    module.save_to_path(str(path))
    return path


@pytest.fixture
def ray_session():
    """A Ray of this test's own, which compare(backend="ray") uses and leaves running."""
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.mark.filterwarnings("ignore::baselines.provenance.ProvenanceWarning")
def test_ray_rows_equal_the_in_process_rows(untrained_module, ray_session):
    entries = suites.suite("smoke")[:2]
    policies = ["dmpc", "pf", f"rllib:{untrained_module}"]
    # A Ray worker runs torch on one thread (Ray sets OMP_NUM_THREADS=1): so does this
    # process here, so that a torch network sums its products in the same order on both
    # sides and the rows are the same bits (with every core, they differ in the last float32
    # digits, which a closed loop carries on).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # The bare module (no train.json) loads only on trust, on both sides alike.
        here = compare(entries, policies, max_steps=30, plots=False, trust_pickle=True)
    finally:
        torch.set_num_threads(threads)
    there = compare(entries, policies, max_steps=30, plots=False, backend="ray", trust_pickle=True)
    assert ray.is_initialized()  # the caller's Ray is left to the caller
    assert len(here["rows"]) == len(entries) * len(policies)
    assert all(row["steps"] == 30 for row in here["rows"])
    assert _without_timings(there["rows"]) == _without_timings(here["rows"])
    assert there["backend"] == "ray" and here["backend"] == "inproc"
    for policy in policies:
        for key, value in here["aggregates"][policy].items():
            if key not in TIMINGS:
                assert there["aggregates"][policy][key] == value, (policy, key)


def test_cli_ray_backend_starts_and_stops_its_own_ray(tmp_path, capsys, monkeypatch):
    # A local Ray of its own: not the cluster a stale RAY_ADDRESS (or /tmp/ray) names.
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")
    assert not ray.is_initialized()
    argv = ["compare", "--suite", "smoke", "--policy", "pf,random", "--episodes", "2"]
    argv += ["--max-steps", "10", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "here")]) == 0
    assert main([*argv, "--out", str(tmp_path / "there"), "--backend", "ray"]) == 0
    capsys.readouterr()
    assert not ray.is_initialized()
    here = json.loads((tmp_path / "here" / "comparison.json").read_text())
    there = json.loads((tmp_path / "there" / "comparison.json").read_text())
    # Every (policy, entry, episode) in the same order; the random policy seeded alike.
    assert _without_timings(there["rows"]) == _without_timings(here["rows"])
    assert {row["episode"] for row in there["rows"]} == {0, 1}
    # Episode 0's records came back for the figures.
    assert sorted(p.name for p in (tmp_path / "there").glob("trajectories_*.png")) == sorted(
        p.name for p in (tmp_path / "here").glob("trajectories_*.png")
    )


def test_backend_options_are_checked_in_one_line(tmp_path, capsys):
    argv = ["compare", "--suite", "smoke", "--policy", "pf", "--out", str(tmp_path)]
    assert main([*argv, "--address", "auto"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "vform compare: error: --address names a Ray cluster: it needs --backend ray"
    with pytest.raises(ValueError, match="unknown backend 'dask'"):
        compare("smoke", ["pf"], backend="dask")
    assert not ray.is_initialized()


def test_a_saved_model_is_checked_by_the_driver_before_any_task(tmp_path, untrained_module):
    with pytest.raises(ValueError, match="the model's observation shape"):
        compare(
            suites.suite("smoke")[:1],
            [f"rllib:{untrained_module}"],
            overrides={"obs_sectors": 8},
            backend="ray",
            plots=False,
            trust_pickle=True,
        )
    assert not ray.is_initialized()
