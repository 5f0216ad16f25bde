"""The label-free sigma rule (pfd-choose-sigma): the rule, the paired drop, and the executed variants."""

import json
import os
import subprocess
import sys

import pytest
import torch
from conftest import assert_same_weights, hook_count, snapshot

from pfd_gym import PFD
from pfd_gym.policies.evaluate_success import variant_runner
from pfd_gym.sigma_rule import choose_sigma, competence_table


def _rows(drops):
    return [{"sigma": s, "drop": d} for s, d in drops]


def test_rule_takes_the_largest_sigma_before_the_first_one_that_breaks_the_policy():
    assert choose_sigma(_rows([(0.1, 0.0), (0.2, 0.05), (0.5, 0.06), (1.0, 0.0)])) == (0.2, "inside")
    # the order of the rows does not matter; a negative drop (variants better) passes
    assert choose_sigma(_rows([(1.0, 0.3), (0.1, -0.1), (0.5, 0.02)])) == (0.5, "inside")


def test_rule_says_when_the_grid_must_be_extended():
    assert choose_sigma(_rows([(0.1, 0.0), (0.2, 0.01)])) == (0.2, "upper edge")
    assert choose_sigma(_rows([(0.1, 0.2), (0.2, 0.0)])) == (None, "lower edge")
    assert choose_sigma(_rows([(0.1, 0.2)]), tolerance=0.25) == (0.1, "upper edge")
    with pytest.raises(ValueError, match="tolerance"):
        choose_sigma(_rows([(0.1, 0.0)]), tolerance=-0.1)


def _results(outcomes):
    return [{"episodes": [{"seed": s, "success": ok} for s, ok in outcomes.items()]}]


def test_drop_is_paired_over_seeds():
    base = _results({0: True, 1: True, 2: False, 3: True})
    # variants: lose seed 0, win seed 2 -> drop 0; lose 0 and 1 -> drop 0.5
    rows = competence_table(base, {0.5: _results({0: False, 1: True, 2: True, 3: True}),
                                   2.0: _results({0: False, 1: False, 2: False, 3: True})}, n_boot=200)
    assert [r["sigma"] for r in rows] == [0.5, 2.0]
    assert rows[0]["drop"] == 0.0 and rows[0]["rate"] == 0.75 and rows[0]["base_rate"] == 0.75
    assert rows[1]["drop"] == 0.5 and rows[1]["rate"] == 0.25
    for r in rows:
        assert r["drop_low"] <= r["drop"] <= r["drop_high"]
    same = competence_table(base, {0.1: base})[0]
    assert (same["drop"], same["drop_low"], same["drop_high"]) == (0.0, 0.0, 0.0)


def test_drop_needs_the_base_on_the_same_seeds():
    with pytest.raises(ValueError, match="same seeds"):
        competence_table(_results({0: True}), {0.1: _results({0: True, 9: False})})


def _noise(policy, seed=0):
    cfg = policy.config
    return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("k", [1, 2])
def test_executed_variant_is_the_monitors_variant_bit_for_bit(smolvla, k):
    """Inside the runner the policy is exactly PFD's variant k of that episode; outside it is itself again."""
    policy, batch = smolvla
    batch = {key: v[:1] for key, v in batch.items()}
    noise = _noise(policy)
    settings = dict(sigma=0.5, num_variants=3, rank=64, targets="auto", seed=4)
    monitor = PFD(policy, mode="sequential", **settings)
    monitor.reset(seed=17)
    expected = monitor.variant_chunks(dict(batch), noise)
    before, hooks = snapshot(policy), hook_count(policy)
    run = variant_runner(policy, settings)
    with run(17, k):
        chunk = policy.predict_action_chunk(dict(batch), noise=noise)
    assert torch.equal(chunk, expected[k])
    assert not torch.allclose(chunk, expected[0])  # the perturbation acts
    assert torch.equal(policy.predict_action_chunk(dict(batch), noise=noise), expected[0])
    assert hook_count(policy) == hooks
    assert_same_weights(policy, before)


def test_variant_runner_cleans_up_after_an_exception_and_checks_the_variant(smolvla):
    policy, batch = smolvla
    before, hooks = snapshot(policy), hook_count(policy)
    run = variant_runner(policy, dict(sigma=0.5, num_variants=3))
    with pytest.raises(RuntimeError, match="inside"):
        with run(0, 1):
            raise RuntimeError("inside")
    assert hook_count(policy) == hooks
    assert_same_weights(policy, before)
    with pytest.raises(ValueError, match="out of range"):
        run(0, 3)


