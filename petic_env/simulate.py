"""Closed-loop simulation of the MAS under PETIC, batched over sample paths.

:class:`ClosedLoop` holds ``B`` sample paths in one ``(B, D)`` array and
advances them together: an SDE step (:mod:`petic_env.dynamics`), and at each
sampling instant :math:`\\iota\\Delta` the impulse of any agent that fires
(:mod:`petic_env.impulse`). It is the engine of :func:`simulate` and of the RL
environments. :func:`simulate` runs one of four controllers:

* ``petm``: PETIC, the PETM (007)/(07) decides; impulse (00), or (000)/(15)
  with a delay history when ``actuation_delay > 0``;
* ``periodic``: an impulse at every sampling instant (the paper's fixed-period
  comparison);
* ``none``: no control.

Divergence: a path whose state becomes non-finite or exceeds
``divergence_bound`` in absolute value is marked diverged and frozen at its
last finite state; the others go on. Mean squares are over the paths still
alive, and a :class:`~petic_env.errors.SimulationDiverged` warning is issued.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from petic_env.dynamics import SCHEMES, StackedModel, euler_maruyama_step, milstein_step
from petic_env.errors import ConfigError, SimulationDiverged
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.topology import edge_weights, energy_consumption
from petic_env.trigger import PeriodicEventTrigger

__all__ = ["TRIGGERS", "ClosedLoop", "SimulationResult", "simulate"]

TRIGGERS = ("petm", "periodic", "none")


class ClosedLoop:
    """``B`` sample paths of the closed loop, advanced in lock-step arrays.

    Parameters
    ----------
    scenario
        The system.
    controller
        PETIC parameters (gains, :math:`\\alpha`, :math:`\\tau`, :math:`\\Delta`, delay, impulse form).
    batch
        Number of sample paths ``B``.
    model
        ``analysis`` (eq. (03)/(05)) or ``physical`` (eqs. (01)-(02)).
    scheme
        ``euler`` (Euler-Maruyama) or ``milstein``.
    divergence_bound
        A path with :math:`\\max |S| >` this is stopped and flagged.
    """

    def __init__(self, scenario: Scenario, controller: ControllerConfig, batch: int, *,
                 model: str = "analysis", scheme: str = "euler", divergence_bound: float = 1e12) -> None:
        if not isinstance(batch, int | np.integer) or batch < 1:
            raise ConfigError("paths", f"expected a positive integer number of paths, got {batch!r}")
        if scheme not in SCHEMES:
            raise ConfigError("scheme", f"expected one of {SCHEMES}, got {scheme!r}")
        if not (divergence_bound > 0):
            raise ConfigError("divergence_bound", f"expected a positive bound, got {divergence_bound}")
        scenario.validate_controller(controller)
        self.scenario = scenario
        self.controller = controller
        self.B = int(batch)
        self.model = StackedModel.build(scenario, model)
        self.dt = scenario.dt
        self.sqrt_dt = math.sqrt(self.dt)
        self.period_steps = round(controller.sampling_period / self.dt)  # Delta / dt
        self.divergence_bound = float(divergence_bound)
        self._step_fn = euler_maruyama_step if scheme == "euler" else milstein_step
        self.space = self.model.space
        self.N, self.m = self.space.N, self.space.m
        self.n0 = self.model.n0
        self.power = np.array([f.power for f in scenario.followers])  # beta_i, (N,)
        # agent index of each error coordinate, for per-agent impulse masks
        self._agent_of_coord = np.repeat(np.arange(self.N), self.space.dims)
        # actuation-delay history: y(t - tau_s) by linear interpolation between grid points
        lag = controller.actuation_delay / self.dt
        self._lag_int = int(math.floor(lag + 1e-9))
        self._lag_frac = lag - self._lag_int if lag - self._lag_int > 1e-9 else 0.0
        self._hist_len = self._lag_int + 2 if controller.actuation_delay > 0 else 0
        self.rng: np.random.Generator = np.random.default_rng()

    # ------------------------------------------------------------------ state
    def reset(self, rng: np.random.Generator, initial_state: np.ndarray | None = None) -> None:
        """All paths to :math:`t = 0` at the scenario's initial values (or ``initial_state``, ``(B, D)``)."""
        self.rng = rng
        init = self.model.initial_state if initial_state is None else np.asarray(initial_state, float)
        self.S = np.array(np.broadcast_to(init, (self.B, self.model.dim)))  # (B, D)
        self.k = np.zeros(self.B, dtype=np.int64)          # step index per path
        self.updates = np.zeros((self.B, self.N), dtype=np.int64)  # n_i(t)
        self.alive = np.ones(self.B, dtype=bool)
        self.diverged_step = np.full(self.B, -1, dtype=np.int64)
        if self._hist_len:
            self._hist = np.repeat(self.S[None], self._hist_len, axis=0)  # (L, B, D) ring buffer

    def reset_paths(self, mask: np.ndarray, initial_state: np.ndarray | None = None) -> None:
        """Reset only the paths in ``mask`` (``(B,)`` bool), e.g. for vector-env autoreset."""
        init = self.model.initial_state if initial_state is None else np.asarray(initial_state, float)
        self.S[mask] = init
        self.k[mask] = 0
        self.updates[mask] = 0
        self.alive[mask] = True
        self.diverged_step[mask] = -1
        if self._hist_len:
            self._hist[:, mask] = init

    @property
    def t(self) -> np.ndarray:
        """Time per path, ``(B,)``."""
        return self.k * self.dt

    @property
    def y(self) -> np.ndarray:
        """Virtual state :math:`y` (eq. (04)), ``(B, N, m)``."""
        return self.model.virtual(self.S)

    @property
    def z(self) -> np.ndarray:
        """Stacked errors :math:`z`, ``(B, sum n_i)``."""
        return self.model.errors(self.S)

    @property
    def x(self) -> np.ndarray:
        """Physical coordinates ``[x_0; x_1; ...]``, ``(B, D)``."""
        return self.model.physical(self.S)

    def at_sampling_instant(self) -> np.ndarray:
        """``(B,)`` bool: the current time is a positive multiple of :math:`\\Delta`."""
        return (self.k > 0) & (self.k % self.period_steps == 0)

    def energy_weights(self, controller: ControllerConfig | None = None) -> np.ndarray:
        """:math:`e^{-\\alpha\\tau_i(t)}` per path and follower, ``(B, N)``."""
        c = controller or self.controller
        updates = self.updates if self.scenario.energy_model == "per_update" else None
        tau = energy_consumption(self.t, c.energy_offset, self.power, updates, self.scenario.update_cost)
        return edge_weights(c.alpha, tau)

    # ------------------------------------------------------------------ dynamics
    def step(self, dW: np.ndarray | None = None, active: np.ndarray | None = None) -> None:
        """One SDE step of length ``dt`` (eqs. (01)-(03) between impulses).

        Parameters
        ----------
        dW
            ``(B, n_noise)`` Wiener increments (variance ``dt``); drawn from
            :attr:`rng` when omitted.
        active
            ``(B,)`` bool: only these paths advance (the others keep state and time).
        """
        if dW is None:
            dW = self.rng.standard_normal((self.B, self.model.n_noise)) * self.sqrt_dt  # (B, n_noise)
        with np.errstate(over="ignore", invalid="ignore"):
            S_new = self._step_fn(self.model, self.S, dW, self.dt)
            ok = np.isfinite(S_new).all(axis=1) & (np.abs(S_new).max(axis=1) <= self.divergence_bound)
        moving = self.alive if active is None else self.alive & active
        newly = moving & ~ok
        if newly.any():
            self.diverged_step[newly] = self.k[newly] + 1
            self.alive &= ~newly
            moving = moving & ok
        self.S = np.where(moving[:, None], S_new, self.S)
        self.k += moving  # frozen and inactive paths keep their time
        if self._hist_len:
            rows = np.flatnonzero(moving)
            self._hist[self.k[rows] % self._hist_len, rows] = self.S[rows]

    def delayed_virtual(self) -> np.ndarray:
        """:math:`y(t - \\tau_s)` from the history (linear interpolation between steps), ``(B, N, m)``."""
        if not self._hist_len:
            return self.y
        L, rows = self._hist_len, np.arange(self.B)
        k0 = np.maximum(self.k - self._lag_int, 0)
        S_del = self._hist[k0 % L, rows]
        if self._lag_frac:
            S_prev = self._hist[np.maximum(k0 - 1, 0) % L, rows]
            S_del = (1.0 - self._lag_frac) * S_del + self._lag_frac * S_prev
        return self.model.virtual(S_del)

    def apply_impulse(self, agent_mask: np.ndarray, gains: np.ndarray | None = None,
                      controller: ControllerConfig | None = None) -> np.ndarray:
        """Apply the impulse law (00) / (000) to the agents in ``agent_mask``.

        .. math::

            z_i(t_s) = z_i(t_s^-) + k_i U_i \\ (\\text{additive}), \\qquad
            z_i(t_s) = k_i U_i \\ (\\text{reset, eq. (15)})

        with :math:`U_i` from :math:`y(t_s^- - \\tau_s)`.

        Parameters
        ----------
        agent_mask
            ``(B, N)`` bool: which followers of which path update now.
        gains
            Optional :math:`k_i` override, ``(N,)`` or ``(B, N)``.

        Returns
        -------
        numpy.ndarray
            ``(B, sum n_i)`` applied jump :math:`\\Delta z` (zero where masked out).
        """
        c = controller or self.controller
        agent_mask = np.asarray(agent_mask, dtype=bool) & self.alive[:, None]  # (B, N)
        k = c.gains if gains is None else gains
        y_hat = self.delayed_virtual()                                   # (B, N, m)
        if not hasattr(self, "_H"):  # L + B, built once (impulse.impulse_increment rebuilds it per call)
            from petic_env.topology import consensus_matrix

            self._H = consensus_matrix(self.scenario.adjacency, self.scenario.pinning)
        e = np.einsum("ij,bjm->bim", self._H, y_hat)                     # same operations as impulse_increment
        scale = np.broadcast_to(np.asarray(k) * np.asarray(self.energy_weights(c)), e.shape[:2])
        kU = self.space.from_virtual(e * scale[..., None])               # (B, sum n_i)
        jump = kU - self.z if c.impulse_form == "reset" else kU
        jump = np.where(agent_mask[:, self._agent_of_coord], jump, 0.0)
        self.S[:, self.n0:] += jump
        self.updates += agent_mask
        if self._hist_len:
            self._hist[self.k % self._hist_len, np.arange(self.B)] = self.S
        return jump


