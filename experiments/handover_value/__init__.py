"""What the monitor's hand-over is worth: uncertainty-triggered hand-over against random hand-overs, same budget.

On a Meta-World shift, how many of a policy's failures a hand-over to the
scripted expert at the monitor's first alarm avoids, how many successes it
loses and how many expert frames it collects, against hand-overs at random
times with the same number of hand-overs, all paired on the same episodes.
The modules: `replay` (the policy alone, the replay check, the outcome
table), `strategies` (the choices read off the table), `stages` (the run and
its cached stages), `report` (Markdown and plot), `cli` (the command).
"""

from .replay import (
    NO_RENDER,
    HandoverOutcome,
    PolicyEpisode,
    ReplayMismatch,
    Scene,
    episode_outcomes,
    frame_digest,
    handover_outcome,
    outcome_table,
    policy_episode,
    run_policy_alone,
    verify_replay,
)
from .report import PLOT_FILE, REPORT_FILE, RESULT_FILE, plot_curves, report
from .stages import DEFAULT_HANDOVER_HOME, HandoverConfig, calibrate, measure, per_episode_rows
from .strategies import (
    STRATEGIES,
    Table,
    alarm_rate_for,
    compare,
    random_episode_choices,
    random_rate_choices,
    summarize,
    sweep,
    uncertainty_choice,
)

__all__ = [
    "DEFAULT_HANDOVER_HOME",
    "NO_RENDER",
    "PLOT_FILE",
    "REPORT_FILE",
    "RESULT_FILE",
    "STRATEGIES",
    "HandoverConfig",
    "HandoverOutcome",
    "PolicyEpisode",
    "ReplayMismatch",
    "Scene",
    "Table",
    "alarm_rate_for",
    "calibrate",
    "compare",
    "episode_outcomes",
    "frame_digest",
    "handover_outcome",
    "measure",
    "outcome_table",
    "per_episode_rows",
    "plot_curves",
    "policy_episode",
    "random_episode_choices",
    "random_rate_choices",
    "report",
    "run_policy_alone",
    "summarize",
    "sweep",
    "uncertainty_choice",
    "verify_replay",
]
