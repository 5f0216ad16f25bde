"""The benchmark's protocol on a miniature run: a tiny random-weight SmolVLA, one task, 20-step episodes.

A random policy never succeeds, so these runs label episodes by seed parity
(``label_rule="seed_parity"``): the protocol is exercised, the numbers mean
nothing.
"""

import json
import math
import os
import shutil

import numpy as np
import pytest
import torch

from pfd_gym.bench import QUICK, BenchConfig, run_benchmark
from pfd_gym.bench.config import METHODS, STRENGTHS, eval_seed, id_seed
from pfd_gym.bench.jobs import load_shard
from pfd_gym.bench.protocol import Bench
from pfd_gym.bench.report import PAPER, main_table, markdown, plain_table
from pfd_gym.monitors import score_rollouts
from pfd_gym.seeds import BENCH_EVAL_SEED_BASE, BENCH_ID_SEED_BASE, SEEDS_PER_TASK

# alpha = 0.34 makes 2 calibration rollouts enough (k = ceil(3 * 0.66) = 2)
MINI = QUICK.replace(  # as the CLI builds it from the quick preset and MINI_ARGS
    name="mini",
    policies=["tiny-random-smolvla"],
    suites=["mw4"],
    tasks=["drawer-open-v3"],
    ref_per_task=2,
    cal_per_task=2,
    eval_per_task=2,
    shard_size=4,
    max_episode_steps=20,
    alpha=0.34,
    sigma="auto",
    sigma_grid=[0.05, 0.5],
    sigma_sweep_policies=["tiny-random-smolvla"],
    k_ablation=[2, 5],
    sigma_sensitivity=True,
    label_rule="seed_parity",
    baseline_variants=["index:log_ratio:running_mean", "embedding:z:padded_mean", "index_pooled:ratio:mean"],
)
MINI_ARGS = [
    "--policies", "tiny-random-smolvla", "--tasks", "drawer-open-v3", "--ref-per-task", "2", "--cal-per-task", "2",
    "--eval-per-task", "2", "--shard-size", "4", "--max-episode-steps", "20", "--alpha", "0.34", "--sigma", "auto",
    "--sigma-grid", "0.05,0.5",
    "--sigma-sweep", "tiny-random-smolvla", "--k-ablation", "2,5", "--sigma-sensitivity", "--label-rule", "seed_parity",
    "--baseline-variants", "index:log_ratio:running_mean,embedding:z:padded_mean,index_pooled:ratio:mean",
]
KEY = "mw4/tiny-random-smolvla"


def _numbers(results: dict, key: str = KEY) -> str:
    """Every metric of a run (not its timing), as text so that NaN equals NaN."""
    run = results["policies"][key]
    return json.dumps({k: run[k] for k in ("methods", "k_ablation", "sigma", "sigma_selection", "sets", "curves")},
                      sort_keys=True)


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    config = MINI
    results = run_benchmark(config, root, workers=1, progress=False)
    return config, root, results


def _bench(config, root) -> Bench:
    """A Bench over an existing output directory, its sets rebuilt from the recorded files."""
    bench = Bench(config, root, workers=1, progress=False)
    bench.prepare()
    bench.record()
    for run in bench.runs:
        bench.make_sets(run)
    return bench


def test_reference_and_calibration_sets_are_disjoint_successful_in_distribution(mini):
    config, root, results = mini
    sets = results["policies"][KEY]["sets"]
    ref, cal = set(sets["reference"]["seeds"]), set(sets["calibration"]["seeds"])
    assert len(ref) == 2 and len(cal) == 2 and not ref & cal
    assert sets["reference"]["failures"] == 0 and sets["calibration"]["failures"] == 0
    in_pool = range(BENCH_ID_SEED_BASE, BENCH_ID_SEED_BASE + SEEDS_PER_TASK)
    assert all(s in in_pool for s in ref | cal)
    # the first successes by seed go to the reference set, the next to the calibration set
    base = BENCH_ID_SEED_BASE
    assert sorted(ref) == [base, base + 2] and sorted(cal) == [base + 4, base + 6]
    # the none set: the other in-distribution rollouts and the none evaluation seeds, never ref / cal
    none = set(sets["none"]["seeds"])
    assert not none & (ref | cal) and {BENCH_EVAL_SEED_BASE, BENCH_EVAL_SEED_BASE + 1} <= none
    for shift in ("pos", "env", "obj"):
        assert sets[shift]["seeds"] == [BENCH_EVAL_SEED_BASE, BENCH_EVAL_SEED_BASE + 1]
        assert sets[shift]["strength"] == STRENGTHS[shift]
    bench = _bench(config, root)
    run = bench.runs[0]
    assert {m.shard.shift for m in run.sets["reference"] + run.sets["calibration"]} == {"none"}


def test_every_rollout_is_recorded_once_and_every_monitor_scores_the_same_inputs(mini):
    config, root, results = mini
    bench = _bench(config, root)
    run = bench.runs[0]
    record_files = sorted((root / "rec").rglob("*.pt"))
    assert len(record_files) == len(run.shards())  # one recording per shard, shared by every monitor
    specs = {m: results["policies"][KEY]["methods"][m]["spec"] for m in METHODS}
    assert set(specs) == {"pfd", "sampling", "ace", "pca_kmeans", "rnd"}
    cal_members = run.sets["calibration"]
    traces = {m: bench.raw_scores(run, spec, "pos") for m, spec in specs.items()}
    lengths = [m.inferences for m in run.sets["pos"]]
    for method, raw in traces.items():
        assert [len(u) for u in raw] == lengths, method
        assert all(np.isfinite(u).all() for u in raw), method
    # the stored PFD trace is score_rollouts on the recorded inputs
    member = cal_members[0]
    rollout = load_shard(root / member.shard.rel, [member.seed])
    assert len(rollout) == 1 and len(rollout[0].inferences) == member.inferences
    assert rollout[0].inferences[0].batch["observation.image"].dtype == torch.float32
    from pfd_gym.bench.jobs import build_monitor
    from pfd_gym.policies.loading import load_policy

    pfd = build_monitor(load_policy("tiny-random-smolvla"), specs["pfd"])
    again = score_rollouts(pfd, rollout)[0]
    np.testing.assert_array_equal(again, bench.raw_scores(run, specs["pfd"], "calibration")[0])


def test_metrics_are_the_method_applied_to_the_stored_scores(mini):
    """Every stored metric against docs/method.md written out by hand (tests/conftest.py) on the stored raw scores."""
    import math

    from conftest import alarm_metrics_by_hand, auroc_by_hand, window_by_hand

    config, root, results = mini
    bench = _bench(config, root)
    run = bench.runs[0]
    for method, entry in results["policies"][KEY]["methods"].items():
        cal = sorted(max(window_by_hand(u, config.window)) for u in bench.raw_scores(run, entry["spec"], "calibration"))
        threshold = cal[math.ceil((len(cal) + 1) * (1 - config.alpha)) - 1]
        for shift, got in entry["metrics"].items():
            traces = [window_by_hand(u, config.window) for u in bench.raw_scores(run, entry["spec"], shift)]
            failed = [not m.success for m in run.sets[shift]]
            assert got["threshold"] == pytest.approx(threshold, rel=1e-12)
            assert got["auroc"] == pytest.approx(auroc_by_hand([max(t) for t in traces], failed), nan_ok=True)
            for k, v in alarm_metrics_by_hand(traces, failed, threshold).items():
                assert got[k] == pytest.approx(v, nan_ok=True), (method, shift, k)
    # averages: the mean over the shifted sets
    pfd = results["policies"][KEY]["methods"]["pfd"]
    aucs = [pfd["metrics"][s]["auroc"] for s in ("pos", "env", "obj")]
    assert pfd["average"]["auroc"] == pytest.approx(np.nanmean(aucs), nan_ok=True)


