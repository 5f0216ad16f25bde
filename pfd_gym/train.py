"""``pfd-train`` lives in `pfd_gym.policies.train`; this name is kept for ``python -m pfd_gym.train`` and old imports.

tests/test_train.py imports from here and runs ``-m pfd_gym.train``; once it
uses `pfd_gym.policies.train`, this module can go.
"""

from pfd_gym.policies.train import *  # noqa: F403
from pfd_gym.policies.train import _cut_record, _summarise, main  # noqa: F401

if __name__ == "__main__":
    main()
