"""Memory as the allocator sees it, for the engine's memory tests and benchmarks.

On a GPU that is torch's caching allocator (``torch.cuda.memory_allocated``);
on the CPU torch takes its tensors from the C library's ``malloc``, so the
bytes in use are glibc's ``mallinfo2()``: arena blocks in use plus mmapped
blocks (the large tensors).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc

import torch


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                     "keepcost")
    ]


def _libc():
    path = ctypes.util.find_library("c")
    lib = ctypes.CDLL(path) if path else None
    if lib is None or not hasattr(lib, "mallinfo2"):
        return None
    lib.mallinfo2.restype = _MallInfo2
    return lib


_LIBC = _libc()


def cpu_allocator_available() -> bool:
    """Whether this C library reports its heap (glibc 2.33 or newer)."""
    return _LIBC is not None


def allocated_bytes(device: str | torch.device = "cpu") -> int:
    """Bytes the allocator serving ``device`` has handed out and not taken back."""
    gc.collect()
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        return int(torch.cuda.memory_allocated(device))
    if _LIBC is None:
        raise RuntimeError("the C library has no mallinfo2() (glibc >= 2.33 needed) to measure CPU memory")
    info = _LIBC.mallinfo2()
    return int(info.uordblks + info.hblkhd)
