# The pipeline. Matrix axes come from params.yaml (grid.envs x grid.methods, and the studies'
# axes); each stage lists exactly the params keys it reads, so a change re-runs only what depends
# on it. `runtime` and `tracking` are read by every stage but never listed: they choose where to
# run, not results. A study stage runs the same script with `--set key=value` for its axis.
stages:
  experts:
    matrix:
      env: ${grid.envs}
    cmd: >-
      python stages/experts.py --env ${item.env} --out data/experts/${item.env}
      --table3 results/table3/${item.env}.json
    deps:
      - experts/${item.env}
      - stages/experts.py
      - src/icil/experts.py
      - src/icil/table3.py
      - src/icil/envs
      - src/icil/nn/batched.py
    params:
      - envs.${item.env}
      - experts.table3_episodes
      - experts.untrained_nets
      - experts.seed
      - experts.agents.${item.env}
      - train.network
    outs:
      - data/experts/${item.env}:
          persist: true
      - results/table3/${item.env}.json:
          cache: false
          persist: true

  demos:
    matrix:
      env: ${grid.envs}
    cmd: python stages/demos.py --env ${item.env} --experts data/experts/${item.env} --out data/demos/${item.env}.npz
    deps:
      - stages/demos.py
      - src/icil/data/collect.py
      - src/icil/data/demos.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/seeding.py
      - data/experts/${item.env}
    params:
      - envs.${item.env}
      - spurious
      - demos
      - grid.seed
    outs:
      - data/demos/${item.env}.npz:
          persist: true

  ebm:
    matrix:
      env: ${grid.envs}
    cmd: >-
      python stages/ebm.py --env ${item.env} --demos data/demos/${item.env}.npz --out runs/ebm/${item.env}
      --diagnostics results/ebm/${item.env}.json
    deps:
      - stages/ebm.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - data/demos/${item.env}.npz
    params:
      - ebm
      - grid.n_traj
      - grid.repetitions
      - grid.seed
    outs:
      - runs/ebm/${item.env}:
          persist: true
      - results/ebm/${item.env}.json:
          cache: false
          persist: true

  train:
    matrix:
      env: ${grid.envs}
      method: ${grid.methods}
    cmd: >-
      python stages/train.py --env ${item.env} --method ${item.method} --demos data/demos/${item.env}.npz
      --ebm runs/ebm/${item.env} --out runs/train/${item.env}/${item.method}
      --summary results/train/${item.env}/${item.method}.csv --curves results/curves/${item.env}/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - data/demos/${item.env}.npz
      - runs/ebm/${item.env}
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - envs.${item.env}
    outs:
      - runs/train/${item.env}/${item.method}:
          persist: true
      - results/train/${item.env}/${item.method}.csv:
          cache: false
          persist: true
      - results/curves/${item.env}/${item.method}.csv:
          cache: false
          persist: true

  evaluate:
    matrix:
      env: ${grid.envs}
      method: ${grid.methods}
    cmd: >-
      python stages/evaluate.py --env ${item.env} --method ${item.method} --model runs/train/${item.env}/${item.method}
      --experts data/experts/${item.env} --table3 results/table3/${item.env}.json
      --out results/eval/${item.env}/${item.method}.csv
      --metrics metrics/${item.env}/${item.method}.json
    deps:
      - stages/evaluate.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/train/${item.env}/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - spurious
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/eval/${item.env}/${item.method}.csv:
          cache: false
          persist: true
    metrics:
      - metrics/${item.env}/${item.method}.json:
          cache: false
          persist: true

  # Figure 5: ICIL's ablation variants (methods entries with `variant_of: icil`) on the ablation tasks.
  ablation_train:
    matrix:
      env: ${studies.ablation_envs}
      method: ${studies.ablation_methods}
    cmd: >-
      python stages/train.py --env ${item.env} --method ${item.method}
      --demos data/demos/${item.env}.npz --ebm runs/ebm/${item.env}
      --out runs/train/${item.env}/${item.method}
      --summary results/train/${item.env}/${item.method}.csv --curves results/curves/${item.env}/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - data/demos/${item.env}.npz
      - runs/ebm/${item.env}
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - envs.${item.env}
    outs:
      - runs/train/${item.env}/${item.method}:
          persist: true
      - results/train/${item.env}/${item.method}.csv:
          cache: false
          persist: true
      - results/curves/${item.env}/${item.method}.csv:
          cache: false
          persist: true

  ablation_evaluate:
    matrix:
      env: ${studies.ablation_envs}
      method: ${studies.ablation_methods}
    cmd: >-
      python stages/evaluate.py --env ${item.env} --method ${item.method}
      --model runs/train/${item.env}/${item.method} --experts data/experts/${item.env}
      --table3 results/table3/${item.env}.json --out results/eval/${item.env}/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/train/${item.env}/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - spurious
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/eval/${item.env}/${item.method}.csv:
          cache: false
          persist: true

  # Figure 7: the number of noise variables, at one N_traj, on one task.
  noise_demos:
    matrix:
      n_noise: ${studies.noise_sizes}
    cmd: >-
      python stages/demos.py --env ${studies.noise_env} --experts data/experts/${studies.noise_env}
      --set spurious.n_noise=${item.n_noise} --out runs/noise/${item.n_noise}/demos.npz
    deps:
      - stages/demos.py
      - src/icil/data/collect.py
      - src/icil/data/demos.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/seeding.py
      - data/experts/${studies.noise_env}
    params:
      - envs.${studies.noise_env}
      - spurious
      - demos
      - grid.seed
    outs:
      - runs/noise/${item.n_noise}/demos.npz:
          persist: true

  noise_ebm:
    matrix:
      n_noise: ${studies.noise_sizes}
    cmd: >-
      python stages/ebm.py --env ${studies.noise_env} --demos runs/noise/${item.n_noise}/demos.npz
      --set 'grid.n_traj=[${studies.noise_n_traj}]' --out runs/noise/${item.n_noise}/ebm
      --diagnostics results/noise/${item.n_noise}/ebm.json
    deps:
      - stages/ebm.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/noise/${item.n_noise}/demos.npz
    params:
      - ebm
      - grid.n_traj
      - grid.repetitions
      - grid.seed
    outs:
      - runs/noise/${item.n_noise}/ebm:
          persist: true
      - results/noise/${item.n_noise}/ebm.json:
          cache: false
          persist: true

  noise_train:
    matrix:
      n_noise: ${studies.noise_sizes}
      method: ${studies.noise_methods}
    cmd: >-
      python stages/train.py --env ${studies.noise_env} --method ${item.method}
      --demos runs/noise/${item.n_noise}/demos.npz --ebm runs/noise/${item.n_noise}/ebm
      --set 'grid.n_traj=[${studies.noise_n_traj}]' --out runs/noise/${item.n_noise}/train/${item.method}
      --summary results/noise/${item.n_noise}/train/${item.method}.csv --curves results/noise/${item.n_noise}/curves/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - runs/noise/${item.n_noise}/demos.npz
      - runs/noise/${item.n_noise}/ebm
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - envs.${studies.noise_env}
    outs:
      - runs/noise/${item.n_noise}/train/${item.method}:
          persist: true
      - results/noise/${item.n_noise}/train/${item.method}.csv:
          cache: false
          persist: true
      - results/noise/${item.n_noise}/curves/${item.method}.csv:
          cache: false
          persist: true

  noise_evaluate:
    matrix:
      n_noise: ${studies.noise_sizes}
      method: ${studies.noise_methods}
    cmd: >-
      python stages/evaluate.py --env ${studies.noise_env} --method ${item.method}
      --model runs/noise/${item.n_noise}/train/${item.method} --experts data/experts/${studies.noise_env}
      --table3 results/table3/${studies.noise_env}.json --set spurious.n_noise=${item.n_noise}
      --out results/noise/${item.n_noise}/eval/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/noise/${item.n_noise}/train/${item.method}
      - data/experts/${studies.noise_env}
      - results/table3/${studies.noise_env}.json
    params:
      - envs.${studies.noise_env}
      - spurious
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/noise/${item.n_noise}/eval/${item.method}.csv:
          cache: false
          persist: true

  # The set-up study (reproducibility): the compared set-ups, every method of studies.setup.compared_methods,
  # on each machine of studies.setup.machines (python -m icil.machine: a CPU capability and operator choice).
  setup_data:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.compared}
    cmd:
      - >-
        python -m icil.machine ${item.machine} stages/demos.py --env ${item.env} --experts data/experts/${item.env}
        --setup ${item.setup} --out runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      - >-
        python -m icil.machine ${item.machine} stages/ebm.py --env ${item.env}
        --demos runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
        --out runs/setups/${item.machine}/${item.env}/${item.setup}/ebm --diagnostics results/setups/${item.machine}/${item.env}/${item.setup}/ebm.json
    deps:
      - stages/demos.py
      - stages/ebm.py
      - src/icil/machine.py
      - src/icil/data/collect.py
      - src/icil/data/demos.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - data/experts/${item.env}
    params:
      - envs.${item.env}
      - spurious
      - studies.setup.setups.${item.setup}
      - demos
      - ebm
      - grid.n_traj
      - grid.repetitions
      - grid.seed
    outs:
      - runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz:
          persist: true
      - runs/setups/${item.machine}/${item.env}/${item.setup}/ebm:
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/ebm.json:
          cache: false
          persist: true

  setup_train:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.compared}
      method: ${studies.setup.compared_methods}
    cmd: >-
      python -m icil.machine ${item.machine} stages/train.py --env ${item.env} --method ${item.method}
      --demos runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      --ebm runs/setups/${item.machine}/${item.env}/${item.setup}/ebm
      --out runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      --summary results/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}.csv --curves results/setups/${item.machine}/${item.env}/${item.setup}/curves/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/machine.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      - runs/setups/${item.machine}/${item.env}/${item.setup}/ebm
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - envs.${item.env}
    outs:
      - runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}:
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}.csv:
          cache: false
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/curves/${item.method}.csv:
          cache: false
          persist: true

  setup_evaluate:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.compared}
      method: ${studies.setup.compared_methods}
    cmd: >-
      python -m icil.machine ${item.machine} stages/evaluate.py --env ${item.env} --method ${item.method}
      --model runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      --experts data/experts/${item.env} --table3 results/table3/${item.env}.json --setup ${item.setup}
      --set 'evaluate.train_split_envs=[${item.env}]' --out results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/machine.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - spurious
      - studies.setup.setups.${item.setup}
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv:
          cache: false
          persist: true

  # The set-up study (reproducibility): the released switches alone, the methods of studies.setup.switch_methods,
  # on each machine of studies.setup.machines (python -m icil.machine: a CPU capability and operator choice).
  switch_data:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.switches}
    cmd:
      - >-
        python -m icil.machine ${item.machine} stages/demos.py --env ${item.env} --experts data/experts/${item.env}
        --setup ${item.setup} --out runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      - >-
        python -m icil.machine ${item.machine} stages/ebm.py --env ${item.env}
        --demos runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
        --out runs/setups/${item.machine}/${item.env}/${item.setup}/ebm --diagnostics results/setups/${item.machine}/${item.env}/${item.setup}/ebm.json
    deps:
      - stages/demos.py
      - stages/ebm.py
      - src/icil/machine.py
      - src/icil/data/collect.py
      - src/icil/data/demos.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - data/experts/${item.env}
    params:
      - envs.${item.env}
      - spurious
      - studies.setup.setups.${item.setup}
      - demos
      - ebm
      - grid.n_traj
      - grid.repetitions
      - grid.seed
    outs:
      - runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz:
          persist: true
      - runs/setups/${item.machine}/${item.env}/${item.setup}/ebm:
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/ebm.json:
          cache: false
          persist: true

  switch_train:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.switches}
      method: ${studies.setup.switch_methods}
    cmd: >-
      python -m icil.machine ${item.machine} stages/train.py --env ${item.env} --method ${item.method}
      --demos runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      --ebm runs/setups/${item.machine}/${item.env}/${item.setup}/ebm
      --out runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      --summary results/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}.csv --curves results/setups/${item.machine}/${item.env}/${item.setup}/curves/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/machine.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - runs/setups/${item.machine}/${item.env}/${item.setup}/demos.npz
      - runs/setups/${item.machine}/${item.env}/${item.setup}/ebm
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - envs.${item.env}
    outs:
      - runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}:
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}.csv:
          cache: false
          persist: true
      - results/setups/${item.machine}/${item.env}/${item.setup}/curves/${item.method}.csv:
          cache: false
          persist: true

  switch_evaluate:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.switches}
      method: ${studies.setup.switch_methods}
    cmd: >-
      python -m icil.machine ${item.machine} stages/evaluate.py --env ${item.env} --method ${item.method}
      --model runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      --experts data/experts/${item.env} --table3 results/table3/${item.env}.json --setup ${item.setup}
      --set 'evaluate.train_split_envs=[${item.env}]' --out results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/machine.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/setups/${item.machine}/${item.env}/${item.setup}/train/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - spurious
      - studies.setup.setups.${item.setup}
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv:
          cache: false
          persist: true

  # The set-up study: the switches that change only the test environment (studies.setup.test_switches) have no
  # data or training of their own: the members of studies.setup.test_switch_base, evaluated under the switch.
  test_switch_evaluate:
    matrix:
      machine: ${studies.setup.machines}
      env: ${studies.setup.envs}
      setup: ${studies.setup.test_switches}
      method: ${studies.setup.switch_methods}
    cmd: >-
      python -m icil.machine ${item.machine} stages/evaluate.py --env ${item.env} --method ${item.method}
      --model runs/setups/${item.machine}/${item.env}/${studies.setup.test_switch_base}/train/${item.method}
      --experts data/experts/${item.env} --table3 results/table3/${item.env}.json --setup ${item.setup}
      --set 'evaluate.train_split_envs=[${item.env}]' --out results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/machine.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/seeding.py
      - runs/setups/${item.machine}/${item.env}/${studies.setup.test_switch_base}/train/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - spurious
      - studies.setup.setups.${item.setup}
      - studies.setup.test_switch_base
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
    outs:
      - results/setups/${item.machine}/${item.env}/${item.setup}/eval/${item.method}.csv:
          cache: false
          persist: true

  report:
    cmd: >-
      python stages/report.py --eval results/eval --noise results/noise --ebm results/ebm --train results/train
      --table3 results/table3 --setups results/setups --out reports
    deps:
      - stages/report.py
      - src/icil/results.py
      - src/icil/plot_data.py
      - src/icil/figures.py
      - src/icil/stats.py
      - src/icil/claims.py
      - src/icil/setup_study.py
      - results/setups/${studies.setup.reference_machine}
      - results/eval
      - results/noise
      - results/ebm
      - results/train
      - results/table3
    params:
      - report
      - envs
      - grid.envs
      - grid.methods
      - studies
    outs:
      - reports/figure3_scaled_test_return.png:
          cache: false
          persist: true
      - reports/figure5_ablation.png:
          cache: false
          persist: true
      - reports/figure6_train_vs_test.png:
          cache: false
          persist: true
      - reports/figure7_noise_size.png:
          cache: false
          persist: true
      - reports/table3.md:
          cache: false
          persist: true
      - reports/summary.md:
          cache: false
          persist: true
      - reports/ebm_diagnostics.md:
          cache: false
          persist: true
      - reports/figure_setup_study.png:
          cache: false
          persist: true
      - reports/setup_study.md:
          cache: false
          persist: true
      - reports/claims.md:
          cache: false
          persist: true
      - reports/summary.csv:
          cache: false
          persist: true
      - reports/plots/figure3.csv:
          cache: false
          persist: true
      - reports/plots/figure5.csv:
          cache: false
          persist: true
      - reports/plots/figure6.csv:
          cache: false
          persist: true
      - reports/plots/figure7.csv:
          cache: false
          persist: true
    metrics:
      - reports/metrics.json:
          cache: false
          persist: true

  # The cross-machine reproduction: the set-up study's two machines, cell by cell and claim by claim.
  cross_machine:
    cmd: python stages/cross_machine.py --setups results/setups --out reports
    deps:
      - stages/cross_machine.py
      - src/icil/claims.py
      - src/icil/setup_study.py
      - src/icil/stats.py
      - results/setups
    params:
      - report
      - studies.setup
    outs:
      - reports/cross_machine.md:
          cache: false
          persist: true
    metrics:
      - reports/cross_machine.json:
          cache: false
          persist: true

  # BeamRider (appendix E.1-E.2), opt-in: one stage per task of `atari.tasks` (none by default), run
  # with the profile `atari.profile` (its overrides of the other sections: `atari.profiles`).
  atari_experts:
    matrix:
      env: ${atari.tasks}
    cmd: >-
      python stages/experts.py --env ${item.env} --profile ${atari.profile} --out data/experts/${item.env}
      --table3 results/table3/${item.env}.json
    deps:
      - experts/${item.env}
      - stages/experts.py
      - src/icil/experts.py
      - src/icil/atari_expert.py
      - src/icil/table3.py
      - src/icil/envs
      - src/icil/nn
    params:
      - envs.${item.env}
      - experts
      - train.network
      - atari.profile
      - atari.profiles
    outs:
      - data/experts/${item.env}:
          persist: true
      - results/table3/${item.env}.json:
          cache: false
          persist: true

  atari_demos:
    matrix:
      env: ${atari.tasks}
    cmd: >-
      python stages/demos.py --env ${item.env} --profile ${atari.profile} --experts data/experts/${item.env}
      --out data/demos/${item.env}.npz
    deps:
      - stages/demos.py
      - src/icil/data/frames.py
      - src/icil/data/demos.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/seeding.py
      - data/experts/${item.env}
    params:
      - envs.${item.env}
      - spurious.next_state_horizon
      - demos
      - grid.seed
      - atari.profile
      - atari.profiles
    outs:
      - data/demos/${item.env}.npz:
          persist: true

  atari_ebm:
    matrix:
      env: ${atari.tasks}
    cmd: >-
      python stages/ebm.py --env ${item.env} --profile ${atari.profile} --demos data/demos/${item.env}.npz
      --out runs/ebm/${item.env} --diagnostics results/atari/${item.env}/ebm.json
    deps:
      - stages/ebm.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data
      - src/icil/seeding.py
      - data/demos/${item.env}.npz
    params:
      - envs.${item.env}
      - ebm
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - atari.profile
      - atari.profiles
    outs:
      - runs/ebm/${item.env}:
          persist: true
      - results/atari/${item.env}/ebm.json:
          cache: false
          persist: true

  atari_train:
    matrix:
      env: ${atari.tasks}
      method: ${atari.methods}
    cmd: >-
      python stages/train.py --env ${item.env} --method ${item.method} --profile ${atari.profile}
      --demos data/demos/${item.env}.npz --ebm runs/ebm/${item.env} --out runs/train/${item.env}/${item.method}
      --summary results/atari/${item.env}/train/${item.method}.csv
      --curves results/atari/${item.env}/curves/${item.method}.csv
    deps:
      - stages/train.py
      - src/icil/results.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - data/demos/${item.env}.npz
      - runs/ebm/${item.env}
    params:
      - envs.${item.env}
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
      - atari.profile
      - atari.profiles
    outs:
      - runs/train/${item.env}/${item.method}:
          persist: true
      - results/atari/${item.env}/train/${item.method}.csv:
          cache: false
          persist: true
      - results/atari/${item.env}/curves/${item.method}.csv:
          cache: false
          persist: true

  atari_evaluate:
    matrix:
      env: ${atari.tasks}
      method: ${atari.methods}
    cmd: >-
      python stages/evaluate.py --env ${item.env} --method ${item.method} --profile ${atari.profile}
      --model runs/train/${item.env}/${item.method} --experts data/experts/${item.env}
      --table3 results/table3/${item.env}.json --out results/atari/${item.env}/eval/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data
      - src/icil/seeding.py
      - runs/train/${item.env}/${item.method}
      - data/experts/${item.env}
      - results/table3/${item.env}.json
    params:
      - envs.${item.env}
      - evaluate
      - grid.seed
      - experts.random_baseline
      - methods.${item.method}
      - atari.profile
      - atari.profiles
    outs:
      - results/atari/${item.env}/eval/${item.method}.csv:
          cache: false
          persist: true

  atari_report:
    matrix:
      env: ${atari.tasks}
    cmd: >-
      python stages/atari_report.py --env ${item.env} --profile ${atari.profile} --results results/atari/${item.env}
      --table3 results/table3/${item.env}.json --out reports
    deps:
      - stages/atari_report.py
      - src/icil/results.py
      - src/icil/figures.py
      - src/icil/stats.py
      - results/atari/${item.env}
      - results/table3/${item.env}.json
    params:
      - report
      - atari
    outs:
      - reports/${item.env}.md:
          cache: false
          persist: true
      - reports/figure_${item.env}.png:
          cache: false
          persist: true

  # The healthcare experiment (appendix E.1, docs/mimic.md): MIMIC-III mechanical ventilation.
  # `mimic.source` is the synthetic cohort by default, or a user's MIMIC-III v1.4 folder.
  mimic_synthetic:
    cmd: python stages/mimic_synthetic.py --out data/mimic/synthetic
    deps:
      - stages/mimic_synthetic.py
      - src/icil/mimic/synthetic.py
      - src/icil/mimic/covariates.py
      - src/icil/mimic/schema.py
      - src/icil/mimic/ventilation.py
    params:
      - mimic.synthetic
    outs:
      - data/mimic/synthetic:
          persist: true

  mimic_extract:
    cmd: python stages/mimic_extract.py --source ${mimic.source} --out data/mimic/demos
    deps:
      - stages/mimic_extract.py
      - src/icil/mimic/extract.py
      - src/icil/mimic/schema.py
      - src/icil/mimic/reader.py
      - src/icil/mimic/cohort.py
      - src/icil/mimic/ventilation.py
      - src/icil/mimic/covariates.py
      - src/icil/mimic/features.py
      - src/icil/mimic/environments.py
      - src/icil/mimic/datacard.py
      - src/icil/data/demos.py
      - src/icil/seeding.py
      - ${mimic.source}
    params:
      - mimic.cohort
      - mimic.reader.lab_hours_before
      - mimic.features
      - mimic.environments
    outs:
      - data/mimic/demos:
          persist: true

  mimic_ebm:
    cmd: python stages/mimic_ebm.py --demos data/mimic/demos/train.npz --out runs/mimic/ebm
    deps:
      - stages/mimic_ebm.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/mimic/experiment.py
      - src/icil/seeding.py
      - data/mimic/demos
    params:
      - ebm_mimic
      - mimic.repetitions
      - grid.seed
    outs:
      - runs/mimic/ebm:
          persist: true

  mimic_train:
    matrix:
      method: ${mimic.methods}
    cmd: >-
      python stages/mimic_train.py --method ${item.method} --demos data/mimic/demos/train.npz
      --ebm runs/mimic/ebm --out runs/mimic/train/${item.method}
    deps:
      - stages/mimic_train.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/ebm.py
      - src/icil/versioned_file.py
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - src/icil/mimic/experiment.py
      - data/mimic/demos
      - runs/mimic/ebm
    params:
      - mimic.repetitions
      - grid.seed
      - mimic_train
      - methods.${item.method}
    outs:
      - runs/mimic/train/${item.method}:
          persist: true

  mimic_evaluate:
    matrix:
      method: ${mimic.methods}
    cmd: >-
      python stages/mimic_evaluate.py --method ${item.method} --model runs/mimic/train/${item.method}
      --test data/mimic/demos/test.npz --out runs/mimic/eval/${item.method}.csv
    deps:
      - stages/mimic_evaluate.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/parallel.py
      - src/icil/data/members.py
      - src/icil/mimic/experiment.py
      - runs/mimic/train/${item.method}
      - data/mimic/demos
    params:
      - mimic.evaluate
      - mimic_train
      - methods.${item.method}
    outs:
      - runs/mimic/eval/${item.method}.csv:
          persist: true

  mimic_report:
    cmd: python stages/mimic_report.py --eval runs/mimic/eval --demos data/mimic/demos --out reports
    deps:
      - stages/mimic_report.py
      - src/icil/mimic/experiment.py
      - src/icil/mimic/datacard.py
      - src/icil/stats.py
      - src/icil/figures.py
      - runs/mimic/eval
      - data/mimic/demos
    params:
      - report
      - mimic.methods
      - mimic.paper_icil
    outs:
      - reports/mimic_table.md:
          cache: false
          persist: true
      - reports/mimic_datacard.md:
          cache: false
          persist: true
    metrics:
      - reports/mimic_metrics.json:
          cache: false
          persist: true

