"""Write a pfd-bench run's results.md again from its results.json, e.g. after the report's tables changed.

    python -m pfd_gym.bench.rerender ~/.cache/pfd_gym/bench/full
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .run import load_results, render


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(prog="python -m pfd_gym.bench.rerender", description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="a pfd-bench output directory (holding results.json)")
    args = p.parse_args(argv)
    path = args.out / "results.md"
    path.write_text(render(load_results(args.out)))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
