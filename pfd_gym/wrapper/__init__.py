"""The Gymnasium face of pfd-gym."""

from .single import PFDMonitorWrapper
from .vector import PFDMonitorVectorWrapper

__all__ = ["PFDMonitorVectorWrapper", "PFDMonitorWrapper"]
