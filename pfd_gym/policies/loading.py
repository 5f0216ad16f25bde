"""Policies by name (shipped reference checkpoints, or tiny random-weight ones for tests) and their fingerprints.

:func:`load_policy` is the one way the library's tools (pfd-bench, pfd-collect,
pfd-score-dataset) load a policy: a shipped checkpoint name, a checkpoint
directory, one of `TINY_RANDOM`, or an already loaded `LoadedPolicy`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: random-weight policies (seeded, identical in every process); for tests and smoke runs
TINY_RANDOM = ("tiny-random-smolvla", "tiny-random-act")
#: executed actions per chunk of the tiny random policies (as the reference policies: 5 of 10)
TINY_CHUNK, TINY_N_ACTION_STEPS = 10, 5

_CACHE: dict[str, "LoadedPolicy"] = {}


@dataclass
class LoadedPolicy:
    name: str
    policy: Any
    preprocessor: Any
    postprocessor: Any
    type: str
    image_size: int = 64
    training: dict = field(default_factory=dict)

    @property
    def recording(self) -> dict:
        """How the training data was recorded (camera, image size; ``training.json``'s ``dataset.recording``), or {}."""
        return (self.training.get("dataset") or {}).get("recording") or {}

    @property
    def stochastic(self) -> bool:
        from ..perturb.policy_types import adapter_for

        return adapter_for(self.policy).stochastic


def _tiny(name: str):
    import torch

    from .factory import make_policy_from_config, make_processors, tiny_act_config, tiny_smolvla_config

    make = tiny_smolvla_config if name == "tiny-random-smolvla" else tiny_act_config
    config = make(chunk_size=TINY_CHUNK, n_action_steps=TINY_N_ACTION_STEPS)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        policy = make_policy_from_config(config)
    policy.eval()
    pre, post = make_processors(config)
    return policy, pre, post, {}


def load_policy(policy: "str | Path | LoadedPolicy") -> LoadedPolicy:
    """The policy ``policy`` (cached per process by name), in eval mode on the CPU; a `LoadedPolicy` as it is."""
    if isinstance(policy, LoadedPolicy):
        return policy
    name = str(policy)
    if name in _CACHE:
        return _CACHE[name]
    from ..perturb.policy_types import policy_type

    if name in TINY_RANDOM:
        policy, pre, post, training = _tiny(name)
    else:
        try:
            from .checkpoints import load_reference_policy, training_record
        except ImportError as exc:  # pragma: no cover - a broken install (lerobot missing)
            raise ValueError(f"cannot load reference policy {name!r}: {exc}") from exc
        try:
            policy, pre, post = load_reference_policy(name)
        except ValueError as exc:
            raise ValueError(f"{exc}; or one of {', '.join(TINY_RANDOM)} (random weights, for tests)") from None
        training = training_record(name)
    loaded = LoadedPolicy(
        name=name,
        policy=policy,
        preprocessor=pre,
        postprocessor=post,
        type=policy_type(policy) or type(policy).__name__,
        image_size=int(training.get("image_size") or 64),
        training=training,
    )
    _CACHE[name] = loaded
    return loaded


def policy_fingerprint(name: str) -> str:
    """What the recordings of a policy depend on besides their own parameters: its weights and versions."""
    import lerobot
    import torch

    h = hashlib.sha1(f"{name}|torch {torch.__version__}|lerobot {lerobot.__version__}".encode())
    if name not in TINY_RANDOM:
        from .checkpoints import reference_policy_dir

        root = reference_policy_dir(name)
        for f in sorted(root.iterdir()):
            if f.is_file():
                h.update(f.name.encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:12]
