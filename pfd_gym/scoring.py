"""Raw and windowed uncertainty scores (docs/method.md, items 5-7, and their options).

Every function takes numpy arrays or torch tensors and returns the same kind.
"""

from __future__ import annotations

import math

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


#: what a variance score compares (``reduce``); the first is the paper's (docs/method.md, item 5)
REDUCTIONS = ("mean", "normalized", "position")
#: how raw scores become U_t (``aggregate``); the first is the paper's (docs/method.md, item 6)
AGGREGATES = ("padded_mean", "mean", "max", "running_mean", "cusum")
#: the action dimensions ``reduce="position"`` keeps: Meta-World's end-effector deltas (x, y, z), not the gripper
POSITION_DIMS = (0, 1, 2)


def check_option(name: str, value, valid: tuple[str, ...]) -> str:
    """``value`` if it is one of ``valid``, else a ``ValueError`` that lists them."""
    if not isinstance(value, str) or value not in valid:
        raise ValueError(f"{name} must be one of {', '.join(repr(v) for v in valid)}; got {value!r}")
    return value


def check_position_dims(position_dims, num_dims: int | None = None) -> tuple[int, ...]:
    """``position_dims`` as a tuple of distinct indices (in ``range(num_dims)`` when given), else ``ValueError``."""
    try:
        dims = tuple(int(j) for j in position_dims)
    except (TypeError, ValueError):
        raise ValueError(f"position_dims must be a sequence of action dim indices, got {position_dims!r}") from None
    bound = num_dims if num_dims is not None else float("inf")
    if not dims or len(set(dims)) != len(dims) or not all(0 <= j < bound for j in dims):
        where = f" of the {num_dims} action dims" if num_dims is not None else ""
        raise ValueError(f"position_dims must be distinct indices{where}, got {list(position_dims)}")
    return dims


def chunk_variance(chunks: ArrayLike, reduce: str = "mean", spread=None, position_dims=POSITION_DIMS) -> ArrayLike:
    """Raw score u_t of K action chunks.

    ``chunks`` has shape (K, B, H, d): K variants (or samples), B batch
    entries, horizon H, action dimension d.  Returns u of shape (B,), from the
    population variance over K (divide by K) of every (h, j):

    - ``reduce="mean"`` (the paper): ``u = mean over (h, j) of Var_k[a_hj]``;
    - ``"normalized"``: ``u = mean over (h, j) of Var_k[a_hj] / spread_j``,
      ``spread`` (d,) the reference set's per-dimension action variance
      (:func:`action_spread`), so that every dimension counts in units of its
      own range; u is then unchanged by any per-dimension affine map of the
      action space (the policy's normalisation included);
    - ``"position"``: ``u = mean over (h, j in position_dims) of Var_k[a_hj]``.

    Example: two variants that disagree by 2 on one of two action dims:
        >>> import numpy as np
        >>> chunks = np.zeros((2, 1, 1, 2)); chunks[1, 0, 0, 0] = 2.0
        >>> chunk_variance(chunks)  # Var_k = 1 on that dim, 0 on the other
        array([0.5])
        >>> chunk_variance(chunks, "normalized", spread=[4.0, 1.0])  # (1/4 + 0/1) / 2
        array([0.125])
        >>> chunk_variance(chunks, "position", position_dims=[1])  # the other dim only
        array([0.])
    """
    check_option("reduce", reduce, REDUCTIONS)
    if chunks.ndim != 4:
        raise ValueError(
            f"chunk_variance expects chunks of shape (K, B, H, d), got shape {tuple(chunks.shape)}"
        )
    d = chunks.shape[-1]
    torch_in = isinstance(chunks, torch.Tensor)
    var = chunks.var(dim=0, correction=0) if torch_in else np.asarray(chunks).var(axis=0, ddof=0)  # (B, H, d)
    if reduce == "normalized":
        if spread is None:
            raise ValueError("reduce='normalized' needs spread, the reference set's per-dimension action variance")
        s = np.asarray(spread, dtype=float).ravel()
        if s.shape != (d,) or not (np.isfinite(s) & (s > 0)).all():
            raise ValueError(f"spread must be {d} positive finite numbers (one per action dim), got {s.tolist()}")
        var = var / (torch.as_tensor(s, dtype=var.dtype, device=var.device) if torch_in else s)
    elif reduce == "position":
        var = var[..., list(check_position_dims(position_dims, d))]
    return var.mean(dim=(-2, -1)) if torch_in else var.mean(axis=(-2, -1))


