"""Small pi0 / pi0.5 policies (lerobot's own classes) that build offline.

lerobot 0.6.1 fixes the sizes of pi0 and pi0.5: ``PI0Config`` accepts only the
variant names ``gemma_2b`` / ``gemma_300m`` (``get_gemma_config`` in
``modeling_pi0`` / ``modeling_pi05`` maps them to Gemma 2B and 300M), and
``PaliGemmaWithExpertModel`` builds a full SigLIP-So400m vision tower
(``CONFIG_MAPPING["paligemma"]()`` defaults) with a projector hard-coded to
2048 outputs.  Its pre-processor loads the PaliGemma tokenizer from the hub
(``TokenizerProcessorStep(tokenizer_name="google/paligemma-3b-pt-224")``).
No config field shrinks any of it.

What is done here instead, only while the policy (or processor) is *built*;
nothing is patched at run time, so every forward pass is lerobot's code:

* ``get_gemma_config`` in the policy's modeling module returns a small Gemma
  config for each of the two variant names (same number of layers for the
  VLM and the action expert, 8 query heads and one KV head as lerobot's joint
  attention expects).
* ``PaliGemmaForConditionalGenerationWithPiGemma`` and ``PiGemmaForCausalLM``
  in that module are called with the configs lerobot built, after the vision
  tower is shrunk, the projector's output size is set to the small Gemma
  width (lerobot's 2048 would not fit a narrower language model) and the
  vocabulary (lerobot's 257152, 99% of the parameters at these widths) is cut
  to the local tokenizer's size.
* The pre-processor is lerobot's ``make_pi0(5)_pre_post_processors`` with the
  ``TokenizerProcessorStep`` it builds handed the local word-level tokenizer
  shipped in ``pfd_gym/assets/tiny_pi_tokenizer`` (``tokenizer=`` wins over
  ``tokenizer_name`` in that step; the name is then not serialised).

Regenerate the tokenizer with ``python -m pfd_gym.policies.tiny_pi``.
"""

from __future__ import annotations

import argparse
import importlib
import json
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from .factory import IMAGE_KEY, STATE_KEY

#: the local tokenizer (word level, BOS prepended as PaliGemma's does) shipped with pfd-gym
TINY_PI_TOKENIZER_DIR = Path(__file__).resolve().parents[1] / "assets" / "tiny_pi_tokenizer"

KINDS = ("pi0", "pi05")


@dataclass(frozen=True)
class TinyPiSizes:
    """Sizes of the shrunken PaliGemma (VLM), action expert and SigLIP tower."""

    depth: int = 4  # layers of the VLM and of the expert (lerobot pairs them layer by layer)
    vlm_width: int = 64
    vlm_mlp_dim: int = 128
    expert_width: int = 32
    expert_mlp_dim: int = 64
    num_heads: int = 8  # lerobot's joint attention reshapes to 8 heads
    num_kv_heads: int = 1
    head_dim: int = 8
    vision_width: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    vision_mlp_dim: int = 64
    patch_size: int = 8
    vocab_size: int = 512  # lerobot's 257152 would be 99% of the parameters; the local tokenizer has < 512


