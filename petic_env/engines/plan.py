"""The arrays every engine of the closed loop runs on, built once from a scenario and a controller.

:class:`KernelPlan` turns the stacked model (:class:`petic_env.dynamics.StackedModel`) and a
:class:`~petic_env.scenario.ControllerConfig` into the matrices of one sampling step:

* drift :math:`\\mathcal{C}` (with a ``linear`` nonlinearity folded in), diffusion :math:`\\mathcal{D}`
  and :math:`\\mathcal{D}^2` (Milstein) of :mod:`petic_env.laws.sde`;
* the elementwise nonlinearity terms, one row per term with its kind's code
  (:mod:`petic_env.laws.nonlinearity`);
* the read-outs :math:`z = ES - c` and :math:`y = YS - y_c` (eq. (04));
* the impulse map: :math:`u = M\\hat S - m_c` with
  :math:`M = \\Theta((\\mathcal{L}+B)\\otimes I_m)\\Phi E` (the bracket of (00)/(000) per error
  coordinate, :mod:`petic_env.laws.impulse`), :math:`a(j)` the agent of coordinate ``j``;
* :math:`P`, :math:`\\gamma`, :math:`\\psi_1, \\psi_2` and the mixed threshold's :math:`\\varepsilon` of the PETM
  (:mod:`petic_env.laws.trigger`);
* the state-independent terms of a step (:func:`petic_env.laws.sde.exogenous`): the additive noise
  :math:`\\mathcal{G}` ``(D, n_add)`` and the leader input's sinusoids with :math:`\\mathcal{B}` ``(D, n0)``
  (:mod:`petic_env.dynamics`).

Dense engines (reference, torch) use the matrices; the compiled engine their sparse rows
(:func:`csr`, :func:`step_pattern`). Nothing here is a formula of the paper: only layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from petic_env.dynamics import StackedModel
from petic_env.laws import impulse as impulse_law
from petic_env.laws import nonlinearity as nl_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.registry import feature_variants, scenario_kinds
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.topology import consensus_matrix

__all__ = ["KernelPlan", "csr", "step_pattern"]


def csr(M: np.ndarray, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row pointers, column indices and values of the entries of ``M`` with ``|M| > tol``."""
    M = np.asarray(M, dtype=np.float64)
    rows, cols = np.nonzero(np.abs(M) > tol)
    ptr = np.zeros(M.shape[0] + 1, dtype=np.int64)
    np.add.at(ptr, rows + 1, 1)
    return np.cumsum(ptr), cols.astype(np.int64), M[rows, cols].astype(np.float64)