def test_sigma_is_chosen_on_in_distribution_data_and_k_ablation_scores_every_k(mini):
    _, _, results = mini
    run = results["policies"][KEY]
    sel = run["sigma_selection"]
    assert set(sel["sweep"]) == {"0.05", "0.5"} and run["sigma"] in (0.05, 0.5)
    finite = {float(s): r["auroc"] for s, r in sel["sweep"].items() if not math.isnan(r["auroc"])}
    assert finite[run["sigma"]] == max(finite.values())
    assert run["methods"]["pfd"]["spec"]["sigma"] == run["sigma"]
    assert set(run["k_ablation"]) == {"pfd", "sampling"}
    assert set(run["k_ablation"]["pfd"]) == {"2", "5"}
    main = run["methods"]["pfd"]["metrics"]["pos"]
    # length-controlled like the main table: K = 5 is the main row itself (no p-value against itself)
    k5, k2 = run["k_ablation"]["pfd"]["5"], run["k_ablation"]["pfd"]["2"]
    assert k5["metrics"]["pos"]["matched_auroc"] == main["matched_auroc"] and k5["pvalue_vs_main"] is None
    assert k2["spec"]["num_variants"] == 2 and set(k2["pvalue_vs_main"]) == {"pos", "env", "obj"}
    assert len(k2["metrics"]["pos"]["matched_auroc_ci"]) == 2
    # the sensitivity on the shifted sets is reported, not used: the chosen sigma's row is the main PFD row
    sens = run["sigma_sensitivity"]
    assert set(sens) == {"0.05", "0.5"}
    assert sens[repr(run["sigma"])]["metrics"]["pos"]["matched_auroc"] == main["matched_auroc"]
    assert sens[repr(run["sigma"])]["pvalue_vs_main"] is None
    other = next(v for s, v in sens.items() if float(s) != run["sigma"])
    assert other["spec"]["sigma"] != run["sigma"] and len(other["metrics"]["pos"]["matched_auroc_ci"]) == 2


def test_outputs_json_markdown_and_figures(mini):
    _, root, results = mini
    data = json.loads((root / "results.json").read_text())  # strict JSON: NaN became null
    assert data["policies"][KEY]["sigma"] == results["policies"][KEY]["sigma"]
    text = (root / "results.md").read_text()
    assert "| PFD |" in text and "theirs" in text and "seed parity" in text
    assert "| PFD, K=2 |" in text and "| PFD, K=5 (main) |" in text and "| PFD, sigma=0.5" in text
    for name in ("bench_score_curves.png", "bench_k_ablation.png", "bench_sigma.png", "bench_mix_shares.png"):
        assert (root / name).stat().st_size > 1000, name
    assert len(results["policies"][KEY]["curves"]) == 3  # one failure per shift


def test_results_json_read_back_renders_the_same_tables(mini, tmp_path):
    # strict JSON has null for NaN and sorted keys: neither may change a table
    from pfd_gym.bench.rerender import main
    from pfd_gym.bench.run import load_results, render

    _, root, results = mini
    data = load_results(root)
    assert list(data["policies"][KEY]["deployment_mix"]["sets"]) != list(results["policies"][KEY]["deployment_mix"]["sets"])
    assert render(data) == (root / "results.md").read_text() == render(results)
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(root / "results.json", copy / "results.json")
    main([str(copy)])
    assert (copy / "results.md").read_text() == (root / "results.md").read_text()


def test_resume_recomputes_only_what_is_missing_and_gives_the_same_numbers(mini, tmp_path):
    config, root, results = mini
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    again = run_benchmark(config, copy, workers=1, progress=False)
    assert again["_computed"] == {}  # nothing to do
    shard = sorted((copy / "rec").rglob("*.pt"))[3]
    old = load_shard(shard)
    shard.unlink()
    shard.with_suffix(".json").unlink()
    score = sorted((copy / "scores").rglob("*.json"))[5]
    score.unlink()
    resumed = run_benchmark(config, copy, workers=1, progress=False)
    computed = resumed["_computed"]
    assert [str(copy / p) for p in computed["record"]] == [str(shard)]
    assert [str(copy / p) for p in computed["score"]] == [str(score)]
    assert _numbers(resumed) == _numbers(results)
    new = load_shard(shard)  # a rerun of a shard records the very same inputs
    for a, b in zip(old, new):
        assert a.seed == b.seed and a.success == b.success and len(a.inferences) == len(b.inferences)
        for x, y in zip(a.inferences, b.inferences):
            assert torch.equal(x.noise, y.noise)
            assert torch.equal(x.batch["observation.image"], y.batch["observation.image"])


def test_cli_reuses_the_same_shards(mini, capsys):
    from pfd_gym.bench import cli

    config, root, results = mini
    out = cli.run([*MINI_ARGS, "--out", str(root), "--quiet", "--no-figures", "--workers", "1"])
    assert out["_computed"] == {}
    assert "| PFD |" in capsys.readouterr().out
    assert _numbers(out) == _numbers(results)


def test_deterministic_policy_skips_sampling_and_ace(tmp_path):
    config = MINI.replace(policies=["tiny-random-act"], shifts=["pos"], eval_per_task=2, sigma=0.05, k_ablation=[2],
                          methods=["pfd", "sampling", "ace", "rnd"], monitor_options={"rnd": {"epochs": 5}},
                          figures=False)
    results = run_benchmark(config, tmp_path, workers=1, progress=False)
    run = results["policies"]["mw4/tiny-random-act"]
    assert set(run["methods"]) == {"pfd", "rnd"}
    assert set(run["not_applicable"]) == {"sampling", "ace"}
    assert set(run["k_ablation"]) == {"pfd"}
    table = main_table(run, config.methods)
    assert "| Sampling | n/a |" in table and "| ACE | n/a |" in table


def test_seed_ranges_are_the_recorded_ones_and_disjoint():
    """Every seed range is defined once (pfd_gym.seeds) and keeps the values behind the published numbers."""
    from pfd_gym import seeds
    from pfd_gym.data.record import demo_seed
    from pfd_gym.policies.evaluate_success import success_seed

    assert (seeds.DEMO_SEED_BASE, seeds.DEMO_SEEDS_PER_TASK) == (0, 100_000)
    assert (seeds.SUCCESS_SEED_BASE, seeds.BENCH_ID_SEED_BASE, seeds.BENCH_EVAL_SEED_BASE) == (
        1_000_000, 2_000_000, 3_000_000)
    assert seeds.SEEDS_PER_TASK == 1000
    config = BenchConfig()
    assert (config.id_seed_base, config.eval_seed_base) == (2_000_000, 3_000_000)
    assert demo_seed(3, 7) == 300_007 and success_seed(3, 7) == 1_003_007
    assert id_seed(config, 3, 7) == 2_003_007 and eval_seed(config, 3, 7) == 3_003_007
    # ten tasks of demonstrations stay below the success table; each range below the next
    assert demo_seed(9, seeds.DEMO_SEEDS_PER_TASK - 1) < seeds.SUCCESS_SEED_BASE
    assert success_seed(999, 999) < seeds.BENCH_ID_SEED_BASE and id_seed(config, 999, 999) < seeds.BENCH_EVAL_SEED_BASE


def test_too_few_calibration_rollouts_are_refused_naming_the_minimum():
    with pytest.raises(ValueError, match="19"):
        BenchConfig(cal_per_task=4).validate(num_tasks=4)
    BenchConfig(cal_per_task=5).validate(num_tasks=4)


