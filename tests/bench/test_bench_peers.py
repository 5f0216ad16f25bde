"""The learned cross-task detector and the deep ensemble in pfd-bench, on a miniature two-task run.

As in test_bench.py, a tiny random-weight SmolVLA labelled by seed parity: the protocol is exercised,
the numbers mean nothing.
"""

import json
import shutil

import numpy as np
import pytest
import torch
from test_bench import MINI

from pfd_gym.bench import run_benchmark
from pfd_gym.bench.cli import build_parser, config_from_args
from pfd_gym.bench.jobs import load_shard
from pfd_gym.bench.protocol import Bench
from pfd_gym.bench.report import markdown
from pfd_gym.monitors import Ensemble, LearnedDetector, score_rollouts
from pfd_gym.policies.loading import TINY_CHUNK, TINY_N_ACTION_STEPS, load_policy

TASKS = ["drawer-open-v3", "button-press-topdown-v3"]
KEY = "mw4/tiny-random-smolvla"


def _member(out, seed: int):
    """Another 'training' of the tiny SmolVLA: the same config, other random weights, saved as lerobot saves one."""
    from pfd_gym.policies import make_policy_from_config, make_processors, tiny_smolvla_config

    config = tiny_smolvla_config(chunk_size=TINY_CHUNK, n_action_steps=TINY_N_ACTION_STEPS)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        policy = make_policy_from_config(config)
    pre, post = make_processors(config)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return str(out)


@pytest.fixture(scope="module")
def peers(tmp_path_factory):
    members = [_member(tmp_path_factory.mktemp(f"member{s}"), s) for s in (1, 2)]
    config = MINI.replace(
        name="peers", tasks=TASKS, methods=["pfd", "learned", "ensemble"], sigma=0.2, sigma_sweep_policies=[],
        k_ablation=[], sigma_sensitivity=False, baseline_variants=["index:log_ratio:running_mean"],
        learned_inputs=["embedding", "embedding+index+pfd"], ensemble_members={"tiny-random-smolvla": members},
        figures=False, n_boot=50, null_draws=10)
    root = tmp_path_factory.mktemp("peers")
    results = run_benchmark(config, root, workers=1, progress=False)
    bench = Bench(config, root, workers=1, progress=False)
    bench.prepare()
    bench.record()
    bench.make_sets(bench.runs[0])
    return config, root, results, bench


def _rollouts(bench, run, keep):
    """(set name, member, recorded rollout) of every set member for which ``keep(member)``."""
    out = []
    for name, members in run.sets.items():
        for m in members:
            if keep(m):
                (rollout,) = load_shard(bench.root / m.shard.rel, [m.seed])
                out.append((name, m, rollout))
    return out


def test_each_task_is_scored_by_a_detector_trained_on_the_other_tasks_only(peers):
    config, root, results, bench = peers
    run = bench.runs[0]
    folds = results["policies"][KEY]["methods"]["learned"]["folds"]
    assert {t: f["train_tasks"] for t, f in folds.items()} == {TASKS[0]: [TASKS[1]], TASKS[1]: [TASKS[0]]}
    n = {t: sum(m.shard.task == t for members in run.sets.values() for m in members) for t in TASKS}
    assert {t: (f["train_rollouts"], f["scored_rollouts"]) for t, f in folds.items()} == {
        TASKS[0]: (n[TASKS[1]], n[TASKS[0]]), TASKS[1]: (n[TASKS[0]], n[TASKS[1]])}


def test_the_bench_scores_are_the_monitors_own_fit_and_predict_on_the_held_out_task(peers):
    """The embedding files' path gives what LearnedDetector.fit (which embeds itself) and predict give."""
    config, root, results, bench = peers
    run = bench.runs[0]
    spec = results["policies"][KEY]["methods"]["learned"]["spec"]
    assert spec == {"method": "learned", "split": "task", "inputs": "embedding+index", "seed": config.monitor_seed}
    held = TASKS[0]
    train = [r for _, _, r in _rollouts(bench, run, lambda m: m.shard.task != held)]
    for r in train:
        r.meta["task"] = TASKS[1]
    policy = load_policy(run.name).policy
    detector = LearnedDetector(policy, heldout_tasks=[held], seed=config.monitor_seed).fit(train)
    fitted, failed = [], []
    for r in train:  # the fold's in-sample check, as stored
        detector.reset(seed=r.seed, num_entries=1)
        fitted += [float(x) for b, z in r.batches() for x in detector.predict_prepared(b, z)[1]]
        failed += [not r.success] * len(r.inferences)
    from sklearn.metrics import roc_auc_score

    stored_fold = results["policies"][KEY]["methods"]["learned"]["folds"][held]
    assert stored_fold["train_auroc"] == pytest.approx(roc_auc_score(failed, fitted), abs=1e-6)
    for name, m, rollout in _rollouts(bench, run, lambda m: m.shard.task == held):
        detector.reset(seed=rollout.seed, num_entries=1)
        ours = np.concatenate([detector.predict_prepared(b, z)[1].numpy() for b, z in rollout.batches()])
        stored = bench.raw_scores(run, spec, name)[run.sets[name].index(m)]
        np.testing.assert_allclose(stored, ours, rtol=1e-5, atol=1e-7)


