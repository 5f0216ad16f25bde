"""Draw the pictures of docs/envs.md: each shift next to the training distribution.

    python experiments/env_figures/make_env_figures.py [--out docs/img] [--size 128] [--suite mw4]

Writes ``shift_<name>.png`` for pos, env and obj (one row per suite task:
``none`` first, then three shifted episodes) and ``suite_<suite>.png`` (every
task of the larger suite under ``none``, as the policy sees it at 64 px,
enlarged). PNGs are saved with a 256-colour palette to keep them small.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

import pfd_gym.envs as envs

SEEDS = (0, 1, 2)  # shifted episodes shown per task; the `none` column uses SEEDS[0]


def first_frame(task: str, shift: str, seed: int, size: int) -> np.ndarray:
    """The first image of one episode."""
    env = envs.MetaWorldShiftEnv(task=task, shift=shift, image_size=size)
    try:
        obs, _ = env.reset(seed=seed)
        return obs["pixels"]
    finally:
        env.close()


def labelled_grid(rows: list[list[np.ndarray]], col_labels: list[str], row_labels: list[str]) -> Image.Image:
    """Tile equally sized images with a header row and a label column."""
    h, w = rows[0][0].shape[:2]
    left, top = 150, 18
    canvas = Image.new("RGB", (left + w * len(rows[0]), top + h * len(rows)), "white")
    draw = ImageDraw.Draw(canvas)
    for j, label in enumerate(col_labels):
        draw.text((left + j * w + 4, 3), label, fill="black")
    for i, (row, label) in enumerate(zip(rows, row_labels, strict=True)):
        draw.text((4, top + i * h + h // 2 - 6), label, fill="black")
        for j, img in enumerate(row):
            canvas.paste(Image.fromarray(img), (left + j * w, top + i * h))
    return canvas


def tiled(cells: list[tuple[np.ndarray, str]], ncols: int) -> Image.Image:
    """Tile equally sized images `ncols` per row, each with its label above."""
    h, w = cells[0][0].shape[:2]
    label_h = 14
    nrows = -(-len(cells) // ncols)
    canvas = Image.new("RGB", (w * ncols, (h + label_h) * nrows), "white")
    draw = ImageDraw.Draw(canvas)
    for k, (img, label) in enumerate(cells):
        x, y = (k % ncols) * w, (k // ncols) * (h + label_h)
        draw.text((x + 3, y + 1), label, fill="black")
        canvas.paste(Image.fromarray(img), (x, y + label_h))
    return canvas


def save_small(img: Image.Image, path: Path) -> None:
    """Save as a palette PNG: these renders have few colours, so it looks the same."""
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, optimize=True
    )
    print("wrote", path, f"({path.stat().st_size // 1024} KiB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--suite", default="mw4", help="tasks of the per-shift pictures")
    parser.add_argument("--overview-suite", default="mw10", help="tasks of the overview picture")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    tasks = envs.suite_tasks(args.suite)

    for shift in ("pos", "env", "obj"):
        strength = envs.DEFAULT_STRENGTH[shift]
        rows = [
            [first_frame(t, "none", SEEDS[0], args.size)]
            + [first_frame(t, shift, s, args.size) for s in SEEDS]
            for t in tasks
        ]
        cols = [f"none, seed {SEEDS[0]}"] + [f"{shift} {strength:g}, seed {s}" for s in SEEDS]
        save_small(labelled_grid(rows, cols, list(tasks)), args.out / f"shift_{shift}.png")

    cells = []
    for t in envs.suite_tasks(args.overview_suite):
        # The 64 px policy view, enlarged without smoothing.
        small = Image.fromarray(first_frame(t, "none", 0, 64))
        cells.append((np.asarray(small.resize((args.size, args.size), Image.NEAREST)), t))
    save_small(tiled(cells, ncols=5), args.out / f"suite_{args.overview_suite}.png")


if __name__ == "__main__":
    main()
