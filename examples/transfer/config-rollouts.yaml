# The statistical variant of the transfer sequence: every labyrinth certifies from fresh rollouts
# (estimator rollouts, confidence 0.95), and a library bound is a final certification with its alpha
# share, charged to every later run that may use it.
env: {observation: local}
loop: {n_train: 50000, n_max: 500000, schedule: paper, rollout_checks: every, estimator: rollouts, confidence: 0.95}