@dataclass
class SimulationResult:
    """Output of :func:`simulate`.

    Attributes
    ----------
    times
        ``(T,)`` recorded times (every ``record_every`` steps).
    mean_square, mean_square_se
        ``(T,)`` Monte Carlo :math:`\\mathbb{E}|y(t)|^2` over live paths and its standard error.
    y
        ``(K, T, N, m)`` virtual states of the first ``K`` kept paths.
    x
        ``(K, T, D)`` physical coordinates ``[x_0; x_1; ...]`` of the kept paths.
    z
        ``(K, T, sum n_i)`` errors of the kept paths (split with :meth:`z_of`).
    W
        ``(K, T)`` :math:`W(y(t))` of the kept paths (``None`` without a weight).
    fired
        ``(B, S)`` bool: impulse at sampling instant ``s`` (time ``sample_times[s]``).
    updates
        ``(B,)`` number of impulse instants per path.
    agent_updates
        ``(B, N)`` impulses per follower.
    diverged
        ``(B,)`` bool; ``diverged_time`` ``(B,)`` (NaN when not diverged).
    """

    times: np.ndarray
    mean_square: np.ndarray
    mean_square_se: np.ndarray
    live_paths: np.ndarray
    y: np.ndarray
    x: np.ndarray
    z: np.ndarray
    W: np.ndarray | None
    sample_times: np.ndarray
    fired: np.ndarray
    updates: np.ndarray
    agent_updates: np.ndarray
    diverged: np.ndarray
    diverged_time: np.ndarray
    follower_slices: list[slice]
    leader_dim: int
    agent_names: list[str]
    agent_kinds: list[str]
    meta: dict[str, Any] = field(default_factory=dict)

    def event_times(self, path: int = 0) -> np.ndarray:
        """Impulse instants :math:`t_s` of one path."""
        return self.sample_times[self.fired[path]]

    def z_of(self, i: int) -> np.ndarray:
        """``(K, T, n_i)`` error of follower ``i``."""
        return self.z[..., self.follower_slices[i]]

    def x_of(self, i: int) -> np.ndarray:
        """``(K, T, n_i)`` physical state of follower ``i``."""
        s = self.follower_slices[i]
        return self.x[..., self.leader_dim + s.start:self.leader_dim + s.stop]

    @property
    def leader(self) -> np.ndarray:
        """``(K, T, n_0)`` leader state."""
        return self.x[..., :self.leader_dim]

    def to_json_dict(self) -> dict[str, Any]:
        """The CLI's JSON content."""
        def clean(a: np.ndarray) -> list:
            return [None if not math.isfinite(v) else v for v in np.asarray(a, float).tolist()]
        return {
            **self.meta,
            "times": self.times.tolist(),
            "mean_square": clean(self.mean_square),
            "mean_square_se": clean(self.mean_square_se),
            "updates": self.updates.tolist(),
            "event_times": self.event_times(0).tolist(),
            "diverged": int(self.diverged.sum()),
            "diverged_paths": np.flatnonzero(self.diverged).tolist(),
            "agent_names": self.agent_names,
        }


