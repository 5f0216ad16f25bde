"""The learned detector in pfd-bench: SAFE's cross-task protocol, one held-out task at a time.

`pfd_gym.monitors.LearnedDetector` needs labelled rollouts to train on and is judged on tasks it
never saw.  The bench's split is *leave one task out*: for each task ``j`` of the suite, a detector
is trained on every recorded rollout of the other tasks (reference, calibration and evaluation
sets, every shift: successes and failures, labelled by the env) and scores every rollout of task
``j`` (in every set, the calibration set's included, so its threshold is calibrated on scores of
a task it did not train on either).  No rollout of task ``j`` enters fold ``j``'s training
(`LearnedDetector.fit_embedded` refuses one, and each fold's training tasks are stored beside the
scores).  The detector has seen the *shifts* on other tasks, never the task.

The inputs are the policy's embedding e_t as the embedding jobs store it (what PCA-KMeans and RND
read, the detector's own ``embed``), optionally the inference index, and optionally PFD's log u_t
on the same inference (``inputs``: ``embedding``, ``embedding+index``, the monitor's default, or
``embedding+index+pfd``, which only the bench can give it).  One file per spec holds every
rollout's u_t, fitted and scored in the bench's process (a few seconds per fold).  Beside each
fold's sizes it stores ``train_auroc``, the AUROC of its own training inferences (in-sample, seen
tasks): a detector that cannot fit them is broken; one that fits them and fails on the held-out task
does not transfer.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import roc_auc_score

from ..files import read_json, write_json
from .store import digest, safe

#: the methods scored by one held-out task at a time (no fit job on the reference set, no score jobs)
CROSS_TASK_METHODS = ("learned",)
INPUTS = ("embedding", "embedding+index", "embedding+index+pfd")
DEFAULT_INPUTS = "embedding+index"


def is_cross_task(spec: dict) -> bool:
    return spec.get("method") in CROSS_TASK_METHODS


def check_inputs(value: str) -> str:
    if value not in INPUTS:
        raise ValueError(f"the learned detector's inputs must be one of {', '.join(INPUTS)}, got {value!r}")
    return value


def _members(run) -> list:
    """Every rollout of the run's sets once, in a fixed order."""
    seen, out = set(), []
    for name in sorted(run.sets):
        for m in run.sets[name]:
            if (m.shard.rel, m.seed) not in seen:
                seen.add((m.shard.rel, m.seed))
                out.append(m)
    return out


class CrossTask:
    """Specs, files and raw scores of the cross-task methods (a part of `pfd_gym.bench.Bench`)."""

    def cross_task_job(self, run, spec: dict) -> tuple[str, dict]:
        members = _members(run)
        params = {"policy": run.name, "policy_id": run.fingerprint, "spec": spec,
                  "rollouts": digest([[m.shard.rel, m.seed, bool(m.success), m.shard.task] for m in members])}
        return f"scores/{safe(run.name)}/{spec['method']}_{digest(params)}.json", params

    def ensure_cross_task(self, run, spec: dict) -> None:
        rel, params = self.cross_task_job(run, spec)
        path = self.root / rel
        if path.exists():
            return
        from ..monitors import make_monitor
        from ..policies.loading import load_policy
        from .relative import RelativeScores

        inputs = check_inputs(spec.get("inputs", DEFAULT_INPUTS))
        embeddings = RelativeScores(self, run)
        self.executor.run(embeddings.embed_jobs(), f"embed {run.name}")
        members = _members(run)
        e = embeddings.embedding_of(members)
        extra = None
        if inputs.endswith("+pfd"):
            pfd = spec["pfd"]
            others = [n for n in run.sets if n != "reference"]
            for names in (["reference"], others):  # the reference set's rollouts are scored in jobs of their own
                self.ensure_scores(run, [pfd], names, f"score {run.name} (the learned detector's PFD input)")
            u = {}
            for name in run.sets:
                for m, trace in zip(run.sets[name], self.raw_scores(run, pfd, name)):
                    u[m.shard.rel, m.seed] = trace
            extra = [np.log(np.maximum(u[m.shard.rel, m.seed], 1e-12))[:, None] for m in members]
        options = {k: v for k, v in spec.items() if k not in ("method", "inputs", "pfd", "split")}
        loaded = load_policy(run.name)
        scores, folds = {}, {}
        for task in run.tasks:
            train = [i for i, m in enumerate(members) if m.shard.task != task]
            test = [i for i, m in enumerate(members) if m.shard.task == task]
            detector = make_monitor("learned", loaded.policy, use_index="index" in inputs, heldout_tasks=[task],
                                    **options)
            detector.fit_embedded([e[i] for i in train], [bool(members[i].success) for i in train],
                                  [members[i].shard.task for i in train],
                                  None if extra is None else [extra[i] for i in train])

            def u_of(i, detector=detector):
                x = detector.features(e[i], np.arange(len(e[i]), dtype=np.float64))
                if extra is not None:
                    x = np.concatenate([x, extra[i]], axis=1)
                return detector.score_features(x)

            for i in test:
                scores[f"{members[i].shard.rel}|{members[i].seed}"] = [float(v) for v in u_of(i)]
            # the fit's own check: can it tell its training inferences apart (seen tasks, in-sample)?
            fitted = np.concatenate([u_of(i) for i in train])
            failed = np.concatenate([np.full(len(e[i]), not members[i].success) for i in train])
            folds[task] = {"train_tasks": detector.train_tasks_, "train_rollouts": len(train),
                           "train_auroc": float(roc_auc_score(failed, fitted)),
                           "train_failures": int(sum(not members[i].success for i in train)),
                           "train_inferences": int(sum(len(e[i]) for i in train)), "scored_rollouts": len(test)}
        write_json(path, {"params": params, "folds": folds, "scores": scores})

    def cross_task_folds(self, run, spec: dict) -> dict:
        """Each held-out task's training tasks and sizes, as stored beside the scores."""
        return read_json(self.root / self.cross_task_job(run, spec)[0])["folds"]

    def cross_task_scores(self, run, spec: dict, set_name: str) -> list[np.ndarray]:
        rel, _ = self.cross_task_job(run, spec)
        if rel not in self.scores_cache:
            self.scores_cache[rel] = read_json(self.root / rel)["scores"]
        stored = self.scores_cache[rel]
        return [np.asarray(stored[f"{m.shard.rel}|{m.seed}"], dtype=float) for m in run.sets[set_name]]
