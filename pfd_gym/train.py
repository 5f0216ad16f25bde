"""Deprecated: ``pfd-train`` is `pfd_gym.policies.train` (``python -m pfd_gym.policies.train``); this name goes in 0.3.0.

Every name of `pfd_gym.policies.train` is still reachable here, with a
DeprecationWarning when this module is imported.
"""

import warnings

from pfd_gym.policies import train as _train
from pfd_gym.policies.train import *  # noqa: F403
from pfd_gym.policies.train import main

warnings.warn("pfd_gym.train is deprecated (removed in 0.3.0): use pfd_gym.policies.train "
              "(python -m pfd_gym.policies.train, or the pfd-train command)", DeprecationWarning, stacklevel=2)


def __getattr__(name: str):
    """Names ``import *`` leaves out (the old re-exports ``_cut_record``, ``_summarise``) from `pfd_gym.policies.train`."""
    return getattr(_train, name)


if __name__ == "__main__":
    main()
