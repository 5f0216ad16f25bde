"""What pfd-score-dataset (`pfd_gym.data.score_dataset`) writes: the per-episode table, the plot, the scored copy.

Under its ``--output-dir``: the dataset with the score columns
(:func:`write_copy`), ``pfd_scores.md`` (:func:`markdown_table`, the riskiest
episodes flagged by :func:`flag_riskiest`), ``pfd_scores.png`` (:func:`plot`)
and ``meta/pfd_gym_scores.json``; `EpisodeScores` is one episode's replayed scores.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..plotting import pyplot, save_figure
from . import columns as C

SCORES_INFO = "meta/pfd_gym_scores.json"
TABLE_FILE = "pfd_scores.md"
PLOT_FILE = "pfd_scores.png"


@dataclass
class EpisodeScores:
    """The replayed scores of one episode."""

    episode_index: int
    task: str
    seed: int
    length: int
    success: bool | None
    end_reason: str | None
    inference_frames: list[int]
    raw_score_trace: list[float]
    score_trace: list[float]
    first_alarm: int | None = None  # 1-based inference
    first_alarm_frame: int | None = None
    flagged: bool = False

    @property
    def max_score(self) -> float:
        return max(self.score_trace) if self.score_trace else math.nan


def flag_riskiest(episodes: list[EpisodeScores], top: int) -> list[EpisodeScores]:
    """The ``top`` episodes of highest U_max (marked ``flagged``), highest first."""
    ranked = sorted((e for e in episodes if e.score_trace), key=lambda e: -e.max_score)[: max(top, 0)]
    for e in ranked:
        e.flagged = True
    return ranked


def markdown_table(episodes: list[EpisodeScores], threshold: float, ranked: list[EpisodeScores]) -> str:
    thr = "none" if math.isinf(threshold) else f"{threshold:.4g}"
    lines = [
        f"Threshold on U_t: {thr}. Riskiest episodes (highest U_max): "
        + (", ".join(str(e.episode_index) for e in ranked) or "none"),
        "",
        "| episode | task | seed | frames | inferences | success | end reason | U_max | first alarm (frame) | flagged |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in episodes:
        success = "?" if e.success is None else ("yes" if e.success else "no")
        alarm = "-" if e.first_alarm_frame is None else str(e.first_alarm_frame)
        lines.append(
            f"| {e.episode_index} | {e.task} | {e.seed} | {e.length} | {len(e.score_trace)} | {success} | "
            f"{e.end_reason or '-'} | {e.max_score:.4g} | {alarm} | {'**risk**' if e.flagged else ''} |"
        )
    return "\n".join(lines) + "\n"


def plot(episodes: list[EpisodeScores], threshold: float, path: Path) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    labelled = set()
    for e in episodes:
        kind = "unknown" if e.success is None else ("success" if e.success else "failure")
        colour = {"success": "tab:blue", "failure": "tab:red", "unknown": "tab:grey"}[kind]
        ax.plot(e.inference_frames, e.score_trace, color=colour, alpha=0.9 if e.flagged else 0.4,
                lw=2 if e.flagged else 1, label=None if kind in labelled else kind)
        labelled.add(kind)
    if not math.isinf(threshold):
        ax.axhline(threshold, color="k", ls="--", lw=1, label="threshold")
    ax.set_xlabel("frame")
    ax.set_ylabel("U_t (windowed score)")
    ax.set_title("Offline monitor scores per episode (thick: flagged riskiest)")
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, path, dpi=110)


def write_copy(dataset, columns: dict, output_dir: Path, name: str, repo_id: str | None, overwrite: bool):
    """The dataset with the score columns, through lerobot's ``dataset_tools`` (columns of the same names replaced).

    ``add_features`` refuses a name the dataset has, so a dataset that already
    carries score columns (a collected one) first goes through
    ``remove_feature`` into a temporary copy.
    """
    from lerobot.datasets.dataset_tools import add_features, remove_feature

    if output_dir.exists():
        if not overwrite:
            raise FileExistsError(f"{output_dir} exists; pass overwrite=True (--overwrite) to replace it")
        shutil.rmtree(output_dir)
    feats = C.monitor_features(name)
    values = {
        C.raw_score_column(name): columns["raw"],
        C.score_column(name): columns["score"],
        C.alarm_column(name): columns["alarm"],
        C.inference_column(name): columns["inference"],
    }
    repo_id = repo_id or f"{dataset.repo_id}_scored"
    replace = [k for k in feats if k in dataset.meta.features]
    tmp = output_dir.with_name(output_dir.name + ".removing")
    source = dataset
    try:
        if replace:
            shutil.rmtree(tmp, ignore_errors=True)
            source = remove_feature(dataset, replace, output_dir=tmp, repo_id=repo_id)
        return add_features(source, {k: (values[k], feats[k]) for k in feats}, output_dir=output_dir, repo_id=repo_id)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
