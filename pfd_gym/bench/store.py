"""The output directory: one file per shard, named by what it depends on, written atomically.

A shard's file name carries a hash of every parameter its content depends
on (:func:`digest`), so a rerun with the same configuration finds (and
reuses) it, and a changed configuration can never pick up a stale file.
Files are written through `pfd_gym.files` (a temporary name, then a rename),
so an interrupted run leaves either the whole file or none; its readers and
writers are re-exported here.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from ..files import read_json, read_pickle, write_atomic, write_json, write_pickle, write_torch

__all__ = ["digest", "read_json", "read_pickle", "safe", "write_atomic", "write_json", "write_pickle", "write_torch"]


def digest(params: Any, length: int = 10) -> str:
    """A short stable hash of JSON-serialisable ``params``."""
    text = json.dumps(params, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:length]


def safe(text: str) -> str:
    """A file-name-safe form of a policy name or path."""
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text))
    return keep.strip("._")[-60:] or "x"
