"""lerobot-eval --policy.path for pfd-gym checkpoints: the stored backbone reference resolves to the installed copy."""

import json

import pytest
from lerobot_env_pfd_gym.checkpoints import fix_checkpoint_args

from pfd_gym.policies.tiny_vlm import ASSETS_DIR


@pytest.fixture
def keep_lerobot_eval(monkeypatch):
    import lerobot.scripts.lerobot_eval as module

    monkeypatch.setattr(module, "make_pre_post_processors", module.make_pre_post_processors)  # restored after


@pytest.fixture
def keep_lerobot_rollout(monkeypatch):
    import lerobot.rollout.context as module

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


@pytest.mark.parametrize("name", ["smolvla_mw4", "smolvla_mw10"])
def test_lerobot_rollout_takes_a_shipped_short_name_and_its_processors_find_the_backbone(
        keep_lerobot_rollout, name, tmp_path, monkeypatch):
    import lerobot.rollout.context as module

    from pfd_gym.policies.checkpoints import reference_policy_dir

    monkeypatch.chdir(tmp_path)  # outside the repository: nothing relative to the working directory
    before = module.make_pre_post_processors
    argv = ["lerobot-rollout", f"--policy.path={name}", "--strategy.type=episodic"]
    assert fix_checkpoint_args(argv, prog="lerobot-rollout")
    backbone = json.loads((reference_policy_dir(name) / "config.json").read_text())["vlm_model_name"]
    assert argv == ["lerobot-rollout", f"--policy.path={reference_policy_dir(name)}", "--strategy.type=episodic",
                    f"--policy.vlm_model_name={ASSETS_DIR / backbone.rsplit('/', 1)[-1]}"]
    assert module.make_pre_post_processors is not before  # its tokenizer step is pointed at the backbone
    seen = {}

    def fake(*args, preprocessor_overrides=None, **kwargs):
        seen.update(preprocessor_overrides)
        return "pre", "post"

    overrides = {"device_processor": {"device": "cpu"}}  # what lerobot-rollout passes, and the tokenizer's
    assert module.make_pre_post_processors(policy_cfg=None, _original=fake, preprocessor_overrides=overrides) == (
        "pre", "post")
    assert seen == {"device_processor": {"device": "cpu"},
                    "tokenizer_processor": {"tokenizer_name": str(ASSETS_DIR / backbone.rsplit("/", 1)[-1])}}


def test_an_act_short_name_is_resolved_and_needs_no_backbone(keep_lerobot_rollout):
    from pfd_gym.policies.checkpoints import reference_policy_dir

    argv = ["lerobot-rollout", "--policy.path=act_mw4"]
    assert not fix_checkpoint_args(argv, prog="lerobot-rollout")  # not a SmolVLA: nothing else to fix
    assert argv == ["lerobot-rollout", f"--policy.path={reference_policy_dir('act_mw4')}"]


@pytest.mark.slow
def test_a_checkpoint_as_lerobot_train_writes_it_works_with_monitor_as_it_is(tmp_path):
    """``<output_dir>/checkpoints/<step>/pretrained_model`` of a training run (pfd-train runs lerobot's own
    training loop, so the layout is lerobot-train's), straight into ``lerobot-eval --monitor pfd``."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_LEROBOT_HOME=str(tmp_path / "hf_lerobot"))

    def run(args):
        proc = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=900)
        assert proc.returncode == 0, proc.stderr[-4000:]

    data, out = tmp_path / "demo", tmp_path / "run"
    run([sys.executable, "-m", "pfd_gym.data.record", "--tasks", "handle-press-v3", "--episodes-per-task", "1",
         "--root", str(data)])
    run([sys.executable, "-m", "pfd_gym.policies.train", "smolvla", "--dataset", str(data), "--steps", "2",
         "--save-freq", "2", "--batch-size", "2", "--num-workers", "0", "--threads", "1", "--output-dir", str(out)])
    pretrained = out / "checkpoints" / "000002" / "pretrained_model"
    assert (pretrained / "config.json").is_file() and not (pretrained / "training.json").exists()
    run([str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={pretrained}", "--policy.device=cpu",
         "--env.type=metaworld_shift", "--env.task=handle-press-v3", "--env.episode_length=6",
         "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval'}", "--monitor", "pfd"])
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["monitor"]["overall"]["pfd"]["num_failures"] + info["monitor"]["overall"]["pfd"]["num_successes"] == 1
    traces = json.loads((tmp_path / "eval" / "monitor_traces.json").read_text())
    assert min(traces["episodes"][0]["monitors"]["pfd"]["raw"]) > 0


def test_the_metaworld_robot_and_a_shipped_policy_agree_on_the_camera_without_a_rename_map():
    from lerobot_env_pfd_gym.checkpoints import fix_robot_camera_args

    from pfd_gym.policies.checkpoints import reference_policy_dir

    for name in ("smolvla_mw4", "act_mw4"):
        argv = ["lerobot-rollout", f"--policy.path={reference_policy_dir(name)}", "--robot.type=metaworld"]
        assert fix_robot_camera_args(argv)
        assert json.loads(argv[-1].split("=", 1)[1]) == {"observation.images.image": "observation.image"}
    argv = ["lerobot-rollout", f"--policy.path={reference_policy_dir('act_mw4')}", "--robot.type=metaworld",
            "--robot.camera_name=wrist"]
    assert fix_robot_camera_args(argv) and argv[-1] == '--rename_map={"observation.images.wrist": "observation.image"}'


def test_a_given_rename_map_another_robot_or_other_camera_names_are_left_to_lerobot(tmp_path):
    from lerobot_env_pfd_gym.checkpoints import fix_robot_camera_args

    from pfd_gym.policies.checkpoints import reference_policy_dir

    shipped = f"--policy.path={reference_policy_dir('smolvla_mw4')}"
    own = ['--rename_map={"observation.images.image": "observation.images.top"}']
    for argv in (["x", shipped, "--robot.type=metaworld", *own], ["x", shipped, "--robot.type=so100_follower"]):
        before = list(argv)
        assert not fix_robot_camera_args(argv) and argv == before
    config = json.loads((reference_policy_dir("smolvla_mw4") / "config.json").read_text())
    config["input_features"]["observation.images.top"] = config["input_features"].pop("observation.image")
    (tmp_path / "config.json").write_text(json.dumps(config))
    argv = ["x", f"--policy.path={tmp_path}", "--robot.type=metaworld"]
    assert not fix_robot_camera_args(argv) and len(argv) == 3
