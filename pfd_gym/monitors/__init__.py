"""Runtime failure monitors behind one interface."""

from .base import Monitor, describe_policy
from .pfd import PFD

__all__ = ["PFD", "Monitor", "describe_policy"]
