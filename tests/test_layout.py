"""The library's layout: what may import what, and how large a module may grow.

Every module under ``pfd_gym/`` is parsed with `ast` (imports inside
functions count as much as those at the top), relative imports resolved to
the modules they name.  Checked:

(a) the benchmark (``pfd_gym.bench``) sits on top of the library: no module
    outside it imports it, nor a study of ``experiments/``;
(b) no import cycle among pfd_gym's modules;
(c) no file over 500 lines;
(d) no private name (``_x``) imported from another module.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "pfd_gym"
MAX_LINES = 500
BENCH = "pfd_gym.bench"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def imports(name: str) -> list[tuple[str, list[str], int]]:
    """(imported module, names taken from it, line) for every import statement of module ``name``."""
    tree = ast.parse(MODULES[name].read_text(), filename=str(MODULES[name]))
    package = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, [alias.name for alias in node.names], node.lineno))
    return out


def edges(name: str) -> list[tuple[str, int]]:
    """The pfd_gym modules importing ``name`` runs.

    ``from pkg import sub`` counts as importing ``pkg.sub``; importing a module
    of a package from outside that package also runs the package's
    ``__init__`` (``pfd_gym.bench.store`` from ``pfd_gym.sigma_rule`` runs
    ``pfd_gym/bench/__init__.py``), so that counts too.
    """
    out = []
    for target, names, line in imports(name):
        subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
        out += [(s, line) for s in subs]
        if target in MODULES and (len(subs) < len(names) or not names):
            out.append((target, line))
    parents = []
    for target, line in out:
        parts = target.split(".")
        for i in range(1, len(parts)):
            package = ".".join(parts[:i])
            if package in MODULES and not (name == package or name.startswith(package + ".")):
                parents.append((package, line))
    return [(t, line) for t, line in out + parents if t != name]


def _where(name: str, line: int) -> str:
    return f"{MODULES[name].relative_to(ROOT)}:{line}"


def test_only_the_bench_imports_the_bench():
    bad = []
    for name in MODULES:
        if name == BENCH or name.startswith(BENCH + "."):
            continue
        for target, _, line in imports(name):
            if target == BENCH or target.startswith(BENCH + "."):
                bad.append(f"{_where(name, line)} imports {target}")
            if target == "experiments" or target.startswith("experiments."):
                bad.append(f"{_where(name, line)} imports the study {target}")
    assert not bad, "the library below the bench imports it:\n" + "\n".join(bad)


def test_no_import_cycle():
    graph = {name: sorted({t for t, _ in edges(name)}) for name in MODULES}
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_module_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in MODULES.values() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_no_private_name_imported_across_modules():
    bad = []
    for name in MODULES:
        for target, names, line in imports(name):
            if not (target == "pfd_gym" or target.startswith("pfd_gym.")):
                continue
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            bad += [f"{_where(name, line)}: from {target} import {n}" for n in private]
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)


def test_the_checks_see_relative_imports():
    """The parser resolves ``from ..x import y`` (a check that found nothing would pass anyway)."""
    targets = {t for t, _ in edges("pfd_gym.bench.protocol")}
    assert "pfd_gym.bench.config" in targets and "pfd_gym.envs" in targets


def test_moved_names_keep_working_one_function_each():
    """The helpers moved below the bench are one object each, under their old names too; old modules warn."""
    import importlib

    import pytest

    from pfd_gym import files
    from pfd_gym.bench import report, store
    from pfd_gym.data import collect
    from pfd_gym.policies import loading

    assert report.to_jsonable is files.to_jsonable and store.write_json is files.write_json
    assert collect.load_policy is loading.load_policy
    for old in ("pfd_gym.bench.policies", "pfd_gym.train"):
        with pytest.warns(DeprecationWarning, match="removed in 0.3.0"):
            module = importlib.reload(importlib.import_module(old))
        if old == "pfd_gym.bench.policies":
            assert module.load_policy is loading.load_policy and module.LoadedPolicy is loading.LoadedPolicy
        else:
            from pfd_gym.policies import train

            assert module.main is train.main and module._cut_record is train._cut_record
