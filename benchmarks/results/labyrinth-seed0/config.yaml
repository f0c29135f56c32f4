schema_version: 2
vcrl_version: 0.2.0
python: 3.11.7
versions:
  numpy: 2.4.6
  scipy: 1.17.1
  jax: 0.10.2
  jaxlib: 0.10.2
  flax: 0.12.8
  optax: 0.2.9
  minigrid: 3.3.0
  gymnasium: 1.4.0
  pyscipopt: 6.3.0
created: 2026-12-18T19:22:09+0000
preset: null
layout:
  name: labyrinth
  source: labyrinth
  text: "# The discrete labyrinth of the paper (Neary et al., Figures 2 and 3; Section\
    \ 6.1).\n#\n# Coordinates: x grows east (column), y grows south (row), (0, 0)\
    \ is the top-left\n# corner.  A state is [x, y, d] with d 0 = east, 1 = south,\
    \ 2 = west, 3 = north.\n# Map characters: '#' wall, '.' floor, 'D' open door (floor),\
    \ 'L' lava (absorbing\n# failure), 'S' start cell, 'G' goal cell.\n#\n# c7 leaves\
    \ the dead-end room (x 9..12, y 6..14) through its only door (10, 5)\n# facing\
    \ south, which is c6's entry: the c6/c7 cycle of the paper's Figure 2.\n# (The\
    \ authors' code gave c7 the exit (10, 5, 3) instead.)\nname: labyrinth\nmap: |\n\
    \  ####################\n  #S...#.............#\n  #....D.............#\n  #....#.............#\n\
    \  #....#.............#\n  ###D######D###D#####\n  #.......#....#.....#\n  #.LLL...#....#.....#\n\
    \  #.....LL#....#.....#\n  #.......#....#.....#\n  #####D###....#.....#\n  #.......#....#.....#\n\
    \  #..LL...#....#.....#\n  #.......#....#.....#\n  #.....LL#....#.....#\n  ###D############D###\n\
    \  #..................#\n  #..................#\n  #G.................#\n  ####################\n\
    slip:\n  probability: 0.1\n  convention: paper      # paper: p/2 to each other\
    \ action; uniform: redraw from all three w.p. p\nstart_direction: east    # the\
    \ initial state is the S cell facing east: [1, 1, 0]\ntarget: goal           \
    \  # every direction at the G cell: [1, 18, d] for d = 0..3\ndelta: 0.05\nhorizon:\
    \ 100             # T_c of every subsystem below that does not set its own\ntask_horizon:\
    \ 1600       # episode length in task mode (initial state to target); 4 x 20 x\
    \ 20\nsubsystems:\n  - {name: c0,  entry: [[1, 1, 0]],   exit: [[3, 5, 0]]}\n\
    \  - {name: c1,  entry: [[1, 1, 0]],   exit: [[5, 2, 1]]}\n  - {name: c2,  entry:\
    \ [[5, 2, 1]],   exit: [[10, 5, 1]]}\n  - {name: c3,  entry: [[5, 2, 1]],   exit:\
    \ [[14, 5, 1]]}\n  - {name: c4,  entry: [[3, 5, 0]],   exit: [[5, 10, 1]]}\n \
    \ - {name: c5,  entry: [[5, 10, 1]],  exit: [[3, 15, 1]]}\n  - {name: c6,  entry:\
    \ [[10, 5, 1]],  exit: [[10, 13, 1]]}\n  - {name: c7,  entry: [[10, 13, 1]], exit:\
    \ [[10, 5, 1]]}\n  - {name: c8,  entry: [[14, 5, 1]],  exit: [[16, 15, 1]]}\n\
    \  - {name: c9,  entry: [[3, 15, 1]],  exit: target}\n  - {name: c10, entry: [[16,\
    \ 15, 1]], exit: [[10, 17, 2]]}\n  - {name: c11, entry: [[10, 17, 2]], exit: target}\n"
trainer: ppo
env:
  observation: index
ppo:
  n_envs: 8
  n_steps: 64
  gamma: 0.99
  gae_lambda: 0.95
  clip: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  learning_rate: 0.00025
  minibatch_size: 64
  n_epochs: 10
  max_grad_norm: 0.5
  adam_eps: 1.0e-05
  hidden:
  - 64
  - 64
  normalize_advantage: true
  network: mlp
  value_head_gain: 0.0
  sparse_updates: true
loop:
  n_train: 50000
  n_max: 500000
  budget: 6000000
  delta: 0.05
  rollouts: 300
  estimate_rollouts: 300
  confidence: 0.95
  estimator: exact
  capability_bounds: true
  solver: exact
  seed: 0
  certify_margin: 0.005
  max_certifications: 20
  schedule: adaptive
  headroom: 2.0
  stall_trainings: 2
  stall_epsilon: 0.01
  rollout_checks: changes
