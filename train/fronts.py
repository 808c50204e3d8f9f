"""Fronts of messages against tracking error, and the metrics read off them that a transient cannot game.

A method that trades communication for tracking error is not summarised by one point: sweeping its communication
weight :math:`\\lambda` (or a fixed-period controller's period, a trigger's threshold) traces a **front** of
(error, messages) points. Per task, each method is compared with the **best analytic front**
(:func:`reference_front`: the lower envelope of the points of several analytic methods, e.g. tuned PETM over
:math:`\\lambda`, fixed-period over periods, burst-then-PETM, the dynamic trigger) through

* the **messages saved at matched error** (:func:`messages_saved_at_matched_error`, the headline number): for a
  method's point :math:`(e, m)`,

  .. math:: s = 1 - \\frac{m}{\\hat m(e)},

  where :math:`\\hat m(e)` is the reference front's messages at the same error (:func:`front_messages`); 0 on the
  front, 0.5 at half its messages, negative above it. For a learned method, one saving per **run** (training seed,
  its held-out episodes averaged first, as in :mod:`train.stats`), then their mean with a bootstrap interval over
  runs;
* the **area between the fronts** (:func:`area_between_fronts`): the mean :math:`\\log_{10}` ratio of two fronts'
  messages at matched error over their common error range.

**Log-log interpolation.** Fronts span decades in both axes (a few messages per episode for a loose trigger, every
step for a tight one; errors likewise), and analytic fronts are close to power laws :math:`m = c\\,e^{-a}`: straight
lines in :math:`(\\log e, \\log m)`. Between two front points :math:`(e_j, m_j)`, :math:`(e_{j+1}, m_{j+1})` the
front is therefore interpolated linearly in log-log,

.. math::

    \\log \\hat m(e) = (1 - t)\\log m_j + t \\log m_{j+1}, \\qquad
    t = \\frac{\\log e - \\log e_j}{\\log e_{j+1} - \\log e_j},

which is exact for a power law, whereas a linear chord across a decade-wide gap lies far above a convex front and
would credit a method in the gap with savings it does not have. The interpolation is **never extrapolated**: outside
:math:`[e_{\\min}, e_{\\max}]` of the front, :math:`\\hat m(e)` is NaN and a point there is counted as *outside the
range* (below it: a method more accurate than any analytic point; above it: less accurate), never silently dropped.

**Units.** The metrics are invariant to rescaling either axis (messages per episode or per second, any error unit),
as long as the method and the front use the same one, and the front's points must be the same statistic as the
method's (episode means of the same metric on the same held-out episodes).

All functions are pure: no global state; the bootstrap draws from the generator (or seed) it is given.
Invalid inputs raise :class:`petic_env.errors.ConfigError` (a :class:`ValueError`) whose message starts with the
offending argument's name.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from petic_env.errors import ConfigError
from train.stats import small_sample_factor

__all__ = ["BOOTSTRAP_SEED", "AreaBetweenFronts", "Front", "MatchedSaving", "area_between_fronts", "front_messages",
           "messages_saved_at_matched_error", "pareto_front", "per_run_means", "reference_front",
           "saving_at_matched_error"]

#: the bootstrap's seed when no generator is given (reproducible by default, as :data:`train.stats.BOOTSTRAP_SEED`)
BOOTSTRAP_SEED = 0


# ----------------------------------------------------------------------------------------------- validation
def _vector(x: Any, name: str, *, positive: bool = False) -> np.ndarray:
    """``x`` as a finite, non-negative (``positive``: positive) 1-D float array with at least one element."""
    try:
        a = np.array(x, dtype=float)
    except (TypeError, ValueError) as e:
        raise ConfigError(name, f"expected an array of numbers, got {type(x).__name__} ({e})") from None
    if a.ndim != 1:
        raise ConfigError(name, f"expected a 1-D array, got shape {a.shape}")
    if a.size == 0:
        raise ConfigError(name, "needs at least one point, got an empty array")
    _check_values(a, name, positive)
    return a


def _check_values(a: np.ndarray, name: str, positive: bool) -> None:
    if np.isnan(a).any():
        raise ConfigError(name, f"must not be NaN (at index {int(np.flatnonzero(np.isnan(a).ravel())[0])})")
    if np.isinf(a).any():
        raise ConfigError(name, "must be finite, got an infinite value")
    if (a < 0).any():
        raise ConfigError(name, f"must be non-negative, got {float(a.min())!r}")
    if positive and (a <= 0).any():
        raise ConfigError(name, "must be positive (log-log interpolation), got 0")


def _same_shape(a: np.ndarray, b: np.ndarray, name_a: str, name_b: str) -> None:
    if a.shape != b.shape:
        raise ConfigError(name_b, f"must have the shape of {name_a} {a.shape}, got {b.shape}")


def _check_front(front: Any, name: str, *, positive: bool = True) -> Front:
    if not isinstance(front, Front):
        raise ConfigError(name, f"expected a Front (pareto_front or reference_front), got {type(front).__name__}")
    if positive and (np.any(front.error <= 0) or np.any(front.messages <= 0)):
        raise ConfigError(name, "log-log interpolation needs positive errors and messages (a point with 0 messages, "
                                "no control, cannot be a reference)")
    return front


# ----------------------------------------------------------------------------------------------- fronts
@dataclass(frozen=True, eq=False)
class Front:
    """A front: non-dominated (error, messages) points, error strictly increasing and messages strictly decreasing.

    Attributes
    ----------
    error : ndarray
        ``(k,)``, strictly increasing (read-only).
    messages : ndarray
        ``(k,)``, strictly decreasing (read-only).
    index : ndarray
        ``(k,)`` int: each point's index in the input of :func:`pareto_front`, or in its method's points for
        :func:`reference_front` (e.g. which :math:`\\lambda` of the sweep).
    method : tuple of str or None
        Per point, the method it comes from (:func:`reference_front`); ``None`` for :func:`pareto_front`.
    """

    error: np.ndarray
    messages: np.ndarray
    index: np.ndarray
    method: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        e = _vector(self.error, "front.error")
        m = _vector(self.messages, "front.messages")
        _same_shape(e, m, "front.error", "front.messages")
        idx = np.array(self.index, dtype=np.int64).reshape(-1)
        if idx.shape != e.shape:
            raise ConfigError("front.index", f"must have the shape of front.error {e.shape}, got {idx.shape}")
        if np.any(np.diff(e) <= 0) or np.any(np.diff(m) >= 0):
            raise ConfigError("front", "error must be strictly increasing and messages strictly decreasing "
                                       "(build fronts with pareto_front or reference_front)")
        if self.method is not None and len(self.method) != e.size:
            raise ConfigError("front.method", f"expected {e.size} labels, got {len(self.method)}")
        for a in (e, m, idx):
            a.flags.writeable = False
        object.__setattr__(self, "error", e)
        object.__setattr__(self, "messages", m)
        object.__setattr__(self, "index", idx)
        if self.method is not None:
            object.__setattr__(self, "method", tuple(str(s) for s in self.method))

    def __len__(self) -> int:
        return int(self.error.size)

    @property
    def error_range(self) -> tuple[float, float]:
        """:math:`[e_{\\min}, e_{\\max}]`: where :func:`front_messages` is defined."""
        return float(self.error[0]), float(self.error[-1])


def _pareto_indices(messages: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Indices of the non-dominated points, by increasing error; of equal points, the first."""
    order = np.lexsort((np.arange(error.size), messages, error))  # by error, then messages, then input order
    keep, best = [], math.inf
    for i in order:
        if messages[i] < best:  # strictly fewer messages than every point of no larger error
            keep.append(i)
            best = messages[i]
    return np.array(keep, dtype=np.int64)


