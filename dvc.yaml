# The pipeline. Matrix axes come from params.yaml (grid.envs x grid.methods); each stage lists
# exactly the params keys it reads, so a change re-runs only what depends on it. `runtime` and
# `tracking` are read by every stage but never listed: they choose where to run, not results.
stages:
  experts:
    matrix:
      env: ${grid.envs}
    cmd: python stages/experts.py --env ${item.env} --out data/experts/${item.env}
    deps:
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
      - train.hidden
      - train.activation
    outs:
      - data/experts/${item.env}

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
      - data/demos/${item.env}.npz

  train:
    matrix:
      env: ${grid.envs}
      method: ${grid.methods}
    cmd: python stages/train.py --env ${item.env} --method ${item.method} --demos data/demos/${item.env}.npz --out runs/train/${item.env}/${item.method}
    deps:
      - stages/train.py
      - src/icil/training.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/seeding.py
      - src/icil/data/demos.py
      - data/demos/${item.env}.npz
    params:
      - grid.n_traj
      - grid.repetitions
      - grid.seed
      - train
      - methods.${item.method}
    outs:
      - runs/train/${item.env}/${item.method}

  evaluate:
    matrix:
      env: ${grid.envs}
      method: ${grid.methods}
    cmd: python stages/evaluate.py --env ${item.env} --method ${item.method} --model runs/train/${item.env}/${item.method} --experts data/experts/${item.env} --out runs/eval/${item.env}/${item.method}.csv
    deps:
      - stages/evaluate.py
      - src/icil/evaluation.py
      - src/icil/envs
      - src/icil/experts.py
      - src/icil/methods
      - src/icil/nn
      - src/icil/seeding.py
      - runs/train/${item.env}/${item.method}
      - data/experts/${item.env}
    params:
      - envs.${item.env}
      - spurious
      - evaluate
      - grid.seed
      - experts.random_baseline
    outs:
      - runs/eval/${item.env}/${item.method}.csv

  report:
    cmd: python stages/report.py --eval runs/eval --experts data/experts --out reports
    deps:
      - stages/report.py
      - src/icil/figures.py
      - src/icil/stats.py
      - runs/eval
      - data/experts
    params:
      - report
      - grid.envs
      - grid.methods
    outs:
      - reports/figure3_scaled_test_return.png:
          cache: false
      - reports/figure6_train_vs_test.png:
          cache: false
      - reports/table3.md:
          cache: false
      - reports/summary.md:
          cache: false
    metrics:
      - reports/metrics.json:
          cache: false

plots:
  - reports/figure3_scaled_test_return.png
  - reports/figure6_train_vs_test.png
