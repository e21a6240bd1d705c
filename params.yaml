# The one hand-edited source of every setting. Each stage validates the sections it reads
# against the typed schema in src/icil/config.py: an unknown key, a wrong type or an
# out-of-range value stops the stage before any work, naming the key.
# Change a value here (or `dvc exp run -S train.iterations=5000`) and `dvc repro` re-runs
# exactly the stages that depend on it.

grid:                       # the experiment grid (appendix E.1)
  envs: [acrobot, cartpole, lunarlander]
  methods: &grid_methods [bc, bc_irm, rcal, rcal_irm, edm, edm_irm, valuedice, valuedice_irm, icil]
  n_traj: [1, 5, 10, 15, 20]  # trajectories per training environment
  repetitions: 10
  seed: 0                   # root seed of members, demonstrations and test environments

envs:
  acrobot: {gym_id: Acrobot-v1}
  cartpole: {gym_id: CartPole-v1}
  lunarlander: {gym_id: LunarLander-v3}   # v2 is removed from gymnasium 1.x (docs/deviations.md)
  beamrider:                # the image task (appendix E.1), run by the `atari_*` stages when `atari.tasks` names it
    gym_id: BeamRiderNoFrameskip-v4   # with our frame skip (docs/deviations.md)
    encoder: {channels: [32, 64, 64], kernels: [8, 4, 3], strides: [4, 2, 1], features: 64, activation: relu}
    decoder: {start: [64, 7, 7], channels: [64, 32], kernels: [3, 4, 8], strides: [1, 2, 4], activation: relu}
    atari: {frame_skip: 4, screen_size: 84, noop_max: 30, frame_stack: 4, train_angles: [10.0, -10.0],
            test_angle: 0.0, rotate: preprocessed, fill: 0, life_restart: serve, sticky_actions: 0.25,
            max_episode_steps: 27000, pool: 8, memory_gb: 8.0}

spurious:                   # noise variables = factors x the last 3 state variables
  n_noise: 3
  source_dims: 3
  train_factors: [1.0, 2.0]
  test_factor_low: -1.0     # test factors ~ U(low, high), drawn once per repetition
  test_factor_high: 1.0
  orthogonal_test_matrix: false   # released code: random orthogonal test matrix
  env_index_feature: false        # released code: environment index as a feature
  state_noise_std: 0.0            # released code: 0.001
  next_state_horizon: 1           # released code: 5

experts:                    # Table 3 and the demonstrators (SB3, raw state)
  table3_episodes: 1000
  untrained_nets: 100       # the "random" row: greedy untrained 2x64 policy networks
  random_baseline: untrained_network   # or uniform
  seed: 0
  agents:
    acrobot:
      algo: ppo
      pretrained: experts/acrobot/model.zip   # the pinned demonstrator (experts/README.md); null trains one
      pretrained_vecnormalize: experts/acrobot/vecnormalize.pkl
      max_timesteps: 1000000
      target_return: -87.32
      eval_every: 16384
      eval_episodes: 50
      n_envs: 16
      normalize_obs: true
      hyperparams: {n_steps: 256, gae_lambda: 0.94, gamma: 0.99, n_epochs: 4, ent_coef: 0.0}
      paper_random: "-439.92 ± 13.14"
      paper_expert: "-87.32 ± 12.02"
    cartpole:
      algo: dqn
      pretrained: experts/cartpole/model.zip
      max_timesteps: 100000
      target_return: 500.0
      eval_every: 2500
      eval_episodes: 50
      n_envs: 1
      normalize_obs: false
      hyperparams:
        learning_rate: 0.0023
        batch_size: 64
        buffer_size: 100000
        learning_starts: 1000
        gamma: 0.99
        target_update_interval: 10
        train_freq: 256
        gradient_steps: 128
        exploration_fraction: 0.16
        exploration_final_eps: 0.04
        policy_kwargs: {net_arch: [256, 256]}
      paper_random: "19.12 ± 1.76"
      paper_expert: "500.00 ± 0.00"
    lunarlander:
      algo: ppo
      pretrained: experts/lunarlander/model.zip
      max_timesteps: 3000000
      target_return: 271.71
      eval_every: 49152
      eval_episodes: 20
      n_envs: 16
      normalize_obs: false
      hyperparams: {n_steps: 1024, batch_size: 64, gae_lambda: 0.98, gamma: 0.999, n_epochs: 4, ent_coef: 0.01}
      paper_random: "-452.22 ± 61.24"
      paper_expert: "271.71 ± 17.88"
    beamrider:              # RL Zoo's Atari PPO (src/icil/atari_expert.py), 2.4 M steps (experts/README.md)
      algo: ppo
      pretrained: experts/beamrider/model.zip
      max_timesteps: 10000000
      table3_episodes: 100
      paper_random: "754.84 ± 214.85"
      paper_expert: "1623.80 ± 482.27"