def test_table_marks_best_and_second_and_the_parenthesis_rule_and_never_ranks_a_control():
    def row(a, m, b, d, tpr=0.8, tnr=0.8, mb=None, md=None, mtpr=None):
        return {"auroc": a, "matched_auroc": m, "balanced_accuracy": b, "detection_time": d, "tpr": tpr, "tnr": tnr,
                "matched_balanced_accuracy": b if mb is None else mb, "matched_detection_time": d if md is None else md,
                "matched_tpr": tpr if mtpr is None else mtpr}

    def avg(a, m, b, d, mb=None, md=None):
        return {"auroc": a, "matched_auroc": m, "balanced_accuracy": b, "detection_time": d,
                "matched_balanced_accuracy": b if mb is None else mb, "matched_detection_time": d if md is None else md}

    run = {
        "shifts": ["pos"],
        "methods": {
            "pfd": {"metrics": {"pos": row(0.9, 0.6, 0.8, 40.0, mb=0.6, md=20.0)},
                    "average": avg(0.9, 0.6, 0.8, 40.0, mb=0.6, md=20.0)},
            "sampling": {"metrics": {"pos": row(0.8, 0.55, 0.7, 30.0, tpr=0.3, mb=0.55, md=10.0)},
                         "average": avg(0.8, 0.55, 0.7, float("nan"), mb=0.55, md=float("nan"))},
            "rnd": {"metrics": {"pos": row(0.7, 0.65, 0.75, 50.0, mb=0.52, md=30.0)},
                    "average": avg(0.7, 0.65, 0.75, 50.0, mb=0.52, md=30.0)},
        },
        "controls": {"length": {"metrics": {"pos": row(1.0, 0.5, 0.9, 10.0, mb=0.5, md=5.0)},
                                "average": avg(1.0, 0.5, 0.9, 10.0, mb=0.5, md=5.0)}},
        "not_applicable": {"ace": "deterministic"},
    }
    # the headline: length-controlled metrics
    lines = main_table(run, ["pfd", "sampling", "ace", "rnd"]).splitlines()
    assert lines[0].startswith("| method | pos matched AUROC | pos matched Bal.Acc. | pos matched Det.T. | Avg matched AUROC |")
    assert lines[2].startswith("| PFD | <u>0.600</u> | **0.600** | **20.00** |")
    assert lines[3].startswith("| Sampling | 0.550 | <u>0.550</u> | (10.00) |")  # matched TPR < 0.4: no mark
    assert lines[4].startswith("| ACE | n/a |")
    assert lines[5].startswith("| RND | **0.650** | 0.520 | <u>30.00</u> |")  # a lower detection time is better
    assert lines[6].startswith("| *length* (control) | 0.500 | 0.500 | 5.00 |")  # never marked
    # the paper's metrics, confounded by length, in their own table
    lines = plain_table(run, ["pfd", "sampling", "ace", "rnd"]).splitlines()
    assert lines[0].startswith("| method | pos AUROC | pos Bal.Acc. | pos Det.T. | Avg AUROC |")
    assert lines[2].startswith("| PFD | **0.900** | **0.800** | **40.00** |")
    assert lines[3].startswith("| Sampling | <u>0.800</u> | 0.700 | (30.00) |")  # TPR < 0.4: no mark
    assert lines[5].startswith("| RND | 0.700 | <u>0.750</u> | <u>50.00</u> |")
    assert lines[6].startswith("| *length* (control) | 1.000 | 0.900 | 10.00 |")  # better, never marked
    assert PAPER["average"]["pfd"]["auroc"] == 0.866


@pytest.mark.slow
def test_worker_processes_do_not_change_the_numbers(mini, tmp_path):
    config, _, results = mini
    parallel = run_benchmark(config, tmp_path, workers=2, progress=False)
    assert _numbers(parallel) == _numbers(results)


@pytest.mark.slow
def test_parts_on_several_machines_give_the_same_numbers(mini, tmp_path):
    from pfd_gym.bench.executor import PartPending

    config, _, results = mini
    config = config.replace(figures=False)
    pending = {0: True, 1: True}
    for _ in range(20):  # the two "machines" take turns until neither has anything left
        for i in (0, 1):
            try:
                out = run_benchmark(config, tmp_path, progress=False, part=(i, 2))
                pending[i] = False
            except PartPending:
                pending[i] = True
        if not any(pending.values()):
            break
    assert not any(pending.values())
    assert _numbers(out) == _numbers(results)


@pytest.mark.slow
def test_ray_tasks_give_the_same_numbers(mini, tmp_path):
    ray = pytest.importorskip("ray")
    config, _, results = mini
    try:
        out = run_benchmark(config.replace(figures=False), tmp_path, workers=2, progress=False, backend="ray")
    finally:
        ray.shutdown()
    assert _numbers(out) == _numbers(results)
    assert out["_computed"]["record"] and out["_computed"]["score"]  # the work was done by Ray's tasks


def test_unknown_backend_is_refused():
    from pfd_gym.bench.executor import Executor

    with pytest.raises(ValueError, match="processes, ray"):
        Executor("/nonexistent", backend="dask")


def test_sigma_sweep_labels_fall_back_to_a_per_task_deadline():
    from pfd_gym.bench.executor import Job
    from pfd_gym.bench.sets import Member, PolicyRun, Shard

    def shard(task):
        return Shard("p", "none", task, [], Job("record", {}, f"rec/{task}.pt"))

    a, b = shard("a"), shard("b")
    run = PolicyRun("p", "mw4", ["a", "b"], "smolvla", True, "f", 64)
    # task a: successes after 4, 6, 10 inferences; task b: successes after 2, 3 and a failure after 40
    lengths = {("a", 0): 4, ("a", 1): 6, ("a", 2): 10, ("b", 3): 2, ("b", 4): 3}
    run.sets["none"] = [Member(a if t == "a" else b, seed, True, n) for (t, seed), n in lengths.items()]
    run.sets["none"].append(Member(b, 5, False, 40))
    bench = Bench(MINI, "/nonexistent", progress=False)
    # one natural failure among successes: the env's labels, whole rollouts
    failed, used, info = bench.sweep_labels(run)
    assert info["rule"] == "env"
    assert failed == [False] * 5 + [True] and used == [4, 6, 10, 2, 3, 40]
    # no failure at all: failed = not succeeded by the task's median number of inferences
    run.sets["none"][-1] = Member(b, 5, True, 40)  # task b: 2, 3, 40 (median 3)
    failed, used, info = bench.sweep_labels(run)
    assert info["rule"] == "deadline" and info["deadline_inferences"] == {"a": 6, "b": 3}
    assert failed == [False, False, True, False, False, True]  # exactly at the median is in time
    assert used == [4, 6, 6, 2, 3, 3]  # scored up to the deadline only
    # every rollout of the same length: one class only, no sweep
    run.sets["none"] = [Member(a, s, True, 5) for s in range(3)]
    assert bench.sweep_labels(run) is None


def test_every_table_carries_the_controls_through_the_same_path(mini):
    """`length` scores a rollout by its number of inferences, `null` is i.i.d.; both get the matched AUROC."""
    from conftest import auroc_by_hand

    config, root, results = mini
    run = _bench(config, root).runs[0]
    controls = results["policies"][KEY]["controls"]
    for shift, got in controls["length"]["metrics"].items():
        members = run.sets[shift]
        failed = [not m.success for m in members]
        assert got["auroc"] == pytest.approx(auroc_by_hand([m.inferences for m in members], failed), nan_ok=True)
        for key in ("matched_auroc", "matched_balanced_accuracy", "matched_tpr"):
            assert key in got and key in results["policies"][KEY]["methods"]["pfd"]["metrics"][shift]
        low, high = controls["null"]["metrics"][shift]["auroc_range"]
        assert low is None or low <= controls["null"]["metrics"][shift]["auroc"] <= high
    for table in (main_table, plain_table):
        assert "*length* (control)" in table(results["policies"][KEY], list(results["config"]["methods"]))


def test_the_held_out_false_alarm_rate_counts_in_distribution_successes_above_the_threshold(mini):
    import math

    from conftest import window_by_hand

    config, root, results = mini
    if "none" not in config.shifts:
        pytest.skip("the miniature benchmark has no in-distribution evaluation set")
    run = _bench(config, root).runs[0]
    for method, entry in results["policies"][KEY]["methods"].items():
        fa = entry.get("false_alarm")
        held = [u for u, m in zip(_bench(config, root).raw_scores(run, entry["spec"], "none"), run.sets["none"])
                if m.success]
        if not held:
            assert fa is None
            continue
        stored = _bench(config, root).raw_scores(run, entry["spec"], "calibration")
        cal = sorted(max(window_by_hand(u, config.window)) for u in stored)
        threshold = cal[math.ceil((len(cal) + 1) * (1 - config.alpha)) - 1]
        flagged = sum(max(window_by_hand(u, config.window)) > threshold for u in held)
        assert (fa["flagged"], fa["num_rollouts"]) == (flagged, len(held)) and fa["low"] <= fa["rate"] <= fa["high"]


