"""The learned cross-task detector: the held-out split never reaches training, a positive control, clear refusals."""

import numpy as np
import pytest
from conftest import _observation, _policy_batch, tiny_smolvla_and_preprocessor
from sklearn.metrics import roc_auc_score

from pfd_gym.monitors import InputRecorder, LearnedDetector, make_monitor

TASKS = ("task_a", "task_b", "task_c")


@pytest.fixture(scope="module")
def recorded():
    """A tiny SmolVLA's rollouts of three tasks, 3 inferences each: failures see bright images, successes dark ones."""
    policy, pre = tiny_smolvla_and_preprocessor()
    recorder = InputRecorder(policy)
    rollouts = []
    for j, task in enumerate(TASKS):
        for r in range(6):
            fails = r % 2 == 1
            recorder.reset(seed=100 * j + r)
            for t in range(3):
                obs = _observation(1, seed=1000 * j + 10 * r + t)
                obs["observation.image"] = obs["observation.image"] * 0.3 + (0.7 if fails else 0.0)
                recorder.predict(_policy_batch(pre, obs))
            rollout = recorder.finish(success=not fails)
            rollout.meta["task"] = task
            rollouts.append(rollout)
    return policy, rollouts


def test_fit_never_looks_at_a_heldout_tasks_rollouts(recorded, monkeypatch):
    policy, rollouts = recorded
    detector = LearnedDetector(policy, epochs=20, heldout_tasks=["task_c"])
    heldout = {id(inf.batch["observation.image"]) for r in rollouts if r.meta["task"] == "task_c" for inf in r.inferences}
    seen = []
    embed = detector.embed

    def spy(batch, noise=None):
        seen.append(batch["observation.image"])
        return embed(batch, noise)

    monkeypatch.setattr(detector, "embed", spy)
    monkeypatch.setattr(type(rollouts[0]), "batches", lambda self, max_batch=32: (
        (inf.batch, inf.noise) for inf in self.inferences))  # one inference per batch: the spy sees the very tensors
    detector.fit(rollouts)
    assert detector.train_tasks_ == ["task_a", "task_b"]
    assert len(seen) == 2 * 6 * 3 and not heldout & {id(x) for x in seen}


def test_on_a_heldout_task_it_tells_the_failures_that_look_different(recorded):
    """Positive control: failures differ in every image; trained on two tasks, the third is told apart."""
    policy, rollouts = recorded
    detector = make_monitor("learned", policy, heldout_tasks=["task_c"]).fit(rollouts)
    test = [r for r in rollouts if r.meta["task"] == "task_c"]
    scores, failed = [], []
    for r in test:
        detector.reset(seed=r.seed, num_entries=1)
        for batch, noise in r.batches():
            u = detector.predict_prepared(batch, noise)[1]
            scores += u.tolist()
            failed += [not r.success] * len(u)
    assert roc_auc_score(failed, scores) > 0.9


def test_scoring_an_episode_in_one_batch_equals_one_by_one(recorded):
    policy, rollouts = recorded
    detector = LearnedDetector(policy, epochs=20).fit(rollouts)
    r = rollouts[0]
    detector.reset(seed=0, num_entries=1)
    together = detector.predict_prepared(*next(r.batches()))[1]
    detector.reset(seed=0, num_entries=1)
    one = [float(detector.predict_prepared(inf.batch, inf.noise)[1][0]) for inf in r.inferences]
    np.testing.assert_allclose(together.numpy(), one, rtol=1e-5)


def test_what_it_cannot_train_on_is_refused_with_what_to_do(recorded):
    policy, rollouts = recorded
    with pytest.raises(ValueError, match="failed and successful rollouts"):
        LearnedDetector(policy, epochs=2).fit([r for r in rollouts if r.success])
    untagged = [type(r)(r.inferences, r.success, r.seed) for r in rollouts]
    with pytest.raises(ValueError, match="no meta\\['task'\\]"):
        LearnedDetector(policy, epochs=2, heldout_tasks=["task_c"]).fit(untagged)


def test_fit_embedded_is_fit_after_embedding_and_refuses_held_out_rollouts(recorded):
    policy, rollouts = recorded
    detector = LearnedDetector(policy, epochs=20, heldout_tasks=["task_c"]).fit(rollouts)
    train = [r for r in rollouts if r.meta["task"] != "task_c"]
    e = [np.concatenate([detector.embed(b, z)[1].numpy() for b, z in r.batches()]) for r in train]
    again = LearnedDetector(policy, epochs=20, heldout_tasks=["task_c"]).fit_embedded(
        e, [r.success for r in train], [r.meta["task"] for r in train])
    x = detector.features(e[0], np.arange(len(e[0]), dtype=np.float64))
    np.testing.assert_array_equal(detector.score_features(x), again.score_features(x))
    with pytest.raises(ValueError, match="held-out tasks \\['task_c'\\]"):
        LearnedDetector(policy, epochs=2, heldout_tasks=["task_c"]).fit_embedded(e, [r.success for r in train],
                                                                                  ["task_c"] * len(e))
    extra = LearnedDetector(policy, epochs=2).fit_embedded(e, [r.success for r in train],
                                                          extra=[np.ones((len(a), 1)) for a in e])
    assert extra.extra_inputs_ == 1 and extra.score_features(np.concatenate([x, np.ones((len(x), 1))], 1)).shape == (3,)
    extra.reset(seed=0, num_entries=1)
    with pytest.raises(ValueError, match="1 extra inputs"):
        extra.predict_prepared(*next(train[0].batches()))
