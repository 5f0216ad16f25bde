"""Write a small SmolVLM backbone directory that lerobot's SmolVLA can load offline.

SmolVLA builds its VLM with ``AutoConfig.from_pretrained(vlm_model_name)`` and
``AutoProcessor.from_pretrained(vlm_model_name)``; its pre-processor loads the
tokenizer from the same name.  Pointing ``vlm_model_name`` at a directory that
holds a small ``SmolVLMConfig``, a fast tokenizer and a saved
``SmolVLMProcessor`` therefore gives a fully offline SmolVLA (with
``load_vlm_weights=False``).  The directory written here is committed under
``pfd_gym/assets/`` so no user has to run this; the command that regenerates it
is ``python -m pfd_gym.policies.tiny_vlm`` (``--preset NAME`` for the other
shipped backbones of `VLM_PRESETS`).

A checkpoint refers to its backbone by the repository-relative name
``pfd_gym/assets/<dir>`` (`vlm_reference`); `resolve_vlm_dir` turns that name
back into the installed package's directory, from any working directory.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

#: Where the shipped backbone directories live (``pfd_gym/assets``).
ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"
#: How a checkpoint names a shipped backbone directory: this prefix + the directory's name.
ASSETS_PREFIX = "pfd_gym/assets/"

# Special tokens SmolVLA and SmolVLMProcessor look up by attribute name.
SPECIAL_TOKENS = {
    "pad_token": "<pad>",
    "unk_token": "<unk>",
    "bos_token": "<s>",
    "eos_token": "</s>",
}
EXTRA_SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}

# Words of manipulation instructions (Meta-World, LIBERO-style).  Unknown words
# map to <unk>; the vocabulary only has to cover the instructions the shipped
# policies are trained on, the rest keeps the tokenizer useful for new tasks.
BASE_WORDS = """
a an the to of on in into onto from with and or then it its at by up down left right front back
top bottom side inside outside near far over under behind next between middle center
open close push pull press pick place put lift grasp grab move turn rotate slide reach touch
insert remove stack drop hold release sweep flip lower raise
drawer door window button lever handle box lid cup mug plate bowl block cube puck peg hole
shelf table basket bin drawer's goal target wall faucet knob switch dial coffee machine soccer
ball hammer nail stick plug socket red green blue yellow black white small big large
topdown sideways gently forward backward toward away position location
""".split()


#: The shipped backbones: directory name under `ASSETS_DIR` -> `write_tiny_vlm` arguments.
#: ``tiny_smolvlm`` (smolvla_mw4): 4 text layers x 128, 2 vision layers x 64.
#: ``smolvlm_256x8`` (the broad mw10 policy, docs/policies.md): 8 text layers x 256
#: (8 query / 4 key-value heads, MLP 512), 4 vision layers x 128; "cabinet" added
#: for plate-slide's instruction. Both take 64 px images in 8 px patches (16
#: image tokens after the 2x2 pixel shuffle).
VLM_PRESETS: dict[str, dict] = {
    "tiny_smolvlm": {},
    "smolvlm_256x8": dict(
        hidden_size=256,
        num_layers=8,
        num_heads=8,
        num_kv_heads=4,
        intermediate_size=512,
        vision_hidden_size=128,
        vision_layers=4,
        vision_heads=4,
        vision_intermediate_size=512,
        image_size=64,
        patch_size=8,
        scale_factor=2,
        extra_words=["cabinet"],
    ),
}


def vlm_reference(path: str | Path) -> str:
    """The name a checkpoint stores for backbone directory `path`.

    A directory under `ASSETS_DIR` (or under any ``.../pfd_gym/assets/``, e.g. of
    another checkout) becomes ``pfd_gym/assets/<dir>``; anything else is returned
    unchanged (such a checkpoint then only loads where that path exists).
    """
    text = str(path)
    if text.startswith(ASSETS_PREFIX):
        return text
    try:
        return ASSETS_PREFIX + Path(text).resolve().relative_to(ASSETS_DIR).as_posix()
    except ValueError:
        pass
    match = re.search(r"(?:^|/)pfd_gym/assets/(.+?)/?$", text)
    return ASSETS_PREFIX + match.group(1) if match else text


def resolve_vlm_dir(name: str | Path) -> Path:
    """The local backbone directory of a stored `vlm_model_name` (see `vlm_reference`).

    ``pfd_gym/assets/<dir>``, a bare shipped ``<dir>`` or an absolute path of
    another checkout's ``pfd_gym/assets/<dir>`` resolves to `ASSETS_DIR` / <dir>; another existing
    directory is returned as is. Raises FileNotFoundError otherwise.
    """
    ref = vlm_reference(name)
    if "/" not in str(name) and (ASSETS_DIR / str(name) / "config.json").is_file():
        ref = ASSETS_PREFIX + str(name)  # a bare shipped name, e.g. "smolvlm_256x8"
    if ref.startswith(ASSETS_PREFIX):
        path = ASSETS_DIR / ref[len(ASSETS_PREFIX) :]
        if (path / "config.json").is_file():
            return path
    path = Path(name).expanduser()
    if (path / "config.json").is_file():
        return path.resolve()
    shipped = ", ".join(sorted(p.name for p in ASSETS_DIR.iterdir() if (p / "processor_config.json").is_file()))
    raise FileNotFoundError(f"no SmolVLM backbone directory for {str(name)!r}; shipped: {shipped}")


def vlm_text_layers(vlm_dir: str | Path) -> int:
    """Number of text (language model) layers of the backbone at `vlm_dir`."""
    config = json.loads((resolve_vlm_dir(vlm_dir) / "config.json").read_text())
    return int(config["text_config"]["num_hidden_layers"])


def unknown_words(vlm_dir: str | Path, texts) -> list[str]:
    """Words of `texts` that the backbone's tokenizer maps to ``<unk>`` (sorted, unique)."""
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(str(resolve_vlm_dir(vlm_dir)))
    unk = tokenizer.unk_token_id
    found = set()
    for text in texts:
        for word in text.split():
            if unk in tokenizer(word, add_special_tokens=False)["input_ids"]:
                found.add(word)
    return sorted(found)


