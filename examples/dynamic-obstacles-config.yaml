# ICRL and SB3 settings for examples/dynamic-obstacles.yaml:
#   vcrl run examples/dynamic-obstacles.yaml --config examples/dynamic-obstacles-config.yaml
trainer: sb3:PPO
loop:
  schedule: paper          # Algorithm 1: benchmarks/results/dynamic-obstacles.md predates the adaptive default
  n_train: 25000
  n_max: 150000
  estimate_rollouts: 200
  rollouts: 200
  certify_margin: 0.05      # certification asks each route subsystem to clear its requirement by 0.05
sb3:
  n_envs: 8
  n_steps: 64
  ent_coef: 0.01
