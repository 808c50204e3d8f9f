"""Oracles that do not come from another engine (issue 22): each registered variant of the simulation side's
registries (nonlinearity kind, trigger rule, impulse form, scheme) against an answer of its own, on every
simulation engine (``reference``, ``fast``, ``torch``), so engines that all ignore a variant the same way fail.

* trigger rules: ``periodic`` fires at every sampling instant, ``none`` never, ``petm`` exactly when
  :math:`W(y(t)) > \\psi W(y(t_s))` (eqs. (007)/(07)), on a noise-free case whose pre-jump states are
  computed here by hand (Euler steps of :math:`\\dot x = \\mathcal{C} x`);
* impulse forms: the jump of (00)/(06) and (15), hand-computed from :math:`y(t_s^-)`, the graph and the gains;
  additive minus reset is :math:`z(t_s^-)`, and neither moves the leader;
* nonlinearity kinds: each kind's formula (written here, not taken from the registry), its Lipschitz constant
  sampled, and one noise-free step of every engine against :math:`x + (\\mathcal{C}x + f(x))\\,dt`;
* schemes: one step of a diagonal linear SDE in closed form, Euler-Maruyama and Milstein (which adds
  :math:`\\tfrac12 b^2 (dW^2 - dt) x`).

Every registered variant must have its oracle here (``test_every_variant_has_an_oracle``).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import petic_env as pe
from petic_env.engines.noise import noise_blocks
from petic_env.engines.rows import HAVE_NUMBA
from petic_env.errors import SimulationDiverged
from petic_env.laws import REGISTRIES
from petic_env.laws import nonlinearity as nl_law
from petic_env.nonlinearity import Nonlinearity
from petic_env.simulate import block_generators

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

try:
    import torch  # noqa: F401

    ENGINES = ["reference", "fast", "torch"]
except ImportError:  # pragma: no cover
    ENGINES = ["reference", "fast"]

#: the formula of each nonlinearity kind, written independently of the registry: (g, L_g); None: matrix kinds
FORMULAS = {
    "sine": (np.sin, 1.0),
    "tanh": (np.tanh, 1.0),
    "saturation": (lambda v: np.clip(v, -1.0, 1.0), 1.0),
    "none": None,
    "linear": None,
}
TRIGGER_ORACLES = ("petm", "periodic", "none")      # simulate()'s rules; action/shielded: tests/test_envs_*.py
IMPULSE_ORACLES = ("additive", "reset")
SCHEME_ORACLES = ("euler", "milstein")


def _run(sc, c, engine, **kw):
    base = dict(trigger="none", paths=4, seed=3, keep_paths=4, model="physical")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SimulationDiverged)
        return pe.simulate(sc, c, engine=engine, **{**base, **kw})


def _noise_free(sc):
    """``sc`` without diffusion (leader and followers)."""
    fs = tuple(dataclasses.replace(f, D=np.zeros_like(f.D)) for f in sc.followers)
    return sc.replace(leader=dataclasses.replace(sc.leader, D=np.zeros_like(sc.leader.D)), followers=fs)


def _virtual(sc, x):
    """``y_i = Phi_i (x_i - Xi_i x_0 - offset_i)`` of physical states ``x`` ``(..., D)``, stacked ``(..., N m)``."""
    n0 = sc.leader.C.shape[0]
    out, o = [], n0
    for f in sc.followers:
        n = f.C.shape[0]
        z = x[..., o:o + n] - x[..., :n0] @ np.asarray(f.Xi).T - np.asarray(f.offset)
        out.append(z @ np.asarray(f.Phi).T)
        o += n
    return np.concatenate(out, axis=-1)


def _drift(sc):
    from scipy.linalg import block_diag

    return block_diag(sc.leader.C, *[f.C for f in sc.followers])


def test_every_variant_has_an_oracle():
    assert set(REGISTRIES["nonlinearity"]) == set(FORMULAS), "give the new kind's formula in FORMULAS"
    assert set(REGISTRIES["impulse_form"]) == set(IMPULSE_ORACLES)
    assert set(REGISTRIES["scheme"]) == set(SCHEME_ORACLES)
    from petic_env.laws.trigger import SIMULATION_RULES

    assert set(SIMULATION_RULES) == set(TRIGGER_ORACLES)


# ---------------------------------------------------------------------- trigger rules
@pytest.mark.parametrize("engine", ENGINES)
def test_periodic_fires_at_every_instant_and_none_never(engine, linear_scenario, controller_factory):
    sc = linear_scenario(horizon=0.5)
    c = controller_factory(2, sampling_period=0.05)
    per = _run(sc, c, engine, trigger="periodic")
    assert per.fired.shape == (4, 10) and per.fired.all()
    np.testing.assert_array_equal(per.updates, 10)
    np.testing.assert_array_equal(per.agent_updates, 10)
    never = _run(sc, c, engine, trigger="none")
    assert not never.fired.any() and not never.updates.any() and not never.agent_updates.any()


@pytest.mark.parametrize("engine", ENGINES)
def test_petm_fires_exactly_when_W_exceeds_psi_W_at_the_last_event(engine, linear_scenario, controller_factory):
    """Noise free, Delta = dt: y(t^-) is one Euler step of the recorded y(t - dt) (post-jump), computed here."""
    sc = _noise_free(linear_scenario(horizon=0.6, dt=0.01))
    c = controller_factory(2, sampling_period=0.01, initial_threshold=1.02, trigger_threshold=1.01, decay_rate=0.5,
                           gains=[-0.5, -0.4])
    r = _run(sc, c, engine, trigger="petm", paths=2, keep_paths=2)
    A = _drift(sc)
    P = c.weight_matrix(4)
    gamma, dt = c.decay_rate, sc.dt
    for k in range(2):
        x = r.x[k]                                              # (T, D), post-jump at each instant
        y0 = _virtual(sc, x[0])
        W_ref, psi = y0 @ P @ y0, c.initial_threshold          # (007): psi_1 W(y(0))
        expected = []
        for s in range(x.shape[0] - 1):
            t = (s + 1) * dt
            x_minus = x[s] + dt * (x[s] @ A.T)                  # one Euler step, no noise, f = 0
            y = _virtual(sc, x_minus)
            W = np.exp(gamma * t) * (y @ P @ y)
            fire = W > psi * W_ref
            expected.append(fire)
            if fire:                                            # (07): psi_2 W(y(t_s^+))
                yp = _virtual(sc, x[s + 1])
                W_ref, psi = np.exp(gamma * t) * (yp @ P @ yp), c.trigger_threshold
        expected = np.array(expected)
        assert 0 < expected.sum() < len(expected), "the case must fire at some instants and not at others"
        np.testing.assert_array_equal(r.fired[k], expected)


@pytest.mark.parametrize("engine", ENGINES)
def test_mixed_threshold_fires_exactly_when_W_exceeds_psi_W_plus_epsilon(engine, linear_scenario, controller_factory):
    """The mixed threshold (issue 23, ``trigger_offset`` epsilon): fire when W(y(t)) > psi W(y(t_s)) + epsilon, on
    the noise-free case above, the pre-jump states computed here; epsilon = 0 gives the same events as the preset
    without it, and a larger epsilon fires less."""
    sc = _noise_free(linear_scenario(horizon=0.6, dt=0.01))
    base = controller_factory(2, sampling_period=0.01, initial_threshold=1.02, trigger_threshold=1.01, decay_rate=0.5,
                              gains=[-0.5, -0.4])
    A = _drift(sc)
    P = base.weight_matrix(4)
    gamma, dt = base.decay_rate, sc.dt
    counts = {}
    for eps in (0.0, 0.02, 0.2):
        c = base.replace(trigger_offset=eps)
        r = _run(sc, c, engine, trigger="petm", paths=2, keep_paths=2)
        if eps == 0.0:
            np.testing.assert_array_equal(r.fired, _run(sc, base, engine, trigger="petm", paths=2, keep_paths=2).fired)
        for k in range(2):
            x = r.x[k]
            y0 = _virtual(sc, x[0])
            W_ref, psi = y0 @ P @ y0, c.initial_threshold
            expected = []
            for s_ in range(x.shape[0] - 1):
                t = (s_ + 1) * dt
                y = _virtual(sc, x[s_] + dt * (x[s_] @ A.T))
                fire = np.exp(gamma * t) * (y @ P @ y) > psi * W_ref + eps
                expected.append(fire)
                if fire:
                    yp = _virtual(sc, x[s_ + 1])
                    W_ref, psi = np.exp(gamma * t) * (yp @ P @ yp), c.trigger_threshold
            np.testing.assert_array_equal(r.fired[k], np.array(expected), err_msg=f"eps={eps}")
        counts[eps] = int(r.fired.sum())
    assert counts[0.0] > counts[0.02] > counts[0.2] >= 0, counts


# ---------------------------------------------------------------------- impulse forms
def _hand_jump(sc, c, x_minus, t, form):
    """z_i(t_s) of (06) (additive) or (15) (reset) from x(t_s^-) ``(B, D)``, by the component formula."""
    n0 = sc.leader.C.shape[0]
    A, b = np.asarray(sc.adjacency), np.asarray(sc.pinning)
    y = [_virtual(sc, x_minus)[:, 2 * i:2 * i + 2] for i in range(len(sc.followers))]
    out, o = [], n0
    for i, f in enumerate(sc.followers):
        e = b[i] * y[i] + sum(A[i, j] * (y[i] - y[j]) for j in range(len(sc.followers)))
        tau = c.energy_offset + f.power * t
        U = np.exp(-c.alpha * tau) * (e @ np.asarray(f.Theta).T)
        n = f.C.shape[0]
        z = x_minus[:, o:o + n] - x_minus[:, :n0] @ np.asarray(f.Xi).T - np.asarray(f.offset)
        out.append(z + c.gains[i] * U if form == "additive" else c.gains[i] * U)
        o += n
    return np.concatenate(out, axis=1)


@pytest.mark.parametrize("engine", ENGINES)
def test_impulse_forms_against_the_hand_computed_jump(engine, linear_scenario, controller_factory):
    Phi = np.array([[1.0, 0.2], [0.0, 0.8]])
    followers = [dict(initial_state=[2.0, 0.5], power=0.3, Phi=Phi, Theta=np.linalg.inv(Phi)),
                 dict(initial_state=[-1.0, 1.5], power=0.1, offset=np.array([0.2, -0.1]))]
    sc = linear_scenario(horizon=0.01, dt=0.01, followers=followers)
    got = {}
    for form in IMPULSE_ORACLES:
        c = controller_factory(2, sampling_period=0.01, impulse_form=form, gains=[-0.7, -0.4])
        before = _run(sc, c, engine, trigger="none")           # same seed: the same x(t_s^-)
        after = _run(sc, c, engine, trigger="periodic")
        x_minus, t = before.x[:, 1], sc.dt
        np.testing.assert_allclose(after.x[:, 1, :2], x_minus[:, :2], rtol=0, atol=0)   # the leader does not jump
        np.testing.assert_allclose(after.z[:, 1], _hand_jump(sc, c, x_minus, t, form), rtol=1e-12, atol=1e-14)
        got[form] = (after.z[:, 1], before.z[:, 1])
    # the forms differ by exactly z(t_s^-), and agree where z(t_s^-) = 0
    np.testing.assert_allclose(got["additive"][0] - got["reset"][0], got["additive"][1], rtol=1e-12, atol=1e-14)


# ---------------------------------------------------------------------- nonlinearity kinds
@pytest.mark.parametrize("kind", [k for k in REGISTRIES["nonlinearity"] if FORMULAS.get(k) is not None])
def test_each_elementwise_kind_is_its_formula_with_its_lipschitz_constant(kind):
    g, L = FORMULAS[kind]
    entry = nl_law.elementwise_kind(kind)
    assert entry.lipschitz_g == L
    v = np.random.default_rng(0).uniform(-6, 6, 20_001)
    np.testing.assert_allclose(nl_law.term(kind, v, 0.7, 1.3), 0.7 * g(1.3 * v), rtol=1e-15, atol=1e-15)
    assert entry.g(0.0) == 0.0                                  # Assumption 3: f(0) = 0
    a, b = v[:-1], v[1:]
    slopes = np.abs(entry.g(a) - entry.g(b)) / np.abs(a - b)
    assert slopes.max() <= L * (1 + 1e-12)
    h = np.linspace(-1e-3, 1e-3, 11)                            # the constant is the sup: attained at 0
    assert np.max(np.abs(np.diff(entry.g(h)) / np.diff(h))) > 0.999 * L


def _nl(kind, n):
    half = n // 2
    if kind == "none":
        return Nonlinearity()
    if kind == "linear":
        M = np.zeros((n, n))
        M[half:, :half] = 0.3 * np.eye(half)
        return Nonlinearity(kind="linear", matrix=M)
    return Nonlinearity(kind=kind, amplitude=(0.9,) * half, frequency=(0.8,) * half, inputs=tuple(range(half)),
                        outputs=tuple(half + j for j in range(half)))


def _hand_f(kind, x, n):
    half = n // 2
    out = np.zeros_like(x)
    if kind == "linear":
        out[..., half:] = 0.3 * x[..., :half]
    elif FORMULAS[kind] is not None:
        out[..., half:] = 0.9 * FORMULAS[kind][0](0.8 * x[..., :half])
    return out


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("kind", REGISTRIES["nonlinearity"])
def test_each_nonlinearity_kind_in_one_step_of_every_engine(engine, kind, linear_scenario, controller_factory):
    sc = _noise_free(linear_scenario(horizon=0.01, dt=0.01, leader_x0=(3.0, -0.5),
                                     followers=[dict(initial_state=[2.5, 0.5]), dict(initial_state=[-4.0, 1.5])]))
    fs = tuple(dataclasses.replace(f, nonlinearity=_nl(kind, 2)) for f in sc.followers)
    sc = sc.replace(followers=fs)
    c = controller_factory(2)
    r = _run(sc, c, engine)
    x0 = r.x[:, 0]
    f = np.concatenate([np.zeros((4, 2)), _hand_f(kind, x0[:, 2:4], 2), _hand_f(kind, x0[:, 4:6], 2)], axis=1)
    np.testing.assert_allclose(r.x[:, 1], x0 + sc.dt * (x0 @ _drift(sc).T + f), rtol=1e-14, atol=1e-15)
    if kind != "none":
        assert np.abs(f).max() > 0.1                            # the term is not negligible in this case


# ---------------------------------------------------------------------- schemes
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("scheme", SCHEME_ORACLES)
def test_one_step_of_a_scalar_linear_sde_in_closed_form(engine, scheme, linear_scenario, controller_factory):
    """Diagonal C = c, D = b: each coordinate is dx = c x dt + b x dW (one Wiener process per agent);
    Euler: x (1 + c dt + b dW); Milstein adds 0.5 b^2 (dW^2 - dt) x."""
    C, D = np.diag([-0.4, 0.3]), np.diag([0.9, 1.4])
    sc = linear_scenario(C0=C, D0=D, horizon=0.02, dt=0.02, noise="independent")
    c = controller_factory(2)
    B = 6
    r = _run(sc, c, engine, scheme=scheme, paths=B, keep_paths=B, seed=11)
    gen = block_generators(1, 11, None)[0]
    dW = next(iter(noise_blocks(gen, B, 3, 1, 1)))[0].T * np.sqrt(sc.dt)   # (B, n_noise): leader, agents
    agent = np.repeat(np.arange(3), 2)
    x0, dw = r.x[:, 0], dW[:, agent]
    cc, bb = np.tile(np.diag(C), 3), np.tile(np.diag(D), 3)
    expect = x0 * (1 + cc * sc.dt + bb * dw)
    if scheme == "milstein":
        expect = expect + 0.5 * bb ** 2 * (dw ** 2 - sc.dt) * x0
    np.testing.assert_allclose(r.x[:, 1], expect, rtol=1e-13, atol=1e-15)
    other = expect + (-1 if scheme == "milstein" else 1) * 0.5 * bb ** 2 * (dw ** 2 - sc.dt) * x0
    assert np.abs(other - expect).max() > 1e-4                  # the two schemes differ here
