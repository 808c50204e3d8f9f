"""Shared fixtures: the built-in UAV-UGV scenario and a builder of small linear scenarios."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pytest

import petic_env
from petic_env import ControllerConfig, Follower, Leader, Scenario

# A 2x2 drift/diffusion used by the small scenarios (a damped oscillator with
# multiplicative noise on both components).
C_SMALL = np.array([[0.0, 1.0], [-1.0, -0.2]])
D_SMALL = np.array([[0.0, 0.3], [0.0, 0.2]])


@pytest.fixture(scope="session")
def uav_ugv() -> Scenario:
    """The paper's section IV example as shipped (``petic_env/scenarios/uav_ugv.yaml``)."""
    return petic_env.load_scenario("uav_ugv")


def make_controller(n_followers: int, *, gains: Sequence[float] | None = None, alpha: float = 1.0,
                    energy_offset: float = 0.1, trigger_weight=1.0, sampling_period: float = 0.1,
                    initial_threshold: float = 1.2, trigger_threshold: float = 1.1,
                    decay_rate: float = 0.1, actuation_delay: float = 0.0,
                    impulse_form: str = "additive", name: str = "test") -> ControllerConfig:
    """A test-local controller; defaults are mild negative gains."""
    if gains is None:
        gains = [-0.3] * n_followers
    return ControllerConfig(gains=np.asarray(gains, float), alpha=alpha, energy_offset=energy_offset,
                            trigger_weight=trigger_weight, sampling_period=sampling_period,
                            initial_threshold=initial_threshold, trigger_threshold=trigger_threshold,
                            decay_rate=decay_rate, actuation_delay=actuation_delay,
                            impulse_form=impulse_form, name=name)


def make_linear_scenario(*, C0=C_SMALL, D0=D_SMALL, leader_x0=(1.0, -0.5),
                         followers: Sequence[dict] | None = None,
                         adjacency=((0.0, 1.0), (0.5, 0.0)), pinning=(1.0, 0.0),
                         dt: float = 0.01, horizon: float = 1.0, noise: str = "shared",
                         energy_model: str = "linear", update_cost: float = 0.0,
                         controller: ControllerConfig | None = None) -> Scenario:
    """A small linear (f = 0) scenario.

    Default: leader n0 = 2, two followers with n_i = 2, Xi_i = I, C_i = C0, D_i = D0
    (so Assumption 2 holds), m = 2 and Phi_i = Theta_i = I. Each entry of
    ``followers`` overrides fields of the default follower dict.
    """
    C0 = np.asarray(C0, float)
    n0 = C0.shape[0]
    if followers is None:
        followers = [dict(initial_state=[2.0, 0.5]), dict(initial_state=[-1.0, 1.5])]
    fs = []
    for k, over in enumerate(followers):
        n = np.asarray(over.get("C", C0)).shape[0]
        base = dict(name=f"agent_{k}", kind="agent", C=C0, D=np.asarray(D0, float), Xi=np.eye(n0),
                    Phi=np.eye(n0), Theta=np.eye(n0), offset=np.zeros(n),
                    initial_state=np.zeros(n), power=0.0)
        base.update(over)
        fs.append(Follower(**base))
    controllers = {} if controller is None else {controller.name: controller}
    return Scenario(leader=Leader(C=C0, D=np.asarray(D0, float), initial_state=np.asarray(leader_x0, float)),
                    followers=tuple(fs), adjacency=np.asarray(adjacency, float),
                    pinning=np.asarray(pinning, float), noise=noise, energy_model=energy_model,
                    update_cost=update_cost, dt=dt, horizon=horizon, controllers=controllers,
                    name="linear-test")


@pytest.fixture(scope="session")
def linear_scenario() -> Callable[..., Scenario]:
    """Builder of small linear scenarios (see :func:`make_linear_scenario`)."""
    return make_linear_scenario


@pytest.fixture(scope="session")
def controller_factory() -> Callable[..., ControllerConfig]:
    """Builder of test-local controllers (see :func:`make_controller`)."""
    return make_controller


_LOCKER = """
import sys
from petic_env.safeio import lock_output_dir
lock_output_dir(sys.argv[1], "--out")
print("locked", flush=True)
sys.stdin.readline()
"""


@pytest.fixture()
def other_run_holds():
    """``hold(folder)``: another process takes ``folder``'s lock with :func:`petic_env.safeio.lock_output_dir` (as a
    petic run does) and holds it until the test ends; returns its pid."""
    import subprocess
    import sys

    procs = []

    def hold(folder):  # noqa: ANN001, ANN202
        folder.mkdir(parents=True, exist_ok=True)
        proc = subprocess.Popen([sys.executable, "-c", _LOCKER, str(folder)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc.pid

    yield hold
    for proc in procs:
        proc.communicate("\n", timeout=60)
