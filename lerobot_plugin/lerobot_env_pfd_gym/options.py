"""``--monitor ...`` options of lerobot-eval, parsed with draccus like lerobot's own."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import draccus


@dataclass
class MonitorConfig:
    """Settings of ``--monitor``; each is given as ``--monitor.<name>=<value>``."""

    # Monitors to run, comma-separated: pfd, sampling, ace, pca_kmeans, rnd, activation_noise, stac, ensemble,
    # learned. Several score the same episodes.
    type: str = "pfd"
    # PFD's perturbation scale (default: the policy type's preset).
    sigma: float | None = None
    # activation_noise's sigma: the noise's RMS relative to each token's activation RMS (default 0.1).
    noise_sigma: float | None = None
    # K: PFD / activation_noise variants, or Sampling / ACE / STAC samples.
    num_variants: int = 5
    # PFD's rank r.
    rank: int = 64
    # Seed of PFD's factors and of Sampling's extra noise.
    seed: int = 0
    # T_w, inferences in the window.
    window: int = 5
    # How U_t is made from u_t: padded_mean (the paper's window), mean, max, running_mean (the episode so far),
    # cusum (max(0, U_{t-1} + u_t), for a baseline-relative log-ratio).
    aggregate: str = "padded_mean"
    # Score relative to the reference set's successes at the same point of the task: index, index_pooled or
    # embedding, optionally :ratio, :log_ratio (default) or :z (pfd_gym.baseline). Needs --monitor.reference.
    baseline: str | None = None
    # Conformal level for --monitor.calibrate.
    alpha: float = 0.05
    # A calibration record (JSON) whose threshold this run uses (one monitor).
    calibration: str | None = None
    # A threshold given directly instead of a calibration record (one monitor).
    threshold: float | None = None
    # Write a calibration record from this run's successful episodes to this file (one monitor).
    calibrate: str | None = None
    # Directory of a reference set (reference.pt) for ace, pca_kmeans, rnd.
    reference: str | None = None
    # Write this run's successful episodes as a reference set (reference.pt) into this directory.
    record_reference: str | None = None
    # The ensemble's members, comma-separated: other trainings of the policy, as checkpoint directories or
    # shipped names (smolvla_mw4/seed_1002; pfd_gym.policies.checkpoints.ensemble_members). Default: the members
    # shipped for --policy.path when it is a shipped reference policy (smolvla_mw4 has four).
    members: str | None = None
    # Directory of a labelled set (labelled.pt: successful and failed episodes, each with its task) that the
    # learned detector trains on; the tasks this run evaluates are left out of its training (SAFE's protocol).
    labelled: str | None = None
    # Write every episode of this run, success or failure, with its task, as a labelled set (labelled.pt)
    # into this directory.
    record_labelled: str | None = None
    # Tasks the learned detector must not train on besides the ones this run evaluates, comma-separated.
    heldout_tasks: str | None = None
    # End an episode at its first alarm (one monitor and a threshold).
    terminate_on_alarm: bool = False
    # Score off the critical path (--monitor.async=true): the executed chunk comes back at the unmonitored
    # latency and the other variants run in a worker thread; same actions, same scores (pfd, sampling, ace,
    # activation_noise, stac, ensemble).
    # `async` is a Python keyword, so the field is `asynchronous` and --monitor.async is mapped onto it.
    asynchronous: bool = False
    # When the monitor cannot score an inference (its forward raised, its worker failed, the observation holds
    # NaN or inf): "stop" ends the run with the error; "continue" executes the policy's own chunk, logs a warning
    # and records the inference as unscored (NaN score columns, no alarm). The action is the policy's either way.
    on_error: str = "stop"
    # ACE: the env's action scale for delta actions (Meta-World: 0.01, pfd_gym.envs.METAWORLD_ACTION_SCALE);
    # None treats actions as absolute. Delta positions are unnormalised with the policy's processor statistics.
    ace_scale: float | None = 0.01
    # PCA-KMeans sizes.
    n_components: int = 8
    n_clusters: int = 8
    # RND training epochs.
    rnd_epochs: int = 300

    @property
    def names(self) -> list[str]:
        return _split(self.type)

    @property
    def records_inputs(self) -> str | None:
        """The option that keeps every episode's inputs to score after the episodes, if one is given."""
        return "record_reference" if self.record_reference else "record_labelled" if self.record_labelled else None

    @property
    def member_list(self) -> list[str]:
        return _split(self.members)

    @property
    def heldout_list(self) -> list[str]:
        return _split(self.heldout_tasks)


def _split(value: str | None) -> list[str]:
    return [n.strip() for n in (value or "").split(",") if n.strip()]


#: option names that are not field names: `async` is a Python keyword
_ALIASES = {"async": "asynchronous"}
#: options that mean true when given without a value
_FLAGS = ("terminate_on_alarm", "asynchronous")