demos:
  trajectories_per_env: 200   # 10 disjoint repetitions x max n_traj (20)

train:                      # appendix E.2, shared by every method
  iterations: 10000
  batch_size: 64
  learning_rate: 0.001
  network: {hidden: [64, 64], activation: elu}   # every network of every method, unless methods.<m>.networks names its role
  log_every: 100
  on_nonfinite: error       # or mark_failed: what a member with a non-finite or diverging loss does
  divergence_factor: 1.0e+6 # diverging: a logged window's mean |loss| over this times the initial loss (>= 1); 0 = off

ebm:                        # stage `ebm`: energy model of the expert observations (appendix B)
  network: {hidden: [64, 64], activation: relu}
  iterations: 1000
  batch_size: 64            # N
  learning_rate: 0.001
  langevin_steps: 100       # K
  step_size: 0.01           # alpha
  noise_std: 0.01           # sigma
  buffer_size: 10000
  reinit_prob: 0.05
  reg_weight: 1.0
  grad_clip: 0.1            # per-member gradient-norm clip, as in the released code
  scaling: standardise      # member's data statistics, so U(-1, 1) starts cover the data; or none
  released_langevin_ascent: false   # released code: Langevin goes up the energy
  divergence_factor: 1.0e+6 # diverging: energies' magnitude over this times the first iteration's; 0 = off

ebm_mimic:                  # the same for MIMIC-III (appendix B) but K = 50, N = 128, lr 5e-4
  network: {hidden: [64, 64], activation: relu}
  iterations: 1000
  batch_size: 128           # N
  learning_rate: 0.0005
  langevin_steps: 50        # K
  step_size: 0.01
  noise_std: 0.01
  buffer_size: 10000
  reinit_prob: 0.05
  reg_weight: 1.0
  grad_clip: 0.1
  scaling: standardise
  released_langevin_ascent: false
  divergence_factor: 1.0e+6

methods:
  bc: {}
  icil: &icil               # appendix C, Algorithm 2; every term's weight defaults to 1
    # networks: {psi: {hidden: [128, 128], activation: elu}}   # a role's own network (phi, mu, g_s, g_eta, psi, c_s, mine, policy)
    rep_size: 16            # size of the causal and noise representations (released code: 16)
    w_inv: 1.0
    w_dyn: 1.0
    w_mi: 1.0
    w_pi: 1.0
    w_energy: 1.0
    gumbel_temperature: 1.0
    mine_learning_rate: 0.0001   # released code's value; the paper gives none
    released_code: false    # released code: MI and energy terms without gradient, phi and pi stepped twice
  # Ablations (Figure 5): ICIL with one term removed. Add a line to add a variant.
  icil_no_inv: {<<: *icil, variant_of: icil, w_inv: 0.0}
  icil_no_dyn: {<<: *icil, variant_of: icil, w_dyn: 0.0}
  icil_no_mi: {<<: *icil, variant_of: icil, w_mi: 0.0}
  icil_no_energy: {<<: *icil, variant_of: icil, w_energy: 0.0}
  icil_released: {<<: *icil, variant_of: icil, released_code: true}   # the set-up study's released ICIL
  rcal: &rcal               # appendix E.2: cross entropy on Q-logits + L1 on the implied rewards
    sparsity_weight: 0.01
    discount: 0.99          # gamma of r(s, a) = Q(s, a) - gamma max Q(s', .); the paper gives none
  edm: &edm                 # appendix E.2: joint persistent SGLD on E(s) = -logsumexp f(s)
    sgld_buffer_size: 10000 # kappa
    sgld_steps: 20          # l
    sgld_step_size: 0.01    # alpha
    sgld_noise: 0.01        # sigma
    sgld_reinit: 0.05       # delta
    negatives_per_env: 32   # SGLD samples per training environment and iteration (= batch share)
  valuedice: &valuedice     # appendix E.2, strictly offline (expert data only), Gumbel-softmax actor
    discount: 0.99
    actor_learning_rate: 0.00001
    nu_learning_rate: 0.001
    nu_grad_penalty: 10.0   # reference code's nu_reg
    orthogonal_reg: 0.0001  # reference code's actor regulariser
    gumbel_temperature: 1.0
    networks:               # actor and nu are 2x64 ReLU (appendix E.2)
      actor: {hidden: [64, 64], activation: relu}
      nu: {hidden: [64, 64], activation: relu}
  # IRMv1 variants (appendix D): the base method's knobs under its name, IRMv1's under `irm`.
  bc_irm:
    bc: {}
    irm: &irm
      penalty_weight: 10.0
      anneal_iters: 1000
      anneal_weight: 1.0
      rescale: true
  rcal_irm: {rcal: *rcal, irm: *irm}
  edm_irm: {edm: *edm, irm: *irm}
  valuedice_irm: {valuedice: *valuedice, irm: *irm}

