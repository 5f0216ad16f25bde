"""Run a benchmark and write its files: results.json (every number), results.md (the tables), PNGs."""

from __future__ import annotations

import json
from pathlib import Path

from ..files import to_jsonable, write_atomic, write_json
from .config import BenchConfig
from .protocol import Bench
from .report import markdown


def run_benchmark(config: BenchConfig, out: str | Path, workers: int = 1, progress: bool = True,
                  command: str | None = None, log=None, part: tuple[int, int] | None = None,
                  backend: str = "processes", ray_address: str | None = None) -> dict:
    """Run (or resume) ``config`` in ``out``; returns the results (also in ``out/results.json``).

    ``part=(i, n)`` runs only part i of n of every stage's shards and raises
    `PartPending` until the other parts' files are there (n machines sharing
    ``out``); the run that finds every shard writes the results.
    ``backend="ray"`` runs the jobs as Ray tasks (see `Executor`).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bench = Bench(config, out, workers=workers, progress=progress, log=log, part=part, backend=backend,
                  ray_address=ray_address)
    results = bench.run()
    results["command"] = command
    figures = []
    if config.figures:
        from .figures import make_all

        figures = [p.name for p in make_all(results, out, out)]
    results["figures"] = figures
    results = to_jsonable(results)
    write_json(out / "results.json", to_jsonable(results, nan_to_none=True))
    text = render(results)
    write_atomic(out / "results.md", lambda tmp: Path(tmp).write_text(text))
    results["_computed"] = {k: list(v) for k, v in bench.executor.computed.items()}
    return results


def render(results: dict) -> str:
    """results.md of a run: the tables and its figures, from the results in memory or read back from disk."""
    return markdown(results, results.get("command")) + "".join(
        f"\n![{name}]({name})\n" for name in results.get("figures", []))


def load_results(out: str | Path) -> dict:
    """results.json of a finished run (missing numbers, NaN in memory, are null there)."""
    return json.loads((Path(out) / "results.json").read_text())
