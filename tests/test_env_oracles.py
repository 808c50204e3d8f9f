"""Oracles of the env registries that do not come from another engine (issue 22): each registered reward term,
reward mode, action mode and shield against an answer of its own, on both env engines (``backend="numba"``, the
compiled step, and ``backend="numpy"``), so engines that all ignore a variant the same way fail.

* reward terms: a term alone at weight ``w`` gives ``-w`` times its quantity (the tracking cost, the messages,
  the impulse effort, the terminal decades of decay, each computed here from the infos or the state), so the
  reward is linear in ``w`` and nonzero where the quantity is;
* reward modes: ``integrated`` is the sum of the step's tracking costs, ``log`` the increase of
  :math:`\\ln y_i^TP_{ii}y_i` over the step (from the observations' state, computed here);
* action modes: ``trigger`` fires exactly the agents whose action is 1; ``threshold`` with the largest
  :math:`\\psi` fires no agent whose ratio is below it; ``gain`` with :math:`k_i = 0` fires and changes no state;
  ``impulse`` fires by its first half and applies its second half's gains;
* shields: ``petm`` fires when its PETM condition holds although the policy never asks; ``certified-gains``
  replaces a gain vector outside the certified box and keeps one inside it.

Every registered variant must have its oracle here (``test_every_env_variant_has_an_oracle``).
"""

from __future__ import annotations

import numpy as np
import pytest

from petic_env.engines.rows import HAVE_NUMBA
from petic_env.envs.config import EnvConfig
from petic_env.envs.core import PeticCore
from petic_env.laws import REGISTRIES
from petic_env.laws import reward as reward_law

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")

BACKENDS = ["numba", "numpy"]
TERM_ORACLES = ("tracking", "communication", "effort", "terminal")
MODE_ORACLES = ("integrated", "log")
ACTION_ORACLES = ("trigger", "threshold", "gain", "impulse")
SHIELD_ORACLES = ("petm", "certified-gains", "petm+certified-gains")
WEIGHTS = {"tracking": "tracking_weight", "communication": "communication_weight", "effort": "effort_weight",
           "terminal": "terminal_weight"}
B = 3


def test_every_env_variant_has_an_oracle():
    assert set(REGISTRIES["reward_term"]) == set(TERM_ORACLES)
    assert set(REGISTRIES["reward_mode"]) == set(MODE_ORACLES)
    assert set(REGISTRIES["action_mode"]) == set(ACTION_ORACLES)
    assert set(REGISTRIES["shield"]) == set(SHIELD_ORACLES)


def _core(backend: str, **kw) -> PeticCore:
    cfg = {"tracking_weight": 0.0, "communication_weight": 0.0, "effort_weight": 0.0, **kw}
    core = PeticCore(EnvConfig(backend=backend, horizon=0.5, **cfg), num_envs=B)
    core.reset(np.ones(B, bool), [np.random.default_rng(40 + b) for b in range(B)])
    return core


def _quads(core: PeticCore) -> np.ndarray:
    """:math:`q_i = y_i^T P_{ii} y_i` of the current state, ``(B, N)``, computed here."""
    y = core.loop.y
    return np.einsum("bim,imn,bin->bi", y, core.P_ii, y)