evaluate:
  test_episodes: 300
  train_episodes: 300       # in training environment 0 (Figure 6) ...
  train_split_envs: [acrobot, cartpole]   # ... for these tasks (LunarLander's Box2D rollouts are the slow part)
  chunk_slots: 5000

report:
  n_boot: 2000
  confidence: 0.95
  seed: 0
  figure6_env: cartpole
  figure6_methods: [bc, bc_irm, icil]
  near_expert: 0.9         # claim 2: BC is near the demonstrator in training from this scaled return

studies:                    # appendix F
  ablation_envs: [acrobot, cartpole, lunarlander]   # Figure 5 and claim 3: ICIL, these variants and BC on each
  ablation_methods: [icil_no_inv, icil_no_dyn, icil_no_mi, icil_no_energy]
  noise_env: cartpole       # Figure 7: the number of noise variables at one N_traj
  noise_n_traj: 5
  noise_sizes: [3, 6, 9, 12]
  noise_methods: [bc, edm, icil]   # as in the paper
  setup:                    # the set-up study: why the paper's gap appears (reports/README.md)
    envs: [acrobot, cartpole, lunarlander]
    setups:                 # name -> overrides of `spurious`; add a line to add a set-up
      paper: {orthogonal_test_matrix: false, env_index_feature: false, state_noise_std: 0.0, next_state_horizon: 1}
      released: {orthogonal_test_matrix: true, env_index_feature: true, state_noise_std: 0.001, next_state_horizon: 5}
      env_index: {env_index_feature: true}
      orthogonal_test: {orthogonal_test_matrix: true}
      state_noise: {state_noise_std: 0.001}
      horizon_5: {next_state_horizon: 5}
    compared: [paper, released]      # each with every method of compared_methods
    compared_methods: [bc, bc_irm, icil, icil_released]
    switches: [env_index, state_noise, horizon_5]   # the paper's set-up with one switch on, each trained anew
    test_switches: [orthogonal_test]   # switches of the test environment only: test_switch_base's members
    test_switch_base: paper
    switch_methods: [bc, icil]          # under switches and test_switches
    machines: [native, lower-torch]  # the study once per machine: native, and one CPU capability lower
    reference_machine: native        # with our operators off (the cross-machine reproduction)
    compare_envs: []                 # the tasks `cross_machine` compares ([] = every task of `envs`)

