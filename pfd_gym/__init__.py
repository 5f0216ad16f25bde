"""pfd-gym: perturbation-based failure detection for robot policies, as a Gymnasium wrapper."""

from .calibration import CalibrationRecord, conformal_threshold
from .monitors import PFD, Monitor
from .wrapper import PFDMonitorVectorWrapper, PFDMonitorWrapper

__version__ = "0.2.0"

__all__ = ["PFD", "CalibrationRecord", "Monitor", "PFDMonitorVectorWrapper", "PFDMonitorWrapper", "conformal_threshold"]