# DVC plots (`dvc plots show`, `dvc plots diff <experiment>`): the figures' data with their 95% intervals
# (template .dvc/plots/band.json: a band per method, a facet per panel, a dash per revision) and every
# slice's training curves per N_traj (.dvc/plots/curves.json). The PNGs in reports/ draw the same data.
plots:
  - reports/plots/figure3.csv:
      title: Figure 3 - scaled test return (95% bootstrap interval over repetitions)
      template: band
      x: n_traj
      y: mean
      x_label: N_traj (trajectories per training environment)
      y_label: scaled test return
  - reports/plots/figure5.csv:
      title: Figure 5 - ICIL's ablations, scaled test return
      template: band
      x: n_traj
      y: mean
      x_label: N_traj
      y_label: scaled test return
  - reports/plots/figure6.csv:
      title: Figure 6 - training against test environment
      template: band
      x: n_traj
      y: mean
      x_label: N_traj
      y_label: scaled return
  - reports/plots/figure7.csv:
      title: Figure 7 - scaled test return against the number of noise variables
      template: band
      x: n_noise
      y: mean
      x_label: noise variables
      y_label: scaled test return
  - results/curves:               # one plot per slice, titled with its file (task/method)
      template: curves
      x: iteration
      y: loss
      x_label: iteration
      y_label: loss
  - reports/figure3_scaled_test_return.png
  - reports/figure5_ablation.png
  - reports/figure6_train_vs_test.png
  - reports/figure7_noise_size.png
