import pytest
import torch
from torch import nn

from pfd_gym import PFD
from pfd_gym.perturb import resolve_targets


def test_smolvla_preset_is_text_model_down_proj_but_the_first(smolvla):
    policy, _ = smolvla
    names = resolve_targets(policy)
    prefix = "model.vlm_with_expert.vlm.model.text_model.layers"
    assert names == [f"{prefix}.{i}.mlp.down_proj" for i in (1, 2, 3)]


def test_act_preset_is_encoder_linear2_but_the_first(act):
    policy, _ = act
    assert resolve_targets(policy) == [f"model.encoder.layers.{i}.linear2" for i in (1, 2, 3)]


def test_glob_patterns_select_anything(smolvla):
    policy, _ = smolvla
    names = resolve_targets(policy, ["model.vlm_with_expert.lm_expert.layers.*.mlp.down_proj", "model.state_proj"])
    assert "model.state_proj" in names and len(names) == 5


def test_pattern_matching_nothing_lists_candidates(smolvla):
    policy, _ = smolvla
    with pytest.raises(ValueError, match="matches no nn.Linear") as err:
        resolve_targets(policy, "model.*.down_projection")
    assert "model.vlm_with_expert.vlm.model.text_model.layers.1.mlp.down_proj" in str(err.value)


SMOLVLA_SETS = {
    "preset": [f"model.vlm_with_expert.vlm.model.text_model.layers.{i}.mlp.down_proj" for i in (1, 2, 3)],
    "expert": [f"model.vlm_with_expert.lm_expert.layers.{i}.mlp.down_proj" for i in (1, 2, 3)],
    "vision": ["model.vlm_with_expert.vlm.model.vision_model.encoder.layers.1.mlp.fc2"],
}
ACT_SETS = {
    "preset": [f"model.encoder.layers.{i}.linear2" for i in (1, 2, 3)],
    "decoder": ["model.decoder.layers.0.linear2"],  # the decoder has one layer: none is left out
}


@pytest.mark.parametrize("fixture, expected", [("smolvla", SMOLVLA_SETS), ("act", ACT_SETS)])
def test_named_target_sets_select_distinct_non_empty_layers_and_all_is_their_union(fixture, expected, request):
    """Where to perturb, as named sets of the policy type (pfd-bench's --target-ablation)."""
    from pfd_gym.perturb import known_type

    policy, batch = request.getfixturevalue(fixture)
    names = known_type(policy).target_set_names
    assert names == ("preset", *[n for n in expected if n != "preset"], "all")
    resolved = {name: resolve_targets(policy, name) for name in names}
    for name, layers in expected.items():
        assert resolved[name] == layers, name
    assert resolved["preset"] == resolve_targets(policy, "auto")
    union = {n for name in expected for n in resolved[name]}
    assert set(resolved["all"]) == union and len(resolved["all"]) == len(union)
    chosen = [tuple(v) for v in resolved.values()]
    assert all(chosen) and len(set(chosen)) == len(chosen)  # non-empty, and no two sets the same
    for name in ("preset", *[n for n in expected if n != "preset"]):  # disjoint parts of the model
        others = {n for other in expected if other != name for n in resolved[other]}
        assert not set(resolved[name]) & others
    for name in names:  # every set drives PFD on the real policy: K variants, a positive score
        pfd = PFD(policy, sigma=0.5, num_variants=3, targets=name)
        assert pfd.target_names == resolved[name]
        pfd.reset(seed=0)
        _, u = pfd.predict(batch)
        assert u.shape == (2,) and (u > 0).all(), name


def test_a_set_name_of_another_policy_type_or_a_set_pattern_matching_nothing_lists_candidates(act, monkeypatch):
    import dataclasses

    from pfd_gym.perturb import POLICY_TYPES
    from pfd_gym.perturb.policy_types import TargetGroup

    policy, _ = act
    with pytest.raises(ValueError, match="matches no nn.Linear") as err:
        resolve_targets(policy, "vision")  # SmolVLA's name: a glob for ACT
    assert "model.encoder.layers.1.linear2" in str(err.value)
    assert "Named target sets of this policy type: preset, decoder, all" in str(err.value)
    broken = dataclasses.replace(POLICY_TYPES["act"], target_sets=(("decoder", (TargetGroup("model.dec.*.fc2"),)),))
    monkeypatch.setitem(POLICY_TYPES, "act", broken)
    with pytest.raises(ValueError, match="target pattern 'model.dec.\\*.fc2' matches no nn.Linear") as err:
        resolve_targets(policy, "decoder")
    assert "model.decoder.layers.0.linear2" in str(err.value)


def test_unknown_policy_type_says_what_to_do():
    class Custom(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(3, 3)

        def predict_action_chunk(self, batch):
            return self.fc(batch["x"])[:, None]

    with pytest.raises(ValueError, match=r"no target preset.*targets=\["):
        PFD(Custom(), sigma=0.1)
    pfd = PFD(Custom(), sigma=0.1, targets="fc", num_variants=3)
    chunk, u = pfd.predict({"x": torch.ones(2, 3)})
    assert chunk.shape == (2, 1, 3) and u.shape == (2,) and (u > 0).all()


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_pi_presets_resolve_on_the_real_module_tree(kind):
    """pi0 / pi0.5 built on the meta device: real module names, no weights allocated."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config

    config = make_policy_config(
        kind,
        input_features={
            "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
    )
    config.device = "meta"  # lerobot moves the model to config.device at the end of __init__
    with torch.device("meta"):
        policy = get_policy_class(kind)(config)
    pfd = PFD(policy, num_variants=5, rank=64)
    prefix = "model.paligemma_with_expert.paligemma.model.language_model.layers"
    num_layers = len(policy.model.paligemma_with_expert.paligemma.model.language_model.layers)
    assert pfd.target_names == [f"{prefix}.{i}.mlp.down_proj" for i in range(1, num_layers)]
    assert pfd.sigma == 0.6 and pfd.adapter.stochastic
    expert = resolve_targets(policy, "expert")
    vision = resolve_targets(policy, "vision")
    num_expert = len(policy.model.paligemma_with_expert.gemma_expert.model.layers)
    assert expert == [f"model.paligemma_with_expert.gemma_expert.model.layers.{i}.mlp.down_proj"
                      for i in range(1, num_expert)]
    assert vision and all(n.startswith("model.paligemma_with_expert.paligemma.model.vision_tower.") and
                          n.endswith(".mlp.fc2") for n in vision)
    assert sorted(resolve_targets(policy, "all")) == sorted(pfd.target_names + expert + vision)
    pfd.reset()
    first = pfd.factors[pfd.target_names[0]]
    d_out, d_in = policy.get_submodule(pfd.target_names[0]).weight.shape
    assert first.A.shape == (4, 1, d_out, 64) and first.B.shape == (4, 1, d_in, 64)