def build_vocab(extra_words: list[str] = ()) -> dict[str, int]:
    specials = list(SPECIAL_TOKENS.values()) + list(EXTRA_SPECIAL_TOKENS.values())
    words = sorted(set(BASE_WORDS) | {w for w in extra_words})
    punctuation = list(".,;:!?'-\"()")
    tokens = specials + punctuation + [w for w in words if w not in punctuation]
    return {tok: i for i, tok in enumerate(tokens)}


def write_tiny_vlm(
    path: str | Path,
    *,
    hidden_size: int = 128,
    num_layers: int = 4,
    num_heads: int = 4,
    num_kv_heads: int = 2,
    intermediate_size: int = 256,
    vision_hidden_size: int = 64,
    vision_layers: int = 2,
    vision_heads: int = 2,
    vision_intermediate_size: int = 128,
    image_size: int = 64,
    patch_size: int = 8,
    scale_factor: int = 2,
    extra_words: list[str] = (),
) -> Path:
    """Write config, tokenizer and processor of a small SmolVLM to ``path``."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    vocab = build_vocab(list(extra_words))

    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=SPECIAL_TOKENS["unk_token"]))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()]
    )
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core,
        extra_special_tokens=EXTRA_SPECIAL_TOKENS,
        model_max_length=512,
        **SPECIAL_TOKENS,
    )

    config = SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": hidden_size,
            "intermediate_size": intermediate_size,
            "num_hidden_layers": num_layers,
            "num_attention_heads": num_heads,
            "num_key_value_heads": num_kv_heads,
            "head_dim": hidden_size // num_heads,
            "vocab_size": len(vocab),
            "max_position_embeddings": 1024,
            "rms_norm_eps": 1e-5,
            "pad_token_id": vocab[SPECIAL_TOKENS["pad_token"]],
        },
        vision_config={
            "hidden_size": vision_hidden_size,
            "intermediate_size": vision_intermediate_size,
            "num_hidden_layers": vision_layers,
            "num_attention_heads": vision_heads,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        scale_factor=scale_factor,
        image_token_id=vocab[EXTRA_SPECIAL_TOKENS["image_token"]],
        pad_token_id=vocab[SPECIAL_TOKENS["pad_token"]],
    )
    config.save_pretrained(path)

    image_seq_len = (image_size // patch_size) ** 2 // scale_factor**2
    size = {"longest_edge": image_size}
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(
            size=size, max_image_size=size, do_image_splitting=False
        ),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
        image_seq_len=image_seq_len,
    )
    processor.save_pretrained(path)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny_smolvlm", choices=sorted(VLM_PRESETS))
    parser.add_argument("--out", default=None, help="default: pfd_gym/assets/<preset>")
    args = parser.parse_args()
    out = write_tiny_vlm(args.out or ASSETS_DIR / args.preset, **VLM_PRESETS[args.preset])
    files = sorted(p.name for p in out.iterdir())
    print(json.dumps({"path": str(out), "files": files}, indent=1))


if __name__ == "__main__":
    main()
