"""Changes to a shared policy that act only in the thread that made them.

The asynchronous monitor (`pfd_gym.monitors.AsyncMonitor`) runs the perturbed
variants of inference t in a worker thread while the caller already runs the
unperturbed pass of inference t+1 on the same modules.  Forward hooks and
patched instance methods are global to a module, so each one made here checks
the current thread: in any other thread the policy computes exactly as if it
were untouched.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Callable

_MISSING = object()
_LOCK = threading.Lock()
# (id(obj), name) -> the dispatcher installed there, while at least one thread patches it
_DISPATCHERS: dict[tuple[int, str], "_Dispatcher"] = {}


class _Dispatcher:
    """Stands in for ``obj.name`` and calls each thread's own replacement, or the original."""

    def __init__(self, obj, name: str):
        self.obj, self.name = obj, name
        self.own = vars(obj).get(name, _MISSING)
        self.original = self.own if self.own is not _MISSING else getattr(type(obj), name).__get__(obj, type(obj))
        self.users = 0
        self.local = threading.local()

    def __call__(self, *args, **kwargs):
        stack = getattr(self.local, "stack", None)
        return (stack[-1] if stack else self.original)(*args, **kwargs)


@contextmanager
def patched_in_thread(obj, name: str, make: Callable[[Callable], Callable]):
    """Replace method ``name`` of ``obj`` by ``make(original)`` for the current thread only.

    Other threads calling ``obj.name`` meanwhile get the original.  Patches
    nest (the innermost wins) and may overlap across threads; the instance
    attribute is put back as it was when the last one exits, even on an
    exception.
    """
    key = (id(obj), name)
    with _LOCK:
        dispatcher = _DISPATCHERS.get(key)
        if dispatcher is None or dispatcher.obj is not obj:
            dispatcher = _DISPATCHERS[key] = _Dispatcher(obj, name)
            setattr(obj, name, dispatcher)
        dispatcher.users += 1
    stack = dispatcher.local.__dict__.setdefault("stack", [])
    stack.append(make(dispatcher.original))
    try:
        yield
    finally:
        stack.pop()
        with _LOCK:
            dispatcher.users -= 1
            if dispatcher.users == 0:
                del _DISPATCHERS[key]
                if dispatcher.own is _MISSING:
                    vars(obj).pop(name, None)
                else:
                    setattr(obj, name, dispatcher.own)


def in_thread(hook: Callable) -> Callable:
    """A forward hook that acts only in the thread that built it (returns None, i.e. no change, elsewhere)."""
    owner = threading.get_ident()

    def gated(module, args, output):
        if threading.get_ident() != owner:
            return None
        return hook(module, args, output)

    return gated
