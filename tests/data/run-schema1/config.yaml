vcrl_version: 0.1.0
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
created: 2026-12-16T18:24:43+0000
preset: null
layout:
  name: two-rooms
  source: /work/main/tests/data/two-rooms.yaml
  text: "# A small layout for the ICRL tests: a start room above a goal room, two\
    \ routes.\n#   left:  a (start -> door (2, 4) facing south), b (door (2, 4) ->\
    \ goal)\n#   right: c (start -> door (6, 4) facing south, through the door (4,\
    \ 2)), d (door (6, 4) -> goal)\nname: two-rooms\nmap: |\n  #########\n  #S..#...#\n\
    \  #...D...#\n  #...#...#\n  ##D###D##\n  #.......#\n  #G......#\n  #########\n\
    slip: 0.1\nstart_direction: east\ntarget: goal\ndelta: 0.1\nhorizon: 30\ntask_horizon:\
    \ 120\nsubsystems:\n  - {name: a, entry: start,       exit: [[2, 4, 1]]}\n  -\
    \ {name: b, entry: [[2, 4, 1]], exit: target}\n  - {name: c, entry: start,   \
    \    exit: [[6, 4, 1]]}\n  - {name: d, entry: [[6, 4, 1]], exit: target}\n"
trainer: optimal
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
  n_train: 1000
  n_max: 5000
  budget: null
  delta: null
  rollouts: 20
  estimate_rollouts: 20
  confidence: 0.95
  estimator: exact
  capability_bounds: true
  solver: exact
  seed: 0
