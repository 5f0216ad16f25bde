"""Deprecated: the hand-over value study moved to the repository's ``experiments/handover_value``.

    python -m experiments.handover_value ...   # from the repository root

``pfd-handover-value`` and ``python -m pfd_gym.data.handover_value`` still
run it, with a `DeprecationWarning`, until they are removed in 0.3.0; so do
the old names of this module (``from pfd_gym.data import handover_value as
hv; hv.measure(...)``).

This shim is the one deliberate exception to "the library never imports a
study": it finds the study relative to this file (the checkout an editable
install points at) and loads it by file path with `importlib`, registered
under its own name ``experiments.handover_value``; it also appends the
repository root to ``sys.path``, so that the worker processes of
``--workers`` (spawned, they import the replay jobs by module name) find the
study too. An install without the repository has no study and says so.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import warnings
from pathlib import Path

#: the repository checkout this package file lies in (when it lies in one)
REPOSITORY = Path(__file__).resolve().parents[2]
STUDY = REPOSITORY / "experiments" / "handover_value"
MODULE = "pfd_gym.data.handover_value"
NEW = "python -m experiments.handover_value"
MESSAGE = (
    "pfd-handover-value (python -m pfd_gym.data.handover_value) is deprecated, removed in 0.3.0: the study moved "
    f"from pfd_gym.data.handover_value to the repository's experiments/handover_value; run {NEW} from the repository root"
)


class StudyNotFound(ImportError):
    """The study's folder ``experiments/handover_value`` is not beside this package (not a repository checkout)."""


def _load_package(name: str, directory: Path):
    module = sys.modules.get(name)
    if module is not None:
        if Path(directory).resolve() not in {Path(p).resolve() for p in getattr(module, "__path__", [])}:
            raise StudyNotFound(f"another module named {name!r} is loaded ({module!r}), not {directory}")
        return module
    spec = importlib.util.spec_from_file_location(name, directory / "__init__.py", submodule_search_locations=[str(directory)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def load_study():
    """The study's package ``experiments.handover_value``, loaded from this checkout; `StudyNotFound` without one."""
    if not (STUDY / "cli.py").is_file():
        raise StudyNotFound(
            f"the hand-over value study is not part of the installed library: it lives in the pfd-gym repository's "
            f"experiments/handover_value (not found at {STUDY}); from a checkout of the repository run {NEW}"
        )
    if str(REPOSITORY) not in sys.path:
        sys.path.append(str(REPOSITORY))
    _load_package("experiments", STUDY.parent)
    return _load_package("experiments.handover_value", STUDY)


def main(argv: list[str] | None = None) -> None:
    """The old command: warn, then run the study's command line with the same arguments (`SystemExit` without it)."""
    # attributed to this module, not to the caller's __main__: Python's default filters then keep it quiet and the
    # line on stderr is the one message a user sees; pytest, -W error and -W default see the warning
    warnings.warn_explicit(MESSAGE, DeprecationWarning, __file__, main.__code__.co_firstlineno, module=MODULE)
    print(f"warning: {MESSAGE}", file=sys.stderr)
    try:
        load_study()
    except StudyNotFound as error:
        raise SystemExit(f"error: {error}") from None
    importlib.import_module("experiments.handover_value.cli").main(argv, prog="pfd-handover-value")


def __getattr__(name: str):
    """The study's names under their old module, with a `DeprecationWarning`."""
    if name.startswith("_"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        study = load_study()
    except StudyNotFound as error:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}: {error}") from None
    if name not in study.__all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    warnings.warn(
        f"pfd_gym.data.handover_value.{name} is deprecated and will be removed in 0.3.0: use "
        f"experiments.handover_value.{name} (the study moved to the repository's experiments/handover_value)",
        DeprecationWarning,
        stacklevel=2,
    )
    return getattr(study, name)


if __name__ == "__main__":
    main()