def pareto_front(messages: Any, error: Any) -> Front:
    """The non-dominated points of (error, messages) pairs, lower being better for both.

    A point :math:`p` is dominated when another point :math:`q` has
    :math:`e_q \\le e_p` and :math:`m_q \\le m_p` with one inequality strict. The front keeps the others, sorted by
    error, so that

    .. math:: e_0 < e_1 < \\dots < e_{k-1}, \\qquad m_0 > m_1 > \\dots > m_{k-1}.

    **Ties:** of several points with the same error only the one with the fewest messages is kept (the others are
    dominated); of identical points, the first in input order.

    Parameters
    ----------
    messages : array_like
        ``(n,)`` messages per point (e.g. the mean over held-out episodes at one :math:`\\lambda`), finite and
        non-negative.
    error : array_like
        ``(n,)`` tracking error per point, finite and non-negative.

    Returns
    -------
    Front
        The non-dominated points; ``index`` gives their positions in the input.

    Raises
    ------
    ConfigError
        (a :class:`ValueError`) naming ``messages`` or ``error``: not 1-D, empty, of different shapes, NaN,
        infinite or negative.
    """
    m = _vector(messages, "messages")
    e = _vector(error, "error")
    _same_shape(m, e, "messages", "error")
    idx = _pareto_indices(m, e)
    return Front(error=e[idx], messages=m[idx], index=idx)


