"""train/fronts.py against analytic oracles: Pareto fronts of hand-made points, power-law fronts (exact in log-log),
savings of points placed on, below and outside a front, the area between parallel power laws, the coverage of the
seed-level interval, property tests and the argument named by every validation error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from fuzzing import fuzz_settings  # tests/ is on sys.path
from hypothesis import given
from hypothesis import strategies as st

from petic_env.errors import ConfigError
from train import fronts
from train.fronts import Front

#: the oracle front: the power law m = C e^{-A}, sampled at errors spanning three decades
C, A = 50.0, 0.8
NODES = np.array([1e-2, 3e-2, 1e-1, 1.0, 10.0])


def power_law(e: Any, c: float = C, a: float = A) -> np.ndarray:
    return c * np.asarray(e, float) ** (-a)


def law_front(c: float = C, a: float = A, nodes: np.ndarray = NODES) -> Front:
    return fronts.pareto_front(power_law(nodes, c, a), nodes)


# ---------------------------------------------------------------------------------------------- pareto front
def test_pareto_front_removes_dominated_points_and_resolves_ties() -> None:
    #            0     1     2     3     4     5     6     7
    messages = [10.0, 8.0, 12.0, 8.0, 5.0, 5.0, 2.0, 2.0]
    error = [1.0, 2.0, 0.5, 3.0, 2.0, 4.0, 5.0, 5.0]
    # 1 (8 @ 2) is dominated by 4 (5 @ 2: same error, fewer messages), 3 by 4, 5 by 4 (same messages, larger
    # error); 6 and 7 are identical: the first is kept
    f = fronts.pareto_front(messages, error)
    np.testing.assert_array_equal(f.error, [0.5, 1.0, 2.0, 5.0])
    np.testing.assert_array_equal(f.messages, [12.0, 10.0, 5.0, 2.0])
    np.testing.assert_array_equal(f.index, [2, 0, 4, 6])
    assert f.method is None and len(f) == 4 and f.error_range == (0.5, 5.0)
    with pytest.raises(ValueError):  # read-only
        f.error[0] = 0.0
    # a single point, and all points equal
    one = fronts.pareto_front([3.0], [0.2])
    assert one.messages.tolist() == [3.0] and one.index.tolist() == [0]
    same = fronts.pareto_front([1.0, 1.0, 1.0], [2.0, 2.0, 2.0])
    assert same.index.tolist() == [0]


def test_reference_front_is_the_lower_envelope_of_several_methods() -> None:
    petm = (power_law([0.01, 0.1, 1.0]), [0.01, 0.1, 1.0])
    periodic = ([10.0, 200.0, 3000.0], [2.0, 0.05, 0.001])  # 200 @ 0.05 dominates PETM's 315 @ 0.1
    burst = ([400.0, 600.0], [0.02, 0.02])  # a tie in error: 600 @ 0.02 is dominated by 400 @ 0.02
    f = fronts.reference_front({"PETM": petm, "fixed period": periodic, "burst": burst})
    pooled = [(m, e, k, i) for k, (ms, es) in {"PETM": petm, "fixed period": periodic, "burst": burst}.items()
              for i, (m, e) in enumerate(zip(ms, es, strict=True))]
    # oracle: brute-force non-domination
    expect = sorted((e, m, k, i) for m, e, k, i in pooled
                    if not any(m2 <= m and e2 <= e and (m2 < m or e2 < e) for m2, e2, _, _ in pooled))
    assert list(zip(f.error, f.messages, f.method, f.index, strict=True)) == [tuple(x) for x in expect]
    assert f.method == ("fixed period", "PETM", "burst", "fixed period", "PETM", "fixed period")
    # every pooled point is on or above the interpolated envelope (inside its range)
    for m, e, _, _ in pooled:
        assert fronts.front_messages(f, e) <= m * (1 + 1e-12)
    # a Front is accepted as a method's points; the labels and local indices survive
    g = fronts.reference_front({"PETM": fronts.pareto_front(*petm), "x": ([1.0], [50.0])})
    assert g.method == ("PETM", "PETM", "PETM", "x") and g.index.tolist() == [0, 1, 2, 0]


def test_interpolation_is_exact_in_log_log_for_a_power_law_and_never_extrapolates() -> None:
    f = law_front()
    # intermediate points, geometric and arbitrary, across every segment
    e = np.array([1.5e-2, 2e-2, 5e-2, 0.3, 0.5, 2.0, 7.0, 9.999])
    np.testing.assert_allclose(fronts.front_messages(f, e), power_law(e), rtol=1e-12)
    # exact (bitwise) at the front's own points
    np.testing.assert_array_equal(fronts.front_messages(f, NODES), f.messages)
    # outside the range: NaN, on both sides, whatever the shape of the input
    out = fronts.front_messages(f, [[0.0, 9.9e-3], [10.0 + 1e-9, 1e3]])
    assert out.shape == (2, 2) and np.isnan(out).all()
    # a one-point front is defined at its error only
    one = fronts.pareto_front([4.0], [0.5])
    r = fronts.front_messages(one, [0.5, 0.49, 0.51])
    assert r[0] == 4.0 and np.isnan(r[1:]).all()


def test_savings_on_below_and_outside_the_front() -> None:
    f = law_front()
    e = np.array([0.01, 0.02, 0.5, 10.0])
    on = fronts.front_messages(f, e)  # on the front: at its points and between them
    assert np.all(fronts.saving_at_matched_error(on, e, f) == 0.0)  # exactly 0
    assert np.all(fronts.saving_at_matched_error(0.5 * on, e, f) == 0.5)  # half the messages: exactly 0.5
    assert np.all(fronts.saving_at_matched_error(f.messages, f.error, f) == 0.0)  # the front's own points
    # the power law itself, between the front's points: 0 and 0.5 up to round-off only
    np.testing.assert_allclose(fronts.saving_at_matched_error(power_law(e), e, f), 0.0, atol=1e-12)
    np.testing.assert_allclose(fronts.saving_at_matched_error(0.5 * power_law(e), e, f), 0.5, rtol=1e-12)
    np.testing.assert_allclose(fronts.saving_at_matched_error(2.0 * power_law(e), e, f), -1.0, rtol=1e-12)
    assert np.all(fronts.saving_at_matched_error(np.zeros(4), e, f) == 1.0)  # no message: saves all
    s = fronts.saving_at_matched_error([1.0, 1.0], [1e-3, 20.0], f)
    assert np.isnan(s).all()
    # the summary of a deterministic method (one run) at half the front's messages
    r = fronts.messages_saved_at_matched_error([0.5 * power_law(0.3)], [0.3], f)
    assert r.mean == 0.5 and math.isnan(r.low) and math.isnan(r.high) and r.n_outside == 0 and "one run" in r.reason
    # identical runs: a zero-width interval
    r = fronts.messages_saved_at_matched_error(np.full(4, 0.5 * power_law(0.3)), np.full(4, 0.3), f)
    assert (r.mean, r.low, r.high) == (0.5, 0.5, 0.5) and r.reason == ""


def test_runs_outside_the_range_are_counted_not_dropped_silently() -> None:
    f = law_front()
    e = np.array([1e-3, 0.1, 0.1, 0.1, 50.0, 100.0])  # one below the range, two above
    k = np.array([1.0, 0.6, 0.7, 0.8, 1.0, 1.0])
    r = fronts.messages_saved_at_matched_error(k * power_law(e), e, f, reps=200, rng=1)
    assert (r.n_runs, r.n_outside, r.n_below, r.n_above, r.n_inside) == (6, 3, 1, 2, 3)
    assert np.isnan([r.per_run[i] for i in (0, 4, 5)]).all()
    np.testing.assert_allclose([r.per_run[i] for i in (1, 2, 3)], [0.4, 0.3, 0.2], rtol=1e-12)
    assert r.mean == pytest.approx(0.3) and r.low < 0.3 < r.high <= 1.0
    none = fronts.messages_saved_at_matched_error([1.0, 1.0], [1e-4, 1e4], f)
    assert math.isnan(none.mean) and none.n_outside == 2 and "outside" in none.reason


def test_episodes_are_averaged_within_each_run_first() -> None:
    f = law_front()
    # run 0: episodes at errors 0.05 and 0.15 (mean 0.1), messages whose mean is 0.5 * m(0.1)
    m0 = 0.5 * power_law(0.1)
    messages = np.array([[m0 - 1.0, m0 + 1.0], [m0, m0]])
    error = np.array([[0.05, 0.15], [0.1, 0.1]])
    mm, ee = fronts.per_run_means(messages, error)
    np.testing.assert_allclose(mm, [m0, m0])
    np.testing.assert_allclose(ee, [0.1, 0.1])
    r = fronts.messages_saved_at_matched_error(messages, error, f)
    np.testing.assert_allclose(r.per_run, [0.5, 0.5], rtol=1e-12)
    assert r.n_runs == 2


def test_the_bootstrap_is_seeded_and_leaves_the_global_state_alone() -> None:
    f = law_front()
    rng = np.random.default_rng(5)
    e = rng.uniform(0.02, 5.0, 6)
    m = (1 - rng.normal(0.3, 0.1, 6)) * power_law(e)
    before = np.random.get_state()  # noqa: NPY002 (read only)
    a = fronts.messages_saved_at_matched_error(m, e, f, reps=300, rng=7)
    after = np.random.get_state()  # noqa: NPY002
    assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
    b = fronts.messages_saved_at_matched_error(m, e, f, reps=300, rng=np.random.default_rng(7))
    assert (a.low, a.high) == (b.low, b.high)
    assert fronts.messages_saved_at_matched_error(m, e, f, reps=300) == fronts.messages_saved_at_matched_error(
        m, e, f, reps=300, rng=fronts.BOOTSTRAP_SEED)
    # the small-sample expansion: the plain percentile half-widths times c_6
    from train.stats import small_sample_factor

    plain = fronts.messages_saved_at_matched_error(m, e, f, reps=300, rng=7, expand=False)
    c = small_sample_factor(6)
    assert (a.mean - a.low, a.high - a.mean) == pytest.approx((c * (plain.mean - plain.low),
                                                               c * (plain.high - plain.mean)))


# ---------------------------------------------------------------------------------------------- area
def test_area_between_parallel_power_laws_is_log10_of_their_ratio() -> None:
    k = 3.7
    b = law_front()
    a = law_front(c=k * C, nodes=np.array([0.05, 0.2, 0.7, 3.0, 40.0]))  # other breakpoints, range [0.05, 40]
    r = fronts.area_between_fronts(a, b)
    assert r.value == pytest.approx(math.log10(k), rel=1e-12)
    assert (r.error_low, r.error_high) == (0.05, 10.0)
    assert r.width == pytest.approx(math.log10(10.0 / 0.05)) and r.area == pytest.approx(r.value * r.width)
    assert r.ratio == pytest.approx(k) and r.reason == ""
    assert fronts.area_between_fronts(b, a).value == pytest.approx(-math.log10(k), rel=1e-12)
    assert fronts.area_between_fronts(b, b).value == 0.0


def test_area_between_fronts_of_different_slopes_matches_the_integral() -> None:
    # log10 ratio = log10(c1/c2) + (a2 - a1) u, averaged over u in [-2, 1] (errors 0.01 to 10)
    a = law_front(c=10.0, a=0.5)
    b = law_front(c=20.0, a=1.0)
    u0, u1 = -2.0, 1.0
    expect = math.log10(10.0 / 20.0) + 0.5 * 0.5 * (u0 + u1)
    assert fronts.area_between_fronts(a, b).value == pytest.approx(expect, rel=1e-12)


def test_area_is_nan_with_a_reason_without_a_common_range() -> None:
    a = fronts.pareto_front([10.0, 1.0], [0.01, 0.1])
    b = fronts.pareto_front([10.0, 1.0], [1.0, 10.0])
    r = fronts.area_between_fronts(a, b)
    assert math.isnan(r.value) and "do not overlap" in r.reason
    touch = fronts.pareto_front([10.0, 1.0], [0.1, 1.0])
    r = fronts.area_between_fronts(a, touch)
    assert math.isnan(r.value) and "single error" in r.reason and r.error_low == r.error_high == 0.1


# ---------------------------------------------------------------------------------------------- coverage
#: the synthetic experiment: RUNS training runs whose true savings are drawn from N(MU, LEVEL_SD^2), EPISODES
#: held-out episodes each, episode errors log-normal around the run's error, episode messages
#: m_front(run's mean error) * (1 - level) * exp(N(-EPISODE_SD^2 / 2, EPISODE_SD^2)) (log-normal noise of mean 1):
#: each run's expected saving is its level, and the expected saving of a new run is MU exactly
RUNS, EPISODES, MU, LEVEL_SD, EPISODE_SD = 5, 20, 0.3, 0.1, 0.2
#: nominal coverage, the coverage that must be reached, independent repeats and resamples per interval
NOMINAL, REQUIRED, REPEATS, REPS = 0.95, 0.90, 200, 1000


def _coverage_bound(nominal: float = NOMINAL, repeats: int = REPEATS, z: float = 3.0) -> float:
    """The pass bound of the coverage check.

    An interval that covers with probability ``nominal`` hits the truth in ``K ~ Binomial(R, nominal)`` of ``R``
    independent repeats: the observed coverage ``K / R`` has standard error ``se = sqrt(nominal (1 - nominal) /
    R)``, 0.01541 for ``R = 200``. The bound is ``nominal - z se`` with ``z = 3`` (a correct interval fails with
    probability about 0.1 %, the normal approximation's one-sided 3-sigma tail): ``0.95 - 3 * 0.01541 = 0.9038``,
    at least the required 0.90 (so the check fails any interval covering less than 90 %, give or take the same
    noise).
    """
    return nominal - z * math.sqrt(nominal * (1 - nominal) / repeats)


def test_coverage_of_the_seed_level_interval() -> None:
    """The 95 % interval of the mean saving over 5 runs (episodes averaged within each run, percentile bootstrap
    over runs with the small-sample expansion) covers MU in at least :func:`_coverage_bound` of REPEATS repeats."""
    bound = _coverage_bound()
    assert REQUIRED <= bound < NOMINAL and bound == pytest.approx(0.9038, abs=1e-4)
    f = law_front()
    rng = np.random.default_rng(20241)
    hits, hits_plain, widths = 0, 0, []
    for rep in range(REPEATS):
        levels = rng.normal(MU, LEVEL_SD, RUNS)
        run_error = np.exp(rng.uniform(np.log(0.02), np.log(5.0), RUNS))
        error = run_error[:, None] * np.exp(rng.normal(0.0, 0.3, (RUNS, EPISODES)))
        base = fronts.front_messages(f, error.mean(axis=1))
        noise = np.exp(rng.normal(-0.5 * EPISODE_SD**2, EPISODE_SD, (RUNS, EPISODES)))  # mean 1, positive
        messages = base[:, None] * (1.0 - levels[:, None]) * noise
        r = fronts.messages_saved_at_matched_error(messages, error, f, reps=REPS, rng=rep)
        assert r.n_outside == 0
        hits += int(r.low <= MU <= r.high)
        widths.append(r.high - r.low)
        plain = fronts.messages_saved_at_matched_error(messages, error, f, reps=REPS, rng=rep, expand=False)
        hits_plain += int(plain.low <= MU <= plain.high)
    cov = hits / REPEATS
    assert cov >= bound, f"coverage {cov:.3f} < {bound:.4f} over {REPEATS} repeats (mean width {np.mean(widths):.3f})"
    # the check discriminates: the plain percentile interval over 5 runs (no small-sample expansion) fails it
    assert hits_plain / REPEATS < bound, f"plain percentile coverage {hits_plain / REPEATS:.3f} would pass"


# ---------------------------------------------------------------------------------------------- properties
POS = st.floats(1e-3, 1e3, allow_nan=False, allow_infinity=False)
POINTS = st.lists(st.tuples(POS, POS), min_size=1, max_size=25)


def _split(points: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    m, e = zip(*points, strict=True)
    return np.array(m), np.array(e)


@fuzz_settings(60)
@given(POINTS)
def test_pareto_front_is_monotone_idempotent_and_dominates_every_point(points: list[tuple[float, float]]) -> None:
    m, e = _split(points)
    f = fronts.pareto_front(m, e)
    assert np.all(np.diff(f.error) > 0) and np.all(np.diff(f.messages) < 0)
    g = fronts.pareto_front(f.messages, f.error)
    np.testing.assert_array_equal(g.error, f.error)
    np.testing.assert_array_equal(g.messages, f.messages)
    np.testing.assert_array_equal(g.index, np.arange(len(f)))
    np.testing.assert_array_equal(m[f.index], f.messages)
    for mi, ei in zip(m, e, strict=True):  # every point weakly dominated by a front point, none dominates one
        assert np.any((f.messages <= mi) & (f.error <= ei))
        assert not np.any((mi <= f.messages) & (ei <= f.error) & ((mi < f.messages) | (ei < f.error)))
    perm = np.random.default_rng(len(points)).permutation(len(points))
    h = fronts.pareto_front(m[perm], e[perm])
    np.testing.assert_array_equal(h.error, f.error)
    np.testing.assert_array_equal(h.messages, f.messages)


@fuzz_settings(60)
@given(POINTS, st.lists(st.floats(0.0, 1.0), min_size=1, max_size=10))
def test_interpolated_front_is_monotone_inside_its_range(points: list[tuple[float, float]], qs: list[float]) -> None:
    f = fronts.pareto_front(*_split(points))
    lo, hi = f.error_range
    e = np.sort(np.exp(np.log(lo) + np.asarray(qs) * (np.log(hi) - np.log(lo))))
    e = np.clip(e, lo, hi)
    v = fronts.front_messages(f, e)
    assert np.isfinite(v).all()
    assert np.all(np.diff(v) <= 1e-12 * v[:-1])
    assert np.all((v >= f.messages[-1] * (1 - 1e-12)) & (v <= f.messages[0] * (1 + 1e-12)))


@fuzz_settings(60)
@given(POINTS, POINTS, st.floats(1e-3, 1e3), st.floats(1e-3, 1e3))
def test_savings_and_area_are_invariant_to_the_units(ref: list[tuple[float, float]], pts: list[tuple[float, float]],
                                                     km: float, ke: float) -> None:
    f = fronts.pareto_front(*_split(ref))
    m, e = _split(pts)
    g = fronts.pareto_front(km * f.messages, ke * f.error)
    s = fronts.saving_at_matched_error(m, e, f)
    t = fronts.saving_at_matched_error(km * m, ke * e, g)
    # the same points inside the range (up to round-off at its edges) and the same savings there
    both = np.isfinite(s) & np.isfinite(t)
    assert np.sum(np.isfinite(s) != np.isfinite(t)) <= np.sum(np.isclose(e, f.error[0]) | np.isclose(e, f.error[-1]))
    np.testing.assert_allclose(t[both], s[both], rtol=1e-9, atol=1e-9)
    a = fronts.pareto_front(m, e)
    r1 = fronts.area_between_fronts(a, f)
    r2 = fronts.area_between_fronts(fronts.pareto_front(km * a.messages, ke * a.error), g)
    if math.isfinite(r1.value) and math.isfinite(r2.value):
        assert r2.value == pytest.approx(r1.value, rel=1e-9, abs=1e-9)
        assert fronts.area_between_fronts(f, a).value == pytest.approx(-r1.value, rel=1e-12, abs=1e-12)


# ---------------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(("call", "field"), [
    (lambda: fronts.pareto_front([1.0, 2.0], [1.0]), "error"),
    (lambda: fronts.pareto_front([[1.0]], [1.0]), "messages"),
    (lambda: fronts.pareto_front([], []), "messages"),
    (lambda: fronts.pareto_front([1.0, np.nan], [1.0, 2.0]), "messages"),
    (lambda: fronts.pareto_front([1.0, 2.0], [1.0, -2.0]), "error"),
    (lambda: fronts.pareto_front([1.0, np.inf], [1.0, 2.0]), "messages"),
    (lambda: fronts.pareto_front(["a"], [1.0]), "messages"),
    (lambda: fronts.reference_front({}), "points_by_method"),
    (lambda: fronts.reference_front([([1.0], [1.0])]), "points_by_method"),
    (lambda: fronts.reference_front({"PETM": [1.0, 2.0, 3.0]}), "points_by_method['PETM']"),
    (lambda: fronts.reference_front({"PETM": ([0.0], [1.0])}), "points_by_method['PETM'].messages"),
    (lambda: fronts.reference_front({"p": ([1.0], [np.nan])}), "points_by_method['p'].error"),
    (lambda: fronts.reference_front({"p": ([1.0], [1.0, 2.0])}), "points_by_method['p'].error"),
    (lambda: fronts.front_messages((1.0, 2.0), [1.0]), "front"),
    (lambda: fronts.front_messages(fronts.pareto_front([0.0, 1.0], [2.0, 1.0]), [1.0]), "front"),
    (lambda: fronts.front_messages(law_front(), [np.nan]), "error"),
    (lambda: fronts.saving_at_matched_error([1.0, -1.0], [1.0, 1.0], law_front()), "messages"),
    (lambda: fronts.saving_at_matched_error([1.0, 1.0], [1.0], law_front()), "error"),
    (lambda: fronts.messages_saved_at_matched_error(np.ones((2, 2, 2)), np.ones((2, 2, 2)), law_front()),
     "messages"),
    (lambda: fronts.messages_saved_at_matched_error(np.ones((2, 3)), np.ones((2, 2)), law_front()), "error"),
    (lambda: fronts.messages_saved_at_matched_error(np.ones((2, 0)), np.ones((2, 0)), law_front()), "messages"),
    (lambda: fronts.messages_saved_at_matched_error([1.0], [np.nan], law_front()), "error"),
    (lambda: fronts.messages_saved_at_matched_error([1.0], [1.0], law_front(), reps=0), "reps"),
    (lambda: fronts.messages_saved_at_matched_error([1.0], [1.0], law_front(), size=1.5), "size"),
    (lambda: fronts.messages_saved_at_matched_error([1.0], [1.0], law_front(), rng="x"), "rng"),
    (lambda: fronts.messages_saved_at_matched_error([1.0], [1.0], None), "front"),
    (lambda: fronts.area_between_fronts(law_front(), "f"), "front_b"),
    (lambda: Front(error=np.array([1.0, 0.5]), messages=np.array([2.0, 1.0]), index=np.arange(2)), "front"),
])
def test_validation_errors_name_the_argument(call: Any, field: str) -> None:
    with pytest.raises(ValueError) as err:
        call()
    assert isinstance(err.value, ConfigError) and err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