def _resolve(scenario: Scenario, controller: ControllerConfig | str | None) -> ControllerConfig:
    if isinstance(controller, ControllerConfig):
        return controller
    if controller is None:
        if not scenario.controllers:
            raise ConfigError("controller", "the scenario has no controller presets; pass a ControllerConfig")
        return next(iter(scenario.controllers.values()))
    return scenario.controller(controller)


def simulate(scenario: Scenario, controller: ControllerConfig | str | None = None, *,
             trigger: str = "petm", paths: int = 1, horizon: float | None = None,
             seed: int | None = 0, rng: np.random.Generator | None = None,
             model: str = "analysis", scheme: str = "euler", record_every: int = 1,
             keep_paths: int = 8, divergence_bound: float = 1e12, progress: bool = False) -> SimulationResult:
    """Simulate ``paths`` sample paths of the closed loop.

    Parameters
    ----------
    scenario
        The system.
    controller
        A :class:`ControllerConfig` or the name of a preset of ``scenario``
        (default: its first preset). With ``trigger="none"`` it only supplies
        :math:`P, \\gamma` for the recorded :math:`W`.
    trigger
        ``petm`` (eqs. (007)/(07)), ``periodic`` (every :math:`\\Delta`) or ``none``.
    paths
        Number of sample paths ``B``.
    horizon
        Simulated time :math:`T` (default: the scenario's); the grid has
        :math:`\\lceil T/dt \\rceil` steps.
    seed, rng
        Seed of a new ``numpy.random.Generator``, or the generator itself.
    model
        ``analysis`` or ``physical`` (see :mod:`petic_env.dynamics`).
    scheme
        ``euler`` or ``milstein``.
    record_every
        Record every this many steps (the last step is always recorded).
    keep_paths
        Number of paths whose full trajectories are kept.
    divergence_bound
        Paths with a state entry beyond this are stopped and flagged.
    progress
        Show a progress bar (tqdm).
    """
    if trigger not in TRIGGERS:
        raise ConfigError("trigger", f"expected one of {TRIGGERS}, got {trigger!r}")
    c = _resolve(scenario, controller)
    T = scenario.horizon if horizon is None else float(horizon)
    if not (math.isfinite(T) and T > 0):
        raise ConfigError("horizon", f"expected a positive horizon, got {horizon}")
    if not isinstance(record_every, int) or record_every < 1:
        raise ConfigError("record_every", f"expected a positive integer, got {record_every!r}")
    n_steps = max(1, math.ceil(T / scenario.dt - 1e-9))
    loop = ClosedLoop(scenario, c, paths, model=model, scheme=scheme, divergence_bound=divergence_bound)
    loop.reset(rng if rng is not None else np.random.default_rng(seed))
    petm = PeriodicEventTrigger(c.weight_matrix(loop.N * loop.m), c.decay_rate,
                                c.initial_threshold, c.trigger_threshold)
    petm.reset(loop.y)
    K = min(int(keep_paths), paths)
    n_samples = n_steps // loop.period_steps
    fired = np.zeros((paths, n_samples), dtype=bool)
    rec_t, rec_ms, rec_se, rec_live, rec_y, rec_x, rec_z, rec_W = [], [], [], [], [], [], [], []

    def record(time: float) -> None:
        y = loop.y                                          # (B, N, m)
        sq = np.einsum("bim,bim->b", y, y)[loop.alive]      # (live,)
        n = sq.shape[0]
        rec_t.append(time)
        rec_ms.append(sq.mean() if n else np.nan)
        rec_se.append(sq.std(ddof=1) / math.sqrt(n) if n > 1 else np.nan)
        rec_live.append(n)
        rec_y.append(y[:K])
        rec_x.append(loop.x[:K])
        rec_z.append(loop.z[:K])
        rec_W.append(petm.W(y[:K], time))

    record(0.0)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"simulate {trigger}", unit="step", mininterval=0.5)
    all_agents = np.ones((paths, loop.N), dtype=bool)
    for step in range(1, n_steps + 1):
        loop.step()
        if step % loop.period_steps == 0 and trigger != "none":
            s = step // loop.period_steps - 1
            time = step * scenario.dt
            if trigger == "petm":
                fire, _ = petm.check(loop.y, time)
            else:
                fire = np.ones(paths, dtype=bool)
            fire &= loop.alive
            if fire.any():
                loop.apply_impulse(all_agents & fire[:, None])
                petm.after_impulse(fire, loop.y, time)
            fired[:, s] = fire
        if step % record_every == 0 or step == n_steps:
            record(step * scenario.dt)
        if bar is not None and step % 50 == 0:
            bar.update(50)
    if bar is not None:
        bar.update(n_steps - bar.n)
        bar.close()

    diverged = ~loop.alive
    if diverged.any():
        warnings.warn(f"{int(diverged.sum())} of {paths} sample paths diverged (|state| > "
                      f"{divergence_bound:g} or non-finite) and were stopped; mean squares are over "
                      "the remaining paths", SimulationDiverged, stacklevel=2)
    dims = loop.space.dims
    offs = np.concatenate([[0], np.cumsum(dims)]).astype(int)
    return SimulationResult(
        times=np.asarray(rec_t), mean_square=np.asarray(rec_ms), mean_square_se=np.asarray(rec_se),
        live_paths=np.asarray(rec_live), y=np.stack(rec_y, axis=1), x=np.stack(rec_x, axis=1),
        z=np.stack(rec_z, axis=1), W=np.stack(rec_W, axis=1),
        sample_times=np.arange(1, n_samples + 1) * loop.period_steps * scenario.dt,
        fired=fired, updates=fired.sum(axis=1), agent_updates=loop.updates.copy(),
        diverged=diverged, diverged_time=np.where(diverged, loop.diverged_step * scenario.dt, np.nan),
        follower_slices=[slice(int(a), int(b)) for a, b in zip(offs[:-1], offs[1:], strict=True)],
        leader_dim=loop.n0, agent_names=scenario.agent_names,
        agent_kinds=[f.kind for f in scenario.followers],
        meta={"scenario": scenario.name, "controller": c.name, "trigger": trigger, "paths": paths,
              "horizon": n_steps * scenario.dt, "dt": scenario.dt, "seed": seed, "model": model,
              "scheme": scheme, "sampling_period": c.sampling_period},
    )
