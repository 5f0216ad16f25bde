"""What one benchmark run is: policies, suites, set sizes, seeds, monitors (docs/method.md).

A :class:`BenchConfig` fixes every number a run depends on; two runs with the
same config (and the same output directory) give the same files and numbers,
whatever ``workers`` is.  ``QUICK`` is the README's configuration, ``FULL`` the
one behind docs/benchmark.md.

Seeds (`pfd_gym.seeds`): episode ``e`` of the ``j``-th task of a suite uses
env seed ``id_seed_base + 1000 * j + e`` in the in-distribution pool
(reference and calibration sets; ``BENCH_ID_SEED_BASE`` = 2,000,000) and
``eval_seed_base + 1000 * j + e`` in the evaluation sets
(``BENCH_EVAL_SEED_BASE`` = 3,000,000), the same seed under every shift (for a
given seed, ``env`` and ``obj`` show the scene of ``none`` with other looks).
Demonstrations use seeds below 1,000,000 and `pfd-eval-success` seeds from
1,000,000, so the bench's scenes are new to the policies and to the success
table.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

from ..calibration import min_calibration_rollouts
from ..envs import SHIFTS
from ..perturb.policy_types import DEFAULT_SIGMA_GRID, POLICY_TYPES, target_set_names
from ..scoring import AGGREGATES, REDUCTIONS, check_option
from ..seeds import BENCH_EVAL_SEED_BASE, BENCH_ID_SEED_BASE, SEEDS_PER_TASK

#: the shifted evaluation sets, averaged in the main table (every shift of the env but ``none``)
SHIFTED = tuple(s for s in SHIFTS if s != "none")
#: the default methods (the main tables); every method a config may name is ``ALL_METHODS``
METHODS = ("pfd", "sampling", "ace", "pca_kmeans", "rnd")
#: methods scored only when named (``--methods pfd,activation_noise,...``): activation noise, the second
#: perturbation family (`pfd_gym.monitors.ActivationNoise`), STAC (`pfd_gym.monitors.STAC`), the learned
#: cross-task detector (`pfd_gym.monitors.LearnedDetector`, leave-one-task-out: `pfd_gym.bench.crosstask`;
#: it needs failure labels) and the deep ensemble (`pfd_gym.monitors.Ensemble`, the policy's shipped members)
OPTIONAL_METHODS = ("activation_noise", "stac", "learned", "ensemble")
ALL_METHODS = METHODS + OPTIONAL_METHODS
METHOD_LABELS = {"pfd": "PFD", "sampling": "Sampling", "ace": "ACE", "pca_kmeans": "PCA-KMeans", "rnd": "RND",
                 "activation_noise": "ActNoise", "stac": "STAC", "learned": "Learned",
                 "ensemble": "Ensemble"}
#: the methods that draw K samples of a stochastic policy's noise (none applies to a deterministic policy)
SAMPLING_METHODS = ("sampling", "ace", "stac")
#: the methods whose u_t is a variance of K chunks, which ``reduce`` applies to (`pfd_gym.monitors.base.VarianceMonitor`)
VARIANCE_METHODS = ("pfd", "sampling", "activation_noise")
#: the methods that perturb target layers, which ``target_ablation`` applies to
TARGET_METHODS = ("pfd", "activation_noise")
LABEL_RULES = ("env", "seed_parity")
#: the named sigma settings (besides a float), three ways to choose PFD's sigma (`pfd_gym.bench.selection`):
#: ``"rule"`` the label-free rule's (no failures needed), ``"sweep"`` the argmax AUROC of the grid on the
#: in-distribution set (needs failures there), ``"preset"`` the policy type's
SIGMA_SETTINGS = ("rule", "sweep", "preset")
#: old names of the sigma settings, still accepted with a DeprecationWarning (removed in 0.3.0)
SIGMA_ALIASES = {"auto": "sweep"}


def sigma_setting(value):
    """The setting ``value`` names: ``"auto"`` is ``"sweep"`` (with a DeprecationWarning); anything else as it is."""
    if isinstance(value, str) and value in SIGMA_ALIASES:
        warnings.warn(f"sigma={value!r} is deprecated (removed in 0.3.0): it is sigma={SIGMA_ALIASES[value]!r}, "
                      f"the argmax of the in-distribution sweep", DeprecationWarning, stacklevel=2)
        return SIGMA_ALIASES[value]
    return value


@dataclass
class BenchConfig:
    """One benchmark run.

    Policies are names: a shipped checkpoint (``"smolvla_mw4"``, see
    `pfd_gym.policies.checkpoints`), a checkpoint directory, or
    ``"tiny-random-smolvla"`` / ``"tiny-random-act"`` (random weights, for
    tests).  ``{suite}`` in a name is replaced by each suite's name.

    Sets, per task of the suite: ``ref_per_task`` successful in-distribution
    rollouts fit ACE / PCA-KMeans / RND, another ``cal_per_task`` calibrate the
    conformal threshold (their total must reach the minimum of split
    conformal, 19 for alpha = 0.05); ``eval_per_task`` seeds per shift are
    evaluated.  The in-distribution pool runs seeds in order until each task
    has ``ref_per_task + cal_per_task`` successes (at most
    ``pool_max_per_task`` seeds); the first successes by seed go to the
    reference set, the next to the calibration set.

    ``label_rule="seed_parity"`` labels episodes by the parity of their seed
    instead of the env's ``is_success``: only for exercising the protocol
    with untrained policies; its numbers mean nothing.

    Score options (docs/method.md, "Options beyond the paper"): ``aggregate``
    makes U_t from every method's raw u_t (and the controls'); PFD's and
    Sampling's ``reduce`` is a monitor option (``monitor_options={"pfd":
    {"reduce": "normalized"}}``).  ``aggregate_ablation`` re-evaluates every
    method and both controls under other aggregations from the same stored
    raw scores (no policy runs); ``reduce_ablation`` re-scores PFD and
    Sampling with other reductions on the same recordings.  Both report the
    shifted sets only, as the K ablation does, and leave the main tables as
    they are, so a config that adds them to another reuses all of its files.
    """

    name: str = "custom"
    policies: list[str] = field(default_factory=lambda: ["smolvla_{suite}"])
    suites: list[str] = field(default_factory=lambda: ["mw4"])
    tasks: list[str] | None = None  # override the suite's tasks (tests, debugging)
    shifts: list[str] = field(default_factory=lambda: list(SHIFTS))
    strengths: dict[str, float] = field(default_factory=dict)  # default: the env's DEFAULT_STRENGTH
    ref_per_task: int = 5
    cal_per_task: int = 5
    eval_per_task: int = 20
    pool_max_per_task: int = 60
    shard_size: int = 5
    max_episode_steps: int = 200
    # every episode runs to max_episode_steps whatever happens (the env keeps stepping after success;
    # success = achieved at some step): episode length then cannot separate the classes (docs/method.md item 10)
    fixed_length: bool = False
    image_size: int | None = None  # None: the checkpoint's training image size (else 64)
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    num_variants: int = 5  # K of every method
    rank: int = 64
    window: int = 5
    aggregate: str = "padded_mean"  # how U_t is made from u_t (pfd_gym.scoring.AGGREGATES); the paper's by default
    aggregate_ablation: list[str] = field(default_factory=list)  # e.g. ["padded_mean", "mean", "max"]
    reduce_ablation: list[str] = field(default_factory=list)  # PFD / Sampling, e.g. ["mean", "normalized", "position"]
    target_ablation: list[str] = field(default_factory=list)  # PFD's targets, e.g. ["preset", "expert", "vision", "all"]
    noise_sigma: float | None = None  # activation noise's sigma (None: its DEFAULT_SIGMA); another scale than PFD's
    alpha: float = 0.05
    # "rule" (the label-free rule's choice, pfd_gym.sigma_rule: `sigma_rule` or the shipped one, else the preset;
    # no labels), "sweep" (argmax AUROC of the grid on the in-distribution set, which needs failures there; "auto"
    # is its deprecated name), "preset" (the policy type's), a float, or {policy: ...}
    sigma: Any = "sweep"
    sigma_rule: dict[str, str] = field(default_factory=dict)  # policy -> a pfd-choose-sigma --out (or its json)
    # by policy type, or one for all; None: the policy type's (perturb.policy_types)
    sigma_grid: dict[str, list[float]] | list[float] | None = None
    sigma_sweep_policies: list[str] | None = None  # None: every policy
    sigma_sensitivity: bool = False  # also score the grid on the shifted sets (reported, never used to choose)
    k_ablation: list[int] = field(default_factory=lambda: [2, 3, 4, 5])
    monitor_seed: int = 0
    monitor_options: dict[str, dict] = field(default_factory=dict)  # extra kwargs per method
    # the deep ensemble's members by policy name (directories or `ensemble_members` names); default: the shipped ones
    ensemble_members: dict[str, list[str]] = field(default_factory=dict)
    # the learned detector re-scored with other inputs (pfd_gym.bench.crosstask.INPUTS), e.g. ["embedding+index+pfd"]
    learned_inputs: list[str] = field(default_factory=list)
    id_seed_base: int = BENCH_ID_SEED_BASE
    eval_seed_base: int = BENCH_EVAL_SEED_BASE
    label_rule: str = "env"
    # the deployment mix (docs/method.md item 11): none pooled with each shifted set and with all of them
    deployment_mix: bool = True
    # each mix also weighed to these shares of shifted rollouts (a stream that is mostly familiar; relative.share_weights)
    mix_shares: list[float] = field(default_factory=lambda: [0.1])
    # baseline-relative scores (docs/method.md item 12, pfd_gym.bench.relative): BY:FORM:AGGREGATE variants, the
    # first the main one (intervals, null ranges, p-values); [] for none
    baseline_variants: list[str] = field(default_factory=list)
    num_curves: int = 3  # failure score curves in the figure
    null_draws: int = 200  # draws of the i.i.d. `null` control, averaged
    n_boot: int = 1000  # bootstrap resamples of every interval and paired p-value
    figures: bool = True
    threads: int = 1  # torch threads per job (part of the result: keep it fixed)
    score_batch: int = 32

    # ------------------------------------------------------------------ checks
    def validate(self, num_tasks: int | None = None) -> None:
        unknown = set(self.shifts) - set(SHIFTS)
        if unknown:
            raise ValueError(f"unknown shifts {sorted(unknown)}; valid: {', '.join(SHIFTS)}")
        unknown = set(self.methods) - set(ALL_METHODS)
        if unknown:
            raise ValueError(f"unknown methods {sorted(unknown)}; valid: {', '.join(ALL_METHODS)}")
        if "pfd" not in self.methods:
            raise ValueError("methods must include 'pfd'")
        if self.label_rule not in LABEL_RULES:
            raise ValueError(f"label_rule must be one of {LABEL_RULES}, got {self.label_rule!r}")
        for name in ("ref_per_task", "cal_per_task", "eval_per_task", "shard_size", "max_episode_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.pool_max_per_task < self.ref_per_task + self.cal_per_task:
            raise ValueError("pool_max_per_task must be at least ref_per_task + cal_per_task")
        if self.pool_max_per_task > SEEDS_PER_TASK or self.eval_per_task > SEEDS_PER_TASK:
            raise ValueError(f"at most {SEEDS_PER_TASK} seeds per task and set")
        settings = self.sigma.values() if isinstance(self.sigma, dict) else [self.sigma]
        for value in settings:
            if isinstance(value, str) and sigma_setting(value) not in SIGMA_SETTINGS:
                raise ValueError(f"sigma must be a float or one of {', '.join(SIGMA_SETTINGS)}, got {value!r}")
        if any(k < 2 for k in self.k_ablation):
            raise ValueError("every K of the ablation must be >= 2")
        for value in [self.aggregate, *self.aggregate_ablation]:
            check_option("aggregate", value, AGGREGATES)
        for value in self.reduce_ablation:
            check_option("reduce", value, REDUCTIONS)
        for value in self.target_ablation:
            check_option("target_ablation", value, target_set_names())
        if any(not 0 < share < 1 for share in self.mix_shares):
            raise ValueError(f"mix_shares must be fractions between 0 and 1 (exclusive), got {self.mix_shares}")
        if self.baseline_variants:
            from .relative import parse_variant

            for value in self.baseline_variants:
                parse_variant(value)
        from .crosstask import check_inputs

        for value in self.learned_inputs + [self.monitor_options.get("learned", {}).get("inputs", "embedding")]:
            check_inputs(value)
        if self.noise_sigma is not None and self.noise_sigma < 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma}")
        for method in VARIANCE_METHODS:
            if "reduce" in self.monitor_options.get(method, {}):
                check_option(f"monitor_options[{method!r}]['reduce']", self.monitor_options[method]["reduce"], REDUCTIONS)
        if num_tasks is not None:
            need = min_calibration_rollouts(self.alpha)
            if self.cal_per_task * num_tasks < need:
                raise ValueError(
                    f"{self.cal_per_task} calibration rollouts per task x {num_tasks} tasks = "
                    f"{self.cal_per_task * num_tasks} < {need}, the minimum of split conformal at "
                    f"alpha={self.alpha}; use cal_per_task >= {math.ceil(need / num_tasks)}"
                )

    def policy_names(self, suite: str) -> list[str]:
        return [p.replace("{suite}", suite) for p in self.policies]

    def sweep_policy_names(self, suite: str) -> list[str]:
        names = self.policies if self.sigma_sweep_policies is None else self.sigma_sweep_policies
        return [p.replace("{suite}", suite) for p in names]

    def sigma_for(self, policy: str):
        if isinstance(self.sigma, dict):
            return self.sigma.get(policy, "sweep")
        return self.sigma

    def grid_for(self, policy_type: str) -> list[float]:
        if isinstance(self.sigma_grid, list | tuple):
            return [float(s) for s in self.sigma_grid]
        grids = self.sigma_grid or {}
        known = POLICY_TYPES.get(policy_type)
        return list(grids.get(policy_type) or (known.sigma_grid if known else DEFAULT_SIGMA_GRID))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "BenchConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def replace(self, **changes) -> "BenchConfig":
        return dataclasses.replace(self, **changes)


def id_seed(config: BenchConfig, task_index: int, episode: int) -> int:
    return config.id_seed_base + SEEDS_PER_TASK * task_index + episode


def eval_seed(config: BenchConfig, task_index: int, episode: int) -> int:
    return config.eval_seed_base + SEEDS_PER_TASK * task_index + episode


#: the baseline-relative variants of the named configurations (`pfd_gym.bench.relative`): the main one
#: (fixed from the quick run's lead before any paper-scale scoring) first, then its sum over the episode
#: (CUSUM, docs/results/baseline_relative.md), then every by x form x aggregate of the window and the mean
BASELINE_VARIANTS = ["index:log_ratio:running_mean", "index:log_ratio:cusum"] + [
    f"{by}:{form}:{agg}" for by in ("index", "index_pooled", "embedding") for form in ("ratio", "log_ratio", "z")
    for agg in ("padded_mean", "running_mean") if f"{by}:{form}:{agg}" != "index:log_ratio:running_mean"]

#: Shift strengths of the benchmark: the env's defaults (pos 1.0, env 1.0,
#: obj 2.0), at which both reference policies succeed in 19-83% of the
#: episodes of every shift (docs/policies.md).
STRENGTHS = {"pos": 1.0, "env": 1.0, "obj": 2.0}

#: The README's command: one suite, the SmolVLA reference policy, small sets
#: (reference 2 and calibration 5 per task: 20 calibration rollouts on mw4,
#: the minimum of 19 for alpha = 0.05 plus one), 10 evaluation seeds per task
#: and shift (40 per shift), sigma from the label-free rule (pfd_gym.sigma_rule;
#: 0.2, the shipped choice for smolvla_mw4), no sweep, no K ablation.
QUICK = BenchConfig(
    name="quick",
    policies=["smolvla_{suite}"],
    suites=["mw4"],
    strengths=dict(STRENGTHS),
    ref_per_task=2,
    cal_per_task=5,
    eval_per_task=10,
    sigma="rule",
    sigma_sweep_policies=[],
    k_ablation=[],
    baseline_variants=list(BASELINE_VARIANTS),
)

#: docs/benchmark.md, at the paper's set sizes: both reference policies; per task
#: 5 reference and 13 calibration rollouts (52 calibration rollouts on mw4, so
#: the conformal rank k = 51 is below N, as the paper's N = 50, k = 49) and 100
#: evaluation seeds per shift (400 per shift; the paper has 500 per suite);
#: sigma from the label-free rule (the shipped choices, else the policy type's preset). The ablations
#: (K, targets, aggregation, reduction) are separate runs on the same recordings: a config
#: with the same sets and ``eval_per_task`` <= 100 reuses every shard of this one, e.g.
#: ``FULL.replace(aggregate_ablation=list(AGGREGATES), reduce_ablation=list(REDUCTIONS))``
#: in the same output directory adds those two ablations and keeps the main tables.
FULL = BenchConfig(
    name="full",
    policies=["smolvla_{suite}", "act_{suite}"],
    suites=["mw4"],
    strengths=dict(STRENGTHS),
    ref_per_task=5,
    cal_per_task=13,
    eval_per_task=100,
    sigma="rule",
    sigma_sweep_policies=[],
    k_ablation=[],
    baseline_variants=list(BASELINE_VARIANTS),
)

PRESETS = {"quick": QUICK, "full": FULL}
