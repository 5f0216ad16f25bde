"""One monitor factory: the wrapper, lerobot-eval's plugin and pfd-bench build the same monitor from the same
options, and a threshold or fitted state belongs to the weights it was made with."""

import pytest
import torch
from conftest import _observation
from lerobot_env_pfd_gym.options import MonitorConfig
from lerobot_env_pfd_gym.session import MonitorSession

from pfd_gym import CalibrationRecord
from pfd_gym.bench.jobs import build_monitor as bench_monitor
from pfd_gym.calibration import settings_for
from pfd_gym.envs import METAWORLD_ACTION_SCALE
from pfd_gym.monitors import MONITORS, ReferenceSet, make_monitor, score_rollouts
from pfd_gym.monitors import InputRecorder as Recorder
from pfd_gym.policies.checkpoints import ensemble_members
from pfd_gym.policies.loading import load_policy
from pfd_gym.wrapper.tap import build_monitor as wrapper_monitor

K, SIGMA, RND_EPOCHS = 3, 0.1, 20
#: two of the shipped members keep the test short
MEMBERS = ensemble_members("smolvla_mw4")[:2]


@pytest.fixture(scope="module")
def shipped():
    """The shipped SmolVLA: its processors hold real normalisation statistics."""
    return load_policy("smolvla_mw4")


def _rollouts(loaded, count: int, seed: int):
    """Recorded inferences on random observations, in the form the benchmark and the plugin score."""
    recorder = Recorder(loaded.policy)
    out = []
    for j in range(count):
        recorder.reset(seed=seed + j)
        for t in range(3):
            obs = _observation(1, seed=100 * (seed + j) + t)
            batch = {k: v for k, v in loaded.preprocessor(obs).items() if k.startswith("observation") or k == "task"}
            noise = torch.randn(1, 10, loaded.policy.config.max_action_dim, generator=torch.Generator().manual_seed(t))
            recorder.predict(batch, noise=noise)
        out.append(recorder.finish(success=True, seed=seed + j))
    return out


def _bench_spec(name: str) -> dict:
    """What pfd-bench's Runner.spec gives for the plugin's options above."""
    if name == "pfd":
        return {"method": "pfd", "sigma": SIGMA, "num_variants": K, "rank": 64, "seed": 0}
    if name in ("sampling", "ace", "stac"):
        return {"method": name, "num_samples": K, "seed": 0}
    if name == "activation_noise":  # its own sigma (--monitor.noise_sigma), at its default here
        return {"method": name, "num_variants": K, "seed": 0}
    if name == "rnd":
        return {"method": name, "seed": 0, "epochs": RND_EPOCHS}
    if name == "ensemble":
        return {"method": name, "members": MEMBERS}
    return {"method": name, "seed": 0, "n_components": 2, "n_clusters": 2}


@pytest.mark.parametrize("name", [n for n in MONITORS if n != "learned"])
def test_plugin_bench_and_factory_build_the_same_monitor(shipped, name):
    """Every monitor the plugin and the bench take by name (the learned detector, which trains on labelled
    episodes of other tasks: tests/plugin/test_plugin_peers.py)."""
    cfg = MonitorConfig(type=name, sigma=SIGMA, num_variants=K, rnd_epochs=RND_EPOCHS, n_components=2, n_clusters=2,
                        members=",".join(MEMBERS) if name == "ensemble" else None)
    assert cfg.ace_scale == METAWORLD_ACTION_SCALE
    plugin = MonitorSession(cfg).build(name, shipped.policy, shipped.preprocessor, shipped.postprocessor)
    bench = bench_monitor(shipped, _bench_spec(name))
    assert plugin.settings() == bench.settings()
    reference, evaluation = ReferenceSet(_rollouts(shipped, 2, seed=0)), _rollouts(shipped, 1, seed=50)
    if plugin.requires_reference:
        plugin.fit(reference)
        bench.fit(reference)
    a, b = score_rollouts(plugin, evaluation)[0], score_rollouts(bench, evaluation)[0]
    assert a.shape == (3,)
    assert (a == b).all(), (a, b)


def test_the_wrapper_default_is_the_factory_pfd(shipped):
    assert wrapper_monitor(shipped.policy, None).settings() == make_monitor("pfd", shipped.policy).settings()
    assert wrapper_monitor(shipped.policy, "sampling").name == "sampling"


def test_ace_delta_positions_take_the_processor_statistics(shipped):
    ace = make_monitor("ace", shipped.policy, preprocessor=shipped.preprocessor, postprocessor=shipped.postprocessor,
                       scale=METAWORLD_ACTION_SCALE)
    step = next(s for s in shipped.postprocessor.steps if "action" in (getattr(s, "_tensor_stats", None) or {}))
    assert ace.action_stats["std"] == pytest.approx(step._tensor_stats["action"]["std"].tolist())
    assert ace.state_stats is not None and ace.settings()["action_stats"] == ace.action_stats
    with pytest.raises(ValueError, match="preprocessor and postprocessor"):
        make_monitor("ace", shipped.policy, scale=METAWORLD_ACTION_SCALE, integrate=True)
    with pytest.raises(ValueError, match="unknown monitor 'acee'.*pfd, sampling, ace"):
        make_monitor("acee", shipped.policy)


def test_a_calibration_record_is_refused_for_other_weights(shipped, tmp_path):
    pfd = make_monitor("pfd", shipped.policy, sigma=SIGMA)
    record = CalibrationRecord.from_scores([0.1 * i for i in range(19)], 0.05, settings_for(pfd, 5))
    record.check(settings_for(pfd, 5))  # the same weights: accepted
    other = load_policy("tiny-random-smolvla").policy
    with pytest.raises(ValueError, match="weights"):
        record.check(settings_for(make_monitor("pfd", other, sigma=SIGMA), 5))
    # the same architecture with one weight changed is another checkpoint
    import copy

    changed = copy.deepcopy(shipped.policy)
    with torch.no_grad():
        next(changed.parameters()).add_(1e-3)
    with pytest.raises(ValueError, match="weights"):
        record.check(settings_for(make_monitor("pfd", changed, sigma=SIGMA), 5))


@pytest.mark.parametrize("name", ["pca_kmeans", "rnd"])
def test_fitted_state_is_refused_for_other_weights(shipped, name):
    kwargs = {"epochs": RND_EPOCHS} if name == "rnd" else {"n_clusters": 2, "n_components": 2}
    monitor = make_monitor(name, shipped.policy, **kwargs)
    with pytest.raises(ValueError, match="not fitted"):
        monitor.fitted_state()
    assert not [k for k in vars(monitor) if k.endswith("_") and not k.startswith("_")]
    monitor.fit(ReferenceSet(_rollouts(shipped, 2, seed=0)))
    state = monitor.fitted_state()
    make_monitor(name, shipped.policy, **kwargs).load_fitted_state(state)  # same weights: accepted
    other = load_policy("tiny-random-smolvla").policy
    with pytest.raises(ValueError, match="other weights"):
        make_monitor(name, other, **kwargs).load_fitted_state(state)
