"""Every law of the paper, written once (``docs/architecture.md``).

=============================  =================================================  ======================
module                         law                                                paper
=============================  =================================================  ======================
:mod:`.nonlinearity`           the kinds of :math:`f_{xi}`, Lipschitz constants   (01)-(02), Assumption 3
:mod:`.sde`                    Euler-Maruyama and Milstein updates                (01)-(03), (05)
:mod:`.topology`               :math:`\\tau_i(t)`, :math:`e^{-\\alpha\\tau_i(t)}`     section II-B
:mod:`.impulse`                the jump of (00) and (000)/(15), both forms        (00), (06), (000), (15)
:mod:`.trigger`                :math:`W(y)`, the PETM test and the firing rules   (007), (07)
:mod:`.reward`                 the environments' reward terms and observations    --
=============================  =================================================  ======================

Each law is a plain Python function of arithmetic and :mod:`.primitives`: elementwise on NumPy arrays
(the reference engine) and torch tensors (the torch engine), and compiled and inlined where numba
code calls it (the fast engine). Engines own loops, batching and memory layout only.

:data:`REGISTRIES` lists what the all-engines test enumerates.
"""

from petic_env.laws import channel, graph, impulse, nonlinearity, primitives, reward, sde, topology, trigger

#: what an environment's action replaces (``EnvConfig.action_mode``): the firing decision, psi_2, k_i, or
#: the firing decision and k_i together; the env step's mode code is the index
ACTION_MODES = ("trigger", "threshold", "gain", "impulse")
#: per action mode, how its action entries are checked (``envs/kernel.py: _invalid_action``): ``binary`` -- only 0 and
#: 1 are allowed (else the bounds); ``entries`` -- entries per agent (2: the second half of a row has the second
#: bounds, the gains)
ACTION_MODE_BINARY = {"trigger": True, "threshold": False, "gain": False, "impulse": False}
ACTION_MODE_ENTRIES = {"trigger": 1, "threshold": 1, "gain": 1, "impulse": 2}
#: the safe learning modes (``EnvConfig.shield``, :mod:`petic_env.shield`)
SHIELDS = ("petm", "certified-gains", "petm+certified-gains")

#: the PETM's threshold: ``relative`` :math:`\\psi W(y(t_s))` (eqs. (007)/(07)), ``mixed`` plus :math:`\\varepsilon > 0`
#: (``ControllerConfig.trigger_offset``, :func:`.trigger.petm_fires`)
PETM_THRESHOLDS = ("relative", "mixed")
#: the process noise: ``multiplicative`` :math:`D_i x_i d\\omega` (always), ``additive`` :math:`G_i dw^a_i` as well
#: (``Follower.additive_noise``, :func:`.sde.exogenous`)
PROCESS_NOISES = ("multiplicative", "additive")
#: the leader's input: ``none`` (eq. (01)) or ``sinusoidal`` (``Scenario.leader_input``, :func:`.sde.sinusoid`)
LEADER_INPUTS = ("none", "sinusoidal")

#: every registered variant of the closed loop, by dimension (``tests/test_engines.py`` enumerates them)
REGISTRIES = {
    "nonlinearity": nonlinearity.KINDS,
    "trigger": trigger.TRIGGER_RULES,
    "impulse_form": impulse.IMPULSE_FORMS,
    "scheme": sde.SCHEMES,
    "action_mode": ACTION_MODES,
    "reward_term": tuple(reward.REWARD_TERMS),
    "reward_mode": reward.REWARD_MODES,
    "shield": SHIELDS,
    "petm_threshold": PETM_THRESHOLDS,
    "process_noise": PROCESS_NOISES,
    "leader_input": LEADER_INPUTS,
    # the env's network (EnvConfig.packet_loss / switching / proximity_radius; petic_env.envs.network)
    "channel": channel.CHANNELS,
    "channel_delay": channel.CHANNEL_DELAYS,
    "graph_process": graph.GRAPH_PROCESSES,
}

__all__ = ["ACTION_MODES", "ACTION_MODE_BINARY", "ACTION_MODE_ENTRIES", "LEADER_INPUTS", "PETM_THRESHOLDS", "PROCESS_NOISES", "REGISTRIES", "SHIELDS", "channel", "graph", "impulse", "nonlinearity", "primitives", "reward", "sde", "topology", "trigger"]
