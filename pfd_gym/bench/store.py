"""The output directory: one file per shard, named by what it depends on, written atomically.

A shard's file name carries a hash of every parameter its content depends
on, so a rerun with the same configuration finds (and reuses) it, and a
changed configuration can never pick up a stale file.  Files are written to
a temporary name and renamed, so an interrupted run leaves either the whole
file or none.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import torch


def digest(params: Any, length: int = 10) -> str:
    """A short stable hash of JSON-serialisable ``params``."""
    text = json.dumps(params, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:length]


_UMASK = os.umask(0)
os.umask(_UMASK)


def _atomic(path: Path, write) -> Path:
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
    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True, allow_nan=True)
            f.write("\n")

    return _atomic(Path(path), write)


def read_json(path: str | Path) -> Any:
    with open(path) as f:
        return json.load(f)


def write_torch(path: str | Path, obj: Any) -> Path:
    return _atomic(Path(path), lambda tmp: torch.save(obj, tmp))


def write_pickle(path: str | Path, obj: Any) -> Path:
    def write(tmp):
        with open(tmp, "wb") as f:
            pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)

    return _atomic(Path(path), write)


def read_pickle(path: str | Path) -> Any:
    # Only files this benchmark wrote itself (fitted sklearn / torch monitor state).
    with open(path, "rb") as f:
        return pickle.load(f)  # noqa: S301


def safe(text: str) -> str:
    """A file-name-safe form of a policy name or path."""
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text))
    return keep.strip("._")[-60:] or "x"
