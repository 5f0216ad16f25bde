"""The reference-size study's draws and baseline (experiments/reference_size)."""

import numpy as np

from experiments.reference_size.__main__ import draws_of_extra, relative_sets
from pfd_gym.baseline import InferenceBaseline


def test_each_draw_takes_n_distinct_members_of_every_task_and_all_of_a_smaller_one():
    tasks = ["a"] * 6 + ["b"] * 2 + ["a"] * 2
    draws = draws_of_extra(tasks, 3, draws=4)
    assert draws == draws_of_extra(tasks, 3, draws=4)  # seeded by draw
    assert len({tuple(d) for d in draws}) > 1  # the draws differ
    for d in draws:
        assert len(set(d)) == len(d) == 5
        assert sum(tasks[i] == "a" for i in d) == 3 and sum(tasks[i] == "b" for i in d) == 2
    assert draws_of_extra(tasks, 0, draws=1) == [[]]


def test_the_extra_successes_join_the_reference_and_nothing_else_moves_the_baseline():
    rng = np.random.default_rng(0)
    ref = [rng.random(4) + 1 for _ in range(3)]
    pool = [np.full(4, 10.0) for _ in range(4)]  # far above the reference: they move its median
    evaluation = {"pos": ([rng.random(4) + 1 for _ in range(2)], ["a", "a"])}
    kw = {"by": "index", "form": "log_ratio"}
    alone = relative_sets(kw, ref, ["a"] * 3, pool, ["a"] * 4, [], evaluation)["pos"]
    expected = InferenceBaseline(**kw).fit(ref, ["a"] * 3).transform(*evaluation["pos"])
    for a, b in zip(alone, expected):
        np.testing.assert_allclose(a, b)
    joined = relative_sets(kw, ref, ["a"] * 3, pool, ["a"] * 4, [0, 1, 2, 3], evaluation)["pos"]
    assert all((j < a).all() for j, a in zip(joined, alone))  # a higher median: every log-ratio falls
