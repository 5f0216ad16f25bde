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
    pfd.reset()
    first = pfd.factors[pfd.target_names[0]]
    d_out, d_in = policy.get_submodule(pfd.target_names[0]).weight.shape
    assert first.A.shape == (4, 1, d_out, 64) and first.B.shape == (4, 1, d_in, 64)
