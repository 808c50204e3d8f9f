"""The env's network (:mod:`petic_env.envs.network`): switching and proximity graphs and the lossy channel in the
env step, against cases whose answer is known without the feature (limits that make it the fixed graph or no
impulse), a direct distance computation, batch against singles, and seeds."""

from __future__ import annotations

import numpy as np
import pytest

import petic_env
from petic_env.envs.core import EnvConfig, PeticCore
from petic_env.errors import ConfigError


def _run(steps: int = 25, seed: int = 3, fire=None, **kw):  # noqa: ANN001, ANN202
    """Observations, rewards and message counts of one episode prefix of the numpy env step."""
    env = petic_env.parallel_env(backend="numpy", **kw)
    obs, _ = env.reset(seed=seed)
    out = []
    for k in range(steps):
        act = {a: int(fire(k, i)) if fire else int((k + i) % 2 == 0) for i, a in enumerate(env.agents)}
        obs, rew, _, _, info = env.step(act)
        out.append((np.stack([obs[a] for a in env.possible_agents]), np.array([rew[a] for a in env.possible_agents]),
                    np.array([info[a]["messages"] for a in env.possible_agents])))
    return out


def _same(a, b) -> None:  # noqa: ANN001
    for (oa, ra, ma), (ob, rb, mb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ma, mb)


def test_a_radius_beyond_every_distance_is_the_fixed_graph() -> None:
    """Every pair within the radius: the proximity graph is the scenario's, and so is every number."""
    _same(_run(proximity_radius=1e9), _run())


def test_switching_among_copies_of_the_graph_is_the_fixed_graph() -> None:
    """``drop`` -> 0 keeps every edge in every subgraph: the chain switches among copies of the graph."""
    _same(_run(switching={"graphs": 3, "stay": 0.5, "drop": 1e-12}), _run())


def test_messages_are_counted_as_sent_whether_or_not_they_arrive() -> None:
    lossy, lossless = _run(packet_loss=0.5), _run()
    for (_o1, _, m1), (_o2, _, m2) in zip(lossy, lossless, strict=True):
        np.testing.assert_array_equal(m1, m2)
    assert not np.array_equal(lossy[-1][0], lossless[-1][0]), "lost messages change the impulses"


def test_every_message_lost_is_no_impulse() -> None:
    """With (almost) every message lost the bracket of (00) is 0, so firing at every instant moves the state
    exactly as never firing does."""
    lost = _run(packet_loss=1 - 1e-15, fire=lambda k, i: True)
    never = _run(fire=lambda k, i: False)
    for (o1, _, _), (o2, _, _) in zip(lost, never, strict=True):
        np.testing.assert_array_equal(o1[:, :6], o2[:, :6])  # y_i: the same path (same Wiener increments)


@pytest.mark.parametrize("kw", [{"packet_loss": 0.3}, {"switching": {"graphs": 3}}, {"proximity_radius": 4.0},
                                {"message_delay": 3, "packet_loss": 0.1}])