def _check_run(out, data):
    settings = {json.dumps(r.get("perturbation"), sort_keys=True) for r in data["results"]}
    assert len(settings) == 3 and len(data["results"]) == 3 * 4  # base + 2 sigmas, x 4 tasks
    seeds = {}
    for r in data["results"]:
        key = None if r.get("perturbation") is None else r["perturbation"]["sigma"]
        seeds.setdefault(key, []).extend(e["seed"] for e in r["episodes"])
        if key is not None:
            assert [e["variant"] for e in r["episodes"]] == [1]  # episode 0 of each task: variant 1
    assert sorted(seeds[None]) == sorted(seeds[0.01]) == sorted(seeds[3.0])
    assert (out / "sigma_rule.png").stat().st_size > 0
    table = (out / "sigma_rule.md").read_text()
    assert "| 0.01 |" in table and "| 3 |" in table
    assert "Chosen sigma" in table or "No sigma keeps" in table


def test_run_evaluates_base_and_variants_on_the_same_seeds_and_resumes(checkpoint, tmp_path, monkeypatch):
    from pfd_gym import sigma_rule
    from pfd_gym.policies import evaluate_success

    kwargs = dict(grid=[3.0, 0.01], episodes=4, num_variants=3, max_episode_steps=10, out=tmp_path, progress=False)
    report = sigma_rule.run(str(checkpoint), "mw4", **kwargs)
    data = json.loads((tmp_path / "sigma_rule.json").read_text())
    _check_run(tmp_path, data)
    assert [r["sigma"] for r in report["rows"]] == [0.01, 3.0]
    assert report["markdown"] == (tmp_path / "sigma_rule.md").read_text().rstrip("\n")
    # the finished run stores its choice, which pfd-bench --sigma rule reads back
    choice = sigma_rule.load_choice(tmp_path, str(checkpoint))
    assert choice["sigma"] == report["sigma"] and choice["rows"] == report["rows"]
    assert choice["settings"]["num_variants"] == 3 and choice["settings"]["grid"] == [0.01, 3.0]

    def no_job(job):
        raise AssertionError("a finished job ran again")

    monkeypatch.setattr(evaluate_success, "evaluate_job", no_job)
    again = sigma_rule.run(str(checkpoint), "mw4", **kwargs)
    assert again["rows"] == report["rows"]


@pytest.mark.slow
def test_choose_sigma_console_script(checkpoint, tmp_path):
    cmd = [sys.executable, "-m", "pfd_gym.sigma_rule", "--policy", str(checkpoint), "--suite", "mw4",
           "--grid", "0.01,3", "--episodes", "4", "--num-variants", "3", "--max-episode-steps", "10",
           "--out", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Chosen sigma" in done.stdout or "No sigma keeps" in done.stdout
    _check_run(tmp_path, json.loads((tmp_path / "sigma_rule.json").read_text()))


@pytest.mark.parametrize("name, sigma", [("smolvla_mw4", 0.2), ("act_mw4", 0.1)])
def test_shipped_choices_are_the_rule_applied_to_their_tables(name, sigma):
    from pfd_gym.sigma_rule import shipped_choice

    choice = shipped_choice(name)
    assert choice["sigma"] == sigma and choice["policy"] == name
    assert choose_sigma(choice["rows"], choice["tolerance"]) == (sigma, "inside")
    for row in choice["rows"]:  # every drop is the base's success (all 80 episodes) minus the variants'
        assert row["drop"] == pytest.approx(row["base_rate"] - row["rate"]) and row["drop_low"] <= row["drop"] <= row["drop_high"]
    assert shipped_choice("smolvla_mw10") is None


def test_load_choice_refuses_what_it_cannot_use(tmp_path):
    from pfd_gym.sigma_rule import load_choice

    with pytest.raises(FileNotFoundError, match="run pfd-choose-sigma"):
        load_choice(tmp_path)
    path = tmp_path / "sigma_rule.json"
    path.write_text(json.dumps({"policy": "p", "suite": "mw4", "results": []}))
    with pytest.raises(ValueError, match="incomplete"):
        load_choice(path)
    path.write_text(json.dumps({"policy": "p", "suite": "mw4", "choice": {"sigma": None, "where": "lower edge"}}))
    with pytest.raises(ValueError, match="extended downward"):
        load_choice(tmp_path)
    with pytest.raises(ValueError, match="not for 'q'"):
        load_choice(tmp_path, "q")
