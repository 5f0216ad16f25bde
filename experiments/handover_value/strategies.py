"""The strategies, read off the outcome table: which hand-overs each makes and what they give.

``uncertainty`` hands over at the first inference with U_t above the
threshold. The random controls make exactly as many hand-overs (the budget:
one hand-over is one call on the expert): ``random-episode`` picks that many
episodes uniformly and an inference uniformly within each; ``random-rate``
raises a state-blind alarm at every inference with one constant probability
and keeps the draws with exactly that many hand-overs (it reaches long
episodes more often, as a real random alarm would). Expert frames are an
outcome, not matched.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .replay import HandoverOutcome, PolicyEpisode

#: the strategies compared, in the tables' order
STRATEGIES = ("uncertainty", "random-episode", "random-rate")


@dataclass
class Table:
    """The outcome table as arrays: episode e, candidate c (inference c + 1)."""

    policy_success: np.ndarray  # (N,) bool
    candidates: np.ndarray  # (N,) int: inferences at which a hand-over can happen
    success: np.ndarray  # (N, C) bool, False where c >= candidates[e]
    expert_frames: np.ndarray  # (N, C) int, 0 where c >= candidates[e]

    @classmethod
    def build(cls, episodes: list[PolicyEpisode], outcomes: list[list[HandoverOutcome]]) -> "Table":
        n = len(episodes)
        width = max([len(o) for o in outcomes] + [1])
        success = np.zeros((n, width), bool)
        frames = np.zeros((n, width), np.int64)
        for e, rows in enumerate(outcomes):
            for c, o in enumerate(rows):
                success[e, c], frames[e, c] = o.success, o.expert_frames
        return cls(
            policy_success=np.array([ep.success for ep in episodes], bool),
            candidates=np.array([len(o) for o in outcomes], np.int64),
            success=success,
            expert_frames=frames,
        )

    def evaluate(self, choice: np.ndarray) -> dict[str, np.ndarray]:
        """Counts for hand-over choices ``(D, N)`` (candidate index, -1 = no hand-over): arrays of length D."""
        choice = np.atleast_2d(np.asarray(choice, np.int64))
        handed = choice >= 0
        if (choice >= self.candidates[None, :]).any():
            raise ValueError("a choice names a hand-over the episode cannot make")
        idx = np.where(handed, choice, 0)
        rows = np.arange(choice.shape[1])[None, :]
        after = np.where(handed, self.success[rows, idx], self.policy_success[None, :])
        ps = self.policy_success[None, :]
        return {
            "handovers": handed.sum(1),
            "failures_avoided": (~ps & after).sum(1),
            "successes_lost": (ps & ~after).sum(1),
            "successes": after.sum(1),
            "expert_frames": np.where(handed, self.expert_frames[rows, idx], 0).sum(1),
        }


def uncertainty_choice(episodes: list[PolicyEpisode], table: Table, threshold: float) -> np.ndarray:
    """Hand over at the first alarm (U_t > threshold), where the episode goes on after the alarm's frame."""
    choice = np.full(len(episodes), -1, np.int64)
    for e, ep in enumerate(episodes):
        t = ep.first_alarm(threshold)
        if t is not None and t <= table.candidates[e]:
            choice[e] = t - 1
    return choice


def random_episode_choices(table: Table, budget: int, draws: int, rng: np.random.Generator) -> np.ndarray:
    """`budget` episodes drawn uniformly (among those that can hand over), a uniform inference within each."""
    eligible = table.candidates > 0
    budget = min(int(budget), int(eligible.sum()))
    n = len(table.candidates)
    keys = np.where(eligible[None, :], rng.random((draws, n)), np.inf)
    chosen = np.zeros((draws, n), bool)
    if budget:
        picks = np.argsort(keys, axis=1)[:, :budget]
        np.put_along_axis(chosen, picks, True, axis=1)
    within = np.floor(rng.random((draws, n)) * np.maximum(table.candidates, 1)[None, :]).astype(np.int64)
    return np.where(chosen, within, -1)


def alarm_rate_for(table: Table, budget: int) -> float:
    """The per-inference alarm probability p with sum_e P(alarm before episode e ends) = budget."""
    c = table.candidates[table.candidates > 0].astype(float)
    if budget <= 0:
        return 0.0
    if budget >= len(c):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(100):
        p = (lo + hi) / 2
        if (1 - (1 - p) ** c).sum() < budget:
            lo = p
        else:
            hi = p
    return (lo + hi) / 2


