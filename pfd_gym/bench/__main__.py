"""``python -m pfd_gym.bench`` is ``pfd-bench``."""

from .cli import main

main()