def tiny_pi_config(
    kind: str = "pi0",
    image_size: int = 32,
    state_dim: int = 4,
    action_dim: int = 4,
    chunk_size: int = 10,
    n_action_steps: int | None = None,
    **overrides,
):
    """A lerobot ``PI0Config`` / ``PI05Config`` for a small pi0 / pi0.5 on one camera.

    The variant names stay lerobot's; the architecture is shrunk by
    :func:`make_tiny_pi_policy`.
    """
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_policy_config

    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    params = dict(
        input_features={
            IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            STATE_KEY: PolicyFeature(FeatureType.STATE, (state_dim,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        image_resolution=(image_size, image_size),
        chunk_size=chunk_size,
        n_action_steps=n_action_steps or chunk_size,
        max_state_dim=8,
        max_action_dim=8,
        num_inference_steps=10,
        tokenizer_max_length=16 if kind == "pi0" else 32,
        dtype="float32",
        device="cpu",
        push_to_hub=False,
    )
    params.update(overrides)
    return make_policy_config(kind, **params)


def _modeling_module(kind: str):
    return importlib.import_module(f"lerobot.policies.{kind}.modeling_{kind}")


@contextmanager
def shrunken_build(kind: str, sizes: TinyPiSizes = TinyPiSizes()):
    """While the block runs, lerobot's ``kind`` model builds at ``sizes`` (see the module docstring)."""
    module = _modeling_module(kind)
    original_config = module.get_gemma_config
    original_vlm, original_expert = module.PaliGemmaForConditionalGenerationWithPiGemma, module.PiGemmaForCausalLM
    gemma = module.GemmaConfig

    def get_gemma_config(variant: str):
        widths = {  # gemma_2b: the VLM's language model; gemma_300m: the action expert
            "gemma_2b": (sizes.vlm_width, sizes.vlm_mlp_dim),
            "gemma_300m": (sizes.expert_width, sizes.expert_mlp_dim),
        }
        if variant not in widths:
            raise ValueError(f"Unknown variant: {variant}")
        width, mlp_dim = widths[variant]
        return gemma(width, sizes.depth, mlp_dim, sizes.num_heads, sizes.num_kv_heads, sizes.head_dim)

    def small_vlm(config):
        vision = config.vision_config
        vision.hidden_size = sizes.vision_width
        vision.num_hidden_layers = sizes.vision_layers
        vision.num_attention_heads = sizes.vision_heads
        vision.intermediate_size = sizes.vision_mlp_dim
        vision.patch_size = sizes.patch_size
        vision.projection_dim = config.text_config.hidden_size
        config.projection_dim = config.hidden_size = config.text_config.hidden_size
        config.text_config.num_image_tokens = (vision.image_size // vision.patch_size) ** 2
        config.text_config.vocab_size = config.vocab_size = sizes.vocab_size
        return original_vlm(config=config)

    def small_expert(config):
        config.vocab_size = sizes.vocab_size
        return original_expert(config=config)

    module.get_gemma_config = get_gemma_config
    module.PaliGemmaForConditionalGenerationWithPiGemma = small_vlm
    module.PiGemmaForCausalLM = small_expert
    try:
        yield
    finally:
        module.get_gemma_config = original_config
        module.PaliGemmaForConditionalGenerationWithPiGemma = original_vlm
        module.PiGemmaForCausalLM = original_expert


def make_tiny_pi_policy(config, sizes: TinyPiSizes = TinyPiSizes()):
    """lerobot's ``PI0Policy`` / ``PI05Policy`` for ``config`` at ``sizes``, random weights."""
    from lerobot.policies.factory import get_policy_class

    with shrunken_build(config.type, sizes):
        return get_policy_class(config.type)(config)


def load_tiny_pi_tokenizer(path: str | Path = TINY_PI_TOKENIZER_DIR):
    from transformers import PreTrainedTokenizerFast

    return PreTrainedTokenizerFast.from_pretrained(str(path))


def make_tiny_pi_processors(config, dataset_stats=None, tokenizer=None):
    """lerobot's own pi0 / pi0.5 pre- and post-processors, tokenising with the local tokenizer."""
    from lerobot.processor import TokenizerProcessorStep

    tokenizer = tokenizer if tokenizer is not None else load_tiny_pi_tokenizer()
    module = importlib.import_module(f"lerobot.policies.{config.type}.processor_{config.type}")
    factory = getattr(module, f"make_{config.type}_pre_post_processors")
    original = module.TokenizerProcessorStep
    module.TokenizerProcessorStep = partial(TokenizerProcessorStep, tokenizer=tokenizer)
    try:
        return factory(config, dataset_stats=dataset_stats)
    finally:
        module.TokenizerProcessorStep = original


# ---- the local tokenizer

SPECIAL_TOKENS = {"pad_token": "<pad>", "eos_token": "<eos>", "bos_token": "<bos>", "unk_token": "<unk>"}


def build_vocab(extra_words: list[str] = ()) -> dict[str, int]:
    """Manipulation words (as for the tiny SmolVLM), the digits 0..255 of pi0.5's state prompt, its keywords."""
    from .tiny_vlm import BASE_WORDS

    specials = list(SPECIAL_TOKENS.values())
    punctuation = list(".,;:!?'-\"()")
    words = sorted(set(BASE_WORDS) | {"task", "state", "action"} | set(extra_words))
    numbers = [str(i) for i in range(256)]
    tokens = specials + punctuation + numbers + [w for w in words if w not in punctuation]
    return {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}


def write_tiny_pi_tokenizer(path: str | Path = TINY_PI_TOKENIZER_DIR, extra_words: list[str] = ()) -> Path:
    """Write a fast word-level tokenizer (lower-cased, BOS first, as PaliGemma's) to ``path``."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    vocab = build_vocab(list(extra_words))
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=SPECIAL_TOKENS["unk_token"]))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    bos = SPECIAL_TOKENS["bos_token"]
    core.post_processor = processors.TemplateProcessing(single=f"{bos} $A", special_tokens=[(bos, vocab[bos])])
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=core, model_max_length=512, **SPECIAL_TOKENS)
    tokenizer.save_pretrained(path)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description="Write the local tokenizer of the tiny pi0 / pi0.5.")
    parser.add_argument("--out", default=str(TINY_PI_TOKENIZER_DIR))
    args = parser.parse_args()
    out = write_tiny_pi_tokenizer(args.out)
    print(json.dumps({"path": str(out), "files": sorted(p.name for p in out.iterdir())}, indent=1))


if __name__ == "__main__":
    main()