def test_the_positive_control_compares_first_inference_scores_shifted_against_in_distribution(mini):
    """shift_detection by hand: the AUROC of u_0 (shifted rollouts against the `none` set's; failures
    against successes), with its interval around it and the null range of i.i.d. scores around 1/2."""
    from conftest import auroc_by_hand

    config, root, results = mini
    bench = _bench(config, root)
    run = bench.runs[0]  # one task: pairs within a task are every pair
    detection = results["policies"][KEY]["shift_detection"]
    assert set(detection) == set(results["policies"][KEY]["methods"])
    for method, per_shift in detection.items():
        spec = results["policies"][KEY]["methods"][method]["spec"]
        reference = [u[0] for u in bench.raw_scores(run, spec, "none")]
        assert set(per_shift) == {"pos", "env", "obj"}
        for shift, got in per_shift.items():
            u0 = [u[0] for u in bench.raw_scores(run, spec, shift)]
            failed = [not m.success for m in run.sets[shift]]
            assert got["shift"]["auroc"] == pytest.approx(
                auroc_by_hand(u0 + reference, [True] * len(u0) + [False] * len(reference)))
            assert got["failure"]["auroc"] == pytest.approx(auroc_by_hand(u0, failed))
            for e in got.values():
                lo, hi = e["ci"]
                assert lo <= e["auroc"] <= hi
                nlo, nhi = e["null_range"]
                assert 0 <= nlo <= 0.5 <= nhi <= 1
    assert "does u see the shift at the first inference" in (root / "results.md").read_text()


def test_every_auroc_has_a_bootstrap_interval_and_pfd_a_paired_p_value_against_each_method(mini):
    config, root, results = mini
    run = results["policies"][KEY]
    for method, entry in run["methods"].items():
        for shift, r in entry["metrics"].items():
            for key in ("auroc", "matched_auroc"):
                lo, hi = r[f"{key}_ci"]
                assert (lo is None or math.isnan(lo)) or lo <= r[key] <= hi, (method, shift, key)
    assert set(run["pfd_beats"]) == set(run["methods"]) - {"pfd"}
    assert all(0 < p <= 1 for per in run["pfd_beats"].values() for p in per.values() if not math.isnan(p))


def test_recording_renders_only_at_the_policys_cadence_and_records_the_same_inputs(tmp_path, monkeypatch):
    """jobs.record renders every n_action_steps steps; every recorded input equals a render-every-step run."""
    from pfd_gym.bench import jobs

    params = {"policy": "tiny-random-smolvla", "task": "drawer-open-v3", "shift": "env", "strength": 1.0,
              "image_size": 32, "max_episode_steps": 12, "seeds": [3000000], "label_rule": "env"}
    used = []
    make_env = jobs.make_env

    def spy(p, render_every=1):
        used.append(render_every)
        return make_env(p, render_every=render_every)

    monkeypatch.setattr(jobs, "make_env", spy)
    jobs.record(params, tmp_path / "cadence.pt")
    monkeypatch.setattr(jobs, "make_env", lambda p, render_every=1: make_env(p, render_every=1))
    jobs.record(params, tmp_path / "every.pt")
    assert used == [jobs.load_policy("tiny-random-smolvla").policy.config.n_action_steps] and used[0] > 1
    fast, slow = load_shard(tmp_path / "cadence.pt")[0], load_shard(tmp_path / "every.pt")[0]
    assert len(fast.inferences) == len(slow.inferences) > 1
    for a, b in zip(fast.inferences, slow.inferences):
        assert a.batch.keys() == b.batch.keys()
        for key in a.batch:
            if isinstance(a.batch[key], torch.Tensor):
                assert torch.equal(a.batch[key], b.batch[key]), key
        assert torch.equal(a.noise, b.noise)
    assert torch.equal(fast.meta["frames"], slow.meta["frames"])


def test_sigma_preset_takes_the_policy_types_default_without_a_sweep(mini):
    from pfd_gym.perturb.policy_types import POLICY_TYPES

    config, root, _ = mini
    bench = _bench(config.replace(sigma="preset", sigma_sweep_policies=[]), root)
    sigma, info = bench.choose_sigma(bench.runs[0])
    assert sigma == POLICY_TYPES["smolvla"].sigma and info["rule"] == "the smolvla preset" and not info["sweep"]
    from pfd_gym.bench.cli import _sigma

    assert _sigma("preset") == "preset" and _sigma("smolvla_mw4=preset,act_mw4=0.2") == {
        "smolvla_mw4": "preset", "act_mw4": 0.2}


def test_sigma_rule_takes_pfd_choose_sigmas_choice_else_the_preset(mini, tmp_path):
    from pfd_gym.bench.cli import _paths, _sigma
    from pfd_gym.perturb.policy_types import POLICY_TYPES

    config, root, _ = mini
    bench = _bench(config.replace(sigma="rule", sigma_sweep_policies=[]), root)
    run = bench.runs[0]
    # no choice for a tiny random policy: the preset, and the results say why
    sigma, info = bench.choose_sigma(run)
    assert sigma == POLICY_TYPES["smolvla"].sigma and "no pfd-choose-sigma result" in info["rule"]
    choice = {"sigma": 0.37, "where": "inside", "tolerance": 0.05, "rows": [], "settings": {}}
    (tmp_path / "sigma_rule.json").write_text(json.dumps({"policy": run.name, "suite": "mw4", "results": [],
                                                          "choice": choice}))
    bench = _bench(config.replace(sigma="rule", sigma_rule={run.name: str(tmp_path)}, sigma_sweep_policies=[]), root)
    sigma, info = bench.choose_sigma(run)
    assert sigma == 0.37 and "label-free rule" in info["rule"] and info["sigma_rule"]["source"].endswith(".json")
    # another policy's result is refused, not used
    (tmp_path / "sigma_rule.json").write_text(json.dumps({"policy": "act_mw4", "suite": "mw4", "choice": choice}))
    with pytest.raises(ValueError, match="not for"):
        bench.choose_sigma(run)
    assert _sigma("rule") == "rule" and _paths("a=/x, b=y") == {"a": "/x", "b": "y"}
    with pytest.raises(ValueError, match="sigma must be a float or one of"):
        config.replace(sigma="rules").validate()


def test_fixed_length_runs_every_episode_to_the_limit_and_reports_what_follows_success(tmp_path):
    config = MINI.replace(fixed_length=True, methods=["pfd"], k_ablation=[], sigma=0.1, sigma_sweep_policies=[],
                          sigma_sensitivity=False, figures=False, shifts=["none", "pos"])
    results = run_benchmark(config, tmp_path, workers=1, progress=False)
    summaries = [json.loads(p.read_text()) for p in (tmp_path / "rec").rglob("*.json")]
    rollouts = [r for s in summaries for r in s["rollouts"]]
    assert rollouts and all(r["steps"] == config.max_episode_steps for r in rollouts)
    for r in rollouts:  # the untrained policy never succeeds: no first success, nothing kept
        assert r["first_success_step"] is None and r["final_success"] is False and r["success_kept"] is None
    after = results["policies"][KEY]["after_success"]
    assert set(after) == {"none", "pos"} and all(a["successes"] == 0 for a in after.values())
    assert all(a["u_failures"] > 0 for a in after.values())  # every rollout's U_t counted with the failures
    text = markdown(results)  # whole episodes of one length carry no length confound, and the report says so
    assert "(every episode runs to the time limit)" in text and "confounded by episode length" not in text
    after_table = text.split("### After success")[1]
    assert after_table.index("| none | 0 |") < after_table.index("| pos | 0 |")  # every set, in the tables' order