def random_rate_choices(
    table: Table, budget: int, draws: int, rng: np.random.Generator, max_tries: int = 200
) -> np.ndarray:
    """A state-blind alarm at every inference with one probability p; the draws with exactly `budget` hand-overs.

    p is `alarm_rate_for` the budget; a budget of every episode that can hand
    over needs p = 1, so then every episode hands over at its first inference.
    """
    n = len(table.candidates)
    eligible = table.candidates > 0
    budget = min(int(budget), int(eligible.sum()))
    p = alarm_rate_for(table, budget)
    if p <= 0.0:
        return np.full((draws, n), -1, np.int64)
    if p >= 1.0:
        return np.tile(np.where(eligible, 0, -1), (draws, 1))
    kept: list[np.ndarray] = []
    have = 0
    for _ in range(max_tries):
        first = rng.geometric(p, size=(4 * draws, n)) - 1  # 0-based index of the first alarm
        choice = np.where(first < table.candidates[None, :], first, -1)
        good = choice[(choice >= 0).sum(1) == budget]
        kept.append(good)
        have += len(good)
        if have >= draws:
            return np.concatenate(kept)[:draws]
    raise RuntimeError(f"random-rate: fewer than {draws} draws with exactly {budget} hand-overs in {max_tries} tries")


def summarize(counts: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Mean and the 2.5 / 97.5 percentiles of each count over the draws."""
    return {
        k: {"mean": float(v.mean()), "lo": float(np.percentile(v, 2.5)), "hi": float(np.percentile(v, 97.5))}
        for k, v in counts.items()
    }


def compare(
    episodes: list[PolicyEpisode], table: Table, threshold: float, *, draws: int = 2000, seed: int = 0
) -> dict[str, Any]:
    """The policy alone, the uncertainty strategy at `threshold` and both random strategies at its budget."""
    none = table.evaluate(np.full(len(episodes), -1))
    unc_choice = uncertainty_choice(episodes, table, threshold)
    unc = {k: int(v[0]) for k, v in table.evaluate(unc_choice).items()}
    budget = unc["handovers"]
    rng = np.random.default_rng(np.random.SeedSequence([0x68616E64, int(seed)]))  # "hand"
    out: dict[str, Any] = {
        "episodes": len(episodes),
        "policy_alone": {
            "successes": int(none["successes"][0]),
            "failures": int(len(episodes) - none["successes"][0]),
        },
        # failures that a hand-over at some inference turns into a success: the most any strategy can avoid
        "rescuable_failures": int(((~table.policy_success) & table.success.any(axis=1)).sum()),
        "rescuable_failures_at_first_frame": int(((~table.policy_success) & table.success[:, 0]).sum()),
        "threshold": float(threshold),
        "budget": budget,
        "draws": int(draws),
        "draw_seed": int(seed),
        "uncertainty": unc,
        "uncertainty_choice": unc_choice.tolist(),
    }
    for name, make in (("random-episode", random_episode_choices), ("random-rate", random_rate_choices)):
        counts = table.evaluate(make(table, budget, draws, rng))
        out[name] = summarize(counts)
        out[name]["p_at_least_uncertainty"] = {
            "failures_avoided": float((counts["failures_avoided"] >= unc["failures_avoided"]).mean()),
            "net": float(
                (counts["failures_avoided"] - counts["successes_lost"]
                 >= unc["failures_avoided"] - unc["successes_lost"]).mean()
            ),
        }
        if name == "random-rate":
            out[name]["alarm_rate"] = alarm_rate_for(table, budget)
    return out


def sweep(
    episodes: list[PolicyEpisode], table: Table, *, draws: int = 500, seed: int = 1
) -> dict[str, Any]:
    """Every threshold (the uncertainty strategy's curve) and every budget (the random strategies' curves)."""
    values = np.unique(np.concatenate([np.asarray(e.score_trace, float) for e in episodes if e.score_trace] + [[0.0]]))
    thresholds = np.concatenate([[-np.inf], values])  # below all: every episode at its first inference
    unc = [{"threshold": float(d), **{k: int(v[0]) for k, v in table.evaluate(uncertainty_choice(episodes, table, d)).items()}}
           for d in thresholds]
    rng = np.random.default_rng(np.random.SeedSequence([0x73776565, int(seed)]))  # "swee"
    budgets = range(int((table.candidates > 0).sum()) + 1)
    curves = {}
    for name, make in (("random-episode", random_episode_choices), ("random-rate", random_rate_choices)):
        curves[name] = [{**summarize(table.evaluate(make(table, m, draws, rng))), "handovers": m} for m in budgets]
    return {"uncertainty": unc, **curves, "draws": int(draws)}