atari:                      # BeamRider (appendix E.1-E.2), opt-in: the `atari_*` stages run for these tasks
  tasks: []                 # [beamrider] turns it on (`dvc exp run -S 'atari.tasks=[beamrider]'`)
  methods: *grid_methods
  profile: reduced          # the profile below its stages run with; label of every BeamRider result
  profiles:                 # name -> overrides of params keys (as --set); add a line to add a profile
    paper:                  # the paper's settings (appendix E.2): 50 members, 10k iterations, 300 games; a GPU job
      runtime.device: cuda
      ebm.buffer_size: 1000            # 10k frame stacks per member would take 56 GB (docs/deviations.md)
      evaluate.train_split_envs: [beamrider]
      methods.icil.w_dyn: 0.01         # L_dyn sums 28,224 pixels: brought to the policy's scale (docs/deviations.md)
      methods.icil.w_mi: 0.01          # scaled with it: at w_mi 1 MINE's bound runs away on frames
    reduced:                # a 2-core CPU in hours (every reduction of the paper's budget)
      grid.n_traj: [5, 10]
      grid.repetitions: 2
      demos.trajectories_per_env: 20
      train.iterations: 500
      train.batch_size: 32
      ebm.iterations: 100
      ebm.langevin_steps: 10
      ebm.batch_size: 32
      ebm.buffer_size: 1000
      evaluate.test_episodes: 3
      evaluate.train_episodes: 3
      evaluate.train_split_envs: [beamrider]
      envs.beamrider.atari.max_episode_steps: 10000   # above the pinned expert's game lengths, so none of its games is cut
      methods.icil.w_dyn: 0.01         # as in the paper profile
      methods.icil.w_mi: 0.01

# Where to run: never changes results, so no stage lists these as DVC params.
runtime:
  torch_threads: 1
  workers: 0               # worker processes per stage; 0 = one per core
  device: auto             # auto (CUDA when present) | cpu | cuda
  operators: auto          # our CPU operators where they build and pass a self-check | ours | torch
  progress: true
  executor: local          # local worker processes | ray (member groups as Ray tasks: docs/cluster.md)
  ray_address: auto        # host:port of the Ray head | ray://host:10001 | auto | local (a private instance)
  ray_retries: 2           # reruns of a member group whose Ray worker died

tracking:
  enabled: true
  experiment_prefix: icil

# The healthcare experiment (appendix E.1): MIMIC-III mechanical ventilation. docs/mimic.md.
mimic:
  source: data/mimic/synthetic   # a MIMIC-III v1.4 folder; default: the synthetic cohort of `mimic_synthetic`
  methods: *grid_methods    # methods trained and evaluated (default: every method of the grid)
  repetitions: 10           # members per method, differing only in seed
  synthetic:                # stage `mimic_synthetic`: tables in MIMIC-III v1.4's schema, no patient data
    n_subjects: 7500        # ~6600 stays pass the cohort criteria (6000 are needed)
    file_style: upper_gz    # NAME.csv.gz upper-case headers (full release) or lower_csv (demo style)
    simulated_hours: 48     # hours of each stay with charted events
    seed: 0
  cohort:                   # applied in this order; counts in reports/mimic_datacard.md
    min_age: 18.0           # adults
    age_cap: 91.4           # MIMIC-III shows ages over 89 as ~300; median real age 91.4
    first_admission_only: true
    first_icu_stay_only: true
    exclude_units: [NICU]
    min_icu_hours: 12.0
    max_icu_hours: 0.0      # 0 = no upper limit
    hours: 24               # trajectories: the first 24 hours
  reader:
    memory_limit_mb: 3000   # peak memory bound of the extraction (fits a 16 GB laptop)
    lab_hours_before: 6.0   # labs up to 6 h before INTIME count as hour 0
  features:
    window: 4               # observation = last 4 hours x 52 covariates = 208 values (+ channels)
    padding: repeat_first   # hours before 0: repeat_first | zeros (training mean) | drop (start at hour 3)
  environments:
    sizes: [2000, 2000, 2000]   # patients: training env 0, training env 1, test env (disjoint, random)
    train_p: [0.1, 0.2]     # P(spurious channel = action) in the training environments
    test_p: 0.8             # ... in the test environment
    n_channels: 20
    otherwise: opposite     # a channel not equal to the action: opposite | random (a fair bit); docs/deviations.md
    on_too_few: shrink      # fewer cohort stays than sum(sizes): shrink (warning) | error
    seed: 0
  evaluate:
    average_precision: macro   # macro over both classes (released code) | positive (ventilated class only)
  paper_icil: {accuracy: 0.855, roc_auc: 0.856, average_precision: 0.789}   # secondary summary of the paper

mimic_train:                # the policy's settings for MIMIC (appendix E.2: as for every task)
  iterations: 10000
  batch_size: 64
  learning_rate: 0.001
  network: {hidden: [64, 64], activation: elu}
  log_every: 100
  on_nonfinite: error
  divergence_factor: 1.0e+6