def _method_points(key: Any, points: Any) -> tuple[np.ndarray, np.ndarray]:
    name = f"points_by_method[{key!r}]"
    if isinstance(points, Front):
        return points.messages, points.error
    if isinstance(points, (str, bytes)) or not isinstance(points, Sequence) or len(points) != 2:
        raise ConfigError(name, f"expected a (messages, error) pair of arrays or a Front, got {type(points).__name__}")
    m = _vector(points[0], f"{name}.messages", positive=True)
    e = _vector(points[1], f"{name}.error", positive=True)
    _same_shape(m, e, f"{name}.messages", f"{name}.error")
    return m, e


def reference_front(points_by_method: Mapping[str, Any]) -> Front:
    """The best analytic front: the lower envelope of the union of several analytic methods' points.

    The points of all methods are pooled and their non-dominated set taken (:func:`pareto_front`): a monotone
    front, messages strictly decreasing in error, read between its points by log-log interpolation
    (:func:`front_messages`, module docstring) and undefined outside its error range. Every pooled point lies on or
    above the interpolated curve: a dominated point :math:`p` has a front point :math:`q` with
    :math:`e_q \\le e_p`, :math:`m_q \\le m_p`, and the curve is non-increasing, so
    :math:`\\hat m(e_p) \\le m_q \\le m_p`.

    Parameters
    ----------
    points_by_method : mapping of str to (array_like, array_like) or Front
        ``{method: (messages, error)}``, e.g. ``{"PETM (tuned)": (m_over_lambda, e_over_lambda), "fixed period":
        (m_over_periods, e_over_periods), ...}``, each a pair of ``(n,)`` arrays of positive numbers (a
        no-control point, 0 messages, cannot be a reference in log-log), or an already built :class:`Front`.

    Returns
    -------
    Front
        ``method`` names each point's method and ``index`` its position in that method's points. A point that
        several methods share is credited to the first in mapping order.

    Raises
    ------
    ConfigError
        (a :class:`ValueError`) naming ``points_by_method`` (not a mapping, empty) or the offending method's
        ``messages`` / ``error`` (shape, NaN, infinite, non-positive).
    """
    if not isinstance(points_by_method, Mapping):
        raise ConfigError("points_by_method", f"expected a mapping {{method: (messages, error)}}, got "
                                              f"{type(points_by_method).__name__}")
    if not points_by_method:
        raise ConfigError("points_by_method", "needs at least one method")
    ms, es, labels, local = [], [], [], []
    for key, pts in points_by_method.items():
        m, e = _method_points(key, pts)
        if isinstance(pts, Front):
            _check_front(pts, f"points_by_method[{key!r}]")
        ms.append(m)
        es.append(e)
        labels += [str(key)] * m.size
        local.append(pts.index if isinstance(pts, Front) else np.arange(m.size))
    m, e, loc = np.concatenate(ms), np.concatenate(es), np.concatenate(local)
    idx = _pareto_indices(m, e)
    return Front(error=e[idx], messages=m[idx], index=loc[idx], method=tuple(labels[i] for i in idx))