def test_a_batch_equals_single_envs_seeded_alike_and_seeds_reproduce(kw: dict) -> None:
    cfg = EnvConfig(backend="numpy", horizon=0.3, **kw)
    B = 3
    batch = PeticCore(cfg, num_envs=B)
    batch.reset(np.ones(B, bool), [np.random.default_rng(10 + b) for b in range(B)])
    singles = [PeticCore(cfg, num_envs=1) for _ in range(B)]
    for b, core in enumerate(singles):
        core.reset(np.ones(1, bool), [np.random.default_rng(10 + b)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = (rng.random((B, batch.N)) < 0.5).astype(np.int64)
        out = batch.step(action)
        for b, core in enumerate(singles):
            one = core.step(action[b:b + 1])
            np.testing.assert_allclose(one["reward"][0], out["reward"][b], rtol=1e-12, atol=0)
            np.testing.assert_array_equal(one["messages"][0], out["messages"][b])
        if out["truncated"].any():
            break
    np.testing.assert_allclose(batch.observations(), np.concatenate([c.observations() for c in singles]), rtol=1e-6)
    a, b = _run(seed=5, **kw), _run(seed=5, **kw)
    _same(a, b)
    assert not np.array_equal(_run(seed=6, **kw)[-1][0], a[-1][0])


def test_the_proximity_graph_of_the_env_against_a_direct_distance_computation() -> None:
    from petic_env.tasks import task_scenario

    sc = task_scenario("fleet-8")
    core = PeticCore(EnvConfig(scenario=sc, backend="numpy", proximity_radius=8.0, horizon=0.3), num_envs=2)
    core.reset(np.ones(2, bool), [np.random.default_rng(b) for b in range(2)])
    core.step(np.ones((2, core.N)))
    A, b = core._graphs()
    x = core.loop.x                                                   # (B, D) physical coordinates
    n0 = sc.leader.dim
    for env in range(2):
        pos, k = [], n0
        for f in sc.followers:                                        # Phi_i x_i, its first three entries
            pos.append((f.Phi @ x[env, k:k + f.dim])[:3])
            k += f.dim
        for i in range(core.N):
            for j in range(core.N):
                near = float(np.sum((pos[i] - pos[j]) ** 2)) <= 8.0 ** 2
                assert A[env, i, j] == (sc.adjacency[i, j] if near and i != j else 0.0), (env, i, j)
        np.testing.assert_array_equal(b[env], sc.pinning)            # the leader links stay fixed


def test_the_switching_graph_shows_in_the_observation_and_the_messages() -> None:
    """The observed bracket e_i and the messages use each env's current graph (not the scenario's)."""
    from petic_env.impulse import consensus_bracket
    from petic_env.laws.reward import observation_layout
    from petic_env.topology import consensus_matrix

    core = PeticCore(EnvConfig(backend="numpy", switching={"graphs": 2, "drop": 0.9, "stay": 0.0}, horizon=0.5),
                     num_envs=4)
    core.reset(np.ones(4, bool), [np.random.default_rng(b) for b in range(4)])
    out = core.step(np.ones((4, core.N)))
    A, b = core.network.switch.graphs()
    for env in range(4):
        H = consensus_matrix(A[env], b[env])
        e = consensus_bracket(core.loop.y[env:env + 1], H)[0]
        obs = core.observations()[env]
        np.testing.assert_allclose(obs[:, observation_layout(core.m)["e"]], e.astype(np.float32), rtol=1e-6)
    assert out["messages"].sum() > 0


def test_bad_network_options_are_refused_by_name() -> None:
    for kw, field in [({"packet_loss": 1.0}, "packet_loss"), ({"packet_loss": "0.1"}, "packet_loss"),
                      ({"switching": {"graphs": 1}}, "switching.graphs"), ({"switching": {"k": 2}}, "switching.k"),
                      ({"switching": {"stay": 2.0}}, "switching.stay"), ({"switching": 3}, "switching"),
                      ({"proximity_radius": 0.0}, "proximity_radius"),
                      ({"proximity_radius": 1.0, "switching": {}}, "switching"),
                      ({"packet_loss": 0.1, "shield": "petm"}, "packet_loss")]:
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            EnvConfig(backend="numpy", **kw)


def test_the_delayed_bracket_against_a_loop_over_links_and_past_states() -> None:
    """The ring of past states and the clamping before the episode's first instants, against an explicit loop:
    e_i = sum_j a_ij delta_ij (y_i(k) - y_j(k - d_ij)) + b_i delta_i0 y_i(k), y_j(k - d) the oldest recorded
    state when the env has fewer than d + 1."""
    from petic_env.envs.network import EnvNetwork

    cfg = EnvConfig(backend="numpy", message_delay=3, packet_loss=0.2)
    net = EnvNetwork(cfg, 2)
    for b in range(2):
        net.seed(b, np.random.default_rng(b))
    net.reset(np.ones(2, bool))
    rng = np.random.default_rng(9)
    N, m = net.N, cfg.scenario.virtual_dim
    seen: list[np.ndarray] = []
    for k in range(7):
        y = rng.normal(size=(2, N, m))
        fire = rng.random((2, N)) < 0.7
        seen.append(y)
        # the same draws as the network's: the loss mask, then the delays (same generators, same order)
        twins = [np.random.default_rng(0), np.random.default_rng(1)]
        for t, r in zip(twins, net.rngs, strict=True):
            t.bit_generator.state = r.bit_generator.state
        A = np.broadcast_to(net.A, (2, N, N))
        b = np.broadcast_to(net.b, (2, N))
        links, leader = net.channel.draw(twins, fire, A, b)
        from petic_env.laws.channel import draw_delays

        delays = draw_delays(twins, fire, 3)
        got = net.delayed_bracket(fire, y, A, b)
        for env in range(2):
            for i in range(N):
                want = np.zeros(m)
                if fire[env, i]:
                    for j in range(N):
                        if net.A[i, j] > 0 and links[env, i, j]:
                            past = seen[max(0, k - delays[env, i, j])][env, j]
                            want += net.A[i, j] * (y[env, i] - past)
                    if net.b[i] > 0 and leader[env, i]:
                        want += net.b[i] * y[env, i]
                np.testing.assert_allclose(got[env, i], want, rtol=1e-12, atol=1e-12)


def test_the_delays_are_uniform_on_their_bound() -> None:
    """d_ij ~ U{0..D}: each value's frequency within 4 binomial standard errors of 1 / (D + 1)."""
    from petic_env.laws.channel import draw_delays

    D, n_draws = 4, 400
    rngs = [np.random.default_rng(s) for s in range(3)]
    fire = np.ones((3, 10), dtype=bool)
    d = np.concatenate([draw_delays(rngs, fire, D).ravel() for _ in range(n_draws)])
    p = 1 / (D + 1)
    se = np.sqrt(p * (1 - p) / d.size)
    for value in range(D + 1):
        assert abs(np.mean(d == value) - p) < 4 * se, value
    assert d.min() == 0 and d.max() == D


def test_a_delayed_channel_slows_consensus_and_is_refused_where_it_does_not_apply() -> None:
    a = _run(steps=60, message_delay=4, fire=lambda k, i: True)
    b = _run(steps=60, fire=lambda k, i: True)
    assert not np.array_equal(a[-1][0], b[-1][0])
    np.testing.assert_array_equal(a[0][2], b[0][2])  # messages: as many as without delay
    with pytest.raises(ConfigError, match="message_delay"):
        EnvConfig(backend="numpy", message_delay=2, controller="certified-delay")
    for bad in (-1, 65, 1.5, True):
        with pytest.raises(ConfigError, match="message_delay"):
            EnvConfig(backend="numpy", message_delay=bad)