@dataclass(eq=False)
class KernelPlan:
    """The closed loop's matrices for one (scenario, controller, model level) (module docstring).

    Attributes
    ----------
    terms
        ``(inputs, outputs, amplitude, rate, code)`` of every elementwise nonlinearity term,
        ``code`` the kind's index in :data:`petic_env.laws.nonlinearity.ELEMENTWISE`.
    impulse_form, form, kinds, features
        The variants an engine checks against its declaration before it runs the plan
        (:func:`petic_env.laws.registry.check_implements`): the impulse form and its code, the nonlinearity
        kinds, and the variants of the registries the scenario and controller select
        (:func:`petic_env.laws.registry.feature_variants`: ``petm_threshold``, ``process_noise``, ``leader_input``).
    eps
        :math:`\\varepsilon` of the mixed threshold (0: the paper's PETM).
    n_mult, Gadd
        The multiplicative channels and the additive noise :math:`\\mathcal{G}` ``(D, n_add)``.
    leader_input, input_map
        The active leader input (or ``None``) and :math:`\\mathcal{B}` ``(D, n0)``.
    """

    model: StackedModel
    dt: float
    q: int
    A: np.ndarray       # (D, D) drift incl. a linear nonlinearity
    G: np.ndarray
    G2: np.ndarray
    terms: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    noise_index: np.ndarray
    E: np.ndarray       # (nz, D)
    c: np.ndarray       # (nz,)
    Y: np.ndarray       # (Nm, D): y = Y S - yc
    yc: np.ndarray
    M: np.ndarray       # (nz, D)
    mc: np.ndarray      # (nz,)
    agent_of: np.ndarray  # (nz,)
    gains: np.ndarray
    alpha: float
    offset: float
    power: np.ndarray
    update_cost: float
    P: np.ndarray       # (Nm, Nm)
    P_diag: np.ndarray | None
    gamma: float
    psi1: float
    psi2: float
    lag_int: int
    lag_frac: float
    hist_len: int
    impulse_form: str = "additive"   # the controller's form; ``form`` its code (laws.impulse.IMPULSE_FORM_CODES)
    form: int = 0
    kinds: tuple[str, ...] = ()      # the nonlinearity kinds of the scenario (laws.registry.scenario_kinds)
    features: dict | None = None     # laws.registry.feature_variants
    eps: float = 0.0
    n_mult: int = 1
    Gadd: np.ndarray | None = None   # (D, n_add)
    leader_input: object = None      # scenario.LeaderInput or None
    input_map: np.ndarray | None = None  # (D, n0)

    @classmethod
    def build(cls, scenario: Scenario, controller: ControllerConfig, *, model: str = "analysis") -> KernelPlan:
        sm = StackedModel.build(scenario, model)
        f = sm.f
        A = sm.A + (f.linear if f.has_linear else 0.0)
        parts: list[list[np.ndarray]] = [[], [], [], [], []]
        for kind, ins, outs, amp, freq in f.terms:
            parts[0].append(ins)
            parts[1].append(outs)
            parts[2].append(amp)
            parts[3].append(freq)
            parts[4].append(np.full(len(ins), nl_law.kind_code(kind)))
        terms = tuple(np.concatenate(p).astype(dt) if p else np.zeros(0, dt)
                      for p, dt in zip(parts, (np.int64, np.int64, np.float64, np.float64, np.int64), strict=True))
        space = sm.space
        N, m = space.N, space.m
        H = consensus_matrix(scenario.adjacency, scenario.pinning)
        M1 = space.Theta @ np.kron(H, np.eye(m))                  # (nz, Nm)
        Y = space.Phi @ sm.E                                       # (Nm, D)
        yc = space.Phi @ sm.c
        P = controller.weight_matrix(N * m)
        P_diag = np.diag(P).copy() if np.count_nonzero(P - np.diag(np.diag(P))) == 0 else None
        dt = scenario.dt
        lag_int, lag_frac, hist_len = impulse_law.delay_grid(controller.actuation_delay, dt)
        return cls(
            model=sm, dt=dt, q=trigger_law.sampling_steps(controller.sampling_period, dt),
            A=A, G=sm.G, G2=sm.G2, terms=terms,
            noise_index=sm.noise_index.astype(np.int64) if sm.n_mult > 1 else np.zeros(sm.dim, np.int64),
            E=sm.E, c=sm.c, Y=Y, yc=yc, M=M1 @ Y, mc=M1 @ yc,
            agent_of=np.repeat(np.arange(N), space.dims).astype(np.int64),
            gains=np.asarray(controller.gains, dtype=np.float64), alpha=controller.alpha,
            offset=controller.energy_offset, power=np.array([fo.power for fo in scenario.followers]),
            update_cost=scenario.update_cost if scenario.energy_model == "per_update" else 0.0,
            P=P, P_diag=P_diag,
            gamma=controller.decay_rate, psi1=controller.initial_threshold,
            psi2=controller.trigger_threshold, lag_int=lag_int, lag_frac=lag_frac,
            hist_len=hist_len, impulse_form=controller.impulse_form,
            form=impulse_law.form_code(controller.impulse_form), kinds=scenario_kinds(scenario),
            features=feature_variants(scenario, controller), eps=float(controller.trigger_offset),
            n_mult=sm.n_mult, Gadd=sm.Gadd, leader_input=sm.leader_input, input_map=sm.input_map,
        )

    @property
    def D(self) -> int:
        return self.A.shape[0]

    @property
    def N(self) -> int:
        return self.model.space.N

    @property
    def n_add(self) -> int:
        """The additive noise channels."""
        return 0 if self.Gadd is None else self.Gadd.shape[1]

    def exogenous_rows(self) -> dict[str, np.ndarray]:
        """The sparse rows of the exogenous terms for the compiled engines: ``add_ptr, add_ch, add_val`` (row ``d``'s
        entries of :math:`\\mathcal{G}`, ``add_ch`` the absolute channel ``n_mult + a``), ``in_ptr, in_idx,
        in_val`` (of :math:`\\mathcal{B}`), and the sinusoids ``in_row, in_amp, in_freq`` (empty without an input)."""
        D = self.D
        Gadd = self.Gadd if self.Gadd is not None else np.zeros((D, 0))
        a_ptr, a_ch, a_val = csr(Gadd)
        li = self.leader_input
        if li is None:
            i_ptr, i_idx, i_val = csr(np.zeros((D, 0)))
            rows, amp, freq = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        else:
            i_ptr, i_idx, i_val = csr(self.input_map)
            rows, amp, freq = (np.asarray(li.rows, np.int64), np.asarray(li.amplitude, float),
                               np.asarray(li.frequency, float))
        return dict(add_ptr=a_ptr, add_ch=a_ch + int(self.n_mult), add_val=a_val, in_ptr=i_ptr, in_idx=i_idx,
                    in_val=i_val, in_row=rows, in_amp=amp, in_freq=freq)

    @property
    def n_terms(self) -> int:
        return self.terms[0].shape[0]

    def term_row(self) -> np.ndarray:
        """``(D,)``: the term written into each state row (``n_terms`` for none: an all-zero row)."""
        fidx = np.full(self.D, self.n_terms, dtype=np.int64)
        fidx[self.terms[1]] = np.arange(self.n_terms)
        return fidx

    def virtual_sq(self, S: np.ndarray) -> np.ndarray:
        """:math:`|y|^2` per path for ``S`` of shape ``(B, D)``."""
        y = S @ self.Y.T - self.yc
        return np.einsum("bk,bk->b", y, y)