def action_spread(actions: ArrayLike) -> np.ndarray:
    """Per-dimension variance of actions (..., d), all leading axes pooled: ``reduce="normalized"``'s spread.

    ``actions`` are the executed chunks of a reference set, (inferences, H, d)
    or any (..., d): every inference and horizon step counts once.  The
    population variance per dimension; a dimension that does not vary takes
    the largest variance of the others (as ACE's cell size does), so that it
    neither divides by zero nor dominates.  Raises ``ValueError`` when no
    dimension varies or a value is not finite.

    Example: a position dim in [-1, 1] and a gripper that is always closed:
        >>> action_spread(np.array([[-1.0, 1.0], [1.0, 1.0]]))
        array([1., 1.])
        >>> action_spread(np.array([[-1.0, 0.0], [1.0, 4.0]]))
        array([1., 4.])
    """
    a = actions.detach().cpu().double().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions, float)
    if a.ndim < 1 or a.size == 0:
        raise ValueError(f"actions must have shape (..., d) with at least one action, got {a.shape}")
    flat = a.reshape(-1, a.shape[-1])
    if not np.isfinite(flat).all():
        raise ValueError("the reference actions are not all finite")
    var = flat.var(axis=0)
    if not (var > 0).any():
        raise ValueError("the reference actions do not vary along any dimension; there is no spread to normalise by")
    return np.where(var > 0, var, var.max())


def sliding_window(u: ArrayLike, window: int = 5, aggregate: str = "padded_mean") -> ArrayLike:
    """Windowed score U_t from the raw scores u_tau, tau in [max(1, t-T_w+1), t] (T_w = ``window``).

    - ``aggregate="padded_mean"`` (the paper): ``U_t = (1/T_w) * sum of u_tau``;
      the start is zero-padded: it divides by T_w even when fewer than T_w
      raw scores exist yet;
    - ``"mean"``: the mean of the u_tau that exist, ``sum / min(t, T_w)``;
    - ``"max"``: ``U_t = max of u_tau`` (max pooling).  Then U_max = max_t u_t
      and the first alarm is the first u_t above the threshold, whatever T_w;
    - ``"running_mean"``: ``U_t = (1/t) * sum of u_1..u_t``, the mean of every
      raw score so far, whatever T_w (for baseline-relative scores, whose
      evidence accumulates over the episode: `pfd_gym.baseline`);
    - ``"cusum"``: ``U_t = max(0, U_{t-1} + u_t)``, ``U_0 = 0``, whatever T_w:
      Page's CUSUM with no drift term, the evidence summed since it last fell
      to zero.  Meant for a baseline-relative log-ratio (about zero on
      successes at every point of the task); on a raw u >= 0 it is the
      running sum and grows with the episode's length.

    Example:
        >>> sliding_window(np.array([1.0, 1.0, 1.0, 4.0]), window=2)
        array([0.5, 1. , 1. , 2.5])
        >>> sliding_window(np.array([1.0, 1.0, 1.0, 4.0]), window=2, aggregate="mean")
        array([1. , 1. , 1. , 2.5])
        >>> sliding_window(np.array([3.0, 1.0, 1.0, 4.0]), window=2, aggregate="max")
        array([3., 3., 1., 4.])
        >>> sliding_window(np.array([3.0, 1.0, 2.0, 6.0]), window=2, aggregate="running_mean")
        array([3., 2., 2., 3.])
        >>> sliding_window(np.array([1.0, -3.0, 2.0, 0.5]), window=2, aggregate="cusum")
        array([1. , 0. , 2. , 2.5])
    """
    check_option("aggregate", aggregate, AGGREGATES)
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if u.ndim != 1:
        raise ValueError(f"sliding_window expects a 1-D sequence of raw scores, got shape {tuple(u.shape)}")
    if not isinstance(u, torch.Tensor) and np.isnan(np.asarray(u, dtype=float)).any():
        # unscored inferences (NaN): RunningWindow's rule, the same values as the live wrappers
        w = RunningWindow(window, aggregate)
        return np.array([w.push(x) for x in np.asarray(u, dtype=float)])
    if aggregate == "cusum":
        # Lindley's recursion in closed form: S_t = C_t - min(0, C_1, ..., C_t), C the cumulative sum
        if isinstance(u, torch.Tensor):
            c = torch.cumsum(u, dim=0)
            return c - torch.cummin(c, dim=0).values.clamp(max=0) if len(c) else c
        c = np.cumsum(np.asarray(u, dtype=float))
        return c - np.minimum.accumulate(np.minimum(c, 0.0)) if len(c) else c
    if aggregate == "running_mean":
        window = max(len(u), 1)  # the mean of the u_tau that exist, over the whole episode so far
        aggregate = "mean"
    if isinstance(u, torch.Tensor):
        if aggregate == "max":
            if not len(u):
                return u.clone()
            padded = torch.cat([torch.full((window - 1,), -torch.inf, dtype=u.dtype, device=u.device), u])
            return padded.unfold(0, window, 1).amax(dim=-1)
        c = torch.cumsum(u, dim=0)
        lagged = torch.cat([torch.zeros(window, dtype=c.dtype, device=c.device), c])[: len(c)]
        count = torch.arange(1, len(c) + 1, device=c.device).clamp(max=window) if aggregate == "mean" else window
        return (c - lagged) / count
    u = np.asarray(u, dtype=float)
    if aggregate == "max":
        if not len(u):
            return u.copy()
        padded = np.concatenate([np.full(window - 1, -np.inf), u])
        return np.lib.stride_tricks.sliding_window_view(padded, window).max(axis=-1)
    c = np.cumsum(u)
    lagged = np.concatenate([np.zeros(window), c])[: len(c)]
    count = np.minimum(np.arange(1, len(c) + 1), window) if aggregate == "mean" else window
    return (c - lagged) / count


