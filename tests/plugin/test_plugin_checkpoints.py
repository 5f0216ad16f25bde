"""lerobot-eval --policy.path for pfd-gym checkpoints: the stored backbone reference resolves to the installed copy."""

import json

import pytest
from lerobot_env_pfd_gym.checkpoints import fix_checkpoint_args

from pfd_gym.policies.tiny_vlm import ASSETS_DIR


@pytest.fixture
def keep_lerobot_eval(monkeypatch):
    import lerobot.scripts.lerobot_eval as module

    monkeypatch.setattr(module, "make_pre_post_processors", module.make_pre_post_processors)  # restored after


def _checkpoint(tmp_path, vlm):
    (tmp_path / "config.json").write_text(json.dumps({"type": "smolvla", "vlm_model_name": vlm}))
    return tmp_path


@pytest.mark.parametrize("backbone", ["tiny_smolvlm", "smolvlm_256x8"])
def test_a_shipped_backbone_reference_points_at_the_installed_copy(tmp_path, keep_lerobot_eval, backbone):
    path = _checkpoint(tmp_path, f"pfd_gym/assets/{backbone}")
    argv = ["lerobot-eval", f"--policy.path={path}"]
    assert fix_checkpoint_args(argv)
    assert argv[-1] == f"--policy.vlm_model_name={ASSETS_DIR / backbone}"
    import lerobot.scripts.lerobot_eval as module

    assert module.make_pre_post_processors.__name__ == "make_pre_post_processors"
    assert "_original" in module.make_pre_post_processors.__code__.co_varnames  # the tokenizer step redirected


def test_other_checkpoints_are_left_alone_and_a_missing_backbone_names_the_shipped_ones(tmp_path, keep_lerobot_eval):
    (tmp_path / "a").mkdir()
    path = _checkpoint(tmp_path / "a", "HuggingFaceTB/SmolVLM2")
    argv = ["lerobot-eval", f"--policy.path={path}"]
    assert not fix_checkpoint_args(argv) and argv == ["lerobot-eval", f"--policy.path={path}"]
    (tmp_path / "b").mkdir()
    path = _checkpoint(tmp_path / "b", "pfd_gym/assets/no_such_backbone")
    with pytest.raises(FileNotFoundError, match="smolvlm_256x8"):
        fix_checkpoint_args(["lerobot-eval", f"--policy.path={path}"])
