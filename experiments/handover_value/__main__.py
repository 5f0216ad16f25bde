"""``python -m experiments.handover_value``: the study's command line (`cli.main`)."""

from .cli import main

if __name__ == "__main__":
    main()
