"""`lerobot-eval --monitor pfd --monitor.async=true`: the option's parsing, and the real console script."""

import json

import pytest
from lerobot_env_pfd_gym.options import parse_monitor_args, split_monitor_args
from test_plugin import lerobot_eval  # the subprocess runner; the checkpoint fixture is in conftest.py


@pytest.mark.parametrize("args", [["--monitor.async=true"], ["--monitor.async"], ["--monitor.asynchronous=true"]])
def test_async_is_the_asynchronous_field(args):
    mine, rest = split_monitor_args(["--monitor", "pfd", *args, "--env.type=x"])
    assert rest == ["--env.type=x"]
    assert parse_monitor_args(mine).asynchronous is True
    assert parse_monitor_args(split_monitor_args(["--monitor", "pfd"])[0]).asynchronous is False


@pytest.mark.parametrize("monitor", ["pfd", "sampling", "ace", "activation_noise", "stac", "ensemble"])
def test_async_is_accepted_for_every_monitor_that_acts_before_it_scores(monitor):
    assert parse_monitor_args(split_monitor_args(["--monitor", monitor, "--monitor.async=true"])[0]).asynchronous


@pytest.mark.parametrize("monitors", ["pca_kmeans", "pfd,sampling"])
def test_async_is_refused_where_nothing_scores_while_the_episodes_run(monitors, capsys):
    mine, _ = split_monitor_args(["--monitor", monitors, "--monitor.async=true"])
    with pytest.raises(SystemExit) as err:
        parse_monitor_args(mine)
    assert err.value.code == 2 and "--monitor.async" in capsys.readouterr().err


def test_lerobot_eval_async_gives_the_sync_scores(checkpoint, tmp_path):  # noqa: F811
    raw = {}
    for mode in ("false", "true"):
        out = tmp_path / mode
        lerobot_eval(checkpoint, out, "--monitor", "pfd", "--monitor.sigma=0.5", "--monitor.num_variants=3",
                     f"--monitor.async={mode}")
        traces = json.loads((out / "monitor_traces.json").read_text())
        raw[mode] = [e["monitors"]["pfd"]["raw"] for e in traces["episodes"]]
        info = json.loads((out / "eval_info.json").read_text())
        assert info["monitor"]["overall"]["pfd"]["settings"]["num_variants"] == 3
    assert raw["true"] == raw["false"] and all(len(r) == 2 for r in raw["true"])
