"""Closed-loop simulation of the MAS under PETIC, batched over sample paths: the one entry point.

:func:`simulate` runs the closed loop on one of three engines, all built from the laws of
:mod:`petic_env.laws` and drawing the same Wiener increments for the same seed:

* ``fast`` (default): the compiled kernel (:mod:`petic_env.engines.fast`);
* ``reference``: :class:`ClosedLoop`, the readable numpy closed loop and the test oracle. It holds
  ``B`` sample paths in one ``(B, D)`` array and advances them together: an SDE step
  (:mod:`petic_env.dynamics`), and at each sampling instant :math:`\\iota\\Delta` the impulse of any
  agent that fires (:mod:`petic_env.impulse`). It is also the state of the RL environments;
* ``torch``: the dense formulation on torch tensors (:mod:`petic_env.engines.torch_engine`).

Controllers (``trigger``):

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
import sys
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from petic_env.dynamics import SCHEMES, StackedModel, draw_phases, euler_maruyama_step, milstein_step
from petic_env.errors import ConfigError, SimulationDiverged, check_int
from petic_env.impulse import impulse_basis
from petic_env.laws import impulse as impulse_law
from petic_env.laws import sde as sde_law
from petic_env.laws import trigger as trigger_law
from petic_env.laws.registry import REFERENCE_IMPLEMENTS, check_implements, feature_variants, scenario_kinds
from petic_env.scenario import ControllerConfig, Scenario
from petic_env.topology import edge_weights, energy_consumption
from petic_env.trigger import PeriodicEventTrigger

__all__ = ["ENGINES", "PATH_BLOCK", "THROUGHPUT", "TRIGGERS", "ClosedLoop", "SimulationResult", "check_memory",
           "estimate_seconds", "format_duration", "memory_estimate", "path_steps_per_second",
           "simulate"]

TRIGGERS = trigger_law.SIMULATION_RULES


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

    Raises
    ------
    UnimplementedVariant
        For a scenario, controller or scheme with a registered variant that :attr:`IMPLEMENTS` does not list
        (:func:`petic_env.laws.registry.check_implements`), before any step.
    """

    #: What the reference engine implements, per registry: :data:`petic_env.laws.registry.REFERENCE_IMPLEMENTS`
    #: (the table of every engine's declaration, which says what of this module's code each entry describes).
    IMPLEMENTS: dict[str, frozenset[str]] = REFERENCE_IMPLEMENTS

    def __init__(self, scenario: Scenario, controller: ControllerConfig, batch: int, *,
                 model: str = "analysis", scheme: str = "euler", divergence_bound: float = 1e12) -> None:
        if not isinstance(batch, int | np.integer) or batch < 1:
            raise ConfigError("paths", f"expected a positive integer number of paths, got {batch!r}")
        if scheme not in SCHEMES:
            raise ConfigError("scheme", f"expected one of {SCHEMES}, got {scheme!r}")
        check_implements("reference", self.IMPLEMENTS, nonlinearity=scenario_kinds(scenario),
                         impulse_form=controller.impulse_form, scheme=scheme,
                         **feature_variants(scenario, controller))
        if not (divergence_bound > 0):
            raise ConfigError("divergence_bound", f"expected a positive bound, got {divergence_bound}")
        scenario.validate_controller(controller)
        self.scenario = scenario
        self.controller = controller
        self.B = int(batch)
        self.model = StackedModel.build(scenario, model)
        self.dt = scenario.dt
        self.sqrt_dt = math.sqrt(self.dt)
        self.period_steps = trigger_law.sampling_steps(controller.sampling_period, self.dt)  # Delta / dt
        self.divergence_bound = float(divergence_bound)
        self._step_fn = {"euler": euler_maruyama_step, "milstein": milstein_step}[scheme]
        self.space = self.model.space
        self.N, self.m = self.space.N, self.space.m
        self.n0 = self.model.n0
        self.power = np.array([f.power for f in scenario.followers])  # beta_i, (N,)
        # agent index of each error coordinate, for per-agent impulse masks
        self._agent_of_coord = np.repeat(np.arange(self.N), self.space.dims)
        # actuation-delay history: y(t - tau_s) by linear interpolation between grid points
        self._lag_int, self._lag_frac, self._hist_len = impulse_law.delay_grid(controller.actuation_delay, self.dt)
        self.rng: np.random.Generator = np.random.default_rng()
        li = self.model.leader_input
        self.phase = np.zeros((self.B, 0 if li is None else li.size))  # (B, K) phases of the leader input

    # ------------------------------------------------------------------ state
    def reset(self, rng: np.random.Generator, initial_state: np.ndarray | None = None) -> None:
        """All paths to :math:`t = 0` at the scenario's initial values (or ``initial_state``, ``(B, D)``).

        With a leader input, the ``(B, K)`` phases are drawn from ``rng`` first
        (:func:`petic_env.dynamics.draw_phases`), before any increment; without one nothing is drawn."""
        self.rng = rng
        if self.model.leader_input is not None:
            self.phase = draw_phases(self.model.leader_input, rng, self.B)
        init = self.model.initial_state if initial_state is None else np.asarray(initial_state, float)
        self.S = np.array(np.broadcast_to(init, (self.B, self.model.dim)))  # (B, D)
        self.k = np.zeros(self.B, dtype=np.int64)          # step index per path
        self.updates = np.zeros((self.B, self.N), dtype=np.int64)  # n_i(t)
        self.alive = np.ones(self.B, dtype=bool)
        self.diverged_step = np.full(self.B, -1, dtype=np.int64)
        if self._hist_len:
            self._hist = np.repeat(self.S[None], self._hist_len, axis=0)  # (L, B, D) ring buffer

    @property
    def delay_history(self) -> np.ndarray | None:
        """The actuation delay's ring buffer of past states, ``(L, B, D)`` (row ``k % L`` holds step ``k``), the
        array itself (a compiled step writes it in place); ``None`` without a delay."""
        return self._hist if self._hist_len else None

    def reset_paths(self, mask: np.ndarray, initial_state: np.ndarray | None = None,
                    phase: np.ndarray | None = None) -> None:
        """Reset only the paths in ``mask`` (``(B,)`` bool), e.g. for vector-env autoreset; ``phase``
        (``(mask.sum(), K)``) the new episodes' leader-input phases (the caller draws them)."""
        init = self.model.initial_state if initial_state is None else np.asarray(initial_state, float)
        if phase is not None:
            self.phase[mask] = phase
        self.S[mask] = init
        self.k[mask] = 0
        self.updates[mask] = 0
        self.alive[mask] = True
        self.diverged_step[mask] = -1
        if self._hist_len:
            self._hist[:, mask] = init

    @property
    def _H(self) -> np.ndarray:
        """:math:`\\mathcal{L} + B` (built once)."""
        if "_H_cache" not in self.__dict__:
            from petic_env.topology import consensus_matrix

            self._H_cache = consensus_matrix(self.scenario.adjacency, self.scenario.pinning)
        return self._H_cache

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

        With additive noise ``dW`` carries its channels after the multiplicative ones; with a leader input the
        step adds :math:`\\mathcal{B}u_0(t_k)\\,dt` at each path's time :math:`t_k` and phases :attr:`phase`
        (:mod:`petic_env.dynamics`).
        """
        if dW is None:
            dW = self.rng.standard_normal((self.B, self.model.n_noise)) * self.sqrt_dt  # (B, n_noise)
        with np.errstate(over="ignore", invalid="ignore"):
            S_new = self._step_fn(self.model, self.S, dW, self.dt, self.t, self.phase)
            ok = sde_law.within_bound(S_new, sde_law.finite_bound(self.divergence_bound)).all(axis=1)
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
        rows = np.arange(self.B)
        sl0, sl1 = impulse_law.delay_slots(self.k, self._lag_int, self._hist_len)
        S_del = impulse_law.delayed_state(self._hist[sl0, rows], self._hist[sl1, rows], self._lag_frac)
        return self.model.virtual(S_del)

    def apply_impulse(self, agent_mask: np.ndarray, gains: np.ndarray | None = None,
                      controller: ControllerConfig | None = None, H: np.ndarray | None = None,
                      bracket: np.ndarray | None = None) -> np.ndarray:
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
        H
            Optional consensus matrices per path ``(B, N, N)`` in place of the scenario's
            :math:`\\mathcal{L} + B` (the env's switching or proximity graph and lossy channel,
            :mod:`petic_env.envs.network`).
        bracket
            Optional ``(B, N, m)`` bracket :math:`e_i` itself (a delayed channel,
            :func:`petic_env.laws.channel.delayed_bracket`), in place of :math:`H\\hat y`.

        Returns
        -------
        numpy.ndarray
            ``(B, sum n_i)`` applied jump :math:`\\Delta z` (zero where masked out).
        """
        c = controller or self.controller
        if controller is not None:
            check_implements("reference", self.IMPLEMENTS, impulse_form=c.impulse_form)
        agent_mask = np.asarray(agent_mask, dtype=bool) & self.alive[:, None]  # (B, N)
        k = c.gains if gains is None else gains
        y_hat = self.delayed_virtual()                                   # (B, N, m)
        u = impulse_basis(self.space, y_hat, self._H if H is None else H) if bracket is None \
            else self.space.from_virtual(bracket)                        # (B, sum n_i): Theta_i e_i
        scale = np.broadcast_to(impulse_law.impulse_scale(np.asarray(k), self.energy_weights(c)),
                                agent_mask.shape)                        # (B, N)
        jump = impulse_law.impulse_jump(u, scale[:, self._agent_of_coord], self.z, impulse_law.form_code(c.impulse_form))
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
        ``(K, S)`` bool: impulse of kept path ``k`` at sampling instant ``s`` (time ``sample_times[s]``).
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
    if controller is None:  # the preset every command uses by default
        from petic_env.theory import default_preset

        name = default_preset(scenario)
        if name is None:
            raise ConfigError("controller", "the scenario has no controller presets; pass a ControllerConfig")
        return scenario.controller(name)
    return scenario.controller(controller)


