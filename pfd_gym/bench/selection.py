"""Stage 3 of the protocol (`pfd_gym.bench.protocol`): which sigma PFD uses, per policy.

``config.sigma_for(policy)`` names the setting (`pfd_gym.bench.config.SIGMA_SETTINGS`):

- ``"rule"``: the label-free rule's choice (`pfd_gym.sigma_rule`: ``config.sigma_rule``
  or the shipped one; else the policy type's preset);
- ``"sweep"`` (formerly ``"auto"``): the sigma of the grid with the highest AUROC on the
  in-distribution ``none`` set (never a shifted set);
- ``"preset"``: the policy type's; or a float.

Whatever the setting, a policy named by ``config.sigma_sweep_policies`` has
its grid swept on the ``none`` set and reported.  `SigmaSelection` is a part
of `Bench`: its methods use the bench's ``config`` and its scores (`Scores`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .sets import PolicyRun


class SigmaSelection:
    """The sigma of the main tables and the in-distribution sweep behind it (a part of `Bench`)."""

    def choose_sigma(self, run: PolicyRun) -> tuple[float, dict]:
        """PFD's sigma for ``run`` and how it was chosen (``sigma_selection`` in the results).

        A policy of ``config.sigma_sweep_policies`` has the grid swept on the
        ``none`` set first, whatever its setting, and the sweep is reported.
        """
        from ..perturb.policy_types import POLICY_TYPES
        from .config import sigma_setting

        cfg = self.config
        setting = cfg.sigma_for(run.name)
        sweep = run.name in cfg.sweep_policy_names(run.suite) and "none" in run.sets
        info: dict[str, Any] = {"setting": setting, "grid": [], "sweep": {},
                                "set": {"failures": sum(not m.success for m in run.sets.get("none", [])),
                                        "successes": sum(m.success for m in run.sets.get("none", []))}}
        preset = POLICY_TYPES[run.type].sigma if run.type in POLICY_TYPES else 0.1
        labels = self.sweep_labels(run) if sweep else None
        if sweep and labels is None:
            sweep = False
            info["skipped"] = (f"the in-distribution set has {info['set']['failures']} failures and "
                               f"{info['set']['successes']} successes: no AUROC to sweep")
        if sweep:
            failed, lengths, info["labels"] = labels
            grid = cfg.grid_for(run.type)
            info["grid"] = grid
            specs = [self.spec(run, "pfd", sigma=s) for s in grid]
            self.ensure_scores(run, specs, ["calibration", "none"], f"sigma sweep {run.name}")
            from ..evaluation import calibrate_and_evaluate

            for sigma, spec in zip(grid, specs):
                cal = self.raw_scores(run, spec, "calibration")
                raw = [r[:n] for r, n in zip(self.raw_scores(run, spec, "none"), lengths)]
                info["sweep"][repr(float(sigma))] = calibrate_and_evaluate(
                    cal, raw, failed, alpha=cfg.alpha, window=cfg.window, aggregate=cfg.aggregate)
        name = sigma_setting(setting)
        if name == "rule":
            return self.rule_sigma(run, preset, info)
        if name == "sweep":
            return self.sweep_sigma(run, preset, info)
        if name == "preset":
            return float(preset), {**info, "chosen": float(preset), "rule": f"the {run.type} preset"}
        return float(setting), {**info, "chosen": float(setting), "rule": "fixed by the config"}

    def sweep_sigma(self, run: PolicyRun, preset: float, info: dict) -> tuple[float, dict]:
        """The sweep's sigma: the highest AUROC on the in-distribution set (ties: the smallest sigma).

        Without a finite AUROC (no sweep, or one class only) the policy type's
        preset, and the results say why.
        """
        aurocs = {float(s): v["auroc"] for s, v in info["sweep"].items() if not math.isnan(v["auroc"])}
        if not aurocs:
            why = info.get("skipped") or "no finite AUROC in the sweep"
            return float(preset), {**info, "chosen": float(preset), "rule": f"the {run.type} preset ({why})"}
        best = max(aurocs.values())
        chosen = min(s for s, a in aurocs.items() if a == best)  # ties: the smallest sigma
        return chosen, {**info, "chosen": chosen, "rule": "argmax AUROC on the in-distribution (none) set"}

    def rule_sigma(self, run: PolicyRun, preset: float, info: dict) -> tuple[float, dict]:
        """The label-free rule's sigma (`pfd_gym.sigma_rule`): from ``config.sigma_rule`` or the shipped choice.

        A policy without either gets its type's preset, and the results say so.
        """
        from ..sigma_rule import load_choice, shipped_choice

        source = self.config.sigma_rule.get(run.name)
        choice = load_choice(source, run.name) if source else shipped_choice(run.name)
        if choice is None:
            return float(preset), {**info, "chosen": float(preset),
                                   "rule": f"the {run.type} preset (no pfd-choose-sigma result for {run.name}; "
                                           f"--sigma-rule {run.name}=DIR gives one)"}
        sigma = float(choice["sigma"])
        rule = (f"pfd-choose-sigma's label-free rule on {choice['suite']}: the largest sigma whose variants keep the "
                f"base policy's in-distribution success within {100 * choice['tolerance']:g} points")
        return sigma, {**info, "chosen": sigma, "rule": rule, "sigma_rule": choice}

    def sweep_labels(self, run: PolicyRun) -> tuple[list[bool], list[int], dict] | None:
        """Failure labels and score lengths of the in-distribution set for the sigma sweep.

        With natural failures and successes there, the env's labels and whole
        rollouts. A policy that never fails in distribution leaves nothing to
        rank, so then a rollout counts as failed when it has not succeeded by
        its task's median number of inferences over the set's successful
        rollouts (a time budget, as a shorter ``max_episode_steps`` would
        impose), and it is scored on the inferences before that deadline only:
        what a run with that time limit would have seen. Only in-distribution
        rollouts are used, never a shifted set. None when even that has one
        class only.
        """
        members = run.sets["none"]
        fails = sum(not m.success for m in members)
        if fails and fails < len(members):
            return ([not m.success for m in members], [m.inferences for m in members],
                    {"rule": "env", "failures": fails, "successes": len(members) - fails})
        deadline = {}
        for task in run.tasks:
            ok = [m.inferences for m in members if m.success and m.shard.task == task]
            if ok:
                deadline[task] = int(np.median(ok))
        failed, lengths = [], []
        for m in members:
            d = deadline.get(m.shard.task, m.inferences)
            failed.append(not m.success or m.inferences > d)
            lengths.append(min(m.inferences, d))
        n = sum(failed)
        if not n or n == len(failed):
            return None
        return failed, lengths, {"rule": "deadline", "deadline_inferences": deadline, "failures": n,
                                 "successes": len(failed) - n}
