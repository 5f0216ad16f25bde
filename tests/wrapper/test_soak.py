"""The soak benchmark's short form: a monitored asynchronous control loop must not grow (benchmarks/bench_soak.py)."""

import pytest


@pytest.mark.slow
def test_two_minutes_of_asynchronous_monitoring_grow_no_memory_threads_descriptors_or_backlog():
    from benchmarks.bench_soak import soak, tenths, verdict

    samples = soak(minutes=2.0, sample_s=3.0, fps=30.0)
    rows = tenths(samples)
    # latency on a shared machine varies with the load beside it: only a doubling of the median counts as growth
    checks = verdict(rows, max_rss_growth_mb=20.0, max_latency_ratio=2.0)
    assert samples[-1]["inferences"] > 200
    assert all(c["ok"] for c in checks.values()), checks