def _progress_bar_class() -> type:
    """``tqdm.auto.tqdm`` without its import cost outside Jupyter: ``tqdm.auto``'s under IPython or once it is
    imported anyway, else the console bar that ``tqdm.auto`` resolves to there (``tqdm.std.tqdm``;
    ``tqdm.auto`` adds an asyncio subclass, whose import costs a short run about 40 ms, issue 22)."""
    if "IPython" in sys.modules or "tqdm.auto" in sys.modules:
        from tqdm.auto import tqdm
    else:
        from tqdm.std import tqdm
    return tqdm


ENGINES = ("fast", "reference", "torch")
PATH_BLOCK = 65_536  # paths per block of a run (more paths: blocks seeded as ``--chunks``, see simulate())


def check_engine(engine: str) -> None:
    if engine not in ENGINES:
        raise ConfigError("engine", f"expected one of {ENGINES}, got {engine!r}")
    if engine == "fast":
        from petic_env.engines.rows import HAVE_NUMBA

        if not HAVE_NUMBA:
            raise ConfigError("engine", "engine 'fast' needs numba (pip install numba); engine='reference' "
                                        "runs without it")


def block_sizes(paths: int, path_block: int = PATH_BLOCK) -> list[int]:
    """Paths per block: one block up to ``path_block`` paths, else ``ceil(paths / path_block)`` blocks of the
    ``numpy.array_split`` sizes (the chunks of ``--chunks``)."""
    n = max(1, -(-paths // path_block))
    return [len(a) for a in np.array_split(np.arange(paths), n)] if n > 1 else [paths]


def block_generators(n_blocks: int, seed: int | None, rng: np.random.Generator | None) -> list[np.random.Generator]:
    """The generators of the blocks: ``default_rng(seed)`` (or ``rng``) for one block, else the children
    ``default_rng(SeedSequence(seed).spawn(n)[i])`` (or ``rng.spawn(n)``) -- the rule of
    :func:`petic_env.distributed.simulate_distributed`, so ``simulate(paths=B)`` equals its ``chunks=n``."""
    if n_blocks == 1:
        return [rng if rng is not None else np.random.default_rng(seed)]
    if rng is not None:
        return list(rng.spawn(n_blocks))
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(n_blocks)]


def memory_estimate(scenario: Scenario, controller: ControllerConfig, paths: int, n_steps: int, *,
                    record_every: int = 1, keep_paths: int = 8, engine: str = "fast",
                    path_block: int = PATH_BLOCK) -> int:
    """Bytes a run needs beyond the interpreter: the largest block's working set, the per-path results of
    every path and the recorded grid (the kept trajectories included)."""
    D = scenario.leader.dim + sum(f.dim for f in scenario.followers)
    N = scenario.num_followers
    L = impulse_law.delay_grid(controller.actuation_delay, scenario.dt)[2]
    Bb = min(paths, path_block)
    per_path_block = 8 * D * (1 + L + (2 if engine == "fast" else 12)) + 8 * N * 2 + 64
    n_rec = 1 + n_steps // record_every + 1
    K = min(keep_paths, paths)
    results = paths * (8 + 8 * N + 1 + 8)  # updates, agent_updates, diverged, diverged_time
    grid = n_rec * 8 * (4 + K * (3 * D + 2))  # statistics and the kept paths' x, z, y, W, states
    samples = (n_steps // trigger_law.sampling_steps(controller.sampling_period, scenario.dt) + 1) * (K + 8)
    return int(Bb * per_path_block + results + grid + samples)


#: Conservative path-steps per second of each engine, by paths per block (rows ``(B, rate)``: the rate of the
#: largest ``B`` at most the run's paths per block). Each is about a third of the slowest of five rounds in
#: docs/benchmarks.md ("Simulation: path-steps per second", uav_ugv, 2 cores): fast 189 k / 11.9 M / 28.2 M
#: (median 322 k / 14.6 M / 31.5 M) at B = 1 / 100 / 10,000; torch (cpu) 6.39 k / 448 k / 1.95 M; reference
#: (numpy) 11.1 k / 799 k / 933 k. A third leaves room for the Milstein scheme, the physical model, larger
#: scenarios and busy cores, so a run estimated above a limit is really long.
THROUGHPUT: dict[str, tuple[tuple[int, float], ...]] = {
    "fast": ((1, 6.0e4), (100, 4.0e6), (10_000, 1.0e7)),
    "torch": ((1, 2.0e3), (100, 1.5e5), (10_000, 6.5e5)),
    "reference": ((1, 4.0e3), (100, 2.5e5), (10_000, 3.0e5)),
}


def path_steps_per_second(engine: str, paths: int, path_block: int = PATH_BLOCK) -> float:
    """The conservative throughput (:data:`THROUGHPUT`) of ``engine`` for a run of ``paths`` paths.

    Parameters
    ----------
    engine
        ``fast``, ``reference`` or ``torch``.
    paths
        Paths of the run (or of one chunk); blocks of at most ``path_block`` paths run one after the other.
    path_block
        Paths per block (:func:`simulate`).

    Returns
    -------
    float
        Path-steps per second.
    """
    B = max(1, min(int(paths), int(path_block)))
    rows = THROUGHPUT.get(engine, THROUGHPUT["reference"])
    return max((rate for b, rate in rows if b <= B), default=rows[0][1])


def estimate_seconds(paths: int, n_steps: int, engine: str = "fast", path_block: int = PATH_BLOCK) -> float:
    """A conservative estimate of the compute time of ``paths`` paths of ``n_steps`` steps, in seconds.

    ``paths * n_steps`` path-steps at :func:`path_steps_per_second`; on one machine (a Ray cluster divides
    it by its machines).

    Parameters
    ----------
    paths
        Sample paths.
    n_steps
        Steps per path, ``ceil(T / dt)``.
    engine
        The engine.
    path_block
        Paths per block (:func:`simulate`).

    Returns
    -------
    float
        Seconds.
    """
    return float(paths) * float(n_steps) / path_steps_per_second(engine, paths, path_block)


def format_duration(seconds: float) -> str:
    """``seconds`` in words: ``45 s``, ``12 min``, ``3.4 h``, ``5.2 days``, ``3.1 years``."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    if seconds < 730 * 86400:
        return f"{seconds / 86400:.1f} days"
    return f"{seconds / (365.25 * 86400):.3g} years"


def available_memory() -> int | None:
    """Bytes of memory available to this process (``/proc/meminfo``'s MemAvailable), ``None`` if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        return None
    return None


def check_memory(needed: int, what: str = "this run", field: str = "paths", remedies: str | None = None) -> None:
    """Refuse a run needing more than 80 % of the available memory, before any work.

    Parameters
    ----------
    needed
        Bytes the run needs (:func:`memory_estimate`).
    what
        The run in words (``"1,000,000 envs"``).
    field
        The argument the user gave that sets the size (``paths``, ``--paths``, ``num_envs``), named by the
        :class:`~petic_env.errors.ConfigError`.
    remedies
        What the user can change, in words naming only arguments that exist for the caller; default: the
        options of :func:`simulate` (``paths``, ``horizon``, ``keep_paths``).
    """
    avail = available_memory()
    if avail is not None and needed > 0.8 * avail:
        if remedies is None:
            remedies = "use fewer paths, a shorter horizon, a larger record_every or fewer keep_paths"
        raise ConfigError(field, f"{what} needs about {needed / 2**30:.1f} GiB, more than the "
                                 f"{avail / 2**30:.1f} GiB available; {remedies}")


def simulate(scenario: Scenario, controller: ControllerConfig | str | None = None, *,
             trigger: str = "petm", paths: int = 1, horizon: float | None = None,
             seed: int | None = 0, rng: np.random.Generator | None = None,
             model: str = "analysis", scheme: str = "euler", record_every: int = 1,
             keep_paths: int = 8, divergence_bound: float = 1e12, progress: bool = False,
             engine: str = "fast", device: str | None = None, threads: int | None = None,
             path_block: int = PATH_BLOCK, check_memory_first: bool = True) -> SimulationResult:
    """Simulate ``paths`` sample paths of the closed loop.

    Parameters
    ----------
    scenario
        The system.
    controller
        A :class:`ControllerConfig` or the name of a preset of ``scenario``
        (default: :func:`petic_env.theory.default_preset`, ``certified`` when the scenario has it). With ``trigger="none"`` it only supplies
        :math:`P, \\gamma` for the recorded :math:`W`.
    trigger
        ``petm`` (eqs. (007)/(07)), ``periodic`` (every :math:`\\Delta`) or ``none``.
    paths
        Number of sample paths ``B``.
    horizon
        Simulated time :math:`T` (default: the scenario's); the grid has
        :math:`\\lceil T/dt \\rceil` steps.
    seed, rng
        Seed (an integer >= 0) of a new ``numpy.random.Generator``, or the generator itself.
    model
        ``analysis`` or ``physical`` (see :mod:`petic_env.dynamics`).
    scheme
        ``euler`` or ``milstein``.
    record_every
        Record every this many steps (the last step is always recorded).
    keep_paths
        Number of paths whose full trajectories (and impulse flags) are kept (at most the first block's,
        ``path_block``).
    divergence_bound
        Paths with a state entry beyond this are stopped and flagged.
    progress
        Show a progress bar (tqdm).
    engine
        ``fast`` (default: the compiled kernel, :mod:`petic_env.engines.fast`), ``reference`` (the readable
        numpy closed loop :class:`ClosedLoop`, the test oracle) or ``torch`` (:mod:`petic_env.engines.torch_engine`,
        ``device=``). The same seed gives the same numbers on every engine (to round-off; trigger events
        exactly).
    device
        Torch device of ``engine="torch"`` (default ``cpu``).
    threads
        Threads of the fast engine (default: all cores).
    path_block
        Paths per block. A run of more paths is split into ``ceil(paths / path_block)`` blocks of the
        ``numpy.array_split`` sizes, block ``i`` seeded with ``SeedSequence(seed).spawn(n)[i]`` (the rule of
        ``--chunks``), and run one block after the other, so memory does not grow with ``paths`` beyond the
        per-path counts; the statistics are pooled exactly (Chan's formula).
    check_memory_first
        Refuse a run that would not fit in the available memory (:func:`memory_estimate`), before any work.

    Returns
    -------
    SimulationResult
        The same fields whatever the engine.
    """
    if trigger not in TRIGGERS:
        raise ConfigError("trigger", f"expected one of {TRIGGERS}, got {trigger!r}")
    check_engine(engine)
    if device is not None and engine != "torch":
        raise ConfigError("device", "device= needs engine='torch'")
    if scheme not in SCHEMES:
        raise ConfigError("scheme", f"expected one of {SCHEMES}, got {scheme!r}")
    if not isinstance(paths, int | np.integer) or isinstance(paths, bool) or paths < 1:
        raise ConfigError("paths", f"expected a positive integer number of paths, got {paths!r}")
    if rng is None and seed is not None and (not isinstance(seed, int | np.integer) or isinstance(seed, bool)
                                             or seed < 0):
        raise ConfigError("seed", f"expected an integer >= 0 (or None for fresh entropy), got {seed!r}")
    if not isinstance(record_every, int | np.integer) or record_every < 1:
        raise ConfigError("record_every", f"expected a positive integer, got {record_every!r}")
    if not isinstance(keep_paths, int | np.integer) or keep_paths < 0:
        raise ConfigError("keep_paths", f"expected an integer >= 0, got {keep_paths!r}")
    if not isinstance(path_block, int | np.integer) or path_block < 1:
        raise ConfigError("path_block", f"expected a positive integer, got {path_block!r}")
    if threads is not None:
        if engine != "fast":
            raise ConfigError("threads", "threads= is for engine='fast'")
        import numba

        check_int(threads, "threads", 1, numba.config.NUMBA_NUM_THREADS)
    if not (divergence_bound > 0):
        raise ConfigError("divergence_bound", f"expected a positive bound, got {divergence_bound}")
    c = _resolve(scenario, controller)
    scenario.validate_controller(c)
    T = scenario.horizon if horizon is None else float(horizon)
    if not (math.isfinite(T) and T > 0):
        raise ConfigError("horizon", f"expected a positive horizon, got {horizon}")
    if T < scenario.dt:  # ceil(T / dt) = 1 step would simulate dt, not T
        raise ConfigError("horizon", f"expected a horizon >= dt = {scenario.dt:g} s (one step of the scenario "
                          f"{scenario.name!r}), got {T:g}")
    if T / scenario.dt > 2.0 ** 53:  # step counts stay exact int64
        raise ConfigError("horizon", f"expected at most 2**53 steps of dt = {scenario.dt:g} s, got {horizon!r}")
    n_steps = sde_law.horizon_steps(T, scenario.dt)
    paths, keep = int(paths), min(int(keep_paths), int(paths))
    if check_memory_first:
        check_memory(memory_estimate(scenario, c, paths, n_steps, record_every=record_every, keep_paths=keep,
                                     engine=engine, path_block=path_block))
    from petic_env.engines.plan import KernelPlan

    plan = KernelPlan.build(scenario, c, model=model)
    sizes = block_sizes(paths, path_block)
    keep = min(keep, sizes[0])  # the kept paths are the first block's first ones
    gens = block_generators(len(sizes), seed, rng)
    bar = None
    if progress:
        tqdm = _progress_bar_class()
        bar = tqdm(total=paths * n_steps, desc=f"simulate {trigger} ({engine})", unit="path-step",
                   unit_scale=True, mininterval=0.5)
    outs = []
    try:
        for i, (B, gen) in enumerate(zip(sizes, gens, strict=True)):
            kw = dict(rule=trigger, scheme=scheme, rec_every=record_every,
                      bound=float(divergence_bound), keep=keep if i == 0 else 0)
            tick = (lambda k, B=B: bar.update(B * k)) if bar is not None else None  # noqa: E731
            if engine == "fast":
                from petic_env.engines.fast import run_fast

                out = run_fast(plan, gen, B, n_steps, threads=threads, progress=tick, **kw)
            elif engine == "torch":
                from petic_env.engines.torch_engine import run_torch

                out = run_torch(plan, gen, B, n_steps, device=device, progress=tick, **kw)
            else:
                out = _run_reference(scenario, c, gen, B, n_steps, model=model, scheme=scheme,
                                     divergence_bound=float(divergence_bound), trigger=trigger,
                                     record_every=record_every, keep=kw["keep"],
                                     bar=bar if len(sizes) == 1 else None)
            outs.append(out)
            if bar is not None:
                bar.update(B * n_steps - (bar.n - sum(sizes[:i]) * n_steps))
    finally:
        if bar is not None:
            bar.close()
    result = _result(scenario, c, plan, outs, n_steps, record_every, keep)
    result.meta.update({"scenario": scenario.name, "controller": c.name, "trigger": trigger, "paths": paths,
                        "horizon": n_steps * scenario.dt, "requested_horizon": T, "steps": n_steps, "dt": scenario.dt,
                        "seed": seed, "model": model, "scheme": scheme, "sampling_period": c.sampling_period,
                        "engine": engine, "blocks": len(sizes)})
    diverged = result.diverged
    if diverged.any():
        warnings.warn(f"{int(diverged.sum())} of {paths} sample paths diverged (|state| > "
                      f"{divergence_bound:g} or non-finite) and were stopped; mean squares are over "
                      "the remaining paths", SimulationDiverged, stacklevel=2)
    return result


def _run_reference(scenario: Scenario, c: ControllerConfig, rng: np.random.Generator, B: int, n_steps: int, *,
                   model: str, scheme: str, divergence_bound: float, trigger: str, record_every: int, keep: int,
                   bar: Any = None) -> Any:
    """The readable closed loop on ``B`` paths (:class:`ClosedLoop`, :class:`PeriodicEventTrigger`)."""
    from petic_env.engines.fast import BlockOutput, n_record

    check_implements("reference", ClosedLoop.IMPLEMENTS, trigger=trigger)
    loop = ClosedLoop(scenario, c, B, model=model, scheme=scheme, divergence_bound=divergence_bound)
    loop.reset(rng)
    petm = PeriodicEventTrigger(c.weight_matrix(loop.N * loop.m), c.decay_rate,
                                c.initial_threshold, c.trigger_threshold)
    petm.reset(loop.y)
    n_samples = n_steps // loop.period_steps
    n_rec = n_record(n_steps, record_every)
    fired_keep = np.zeros((keep, n_samples), dtype=bool)
    n_fired = np.zeros(B, dtype=np.int64)
    rsum, rM2, rn = np.zeros(n_rec), np.zeros(n_rec), np.zeros(n_rec, dtype=np.int64)
    traj = np.zeros((keep, n_rec, loop.model.dim))

    def record(ri: int) -> None:
        y = loop.y                                          # (B, N, m)
        sq = np.einsum("bim,bim->b", y, y)[loop.alive]      # (live,)
        n = sq.shape[0]
        rsum[ri] = sq.sum()
        rM2[ri] = ((sq - rsum[ri] / n) ** 2).sum() if n else 0.0
        rn[ri] = n
        traj[:, ri] = loop.S[:keep]                         # a copy: nothing of the batch is kept alive

    record(0)
    all_agents = np.ones((B, loop.N), dtype=bool)
    rule = trigger_law.rule_code(trigger)
    for step in range(1, n_steps + 1):
        loop.step()
        if step % loop.period_steps == 0 and trigger != "none":
            s = step // loop.period_steps - 1
            time = step * scenario.dt
            if trigger_law.reads_W(rule):  # (007)/(07), with the mixed threshold's epsilon
                fire = trigger_law.fires(rule, petm.W(loop.y, time), petm.psi, petm.last_W, 0.0, c.trigger_offset)
            else:  # the rule's own definition (periodic; an undeclared rule was refused above)
                fire = trigger_law.fires(rule, np.zeros(B), 1.0, 1.0, 0.0)
            fire &= loop.alive
            if fire.any():
                loop.apply_impulse(all_agents & fire[:, None])
                petm.after_impulse(fire, loop.y, time)
            n_fired += fire
            fired_keep[:, s] = fire[:keep]
        if step % record_every == 0 or step == n_steps:
            record(step // record_every if step % record_every == 0 else n_steps // record_every + 1)
        if bar is not None and step % 50 == 0:
            bar.update(50 * B)
    return BlockOutput(alive=loop.alive.copy(), dstep=loop.diverged_step.copy(), updates=loop.updates.copy(),
                       n_fired=n_fired, fired_keep=fired_keep, rsum=rsum, rM2=rM2, rn=rn, traj=traj)


def _result(scenario: Scenario, c: ControllerConfig, plan: Any, outs: list, n_steps: int, record_every: int,
            keep: int) -> SimulationResult:
    """The :class:`SimulationResult` of the blocks ``outs`` (statistics pooled by Chan's formula)."""
    sm = plan.model
    rsum = np.stack([o.rsum for o in outs])
    rM2 = np.stack([o.rM2 for o in outs])
    rn = np.stack([o.rn for o in outs])
    if len(outs) > 1:
        from petic_env.engines.fast import combine

        tot, M2, n = combine(rsum, rM2, rn)
    else:
        tot, M2, n = rsum[0], rM2[0], rn[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, tot / np.maximum(n, 1), np.nan)
        se = np.where(n > 1, np.sqrt(np.maximum(M2, 0.0) / np.maximum(n - 1, 1)) / np.sqrt(np.maximum(n, 1)), np.nan)
    if record_every == 1:
        steps = np.arange(n_steps + 1)
    else:
        st = list(range(0, n_steps + 1, record_every))
        if st[-1] != n_steps:
            st.append(n_steps)
        steps = np.asarray(st)
    times = steps * scenario.dt
    traj = outs[0].traj[:keep]                                # (K, T, D)
    Kt = traj.reshape(-1, sm.dim)
    y = sm.virtual(Kt).reshape(keep, len(times), sm.space.N, sm.space.m)
    x = sm.physical(Kt).reshape(keep, len(times), -1)
    z = sm.errors(Kt).reshape(keep, len(times), -1)
    P = c.weight_matrix(sm.space.N * sm.space.m)
    yf = y.reshape(keep, len(times), -1)                      # (K, T, N m)
    W = trigger_law.lyapunov_W(np.einsum("kta,ab,ktb->kt", yf, P, yf), c.decay_rate, times[None, :])
    dstep = np.concatenate([o.dstep for o in outs])
    alive = np.concatenate([o.alive for o in outs])
    q = plan.q
    n_samples = n_steps // q
    dims = sm.space.dims
    offs = np.concatenate([[0], np.cumsum(dims)]).astype(int)
    return SimulationResult(
        times=times, mean_square=mean, mean_square_se=se, live_paths=n.astype(np.int64), y=y, x=x, z=z, W=W,
        sample_times=np.arange(1, n_samples + 1) * q * scenario.dt,
        fired=np.asarray(outs[0].fired_keep[:keep], dtype=bool),
        updates=np.concatenate([o.n_fired for o in outs]).astype(np.int64),
        agent_updates=np.concatenate([o.updates for o in outs]).astype(np.int64),
        diverged=~alive, diverged_time=np.where(~alive, dstep * scenario.dt, np.nan),
        follower_slices=[slice(int(a), int(b)) for a, b in zip(offs[:-1], offs[1:], strict=True)],
        leader_dim=sm.n0, agent_names=scenario.agent_names, agent_kinds=[f.kind for f in scenario.followers],
        meta={})