def _episode(core: PeticCore, fire: np.ndarray) -> list[dict]:
    outs = []
    for _ in range(core.n_instants):
        outs.append(core.step(core.check_action(fire.copy())))
    return outs


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("term", ["tracking", "communication", "effort"])
def test_a_reward_term_alone_is_minus_its_weight_times_its_quantity(backend, term):
    """Alone at weight w, a term's reward is -w times its quantity on every step: linear in w, nonzero where
    the quantity is (every agent fires at every instant, so messages and efforts are nonzero)."""
    fire = np.ones((B, 4), dtype=np.int64)
    for w in (0.5, 2.0):
        core = _core(backend, **{WEIGHTS[term]: w})
        quantity = {"tracking": "tracking", "communication": "step_messages", "effort": "effort"}[term]
        seen = 0.0
        for out in _episode(core, fire):
            np.testing.assert_allclose(out["reward"], -w * out[quantity], rtol=1e-12, atol=1e-300)
            seen += float(np.abs(out[quantity]).sum())
        assert seen > 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_terminal_term_charges_the_decades_of_decay_on_the_last_step(backend):
    """``terminal_weight`` w_T: the last step's reward also charges w_T (ln q_i(T) - ln q_i(t_1)), computed here
    from the state at the first observation and at the end; no earlier step changes."""
    fire = np.ones((B, 4), dtype=np.int64)
    plain, withT = _core(backend), _core(backend, terminal_weight=3.0)
    q_first = _quads(withT)
    a, b = _episode(plain, fire), _episode(withT, fire)
    for x, y in zip(a[:-1], b[:-1], strict=True):
        np.testing.assert_array_equal(x["reward"], y["reward"])
    decades = reward_law.log_increase(q_first, _quads(withT))
    assert np.all(np.abs(decades) > 1.0)
    np.testing.assert_allclose(b[-1]["reward"], a[-1]["reward"] - 3.0 * decades, rtol=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_reward_modes_integrated_and_log(backend):
    """``integrated``: the tracking quantity is the step's sum of y_i^T P_ii y_i dt (positive); ``log``: it is
    ln q_i(after) - ln q_i(before), with q from the state before and after the step, computed here."""
    fire = np.zeros((B, 4), dtype=np.int64)
    core = _core(backend, reward="log", tracking_weight=1.0)
    before = _quads(core)
    out = core.step(core.check_action(fire))
    np.testing.assert_allclose(out["tracking"], np.log(_quads(core)) - np.log(before), rtol=1e-9)
    np.testing.assert_allclose(out["reward"], -out["tracking"], rtol=1e-12)
    core = _core(backend, reward="integrated", tracking_weight=1.0)
    out = core.step(core.check_action(fire))
    assert np.all(out["tracking"] > 0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_trigger_mode_fires_exactly_the_agents_asked(backend):
    core = _core(backend, action_mode="trigger", coordination="independent")
    rng = np.random.default_rng(5)
    for _ in range(5):
        act = (rng.random((B, 4)) < 0.5).astype(np.int64)
        out = core.step(core.check_action(act))
        np.testing.assert_array_equal(out["fired"], act.astype(bool))


@pytest.mark.parametrize("backend", BACKENDS)
def test_threshold_mode_sets_the_next_intervals_psi(backend):
    """The action is psi_2 of the agent's next interval (eq. (07)): an agent fires iff its observed ratio
    W/W_s exceeds its current psi -- psi_1 before its first event, then the action it gave at its last event
    (tracked here) -- read from the observation's ratio field; agents alternate a huge and a unit threshold."""
    core = _core(backend, action_mode="threshold", coordination="independent", psi_bounds=(1.0, 1e6))
    ratio_at = reward_law.observation_layout(core.m)["ratio"].start
    psi = np.full((B, 4), core.config.resolved.initial_threshold)
    rng = np.random.default_rng(9)
    checked = fired = 0
    for _ in range(core.n_instants):
        ratio = core.observations()[:, :, ratio_at].astype(float)
        act = np.where(rng.random((B, 4)) < 0.5, 1e6, 1.0)
        out = core.step(core.check_action(act))
        clear = np.abs(ratio - psi) > 1e-5 * psi  # away from the float32 rounding of the observed ratio
        np.testing.assert_array_equal(out["fired"][clear], (ratio > psi)[clear])
        checked += int(clear.sum())
        fired += int(out["fired"].sum())
        psi = np.where(out["fired"], act, psi)
    assert checked > 0.9 * core.n_instants * B * 4 and fired > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_gain_mode_applies_the_action_gains(backend):
    """k_i = 0 for every agent: the PETM's impulses fire but change no state entry -- the episode's states equal,
    bit for bit, those of a twin env (same seeds) that never fires -- and their effort is 0; k_i = -0.5 moves
    every agent that fires."""
    zero = _core(backend, action_mode="gain", coordination="independent")
    idle = _core(backend, action_mode="trigger", coordination="independent")
    fired = 0
    for _ in range(zero.n_instants):
        out = zero.step(zero.check_action(np.zeros((B, 4))))
        idle.step(idle.check_action(np.zeros((B, 4), dtype=np.int64)))
        np.testing.assert_array_equal(out["effort"], 0.0)
        fired += int(out["fired"].sum())
    assert fired > 0
    np.testing.assert_array_equal(zero.loop.S, idle.loop.S)
    moved = _core(backend, action_mode="gain", coordination="independent")
    fired = 0
    for _ in range(moved.n_instants):
        out = moved.step(moved.check_action(np.full((B, 4), -0.5)))
        np.testing.assert_array_equal(out["effort"] > 0, out["fired"])
        fired += int(out["fired"].sum())
    assert fired > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_impulse_mode_fires_by_its_first_half_with_its_second_half_gains(backend):
    core = _core(backend, action_mode="impulse", coordination="independent")
    act = np.zeros((B, 8))
    act[:, :4] = [[1, 0, 1, 0], [0, 0, 0, 0], [1, 1, 1, 1]]
    act[:, 4:] = 0.0  # fire with gain 0: an update without a jump
    out = core.step(core.check_action(act))
    np.testing.assert_array_equal(out["fired"], act[:, :4] >= 0.5)
    np.testing.assert_array_equal(out["effort"], 0.0)
    act[:, 4:] = -0.5
    out = core.step(core.check_action(act))
    assert np.all((out["effort"] > 0) == (act[:, :4] >= 0.5))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shield", ["petm", "petm+certified-gains"])
def test_the_petm_shield_fires_without_being_asked(backend, shield):
    """A policy that never asks: the shield's PETM still fires (whenever its condition holds), and every firing
    is reported as the shield's."""
    mode = "trigger" if shield == "petm" else "impulse"
    core = _core(backend, action_mode=mode, shield=shield)
    never = np.zeros(core.action_shape)
    if mode == "impulse":
        never[:, 4:] = core.config.resolved.gains
    fired = 0
    for _ in range(core.n_instants):
        out = core.step(core.check_action(never))
        np.testing.assert_array_equal(out["shield_fired"], out["fired"])
        fired += int(out["fired"].sum())
    assert fired > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_certified_gains_shield_replaces_gains_outside_the_box(backend):
    """Gains far outside the certified box are replaced (and reported) where an agent fires; the preset's own
    certified gains are kept."""
    core = _core(backend, action_mode="gain", shield="certified-gains")
    lo, hi = core.config.safe["gain_box"]
    replaced = kept = 0
    half = core.n_instants // 2
    for gains in (np.full((B, 4), -5.0), np.broadcast_to(core.config.resolved.gains, (B, 4)).copy()):
        inside = bool(np.all((gains >= lo) & (gains <= hi)))
        for _ in range(half):  # the first half of the episode outside the box, the second inside
            out = core.step(core.check_action(gains))
            np.testing.assert_array_equal(out["gains_replaced"], out["fired"] & (not inside))
            replaced += int(out["gains_replaced"].sum()) if not inside else 0
            kept += int(out["fired"].sum()) if inside else 0
    assert replaced > 0 and kept > 0