def front_messages(front: Front, error: Any) -> np.ndarray:
    """The front's messages at matched error, :math:`\\hat m(e)`, interpolated in log-log, never extrapolated.

    .. math::

        \\hat m(e) = m_j \\left(\\frac{m_{j+1}}{m_j}\\right)^{t}, \\quad
        t = \\frac{\\log e - \\log e_j}{\\log e_{j+1} - \\log e_j}, \\quad e_j \\le e \\le e_{j+1},

    exact at the front's points and for a power law :math:`m = c\\,e^{-a}`; NaN for
    :math:`e \\notin [e_0, e_{k-1}]` (outside the range). A one-point front is defined at its error only.

    Parameters
    ----------
    front : Front
        With positive errors and messages.
    error : array_like
        Errors, any shape, finite and non-negative.

    Returns
    -------
    ndarray
        The shape of ``error``; NaN outside the front's range.

    Raises
    ------
    ConfigError
        Naming ``front`` (not a :class:`Front`, or a non-positive point) or ``error`` (NaN, infinite, negative).
    """
    f = _check_front(front, "front")
    try:
        e = np.array(error, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError("error", f"expected an array of numbers ({exc})") from None
    _check_values(e, "error", positive=False)
    out = np.full(e.shape, np.nan)
    lo, hi = f.error_range
    inside = (e >= lo) & (e <= hi)
    if inside.any():
        x = np.log(e[inside])
        out[inside] = np.exp(np.interp(x, np.log(f.error), np.log(f.messages)))
        # exact at the front's own points (no exp(log(.)) round-off): a method on a front point saves exactly 0
        pos = np.searchsorted(f.error, e[inside])
        pos_c = np.minimum(pos, f.error.size - 1)
        hit = f.error[pos_c] == e[inside]
        vals = out[inside]
        vals[hit] = f.messages[pos_c[hit]]
        out[inside] = vals
    return out


def saving_at_matched_error(messages: Any, error: Any, front: Front) -> np.ndarray:
    """Elementwise messages saved at matched error, :math:`s = 1 - m / \\hat m(e)` (:func:`front_messages`).

    Parameters
    ----------
    messages : array_like
        Messages of each point, finite and non-negative.
    error : array_like
        Its error, the same shape.
    front : Front
        The reference (:func:`reference_front`).

    Returns
    -------
    ndarray
        The savings, the shape of ``messages``: :math:`s \\le 1`, 0 on the front, negative above it; NaN outside
        the front's error range.

    Raises
    ------
    ConfigError
        Naming ``messages``, ``error`` or ``front``.
    """
    m = np.array(messages, dtype=float)
    _check_values(m, "messages", positive=False)
    e = np.array(error, dtype=float)
    _check_values(e, "error", positive=False)
    _same_shape(m, e, "messages", "error")
    return 1.0 - m / front_messages(front, e)


def per_run_means(messages: Any, error: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each run's messages and error, its held-out episodes averaged first (one training seed is one run).

    .. math:: \\bar m_r = \\frac{1}{E}\\sum_{i=1}^{E} m_{r,i}, \\qquad \\bar e_r = \\frac{1}{E}\\sum_{i=1}^{E} e_{r,i}

    Parameters
    ----------
    messages : array_like
        ``(runs, episodes)``, or ``(runs,)`` already averaged; finite and non-negative.
    error : array_like
        The same shape.

    Returns
    -------
    tuple of ndarray
        ``(runs,)`` mean messages and mean errors.

    Raises
    ------
    ConfigError
        Naming ``messages`` or ``error``: not 1- or 2-D, no run or no episode, different shapes, NaN, infinite or
        negative.
    """
    out = []
    for x, name in ((messages, "messages"), (error, "error")):
        try:
            a = np.array(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError(name, f"expected an array of numbers, (runs,) or (runs, episodes) ({exc})") from None
        if a.ndim not in (1, 2):
            raise ConfigError(name, f"expected shape (runs,) or (runs, episodes), got {a.shape}")
        if a.size == 0:
            raise ConfigError(name, f"needs at least one run and one episode, got shape {a.shape}")
        _check_values(a, name, positive=False)
        out.append(a)
    m, e = out
    _same_shape(m, e, "messages", "error")
    if m.ndim == 2:
        m, e = m.mean(axis=1), e.mean(axis=1)
    return m, e


# ----------------------------------------------------------------------------------------------- the headline
@dataclass(frozen=True)
class MatchedSaving:
    """Messages saved at matched error by one method (one :math:`\\lambda`), over its runs.

    Attributes
    ----------
    mean : float
        Mean saving over the runs inside the front's error range; NaN when none is.
    low, high : float
        The interval of ``mean`` (nominal coverage ``size``); NaN with fewer than two runs inside; equal to
        ``mean`` when those runs all agree.
    n_runs : int
        Runs given.
    n_outside : int
        Runs whose mean error is outside the front's range (``n_below + n_above``): not in ``mean``.
    n_below, n_above : int
        Of those, runs more accurate than the front's most accurate point, and less accurate than its least.
    per_run : tuple of float
        Each run's saving, NaN outside the range, in input order.
    size : float
        The interval's nominal coverage.
    reason : str
        Why ``mean`` or the interval is NaN (empty when both are defined).
    """

    mean: float
    low: float
    high: float
    n_runs: int
    n_outside: int
    n_below: int
    n_above: int
    per_run: tuple[float, ...] = field(repr=False)
    size: float = 0.95
    reason: str = ""

    @property
    def n_inside(self) -> int:
        """Runs in ``mean``."""
        return self.n_runs - self.n_outside


def _bootstrap_percentile(x: np.ndarray, reps: int, size: float, rng: np.random.Generator) -> tuple[float, float]:
    """The percentile interval of the mean of ``x`` (:func:`scipy.stats.bootstrap`, resampling ``x``)."""
    from scipy import stats as sps

    kw: dict[str, Any] = ({"rng": rng} if "rng" in inspect.signature(sps.bootstrap).parameters
                          else {"random_state": rng})
    res = sps.bootstrap((x,), np.mean, n_resamples=reps, confidence_level=size, method="percentile",
                        vectorized=True, axis=-1, **kw)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def messages_saved_at_matched_error(messages: Any, error: Any, front: Front, *, reps: int = 2000,
                                    size: float = 0.95, expand: bool = True,
                                    rng: np.random.Generator | int | None = None) -> MatchedSaving:
    """Messages saved at matched error against a front, per run, with a seed-level interval.

    Each run :math:`r` (training seed) is averaged over its held-out episodes first (:func:`per_run_means`), then
    compared with the front at its mean error:

    .. math:: s_r = 1 - \\frac{\\bar m_r}{\\hat m(\\bar e_r)},

    NaN (and counted in ``n_outside``) when :math:`\\bar e_r` is outside the front's range. The summary is the mean
    of the :math:`n` runs inside, :math:`\\bar s = \\frac{1}{n}\\sum_r s_r`, with a percentile bootstrap interval over
    those runs (:func:`scipy.stats.bootstrap`, ``reps`` resamples drawn from ``rng``) whose half-widths are scaled,
    when ``expand``, by :func:`train.stats.small_sample_factor`

    .. math:: c_n = \\sqrt{\\frac{n}{n-1}}\\,\\frac{t_{n-1,(1+\\text{size})/2}}{z_{(1+\\text{size})/2}}

    (1.58 for 5 runs at 95 %: the percentile bootstrap of the mean over a few runs is too narrow, see
    :mod:`train.stats`), then clipped above at 1 (no method saves more than every message). One run inside gives
    no interval (NaN bounds); several runs that all agree (an analytic method repeated) a zero-width one.

    Parameters
    ----------
    messages : array_like
        ``(runs, episodes)`` per-episode messages, or ``(runs,)`` per-run means; an analytic (deterministic) method
        is one run.
    error : array_like
        The same shape: tracking errors.
    front : Front
        The reference (:func:`reference_front`), built from the same statistic (episode means).
    reps : int, optional
        Bootstrap resamples.
    size : float, optional
        The interval's nominal coverage, in (0, 1).
    expand : bool, optional
        Apply the small-sample factor (default); ``False`` gives the plain percentile interval.
    rng : numpy.random.Generator or int or None, optional
        The bootstrap's generator, or a seed for :func:`numpy.random.default_rng`; ``None`` seeds it with
        :data:`BOOTSTRAP_SEED` (reproducible; the global NumPy state is never used).

    Returns
    -------
    MatchedSaving
        Mean, interval, counts (runs outside the range are reported, not silently dropped) and per-run savings.

    Raises
    ------
    ConfigError
        Naming ``messages``, ``error`` (:func:`per_run_means`), ``front``, ``reps``, ``size`` or ``rng``.
    """
    f = _check_front(front, "front")
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ConfigError("reps", f"expected a positive integer, got {reps!r}")
    if not isinstance(size, (float, int)) or isinstance(size, bool) or not 0.0 < float(size) < 1.0:
        raise ConfigError("size", f"expected a coverage in (0, 1), got {size!r}")
    if rng is None:
        gen = np.random.default_rng(BOOTSTRAP_SEED)
    elif isinstance(rng, np.random.Generator):
        gen = rng
    elif isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        gen = np.random.default_rng(int(rng))
    else:
        raise ConfigError("rng", f"expected a numpy.random.Generator or an int seed, got {type(rng).__name__}")
    m, e = per_run_means(messages, error)
    s = 1.0 - m / front_messages(f, e)
    lo_e, hi_e = f.error_range
    n_below, n_above = int(np.sum(e < lo_e)), int(np.sum(e > hi_e))
    inside = s[np.isfinite(s)]
    n = int(inside.size)
    common = {"n_runs": int(s.size), "n_outside": n_below + n_above, "n_below": n_below, "n_above": n_above,
              "per_run": tuple(float(v) for v in s), "size": float(size)}
    if n == 0:
        return MatchedSaving(math.nan, math.nan, math.nan, reason=f"all {s.size} runs are outside the front's error "
                             f"range [{lo_e:.6g}, {hi_e:.6g}] ({n_below} below, {n_above} above)", **common)
    p = float(np.mean(inside))
    if n == 1:
        return MatchedSaving(p, math.nan, math.nan, reason="one run inside the front's range: no interval", **common)
    if np.all(inside == inside[0]):
        return MatchedSaving(p, p, p, **common)
    lo, hi = _bootstrap_percentile(inside, int(reps), float(size), gen)
    if expand:
        c = small_sample_factor(n, float(size))
        lo, hi = p - c * max(p - lo, 0.0), p + c * max(hi - p, 0.0)
    return MatchedSaving(p, lo, min(hi, 1.0), **common)


# ----------------------------------------------------------------------------------------------- area
@dataclass(frozen=True)
class AreaBetweenFronts:
    """The signed area between two fronts in :math:`(\\log_{10} e, \\log_{10} m)` (:func:`area_between_fronts`).

    Attributes
    ----------
    value : float
        The area normalised by the common range's width: the mean :math:`\\log_{10}` ratio of ``front_a``'s
        messages to ``front_b``'s at matched error (negative: ``front_a`` sends fewer); NaN with ``reason``.
    area : float
        The unnormalised signed area, in decades squared.
    error_low, error_high : float
        The common error range (NaN when there is none).
    width : float
        Its width in decades, :math:`\\log_{10}(e_{\\text{high}}/e_{\\text{low}})`.
    reason : str
        Why ``value`` is NaN (empty otherwise).
    """

    value: float
    area: float
    error_low: float
    error_high: float
    width: float
    reason: str = ""

    @property
    def ratio(self) -> float:
        """:math:`10^{\\text{value}}`: the geometric-mean ratio of messages at matched error."""
        return float(10.0 ** self.value)


def area_between_fronts(front_a: Front, front_b: Front) -> AreaBetweenFronts:
    """The signed area between two fronts over their common error range, normalised by its width.

    With :math:`u = \\log_{10} e` and :math:`[u_0, u_1]` the intersection of the fronts' error ranges,

    .. math::

        A = \\int_{u_0}^{u_1} \\left(\\log_{10} \\hat m_a(10^u) - \\log_{10} \\hat m_b(10^u)\\right) du,
        \\qquad \\text{value} = \\frac{A}{u_1 - u_0}
        = \\frac{1}{u_1 - u_0}\\int_{u_0}^{u_1} \\log_{10} \\frac{\\hat m_a}{\\hat m_b}\\, du:

    the mean :math:`\\log_{10}` ratio of messages at matched error, uniform in log error (each decade of error
    weighs the same), independent of the range's width, so comparable across tasks; :math:`\\log_{10} k` for two
    parallel power laws offset by a factor :math:`k`. Both fronts are piecewise linear in these coordinates
    (:func:`front_messages`), so their difference is piecewise linear on the union of their breakpoints and the
    trapezoidal rule over those breakpoints is exact. Antisymmetric: swapping the fronts negates it.

    Parameters
    ----------
    front_a, front_b : Front
        With positive errors and messages (e.g. a method's :func:`pareto_front` over :math:`\\lambda` and the
        :func:`reference_front`).

    Returns
    -------
    AreaBetweenFronts
        NaN ``value`` with a ``reason`` when the ranges do not overlap or share a single error.

    Raises
    ------
    ConfigError
        Naming ``front_a`` or ``front_b`` (not a :class:`Front`, or a non-positive point).
    """
    a = _check_front(front_a, "front_a")
    b = _check_front(front_b, "front_b")
    lo = max(a.error_range[0], b.error_range[0])
    hi = min(a.error_range[1], b.error_range[1])
    if lo > hi:
        return AreaBetweenFronts(math.nan, math.nan, math.nan, math.nan, math.nan,
                                 reason=f"the error ranges [{a.error_range[0]:.6g}, {a.error_range[1]:.6g}] and "
                                        f"[{b.error_range[0]:.6g}, {b.error_range[1]:.6g}] do not overlap")
    if lo == hi:
        return AreaBetweenFronts(math.nan, math.nan, lo, hi, 0.0,
                                 reason=f"the fronts share a single error ({lo:.6g}): no range to average over")
    nodes = np.concatenate([a.error, b.error, [lo, hi]])
    nodes = np.unique(nodes[(nodes >= lo) & (nodes <= hi)])
    diff = np.log10(front_messages(a, nodes)) - np.log10(front_messages(b, nodes))
    u = np.log10(nodes)
    area = float(np.sum(0.5 * (diff[1:] + diff[:-1]) * np.diff(u)))
    width = float(u[-1] - u[0])
    return AreaBetweenFronts(area / width, area, lo, hi, width)