def _pool_parent(tmp_path, then: list[str]):
    """A process whose 2-worker pfd-bench pool is busy on 120 s jobs: it prints the workers' pids, then runs ``then``."""
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(
        "import ctypes, multiprocessing, os, threading, time\n"
        "from concurrent.futures import ProcessPoolExecutor\n"
        "from pfd_gym.bench.executor import _init_pool_worker\n"
        "if __name__ == '__main__':\n"
        "    pool = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context('spawn'),\n"
        "                               initializer=_init_pool_worker, initargs=(os.getpid(), 0.2))\n"
        "    futures = [pool.submit(time.sleep, 120) for _ in range(2)]\n"
        "    while len(pool._processes) < 2: time.sleep(0.1)\n"
        "    time.sleep(1)\n"
        "    print(' '.join(str(p) for p in pool._processes), flush=True)\n"
        + "".join(f"    {line}\n" for line in then)
    )
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == 2
    return parent, pids


def _still_running(pids: list[int], seconds: float = 30) -> set[int]:
    """Those of ``pids`` that have not exited (gone, or a zombie not yet reaped) within ``seconds``."""
    import time

    deadline = time.monotonic() + seconds
    alive = set(pids)
    while alive and time.monotonic() < deadline:
        for pid in list(alive):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                        alive.discard(pid)
            except FileNotFoundError:
                alive.discard(pid)
        time.sleep(0.2)
    return alive


def test_worker_processes_exit_when_the_benchmark_process_is_killed(tmp_path):
    """A killed pfd-bench (SIGKILL: no clean-up runs) leaves no worker computing on."""
    import signal

    parent, pids = _pool_parent(tmp_path, ["time.sleep(120)"])
    for pid in pids:
        os.kill(pid, 0)  # alive while the parent is
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    alive = _still_running(pids)
    assert not alive, f"workers {sorted(alive)} still running after their parent was killed"


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="the parent's state is read from /proc (Linux)")
def test_worker_processes_exit_when_the_benchmark_process_main_thread_is_gone(tmp_path):
    """Seen after a SIGTERM: pfd-bench's main thread had exited (the process a zombie, 'Z' in ps) while another
    of its threads lived on, so its workers were not reparented and computed on; they must exit then too."""
    parent, pids = _pool_parent(tmp_path, [
        "threading.Thread(target=time.sleep, args=(120,), daemon=True).start()",
        "ctypes.CDLL(None).pthread_exit(None)  # the main thread alone ends: the process lives on as 'Z'",
    ])
    try:
        alive = _still_running(pids)
        assert parent.poll() is None  # the parent's other thread still runs: no reparenting happened
        assert not alive, f"workers {sorted(alive)} still running after their parent's main thread ended"
    finally:
        parent.kill()
        parent.wait()


def test_aggregate_and_reduce_ablations_reuse_the_recordings_and_leave_the_main_tables(mini, tmp_path):
    """A config that adds the ablations to a finished run records nothing again."""
    from pfd_gym.evaluation import calibrate_and_evaluate

    config, root, results = mini
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    ablated = config.replace(aggregate_ablation=["padded_mean", "mean", "max"],
                             reduce_ablation=["mean", "normalized", "position"],
                             target_ablation=["preset", "expert", "vision", "all", "decoder"], figures=False)
    out = run_benchmark(ablated, copy, workers=1, progress=False)
    computed = out["_computed"]
    assert "record" not in computed  # the same recordings
    # new raw scores only for the new reductions of PFD and Sampling and PFD's other targets; the aggregations
    # reuse the stored ones
    assert {rel.split("/")[2].rsplit("_", 1)[0] for rel in computed["score"]} == {"pfd", "sampling"}
    assert len(computed["fit"]) == 2  # the action spread of PFD and of Sampling for "normalized"
    assert _numbers(out) == _numbers(results)  # the main tables are those of the run without ablations

    run = out["policies"][KEY]
    shifted = ["pos", "env", "obj"]
    agg = run["aggregate_ablation"]
    assert set(agg) == {"padded_mean", "mean", "max"}
    for name, entry in run["methods"].items():  # the main aggregation's entry is the main table
        got = agg["padded_mean"]["methods"][name]
        assert got["pvalue_vs_main"] is None and set(got["metrics"]) == set(shifted)
        for shift in shifted:
            assert _json(got["metrics"][shift]) == _json(entry["metrics"][shift])
    bench = _bench(ablated, copy)
    member_run = bench.runs[0]
    for name, entry in run["methods"].items():  # every other aggregation: the same path on the stored raw scores
        cal = bench.raw_scores(member_run, entry["spec"], "calibration")
        for shift in shifted:
            members = member_run.sets[shift]
            expected = calibrate_and_evaluate(cal, bench.raw_scores(member_run, entry["spec"], shift),
                                              [not m.success for m in members], alpha=config.alpha,
                                              window=config.window, groups=[m.shard.task for m in members],
                                              aggregate="max")
            got = agg["max"]["methods"][name]["metrics"][shift]
            for key in ("auroc", "matched_auroc", "threshold", "matched_balanced_accuracy"):
                assert got[key] == pytest.approx(expected[key], nan_ok=True), (name, shift, key)
            assert len(got["matched_auroc_ci"]) == 2
        assert set(agg["max"]["methods"][name]["pvalue_vs_main"]) == set(shifted)
    assert set(agg["max"]["controls"]) == {"length", "null"}
    for name in ("length", "null"):
        assert _json(agg["padded_mean"]["controls"][name]["metrics"]) == \
            _json({s: run["controls"][name]["metrics"][s] for s in shifted})

    red = run["reduce_ablation"]
    assert set(red) == {"mean", "normalized", "position"} and set(red["mean"]) == {"pfd", "sampling"}
    main_spec = run["methods"]["pfd"]["spec"]
    assert "reduce" not in main_spec and red["mean"]["pfd"]["spec"] == main_spec  # the default names no new files
    assert red["mean"]["pfd"]["pvalue_vs_main"] is None
    assert _json(red["mean"]["pfd"]["metrics"]) == _json({s: run["methods"]["pfd"]["metrics"][s] for s in shifted})
    for reduce in ("normalized", "position"):
        spec = red[reduce]["pfd"]["spec"]
        assert spec == {**main_spec, "reduce": reduce}
        assert set(red[reduce]["pfd"]["pvalue_vs_main"]) == set(shifted)
        raw = bench.raw_scores(member_run, spec, "pos")
        assert all(np.isfinite(u).all() for u in raw)
        # how close the reduction orders u_t to the main one: Spearman's rho over every inference, by hand
        from scipy.stats import rankdata

        ours = np.concatenate([u for s in shifted for u in bench.raw_scores(member_run, spec, s)])
        theirs = np.concatenate([u for s in shifted for u in bench.raw_scores(member_run, main_spec, s)])
        rho = np.corrcoef(rankdata(ours), rankdata(theirs))[0, 1]
        assert red[reduce]["pfd"]["rank_correlation_vs_main"] == pytest.approx(rho)
    assert red["mean"]["pfd"]["rank_correlation_vs_main"] == pytest.approx(1.0)
    spread = red["normalized"]["pfd"]["action_spread"]
    assert len(spread) == 4 and all(x > 0 for x in spread) and "action_spread" not in red["position"]["pfd"]

    # the target ablation: PFD with the policy type's other target sets; ACT's "decoder" is not SmolVLA's
    from pfd_gym.perturb import resolve_targets
    from pfd_gym.policies.loading import load_policy

    tgt = run["target_ablation"]
    assert list(tgt) == ["preset", "expert", "vision", "all"] and all(set(v) == {"pfd"} for v in tgt.values())
    assert tgt["preset"]["pfd"]["spec"] == main_spec and tgt["preset"]["pfd"]["pvalue_vs_main"] is None
    assert _json(tgt["preset"]["pfd"]["metrics"]) == _json({s: run["methods"]["pfd"]["metrics"][s] for s in shifted})
    policy = load_policy("tiny-random-smolvla").policy
    layers = {name: tuple(entry["pfd"]["targets"]) for name, entry in tgt.items()}
    assert len(set(layers.values())) == 4 and all(layers.values())  # four distinct, non-empty sets
    for name, entry in tgt.items():
        assert list(layers[name]) == resolve_targets(policy, name)
        if name != "preset":
            assert entry["pfd"]["spec"] == {**main_spec, "targets": name}
            assert set(entry["pfd"]["pvalue_vs_main"]) == set(shifted)
            assert all(np.isfinite(u).all() for u in bench.raw_scores(member_run, entry["pfd"]["spec"], "pos"))

    # results.md: one section per ablation; every other section exactly that of the run without them
    text = (copy / "results.md").read_text()
    for title in ABLATION_TITLES[:3]:
        assert text.count(title) == 1, title
    assert ABLATION_TITLES[3] not in text  # no activation noise in this run
    assert "| PFD, max |" in text and "| *null* (control), mean |" in text and "| PFD, reduce=normalized |" in text
    assert "| PFD, vision |" in text and "| PFD, preset (main) |" in text
    assert _strip_ablations(markdown({**out, "timing": {}})) == markdown({**results, "timing": {}})
    assert not any(t in (root / "results.md").read_text() for t in ABLATION_TITLES)