def split_monitor_args(argv: list[str]) -> tuple[list[str] | None, list[str]]:
    """(the --monitor arguments as draccus arguments, or None; the rest of argv)."""
    mine: list[str] = []
    rest: list[str] = []
    found = False
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--monitor" or arg.startswith("--monitor=") or arg.startswith("--monitor."):
            found = True
            key, eq, value = arg.partition("=")
            field = key[len("--monitor") :].lstrip(".") or "type"
            field = _ALIASES.get(field, field)
            if not eq:
                nxt = argv[i + 1] if i + 1 < len(argv) else None
                if nxt is not None and not nxt.startswith("--"):
                    value, i = nxt, i + 1
                elif field in _FLAGS:
                    value = "true"
                else:
                    value = ""
            mine.append(f"--{field}={value}")
        else:
            rest.append(arg)
        i += 1
    return (mine if found else None), rest


def _refuse(prog: str, message: str) -> None:
    sys.stderr.write(f"{prog}: error: {message}\n")
    sys.exit(2)


def parse_monitor_args(args: list[str], prog: str = "lerobot-eval") -> MonitorConfig:
    cfg = draccus.parse(config_class=MonitorConfig, args=args)
    from pfd_gym.monitors import MONITORS

    unknown = [n for n in cfg.names if n not in MONITORS]
    if unknown or not cfg.names:
        sys.stderr.write(
            f"{prog}: error: --monitor: unknown monitor {', '.join(unknown) or repr(cfg.type)}; "
            f"choose from {', '.join(MONITORS)}\n"
        )
        sys.exit(2)
    if cfg.members and "ensemble" not in cfg.names:
        _refuse(prog, f"--monitor.members is the ensemble's option; --monitor={cfg.type} has no ensemble")
    if (cfg.labelled or cfg.heldout_tasks) and "learned" not in cfg.names:
        option = "labelled" if cfg.labelled else "heldout_tasks"
        _refuse(prog, f"--monitor.{option} is the learned detector's option; --monitor={cfg.type} has no learned")
    if "learned" in cfg.names:
        if not cfg.labelled:
            _refuse(prog, "--monitor learned trains on failed and successful episodes of other tasks: give "
                          "--monitor.labelled=<dir> (make one with --monitor.record_labelled=<dir>, e.g. "
                          "lerobot-eval on other tasks of the suite; every episode is kept with its outcome)")
        if cfg.baseline:
            _refuse(prog, "--monitor.baseline fits on the reference set's successes, which the learned detector "
                          "cannot train on; run learned without --monitor.baseline (its u_t is already P(failure))")
    single_only = [o for o, v in (("calibration", cfg.calibration), ("threshold", cfg.threshold is not None),
                                  ("calibrate", cfg.calibrate),
                                  ("terminate_on_alarm", cfg.terminate_on_alarm)) if v]
    if single_only and len(cfg.names) > 1:
        sys.stderr.write(f"{prog}: error: --monitor.{single_only[0]} works with one monitor, got {cfg.type}\n")
        sys.exit(2)
    if cfg.asynchronous and (len(cfg.names) > 1 or cfg.records_inputs):
        sys.stderr.write(
            f"{prog}: error: --monitor.async scores one monitor while the episodes run; with several "
            f"monitors or --monitor.{cfg.records_inputs or 'record_reference'} the scores are computed after the "
            "episodes anyway\n"
        )
        sys.exit(2)
    if cfg.asynchronous and cfg.names[0] not in ("pfd", "sampling", "ace", "activation_noise", "stac", "ensemble"):
        sys.stderr.write(
            f"{prog}: error: --monitor.async needs pfd, sampling, ace, activation_noise, stac or ensemble, "
            f"got {cfg.type}\n"
        )
        sys.exit(2)
    from pfd_gym.baseline import parse_baseline
    from pfd_gym.scoring import AGGREGATES, check_option

    try:
        check_option("--monitor.aggregate", cfg.aggregate, AGGREGATES)
        if cfg.baseline:
            parse_baseline(cfg.baseline)
    except ValueError as err:
        sys.stderr.write(f"{prog}: error: {err}\n")
        sys.exit(2)
    from pfd_gym.wrapper.tap import ON_ERROR

    if cfg.on_error not in ON_ERROR:
        _refuse(prog, f"--monitor.on_error must be one of {', '.join(ON_ERROR)}, got {cfg.on_error!r}")
    if cfg.calibration and cfg.threshold is not None:
        sys.stderr.write(f"{prog}: error: give --monitor.calibration=<file> or --monitor.threshold=<float>, not both\n")
        sys.exit(2)
    if cfg.terminate_on_alarm and cfg.records_inputs:
        what = "reference" if cfg.record_reference else "labelled"
        sys.stderr.write(
            f"{prog}: error: --monitor.terminate_on_alarm cannot act with --monitor.{cfg.records_inputs}: recording a "
            f"{what} set runs the episodes with a recorder and scores them afterwards, so no alarm is known while "
            f"they run; record the {what} set in a run without terminate_on_alarm\n"
        )
        sys.exit(2)
    if cfg.terminate_on_alarm and not cfg.calibration and cfg.threshold is None:
        sys.stderr.write(
            f"{prog}: error: --monitor.terminate_on_alarm needs --monitor.calibration=<file> "
            f"or --monitor.threshold=<float>\n"
        )
        sys.exit(2)
    return cfg
