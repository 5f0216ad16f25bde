"""Deprecated: the policy loader is `pfd_gym.policies.loading` (this module goes in 0.3.0)."""

from __future__ import annotations

import warnings

from ..policies.loading import TINY_CHUNK, TINY_N_ACTION_STEPS, TINY_RANDOM, LoadedPolicy, load_policy, policy_fingerprint

__all__ = ["TINY_CHUNK", "TINY_N_ACTION_STEPS", "TINY_RANDOM", "LoadedPolicy", "load_policy", "policy_fingerprint"]

warnings.warn("pfd_gym.bench.policies is deprecated (removed in 0.3.0): import LoadedPolicy, load_policy and "
              "policy_fingerprint from pfd_gym.policies.loading", DeprecationWarning, stacklevel=2)