ABLATION_TITLES = ("### Where to perturb", "### What to compare", "### How to aggregate over time",
                   "### The perturbation family")


def _strip_ablations(text: str) -> str:
    """``text`` without the ablation sections (each from its title to the next heading)."""
    lines, out, skip = text.split("\n"), [], False
    for line in lines:
        if line.startswith("#"):
            skip = line.startswith(ABLATION_TITLES)
        if not skip:
            out.append(line)
    return "\n".join(out)


def _json(value) -> str:
    return json.dumps(value, sort_keys=True)


#: the keys of results.json and of one policy's entry in a run of the default options (MINI adds the
#: sigma sensitivity); the ablations and activation noise add theirs only when configured
RESULT_KEYS = {"policies", "config", "timing", "paper", "command", "figures"}
POLICY_KEYS = {"policy", "suite", "tasks", "policy_type", "stochastic", "fingerprint", "image_size", "sigma",
               "sigma_selection", "methods", "controls", "not_applicable", "k_ablation", "sets", "pfd_beats",
               "sigma_sensitivity", "curves", "shifts", "shift_detection", "deployment_mix", "baseline_relative"}


def test_the_default_configuration_keeps_its_results_keys_and_methods(mini):
    _, root, results = mini
    data = json.loads((root / "results.json").read_text())
    assert set(data) == RESULT_KEYS
    assert set(data["policies"][KEY]) == POLICY_KEYS
    assert set(data["policies"][KEY]["methods"]) == set(METHODS) == {"pfd", "sampling", "ace", "pca_kmeans", "rnd"}
    assert "activation_noise" not in QUICK.methods and QUICK.target_ablation == [] and QUICK.noise_sigma is None
    # the config records the two new options at their defaults
    assert data["config"]["target_ablation"] == [] and data["config"]["noise_sigma"] is None


def test_activation_noise_is_scored_beside_pfd_on_the_same_recordings_reproducibly(mini, tmp_path):
    """The second perturbation family in pfd-bench: --methods ...,activation_noise, with its sigma and the target ablation."""
    config, root, results = mini
    shifted = ["pos", "env", "obj"]
    noisy = config.replace(methods=[*METHODS, "activation_noise"], noise_sigma=0.2,
                           target_ablation=["preset", "expert"], figures=False)
    outs = []
    for name in ("a", "b"):  # two fresh copies of the finished run: the same seed gives the same numbers
        copy = tmp_path / name
        shutil.copytree(root, copy)
        outs.append(run_benchmark(noisy, copy, workers=1, progress=False))
    out = outs[0]
    assert "record" not in out["_computed"]
    assert {rel.split("/")[2].rsplit("_", 1)[0] for rel in out["_computed"]["score"]} == {"pfd", "activation_noise"}
    run = out["policies"][KEY]
    for m in METHODS:  # the other methods' numbers are the main run's
        assert _json(run["methods"][m]["metrics"]) == _json(results["policies"][KEY]["methods"][m]["metrics"])
    spec = run["methods"]["activation_noise"]["spec"]
    assert spec == {"method": "activation_noise", "sigma": 0.2, "num_variants": config.num_variants,
                    "seed": config.monitor_seed}
    bench = _bench(noisy, tmp_path / "a")
    raw = bench.raw_scores(bench.runs[0], spec, "pos")
    assert [len(u) for u in raw] == [m.inferences for m in bench.runs[0].sets["pos"]]
    assert all(np.isfinite(u).all() and (u > 0).all() for u in raw)
    assert set(run["pfd_beats"]["activation_noise"]) == set(shifted)
    tgt = run["target_ablation"]
    assert set(tgt["expert"]) == {"pfd", "activation_noise"}
    assert tgt["expert"]["activation_noise"]["spec"] == {**spec, "targets": "expert"}
    assert tgt["preset"]["activation_noise"]["pvalue_vs_main"] is None
    keys = ("methods", "pfd_beats", "target_ablation", "controls")
    assert _json({k: run[k] for k in keys}) == _json({k: outs[1]["policies"][KEY][k] for k in keys})
    text = markdown(out)
    assert _strip_timing(text) == _strip_timing(markdown(outs[1]))
    assert "| ActNoise |" in text and "| ActNoise, expert |" in text
    assert "| PFD (low-rank weights, sigma " in text and "| ActNoise (activation noise, sigma 0.2) |" in text
    assert text.count(ABLATION_TITLES[3]) == 1 and text.count(ABLATION_TITLES[0]) == 1


def _strip_timing(text: str) -> str:
    return "\n".join(line for line in text.split("\n") if not line.startswith("Wall time"))


def test_a_deterministic_policy_gets_activation_noise_and_its_own_target_sets(tmp_path):
    """ACT: activation noise applies (no sampling needed); its target sets are preset, decoder, all."""
    config = MINI.replace(policies=["tiny-random-act"], shifts=["pos"], sigma=0.05, k_ablation=[],
                          sigma_sensitivity=False, sigma_sweep_policies=[], methods=["pfd", "activation_noise"],
                          target_ablation=["preset", "expert", "decoder", "all"], figures=False)
    results = run_benchmark(config, tmp_path, workers=1, progress=False)
    run = results["policies"]["mw4/tiny-random-act"]
    assert set(run["methods"]) == {"pfd", "activation_noise"} and not run["not_applicable"]
    tgt = run["target_ablation"]
    assert list(tgt) == ["preset", "decoder", "all"]  # "expert" is SmolVLA's and pi0's
    assert tgt["decoder"]["pfd"]["targets"] == ["model.decoder.layers.0.linear2"]
    assert tgt["all"]["pfd"]["targets"] == [f"model.encoder.layers.{i}.linear2" for i in (1, 2, 3)] + \
        ["model.decoder.layers.0.linear2"]
    text = (tmp_path / "results.md").read_text()
    assert "| PFD, decoder | 1 |" in text and "| ActNoise, all | 4 |" in text
    assert "decoder: `model.decoder.layers.{0}.linear2`" in text


def test_score_options_of_a_config_are_checked_and_reach_the_cli():
    from pfd_gym.bench import cli

    for changes, message in [
        ({"aggregate": "median"}, "aggregate must be one of 'padded_mean', 'mean', 'max', 'running_mean', 'cusum'; got 'median'"),
        ({"aggregate_ablation": ["mean", "sum"]}, "aggregate must be one of .*; got 'sum'"),
        ({"reduce_ablation": ["l2"]}, "reduce must be one of 'mean', 'normalized', 'position'; got 'l2'"),
        ({"monitor_options": {"pfd": {"reduce": "dims"}}}, r"monitor_options\['pfd'\]\['reduce'\] must be one of"),
        ({"baseline_variants": ["index:ratio"]}, "a baseline variant is BY:FORM:AGGREGATE"),
        ({"baseline_variants": ["state:ratio:mean"]}, "baseline must be one of 'index', 'index_pooled', 'embedding'"),
        ({"baseline_variants": ["index:ratio:sum"]}, "AGGREGATE must be one of"),
    ]:
        with pytest.raises(ValueError, match=message):
            MINI.replace(**changes).validate()
    config = cli.config_from_args(cli.build_parser().parse_args(["--baseline-variants", "none", "--no-deployment-mix"]))
    assert config.baseline_variants == [] and config.deployment_mix is False
    assert QUICK.baseline_variants[0] == "index:log_ratio:running_mean" and len(set(QUICK.baseline_variants)) == 19
    config = cli.config_from_args(cli.build_parser().parse_args(
        ["--aggregate", "max", "--aggregate-ablation", "padded_mean,max", "--reduce-ablation", "none"]))
    assert (config.aggregate, config.aggregate_ablation, config.reduce_ablation) == ("max", ["padded_mean", "max"], [])
    assert QUICK.aggregate == "padded_mean" and QUICK.aggregate_ablation == [] and QUICK.reduce_ablation == []


