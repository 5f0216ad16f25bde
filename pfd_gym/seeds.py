"""Every range of env seeds pfd-gym uses, each defined once.

Episode ``e`` of the ``j``-th task of a suite (its position in the suite's
task list) runs with env seed ``base + per_task * j + e``.  The ranges are
disjoint, so the demonstrations, the success table and the benchmark never
share a scene:

- demonstrations (`pfd_gym.data.record`, ``pfd-record``): from
  ``DEMO_SEED_BASE`` = 0, ``DEMO_SEEDS_PER_TASK`` = 100,000 per task, so below
  1,000,000 for up to 10 tasks;
- the success table (`pfd_gym.policies.evaluate_success`,
  ``pfd-eval-success``, docs/policies.md): from ``SUCCESS_SEED_BASE`` =
  1,000,000, ``SEEDS_PER_TASK`` = 1,000 per task;
- the benchmark's in-distribution pool (`pfd_gym.bench`: the reference,
  calibration and ``none`` sets): from ``BENCH_ID_SEED_BASE`` = 2,000,000,
  1,000 per task;
- the benchmark's evaluation sets (the same seeds under every shift): from
  ``BENCH_EVAL_SEED_BASE`` = 3,000,000, 1,000 per task;
- monitored data collection (`pfd_gym.data.collect`, ``pfd-collect``, its
  ``--first-seed`` default): from ``COLLECT_SEED_BASE`` = 4,000,000, 1,000
  per task;
- the label-free sigma rule (`pfd_gym.sigma_rule`, ``pfd-choose-sigma``,
  closed-loop rollouts of perturbed variants in distribution): from
  ``SIGMA_RULE_SEED_BASE`` = 5,000,000, 1,000 per task;
- the hand-over value study (the repository's ``experiments/handover_value``,
  ``python -m experiments.handover_value``): its shifted evaluation episodes from
  ``HANDOVER_EVAL_SEED_BASE`` = 6,000,000 and its in-distribution
  calibration episodes from ``HANDOVER_CALIB_SEED_BASE`` = 7,000,000, 1,000
  per task each.

A number here changes the scenes behind every published number (the
demonstrations the reference policies learnt from, the success table,
docs/benchmark.md): change none of them without redoing those.
"""

from __future__ import annotations

#: First demonstration seed (pfd-record): task j first tries seeds from DEMO_SEED_BASE + DEMO_SEEDS_PER_TASK * j.
DEMO_SEED_BASE = 0
#: Seeds per task of the demonstration range.
DEMO_SEEDS_PER_TASK = 100_000

#: Seeds per task of the success table's range and of each of the benchmark's two ranges.
SEEDS_PER_TASK = 1000
#: First seed of the success table (pfd-eval-success; its ``--first-seed`` default).
SUCCESS_SEED_BASE = 1_000_000
#: First seed of the benchmark's in-distribution pool (`BenchConfig.id_seed_base` default).
BENCH_ID_SEED_BASE = 2_000_000
#: First seed of the benchmark's evaluation sets (`BenchConfig.eval_seed_base` default).
BENCH_EVAL_SEED_BASE = 3_000_000
#: First seed of monitored data collection (pfd-collect; its ``--first-seed`` default).
COLLECT_SEED_BASE = 4_000_000
#: First seed of the label-free sigma rule's rollouts (pfd-choose-sigma; its ``--first-seed`` default).
SIGMA_RULE_SEED_BASE = 5_000_000
#: First seed of the hand-over value study's shifted evaluation episodes (its ``--first-seed`` default).
HANDOVER_EVAL_SEED_BASE = 6_000_000
#: First seed of the hand-over value study's in-distribution calibration episodes (its ``--calib-first-seed`` default).
HANDOVER_CALIB_SEED_BASE = 7_000_000

__all__ = [
    "BENCH_EVAL_SEED_BASE",
    "BENCH_ID_SEED_BASE",
    "COLLECT_SEED_BASE",
    "DEMO_SEEDS_PER_TASK",
    "DEMO_SEED_BASE",
    "HANDOVER_CALIB_SEED_BASE",
    "HANDOVER_EVAL_SEED_BASE",
    "SEEDS_PER_TASK",
    "SIGMA_RULE_SEED_BASE",
    "SUCCESS_SEED_BASE",
]
