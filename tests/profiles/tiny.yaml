# Overrides merged onto params.yaml for the end-to-end tests: every stage, tiny budgets.
grid:
  envs: [acrobot, cartpole]
  methods: [bc, bc_irm, valuedice, icil]   # one of each stage path (RCAL is BC's; EDM runs in the noise study);
                                          # every method trains in tests/test_methods_contract.py
  n_traj: [1, 2]
  repetitions: 2
experts:
  table3_episodes: 20
  untrained_nets: 4
  agents:
    acrobot: {max_timesteps: 4096, eval_every: 4096, eval_episodes: 2, n_envs: 4, hyperparams: {n_steps: 256, n_epochs: 1}}
    cartpole: {max_timesteps: 600, eval_every: 600, eval_episodes: 2, hyperparams: {learning_starts: 100, train_freq: 64, gradient_steps: 8}}
demos:
  trajectories_per_env: 4
ebm:
  iterations: 20
  langevin_steps: 5
  buffer_size: 200
train:
  iterations: 200
  log_every: 50
methods:
  bc_irm: {irm: {anneal_iters: 50}}
evaluate:
  test_episodes: 6
  train_episodes: 4
report:
  n_boot: 100
studies:
  ablation_envs: [cartpole]
  ablation_methods: [icil_no_inv]
  noise_n_traj: 1
  noise_sizes: [3, 6]
  noise_methods: [edm, icil]    # EDM's only stage path; ICIL for the study's claims
  setup:                    # both machines, one set-up, on CartPole (the switch stages are the same scripts)
    envs: [cartpole]
    setups:                 # released's training, the paper's U(low, high) test factors: a test switch
      released_factor_test: {orthogonal_test_matrix: false, env_index_feature: true, state_noise_std: 0.001,
                             next_state_horizon: 5}
    compared: [released]
    compared_methods: [bc, icil]
    switches: []
    test_switches: [released_factor_test]
    test_switch_base: released
    switch_methods: [bc]
    compare_envs: []        # every task of the study
mimic:                      # a synthetic cohort of ~70 stays in the demo's file style
  methods: [bc, icil]
  repetitions: 2
  synthetic: {n_subjects: 80, file_style: lower_csv}
  environments: {sizes: [20, 20, 20]}
mimic_train:
  iterations: 60
  log_every: 20
ebm_mimic:
  iterations: 10
  langevin_steps: 5
  buffer_size: 200
runtime:
  workers: 1
  progress: false
atari:                      # BeamRider with a handful of frames: an expert trained for one PPO update (not the pinned one)
  tasks: [beamrider]
  methods: [bc, icil]
  profile: tiny
  profiles:
    tiny:
      grid.n_traj: [1]
      grid.repetitions: 2
      demos.trajectories_per_env: 2
      train.iterations: 4
      train.log_every: 2
      ebm.iterations: 2
      ebm.langevin_steps: 2
      ebm.batch_size: 8
      ebm.buffer_size: 16
      evaluate.test_episodes: 1
      evaluate.train_episodes: 1
      evaluate.train_split_envs: [beamrider]
      experts.untrained_nets: 1
      experts.agents.beamrider.pretrained: null
      experts.agents.beamrider.max_timesteps: 1024
      experts.agents.beamrider.table3_episodes: 2
      envs.beamrider.atari.max_episode_steps: 30
      envs.beamrider.atari.pool: 2