def test_activation_noise_and_target_sets_are_checked_and_reach_the_cli():
    from pfd_gym.bench import cli

    for changes, message in [
        ({"target_ablation": ["preset", "text"]}, "target_ablation must be one of 'preset', 'expert', 'vision', "
                                                  "'all', 'decoder'; got 'text'"),
        ({"methods": ["pfd", "act_noise"]}, r"unknown methods \['act_noise'\]; valid: .*rnd, activation_noise"),
        ({"noise_sigma": -0.1}, "noise_sigma must be >= 0"),
    ]:
        with pytest.raises(ValueError, match=message):
            MINI.replace(**changes).validate()
    MINI.replace(methods=["pfd", "activation_noise"], target_ablation=["preset", "decoder"]).validate()
    config = cli.config_from_args(cli.build_parser().parse_args(
        ["--methods", "pfd,activation_noise", "--noise-sigma", "0.3", "--target-ablation", "preset,expert,vision,all"]))
    assert (config.methods, config.noise_sigma, config.target_ablation) == (
        ["pfd", "activation_noise"], 0.3, ["preset", "expert", "vision", "all"])
    default = cli.config_from_args(cli.build_parser().parse_args([]))
    assert default == QUICK and default.methods == list(METHODS) and "activation_noise" not in default.methods
    assert cli.config_from_args(cli.build_parser().parse_args(["--target-ablation", "none"])).target_ablation == []
    spec = Bench(MINI.replace(noise_sigma=None), "/nonexistent").spec(None, "activation_noise")
    from pfd_gym.perturb.activation import DEFAULT_SIGMA

    assert spec == {"method": "activation_noise", "sigma": DEFAULT_SIGMA, "num_variants": 5, "seed": 0}
    bench = Bench(MINI.replace(noise_sigma=0.3, monitor_options={"activation_noise": {"sigma": 0.05}}), "/nonexistent")
    assert bench.spec(None, "activation_noise")["sigma"] == 0.05  # the monitor option wins
    assert bench.spec(None, "pfd", sigma=0.1, targets="preset") == bench.spec(None, "pfd", sigma=0.1)


# ---------------------------------------------------------------- the deployment mix and baseline-relative scores
def test_the_mix_pools_the_none_set_with_each_shift_and_carries_the_oracle_and_the_controls(mini):
    from pfd_gym.bench.relative import RelativeScores
    from pfd_gym.evaluation import calibrate_and_evaluate

    config, root, results = mini
    mix = results["policies"][KEY]["deployment_mix"]
    assert list(mix["sets"]) == ["none+pos", "none+env", "none+obj", "none+all"]
    bench = _bench(config, root)
    run = bench.runs[0]
    rel = RelativeScores(bench, run)
    members = rel.members("none+all")
    assert [m.seed for m in members] == [m.seed for s in ("none", "pos", "env", "obj") for m in run.sets[s]]
    d = mix["sets"]["none+all"]
    assert d["rollouts"] == len(members) and d["failures"] == sum(not m.success for m in members)
    assert d["shifted_share"] == pytest.approx(1 - len(run.sets["none"]) / len(members))
    # PFD's row is the paper's path on the pooled rollouts, pairs within a task
    spec = results["policies"][KEY]["methods"]["pfd"]["spec"]
    raw = [u for s in ("none", "pos", "env", "obj") for u in bench.raw_scores(run, spec, s)]
    expect = calibrate_and_evaluate(bench.raw_scores(run, spec, "calibration"), raw, [not m.success for m in members],
                                    alpha=config.alpha, groups=[m.shard.task for m in members])
    assert mix["methods"]["pfd"]["metrics"]["none+all"]["matched_auroc"] == pytest.approx(expect["matched_auroc"])
    # the oracle: 1 on shifted rollouts, 0 on in-distribution ones (its calibration scores are all 0)
    oracle = mix["controls"]["oracle_shift"]["none+all"]
    shifted = [s != "none" for s in ("none", "pos", "env", "obj") for _ in run.sets[s]]
    failed = [not m.success for m in members]
    pairs = [(f, s) for f in range(len(members)) for s in range(len(members))
             if failed[f] and not failed[s] and members[f].shard.task == members[s].shard.task]
    by_hand = np.mean([1.0 if shifted[f] > shifted[s] else 0.5 if shifted[f] == shifted[s] else 0.0 for f, s in pairs])
    assert oracle["matched_auroc"] == pytest.approx(by_hand)
    assert set(mix["controls"]) == {"length", "null", "oracle_shift"}
    # weighed to 10% shifted, each pair weighs the product of its rollouts' weights (in-distribution 1)
    n_in = len(run.sets["none"])
    w = [1.0 if not s else 0.1 / 0.9 * n_in / (len(members) - n_in) for s in shifted]
    by_hand = sum(w[f] * w[s] * (1.0 if shifted[f] > shifted[s] else 0.5 if shifted[f] == shifted[s] else 0.0)
                  for f, s in pairs) / sum(w[f] * w[s] for f, s in pairs)
    assert oracle["at_share"]["0.1"]["matched_auroc"] == pytest.approx(by_hand)
    low, high = mix["methods"]["pfd"]["at_share"]["0.1"]["none+all"]["matched_auroc_ci"]
    assert low <= mix["methods"]["pfd"]["at_share"]["0.1"]["none+all"]["matched_auroc"] <= high
    null = mix["controls"]["null"]["none+all"]
    assert null["matched_auroc_at_0.1"] == pytest.approx(0.5, abs=0.1) and len(null["matched_auroc_at_0.1_range"]) == 2
    assert mix["controls"]["length"]["none+all"]["matched_auroc"] == pytest.approx(0.5, abs=0.26)


def test_share_weights_give_shifted_rollouts_the_share_and_are_checked():
    from pfd_gym.bench import cli
    from pfd_gym.bench.relative import share_weights

    shifted = np.array([False] * 6 + [True] * 18)  # the sets' own share, 75% shifted: every weight is 1
    np.testing.assert_allclose(share_weights(shifted, 0.75), np.ones(24))
    w = share_weights(shifted, 0.1)
    assert w[shifted].sum() / w.sum() == pytest.approx(0.1) and (w[~shifted] == 1).all()
    for share, message in [(0.0, "between 0 and 1"), (1.0, "between 0 and 1")]:
        with pytest.raises(ValueError, match=message):
            share_weights(shifted, share)
    with pytest.raises(ValueError, match="in-distribution and shifted rollouts, got 0 of 3"):
        share_weights([False] * 3, 0.1)
    args = cli.build_parser().parse_args
    assert cli.config_from_args(args(["--mix-shares", "0.05,0.2"])).mix_shares == [0.05, 0.2]
    assert cli.config_from_args(args(["--mix-shares", "none"])).mix_shares == [] and QUICK.mix_shares == [0.1]
    with pytest.raises(ValueError, match="mix_shares"):
        MINI.replace(mix_shares=[1.5]).validate()