class RunningWindow:
    """Online form of :func:`sliding_window` for one stream of raw scores.

    ``push(u_t)`` returns U_t; ``trace`` holds every U_t since the last
    ``reset()``.  It agrees with ``sliding_window(raw, window, aggregate)`` on
    the whole sequence, for every ``aggregate``.
    """

    def __init__(self, window: int = 5, aggregate: str = "padded_mean"):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self.aggregate = check_option("aggregate", aggregate, AGGREGATES)
        self.reset()

    def reset(self) -> None:
        self.raw: list[float] = []
        self.trace: list[float] = []

    def push(self, u: float) -> float:
        """U_t after u_t. An unscored inference (u_t NaN, the monitor failed on it) has U_t NaN, so no alarm,
        and the later U_t leave it out: the window's scored values only (``padded_mean`` still divides by
        T_w), and ``cusum`` goes on from the last U_t it had."""
        u = float(u)
        self.raw.append(u)
        if math.isnan(u):
            self.trace.append(math.nan)
            return math.nan
        if self.aggregate == "cusum":
            previous = next((x for x in reversed(self.trace) if not math.isnan(x)), 0.0)
            value = max(0.0, previous + u)
            self.trace.append(value)
            return value
        last = self.raw if self.aggregate == "running_mean" else self.raw[-self.window :]
        last = [x for x in last if not math.isnan(x)]
        if self.aggregate == "max":
            value = max(last)
        else:
            value = sum(last) / (self.window if self.aggregate == "padded_mean" else len(last))
        self.trace.append(value)
        return value

    @property
    def max(self) -> float:
        """U_max of the stream so far, over the scored inferences (NaN before the first)."""
        return nanmax(self.trace)


def nanmax(values) -> float:
    """The largest value that is not NaN (NaN when there is none): U_max over the scored inferences."""
    finite = [float(x) for x in values if not math.isnan(float(x))]
    return max(finite) if finite else math.nan


#: ACE's grid for one horizon step starts this fraction of the K points' spread below their
#: minimum (FIPER's ``_entropy_endpoints``, repeated in UQ-VLA: a 1% buffer on either side)
ACE_GRID_BUFFER = 0.01