def test_no_fold_trains_on_its_held_out_tasks_rollouts(peers, tmp_path, monkeypatch):
    """Spy on every fit: the embeddings it gets are exactly those of the other task's rollouts."""
    config, root, results, _ = peers
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    for f in (copy / "scores" / "tiny-random-smolvla").glob("learned_*.json"):
        f.unlink()
    bench = Bench(config, copy, workers=1, progress=False)
    bench.prepare()
    bench.record()
    run = bench.runs[0]
    bench.make_sets(run)
    from pfd_gym.bench.relative import RelativeScores

    embedded = RelativeScores(bench, run)
    by_task = {t: embedded.embedding_of([m for ms in run.sets.values() for m in ms if m.shard.task == t]) for t in TASKS}
    calls = []
    fit = LearnedDetector.fit_embedded

    def spy(self, embeddings, successes, tasks=(), extra=None):
        calls.append((self.heldout_tasks, [e.tobytes() for e in embeddings]))
        return fit(self, embeddings, successes, tasks, extra)

    monkeypatch.setattr(LearnedDetector, "fit_embedded", spy)
    spec = results["policies"][KEY]["methods"]["learned"]["spec"]
    bench.ensure_scores(run, [spec], ["calibration"], "learned")
    assert [c[0] for c in calls] == [(TASKS[0],), (TASKS[1],)]
    for (held,), seen in calls:
        other = TASKS[1] if held == TASKS[0] else TASKS[0]
        assert sorted(seen) == sorted(e.tobytes() for e in by_task[other])
        assert not set(seen) & {e.tobytes() for e in by_task[held]}


def test_the_ensemble_scores_are_the_ensemble_monitors_and_name_its_members(peers):
    config, root, results, bench = peers
    run = bench.runs[0]
    spec = results["policies"][KEY]["methods"]["ensemble"]["spec"]
    members = config.ensemble_members["tiny-random-smolvla"]
    assert spec["members"] == members and len(spec["member_ids"]) == 2 and spec["member_ids"][0] != spec["member_ids"][1]
    policy = load_policy(run.name).policy
    monitor = Ensemble(policy, [load_policy(m).policy for m in members])
    rows = _rollouts(bench, run, lambda m: True)
    rows = [row for row in rows if row[0] == "pos"]
    ours = score_rollouts(monitor, [r for _, _, r in rows])
    stored = bench.raw_scores(run, spec, "pos")
    for (name, m, _), u in zip(rows, ours):
        np.testing.assert_allclose(stored[run.sets[name].index(m)], u, rtol=1e-5, atol=1e-9)


def test_the_mix_carries_paired_p_values_against_pfd_and_the_report_every_part(peers):
    config, root, results, bench = peers
    run = results["policies"][KEY]
    mix = run["deployment_mix"]["methods"]
    assert set(mix["learned"]["pfd_beats"]) == set(mix["ensemble"]["pfd_beats"]) == set(run["deployment_mix"]["sets"])
    assert "pfd_beats" not in mix["pfd"]
    assert set(run["pfd_beats"]) == {"learned", "ensemble"}
    ablation = run["learned_inputs"]
    assert list(ablation) == ["embedding+index", "embedding", "embedding+index+pfd"]  # the main inputs first
    assert ablation["embedding+index"]["learned"]["pvalue_vs_main"] is None
    main_row = ablation["embedding+index"]["learned"]["metrics"]
    assert set(main_row) == {"pos", "env", "obj"}  # shifted sets only, as every ablation
    same = json.dumps({s: run["methods"]["learned"]["metrics"][s] for s in main_row}, sort_keys=True)
    assert json.dumps(main_row, sort_keys=True) == same  # as text, so that NaN equals NaN
    assert ablation["embedding+index+pfd"]["learned"]["spec"]["pfd"] == run["methods"]["pfd"]["spec"]
    assert set(ablation["embedding"]["learned"]["mix"]) == set(run["deployment_mix"]["sets"])
    text = markdown(results)
    for piece in ("| Learned |", "| Ensemble |", "p(PFD > it), none+all", "held-out task (scored)",
                  "| Learned, embedding+index+pfd |", "| embedding+index (main) |",
                  "| Learned, embedding+index (main) |"):
        assert piece in text, piece


def test_the_learned_detector_is_not_applicable_to_a_one_task_suite(tmp_path):
    from test_bench import _bench

    config = MINI.replace(methods=["pfd", "learned"], sigma=0.2, sigma_sweep_policies=[], k_ablation=[],
                          sigma_sensitivity=False, baseline_variants=[], figures=False)
    bench = _bench(config, tmp_path)
    assert "one task" in bench.not_applicable(bench.runs[0], "learned")
    assert "no ensemble members" in bench.not_applicable(bench.runs[0], "ensemble")


def test_the_cli_takes_the_peers_options_and_checks_them():
    args = build_parser().parse_args(["--methods", "pfd,learned,ensemble", "--learned-inputs", "embedding",
                                      "--ensemble-members", "smolvla_mw4=/a:/b"])
    config = config_from_args(args)
    assert config.methods == ["pfd", "learned", "ensemble"] and config.learned_inputs == ["embedding"]
    assert config.ensemble_members == {"smolvla_mw4": ["/a", "/b"]}
    config.validate()
    with pytest.raises(ValueError, match="inputs must be one of"):
        config.replace(learned_inputs=["pixels"]).validate()
    json.dumps(config.to_dict())
