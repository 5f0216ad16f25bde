"""Files written whole or not at all, and plain JSON values.

A file is written to a temporary name beside it and renamed into place
(:func:`write_atomic`), so an interrupted process leaves either the old file
or the new one, never half of one.  Used by the benchmark's output directory
(`pfd_gym.bench.store`), pfd-eval-success's and pfd-choose-sigma's JSON files
and pfd-train's training record.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


def write_atomic(path: str | Path, write: Callable[[str], Any]) -> Path:
    """Make ``path`` (and its folders) with ``write(tmp)``, which writes a temporary file, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def write_json(path: str | Path, data: Any) -> Path:
    """``data`` as JSON (keys sorted, indent 1, NaN allowed), atomically."""
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True, allow_nan=True)
            f.write("\n")

    return write_atomic(path, write)


def read_json(path: str | Path) -> Any:
    with open(path) as f:
        return json.load(f)


def write_torch(path: str | Path, obj: Any) -> Path:
    """``torch.save(obj)``, atomically."""
    import torch

    return write_atomic(path, lambda tmp: torch.save(obj, tmp))


def write_pickle(path: str | Path, obj: Any) -> Path:
    """``obj`` pickled, atomically."""
    def write(tmp):
        with open(tmp, "wb") as f:
            pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)

    return write_atomic(path, write)


def read_pickle(path: str | Path) -> Any:
    """A pickle this library wrote itself (fitted sklearn / torch monitor state); never one from elsewhere."""
    with open(path, "rb") as f:
        return pickle.load(f)  # noqa: S301


def to_jsonable(obj: Any, nan_to_none: bool = False) -> Any:
    """Plain JSON types: dict keys as ``str(key)``, tuples as lists, numpy scalars as Python ones.

    With ``nan_to_none`` NaN becomes None (strict JSON); infinities stay.
    Anything else (an array, an object) is returned as it is.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, nan_to_none) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, nan_to_none) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if nan_to_none and isinstance(obj, float) and math.isnan(obj):
        return None
    return obj
