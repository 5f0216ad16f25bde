"""pfd-bench: the PFD paper's protocol on the Meta-World shift suites.

    from pfd_gym.bench import QUICK, run_benchmark
    results = run_benchmark(QUICK, "out/quick", workers=2)

Every rollout runs once with the base policy while its inputs are recorded;
PFD, Sampling, ACE, PCA-KMeans and RND then score the same recorded inputs,
and the one path of `pfd_gym.evaluation` turns raw scores into metrics.  See
docs/benchmark.md.
"""

from .config import FULL, PRESETS, QUICK, BenchConfig
from .run import run_benchmark

__all__ = ["FULL", "PRESETS", "QUICK", "BenchConfig", "run_benchmark"]
