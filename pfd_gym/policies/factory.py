"""Small lerobot policies built from configs kept in this repository (no downloads)."""

from __future__ import annotations

from pathlib import Path

from lerobot.configs import FeatureType, PolicyFeature

#: the small SmolVLM backbone (config, tokenizer, processor) shipped with pfd-gym
TINY_VLM_DIR = Path(__file__).resolve().parents[1] / "assets" / "tiny_smolvlm"

IMAGE_KEY = "observation.image"  # lerobot's key for a single "pixels" camera
STATE_KEY = "observation.state"


def _features(image_size: int, state_dim: int, action_dim: int, image_keys=(IMAGE_KEY,)):
    inputs = {key: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for key in image_keys}
    inputs[STATE_KEY] = PolicyFeature(FeatureType.STATE, (state_dim,))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return inputs, outputs


def tiny_smolvla_config(
    image_size: int = 64,
    state_dim: int = 4,
    action_dim: int = 4,
    chunk_size: int = 10,
    n_action_steps: int | None = None,
    vlm_dir: str | Path = TINY_VLM_DIR,
    **overrides,
):
    """A SmolVLA config on the shipped tiny SmolVLM, trainable from scratch on a CPU."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    inputs, outputs = _features(image_size, state_dim, action_dim)
    params = dict(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        # A randomly initialised VLM must be trained too.
        freeze_vision_encoder=False,
        train_expert_only=False,
        input_features=inputs,
        output_features=outputs,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps or chunk_size,
        resize_imgs_with_padding=(image_size, image_size),
        num_vlm_layers=4,
        max_state_dim=8,
        max_action_dim=8,
        num_steps=10,
        device="cpu",
        push_to_hub=False,
    )
    params.update(overrides)
    return SmolVLAConfig(**params)


def tiny_act_config(
    image_size: int = 64,
    state_dim: int = 4,
    action_dim: int = 4,
    chunk_size: int = 10,
    n_action_steps: int | None = None,
    **overrides,
):
    """An ACT config (deterministic regression policy) that builds offline."""
    from lerobot.policies.act.configuration_act import ACTConfig

    inputs, outputs = _features(image_size, state_dim, action_dim)
    params = dict(
        input_features=inputs,
        output_features=outputs,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps or chunk_size,
        pretrained_backbone_weights=None,  # no download of ImageNet weights
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=4,
        n_decoder_layers=1,
        use_vae=False,
        device="cpu",
        push_to_hub=False,
    )
    params.update(overrides)
    return ACTConfig(**params)


def make_policy_from_config(config):
    """Instantiate the lerobot policy class of ``config`` (random weights)."""
    from lerobot.policies.factory import get_policy_class

    return get_policy_class(config.type)(config)


def make_processors(config, dataset_stats=None):
    """lerobot's own pre- and post-processors for ``config``."""
    from lerobot.policies.factory import make_pre_post_processors

    return make_pre_post_processors(config, dataset_stats=dataset_stats)


def to_policy_batch(observation: dict, preprocessor, task: str | list[str] | None = None) -> dict:
    """A Gymnasium observation (single or vector, lerobot-style keys) -> the policy's input batch.

    lerobot's own ``preprocess_observation`` maps ``pixels``/``agent_pos`` to
    ``observation.image``/``observation.state``; the policy's pre-processor
    then normalises, tokenises ``task`` and adds what the policy needs.
    """
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(observation)
    if task is not None:
        size = next(iter(batch.values())).shape[0]
        batch["task"] = [task] * size if isinstance(task, str) else list(task)
    return preprocessor(batch)