def ace_cell_size(points: ArrayLike, cell_fraction: float = 0.03) -> np.ndarray:
    """ACE's cell size per axis from every reference-set prediction (FIPER, UQ-VLA).

    ``points`` (..., axes) are the binned points of every prediction of the
    reference set (all rollouts, inferences, samples and horizon steps); the
    cell along an axis is ``cell_fraction`` x their range (max - min) on it.
    An axis on which they do not vary takes the largest range of the others,
    as FIPER does.  Raises ``ValueError`` when no axis varies.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    if pts.ndim < 1 or pts.shape[-1] < 1 or pts.size == 0:
        raise ValueError(f"points must have shape (..., axes) with at least one point, got {pts.shape}")
    if not cell_fraction > 0:
        raise ValueError(f"cell_fraction must be > 0, got {cell_fraction}")
    flat = pts.reshape(-1, pts.shape[-1])
    ranges = flat.max(axis=0) - flat.min(axis=0)
    if not np.isfinite(ranges).all():
        raise ValueError(f"the reference points are not all finite (ranges {ranges})")
    if not (ranges > 0).any():
        raise ValueError("the reference predictions do not vary along any axis; cannot size ACE's grid")
    ranges = np.where(ranges > 0, ranges, ranges.max())
    return float(cell_fraction) * ranges


def action_conditional_entropy(points: ArrayLike, cell_size) -> np.ndarray:
    """ACE (FIPER): mean over horizon steps of the base-2 entropy of K points on a grid.

    ``points`` is (K, B, H, axes): the K sampled chunks' binned points.  For
    each entry and horizon step the grid along each axis starts 1% of that
    step's spread (max - min over the K points) below the step's minimum
    (FIPER's buffer) and has cells of ``cell_size``; the K points are binned
    and the Shannon entropy of the counts is taken.  Returns (B,) in bits: 0
    when all points share a cell, log2(m) when they fall evenly into m cells.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    if pts.ndim != 4:
        raise ValueError(f"points must have shape (K, B, H, axes), got {pts.shape}")
    cell = np.asarray(cell_size, dtype=float)
    if cell.shape != (pts.shape[-1],) or not (cell > 0).all():
        raise ValueError(f"cell_size must be {pts.shape[-1]} positive numbers, got {cell_size}")
    K, B, H, _ = pts.shape
    lo, hi = pts.min(axis=0), pts.max(axis=0)  # (B, H, axes)
    start = lo - ACE_GRID_BUFFER * (hi - lo)
    cells = np.floor((pts - start) / cell).astype(np.int64)  # (K, B, H, axes)
    out = np.zeros(B)
    for b in range(B):
        total = 0.0
        for h in range(H):
            _, counts = np.unique(cells[:, b, h], axis=0, return_counts=True)
            prob = counts / K
            total += float(-(prob * np.log2(prob)).sum())
        out[b] = total / H
    return out


def temporal_mmd(previous: torch.Tensor, current: torch.Tensor, shift: int, gamma: float | str = "median",
                 dims=None) -> torch.Tensor:
    """STAC's raw score (Sentinel, Agia et al. 2024): MMD^2 between two inferences' samples of the same steps.

    ``previous`` and ``current`` are the K samples of two consecutive inferences, (K, H, d) each;
    ``shift`` actions were executed between them, so ``previous[:, shift:]`` and ``current[:, :H-shift]``
    predict the same H - shift steps. Each sample's overlap (restricted to the action dims ``dims``,
    all by default) is one flattened point; the score is the biased (V-statistic) squared MMD

        MMD^2 = mean_ij k(x_i, x_j) + mean_ij k(y_i, y_j) - 2 mean_ij k(x_i, y_j),  k(a, b) = exp(-gamma |a - b|^2)

    with ``gamma`` a number or ``"median"``: 1 / (2 m), m the median of the nonzero squared distances
    between the 2K pooled points (0 when all points coincide). Computed in float64.

    Example: the same K samples twice give 0; two far-apart sets give close to 2 (each set's own
    kernel mean is 1, the cross term about 0):
        >>> import torch
        >>> a = torch.zeros(3, 4, 1); a[1] += 0.1; a[2] -= 0.1
        >>> float(temporal_mmd(a, a, shift=1))
        0.0
        >>> round(float(temporal_mmd(a, a + 10.0, shift=1, gamma=1.0)), 6)
        1.923471
    """
    if previous.ndim != 3 or previous.shape != current.shape:
        raise ValueError(f"temporal_mmd expects two (K, H, d) sample sets of one shape, got "
                         f"{tuple(previous.shape)} and {tuple(current.shape)}")
    K, H, d = current.shape
    if not 1 <= shift < H:
        raise ValueError(f"shift must be in [1, H) so that the two inferences overlap (H = {H}), got {shift}")
    keep = list(range(d)) if dims is None else list(dims)
    x = previous[:, shift:, keep].reshape(K, -1).double()
    y = current[:, : H - shift, keep].reshape(K, -1).double()
    z = torch.cat([x, y])
    sq = torch.cdist(z, z).pow(2)
    if isinstance(gamma, str):
        if gamma != "median":
            raise ValueError(f"gamma must be a number or 'median', got {gamma!r}")
        nonzero = sq[sq > 0]
        if nonzero.numel() == 0:
            return torch.zeros((), dtype=torch.float64)
        gamma = 1.0 / (2.0 * float(nonzero.median()))
    k = torch.exp(-float(gamma) * sq)
    return k[:K, :K].mean() + k[K:, K:].mean() - 2.0 * k[:K, K:].mean()