def step_pattern(plan: KernelPlan) -> tuple[bool, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Shared sparsity of A, G, G2: ELL width 2 when every row has <= 2 entries, else CSR.

    Returns ``(ell, ptr, cols, [a, g, h])``: for ELL ``cols`` and the values are ``(D, 2)`` (a row with fewer
    entries is padded with coefficient 0 on itself); for CSR ``ptr`` ``(D + 1,)`` and flat ``cols``/values.
    """
    pat = (np.abs(plan.A) > 0) | (np.abs(plan.G) > 0) | (np.abs(plan.G2) > 0)
    D = pat.shape[0]
    width = int(pat.sum(axis=1).max()) if D else 0
    if width <= 2:
        cols = np.zeros((D, 2), dtype=np.int64)
        vals = [np.zeros((D, 2)) for _ in range(3)]
        for d in range(D):
            nzc = np.flatnonzero(pat[d])
            cols[d, :] = d          # padding: coefficient 0 on itself
            cols[d, :len(nzc)] = nzc
            for M, out in zip((plan.A, plan.G, plan.G2), vals, strict=True):
                out[d, :len(nzc)] = M[d, nzc]
        return True, np.zeros(D + 1, np.int64), cols, vals
    rows, cs = np.nonzero(pat)
    ptr = np.concatenate([[0], np.cumsum(pat.sum(axis=1))]).astype(np.int64)
    vals = [M[rows, cs].astype(np.float64) for M in (plan.A, plan.G, plan.G2)]
    return False, ptr, cs.astype(np.int64), vals