def test_the_leader_of_each_set_is_the_best_matched_auroc_with_its_paired_p_value_against_the_runner_up(mini):
    from pfd_gym.bench.mix_tables import leaders_table
    from pfd_gym.bench.relative import RelativeScores
    from pfd_gym.evaluation import windowed
    from pfd_gym.metrics import matched_auroc, paired_bootstrap_pvalue

    config, root, results = mini
    run_results = results["policies"][KEY]
    mix = run_results["deployment_mix"]
    assert list(mix["leaders"]) == ["pos", "env", "obj", "none+pos", "none+env", "none+obj", "none+all"]
    bench = _bench(config, root)
    rel = RelativeScores(bench, bench.runs[0])
    for n, row in mix["leaders"].items():
        metrics = {m: (run_results["methods"][m]["metrics"] if "+" not in n else mix["methods"][m]["metrics"])[n]
                   for m in mix["methods"]}
        best = sorted(metrics, key=lambda m: -metrics[m]["matched_auroc"])
        assert [row["first"], row["second"]] == best[:2]
        assert row["matched_auroc"] == pytest.approx([metrics[m]["matched_auroc"] for m in best[:2]])
        failed, groups, _ = rel.labels(n)
        a, b = (windowed(rel.raw(run_results["methods"][m]["spec"], n), config.window, config.aggregate) for m in best[:2])
        assert row["p"] == paired_bootstrap_pvalue(lambda u, f, g: matched_auroc(u, f, g, window=None), a, b, failed,
                                                   groups, n_boot=config.n_boot, seed=0)
    table = leaders_table(run_results)
    assert table.count("\n") == 1 + len(mix["leaders"]) and "| none+all |" in table


def test_the_baseline_is_fitted_on_the_reference_set_only(mini):
    from pfd_gym.bench.relative import RelativeScores

    config, root, results = mini
    bench = _bench(config, root)
    run = bench.runs[0]
    rel = RelativeScores(bench, run)
    spec = results["policies"][KEY]["methods"]["pfd"]["spec"]
    names = ["reference", "calibration", "pos", "none+all"]
    raw = {n: rel.raw(spec, n) for n in names}
    assert len(raw["reference"]) == len(run.sets["reference"]) and all(len(u) for u in raw["reference"])
    before = rel.relative(None, "index:ratio:running_mean", ["pos", "none+all"], raw)
    changed = dict(raw, calibration=[u * 100.0 for u in raw["calibration"]])  # a calibration rollout changes nothing
    after = rel.relative(None, "index:ratio:running_mean", ["pos", "none+all"], changed)
    for n in ("pos", "none+all"):
        for a, b in zip(before[n], after[n]):
            np.testing.assert_array_equal(a, b)
    moved = dict(raw, reference=[u * 2.0 for u in raw["reference"]])  # the reference set moves every baseline
    halved = rel.relative(None, "index:ratio:running_mean", ["pos"], moved)["pos"]
    for a, b in zip(before["pos"], halved):
        np.testing.assert_allclose(b, a / 2.0)


def test_baseline_relative_results_carry_every_variant_and_the_main_ones_intervals_and_null(mini):
    config, root, results = mini
    rel = results["policies"][KEY]["baseline_relative"]
    assert rel["main"] == config.baseline_variants[0] and list(rel["variants"]) == config.baseline_variants
    names = ["none", "pos", "env", "obj", "none+pos", "none+env", "none+obj", "none+all"]
    assert list(rel["sets"]) == names
    for variant, per_method in rel["variants"].items():
        assert set(per_method) == set(config.methods)
        for m, entry in per_method.items():
            assert set(entry["metrics"]) == set(names)
            assert ("matched_auroc_ci" in entry["metrics"]["pos"]) == (variant == rel["main"])
    assert set(rel["null"]) == set(names) and all(len(rel["null"][n]["matched_auroc_range"]) == 2 for n in names)
    assert set(rel["pvalues"]) == set(names) - {"none"}
    assert set(rel["pvalues"]["none+all"]) == {"vs_paper_pfd", "vs_paper_rnd", "vs_relative_rnd", "vs_paper_rnd_at_0.1"}
    assert set(rel["pvalues"]["pos"]) == {"vs_paper_pfd", "vs_paper_rnd", "vs_relative_rnd"}  # a share is a mix's
    assert set(rel["variants"][rel["main"]]["pfd"]["at_share"]["0.1"]) == set(names) - {"none", "pos", "env", "obj"}
    # two calibration rollouts cannot be split into a band's two halves: said, not computed
    assert all("skipped" in e for per in rel["over_time"].values() for e in per.values())
    md = (root / "results.md").read_text()
    assert "### The deployment mix" in md and "### Baseline-relative scores" in md and "*oracle shift*" in md
    assert "### The deployment mix weighed to 10% shifted rollouts" in md
    # each method's matched Bal.Acc. and detection time at the threshold, its paper score beside the main variant's
    from pfd_gym.bench.mix_tables import relative_alarms_table
    from pfd_gym.bench.tables import fmt
    from pfd_gym.metrics import format_detection_time

    table = relative_alarms_table(results["policies"][KEY], config.methods)
    assert "#### Matched Bal.Acc. / detection time at the conformal threshold" in md and table in md
    row = rel["variants"][rel["main"]]["pfd"]["metrics"]["none+all"]
    cell = (f"{fmt(row['matched_balanced_accuracy'])} / "
            f"{format_detection_time(row['matched_detection_time'], row['matched_tpr'], row['tnr'])}")
    line = next(t for t in table.splitlines() if t.startswith(f"| PFD | `{rel['main']}` |"))
    assert line.rstrip(" |").endswith(cell) and "| none (" not in table  # no failure in distribution: no column


def test_sigma_auto_is_the_deprecated_name_of_sweep():
    from pfd_gym.bench.cli import _sigma
    from pfd_gym.bench.config import SIGMA_SETTINGS, sigma_setting

    assert BenchConfig().sigma == "sweep" and "auto" not in SIGMA_SETTINGS
    with pytest.warns(DeprecationWarning, match="removed in 0.3.0"):
        assert sigma_setting("auto") == "sweep"
    with pytest.warns(DeprecationWarning):
        MINI.replace(sigma={"a": "auto"}).validate()
    # the command line keeps the name it was given (the results record it); the bench reads it as "sweep"
    assert _sigma("auto") == "auto" and _sigma("a=auto,b=sweep") == {"a": "auto", "b": "sweep"}


@pytest.mark.slow
def test_a_run_sigkilled_at_random_points_and_rerun_writes_the_uninterrupted_runs_results(tmp_path):
    """pfd-bench killed with SIGKILL at random points of the mini configuration, then rerun, writes a results.json
    identical to an uninterrupted run's but for its timing (every file it writes is written whole or not at all,
    and a rerun skips the shards on disk)."""
    import random
    import signal
    import subprocess
    import sys
    import time

    env = dict(os.environ, HF_HUB_OFFLINE="1")

    def cmd(out):
        return [sys.executable, "-m", "pfd_gym.bench.cli", *MINI_ARGS, "--out", str(out), "--quiet", "--workers", "1"]

    def results(out):
        data = json.loads((out / "results.json").read_text().replace(str(out), "OUT"))  # the command names --out
        data.pop("timing")  # wall time and the jobs this process computed
        return json.dumps(data, sort_keys=True)

    t0 = time.perf_counter()
    subprocess.run(cmd(tmp_path / "whole"), check=True, capture_output=True, env=env)
    whole_seconds = time.perf_counter() - t0
    rng, out, kills = random.Random(0), tmp_path / "killed", []
    for _ in range(5):
        delay = rng.uniform(2.0, whole_seconds)
        proc = subprocess.Popen(cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            kills.append(round(delay, 1))
    subprocess.run(cmd(out), check=True, capture_output=True, env=env)
    print(f"pfd-bench mini killed at {kills} s (an uninterrupted run: {whole_seconds:.0f} s)")
    assert kills and results(out) == results(tmp_path / "whole")
    def tables(out):  # results.md but for its wall-time line
        text = (out / "results.md").read_text().replace(str(out), "OUT")
        return [line for line in text.splitlines() if not line.startswith("Wall time")]

    assert tables(out) == tables(tmp_path / "whole")
