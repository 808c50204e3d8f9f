# The UAV-UGV example of the paper's section IV, as printed.
# Matrices given as `axis_blocks` are the paper's per-axis 2x2 blocks acting on
# (eta_x, v_x, eta_y, v_y, ...); the loader converts them with one permutation
# to the [positions; velocities] order used by Xi, Phi, Theta, f and x* (see
# docs/conventions.md). The graph is read from the printed H = -L + B.
name: uav_ugv
description: >-
  Leader UAV, followers two UAVs (n_i = 6) and two UGVs (n_i = 4) in a common
  virtual space of dimension m = 6 (Yang, An, Zhu, PETIC for fully
  heterogeneous stochastic MASs, section IV).
noise: shared            # one scalar Wiener process omega(t) for leader and followers
energy_model: linear     # tau_i(t) = tau + beta_i t
dt: 0.003                # "step = 0.003"
horizon: 5.0
leader:
  name: leader_uav
  C: {axis_blocks: [[[0, 1], [0, 0]], [[0, 1], [0, 0]], [[0, 1], [-0.05, 0.05]]]}
  D: {axis_blocks: [[[0, 0.01], [0, 0]], [[0, 0.01], [0, 0]], [[0, 0.01], [0, 0]]]}
  initial_state: [1.55, -1.5, 10.01, 2.3, -3.15, 1.1]   # eta_0(0), v_0(0)
  nonlinearity: none
paper_H:                  # H = -L + B as printed
  - [1, 0, 0, 0]
  - [1, -1, 1, 0]
  - [1, 0, -2, 1]
  - [0, 0, 1, -1]
followers:
  - name: uav_0
    kind: uav
    C: {axis_blocks: [[[0, 1], [-0.9, 0.9]], [[0, 1], [0.6, 0.6]], [[0, 1], [-0.01, 0.01]]]}
    D: {axis_blocks: [[[0, 1.5], [0.6, 0.6]], [[0, 1.9], [1.6, 1.6]], [[0, 1.7], [0.6, 0.6]]]}
    Xi: {identity: 6}
    Phi: {identity: 6}
    Theta: {identity: 6}
    offset: [3, 3, 0, 0, 0, 0]
    initial_state: [7.11, -2.78, 2.4, 2, 1.52, 0.51]
    nonlinearity: {kind: sine, amplitude: [0.5, 0.7, 0.5], frequency: [0.3, 0.5, 0.9],
                   inputs: [0, 1, 2], outputs: [3, 4, 5]}
    power: 0.005
  - name: uav_1
    kind: uav
    C: {axis_blocks: [[[0, 1], [-0.9, 0.9]], [[0, 1], [0.6, 0.6]], [[0, 1], [-0.01, 0.01]]]}
    D: {axis_blocks: [[[0, 1.5], [0.6, 0.6]], [[0, 1.9], [1.6, 1.6]], [[0, 1.7], [0.6, 0.6]]]}
    Xi: {identity: 6}
    Phi: {identity: 6}
    Theta: {identity: 6}
    offset: [0, 3, 0, 0, 0, 0]
    initial_state: [10.12, 7.63, 2.6, -0.5, -1.02, 1.3]
    nonlinearity: {kind: sine, amplitude: [0.5, 0.7, 0.5], frequency: [0.3, 0.5, 0.9],
                   inputs: [0, 1, 2], outputs: [3, 4, 5]}
    power: 0.005
  - name: ugv_0
    kind: ugv
    C: {axis_blocks: [[[0, 1], [-0.8, 0.8]], [[0, 1], [-0.6, 0.6]]]}
    D: {axis_blocks: [[[0, 1.5], [1.2, 1.2]], [[0, 1.9], [0.5, 0.5]]]}
    Xi: &ugv_select [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]]
    Phi: &ugv_embed [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]]
    Theta: *ugv_select
    offset: [2, 2, 0, 0]
    initial_state: [10.51, -7.7, 2, -2.92]
    nonlinearity: {kind: sine, amplitude: [0.5, 0.7], frequency: [0.3, 0.5],
                   inputs: [0, 1], outputs: [2, 3]}
    power: 0.0047
  - name: ugv_1
    kind: ugv
    C: {axis_blocks: [[[0, 1], [-0.8, 0.8]], [[0, 1], [-0.6, 0.6]]]}
    D: {axis_blocks: [[[0, 1.5], [1.2, 1.2]], [[0, 1.9], [0.5, 0.5]]]}
    Xi: *ugv_select
    Phi: *ugv_embed
    Theta: *ugv_select
    offset: [0, 0, 0, 0]
    initial_state: [5.12, 5.63, 1.5, -3.02]
    nonlinearity: {kind: sine, amplitude: [0.5, 0.7], frequency: [0.3, 0.5],
                   inputs: [0, 1], outputs: [2, 3]}
    power: 0.0047
controllers:
  petic:                  # PETIC (23), Theorem 1 parameters as printed
    gains: [-1.51, -2.38, -3.41, -1.10]
    alpha: 12.34
    energy_offset: 0.003  # tau
    trigger_weight: 0.95  # P = 0.95 I_24
    sampling_period: 0.009
    initial_threshold: 1.4
    trigger_threshold: 1.001
    decay_rate: 0.0019
    actuation_delay: 0.0
    impulse_form: additive   # eq. (06)
  petic-delay:            # PETIC (24) with actuation delay, Theorem 2 parameters as printed
    gains: [-0.71, 0.55, 0.08, -0.32]
    alpha: 2000
    energy_offset: 0.0    # tau = 0
    trigger_weight: 0.5   # P = 0.5 I_24
    sampling_period: 0.09
    initial_threshold: 1.2
    trigger_threshold: 1.1
    decay_rate: 0.03
    actuation_delay: 0.04
    impulse_form: reset      # eq. (15) as printed
