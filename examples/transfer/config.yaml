# The run configuration of every labyrinth of the transfer sequence: the paper's loop settings, and the
# room-local observation that lets a policy run wherever its room is placed.  Algorithm 1's schedule and
# rollouts (schedule paper, rollout_checks every) reproduce benchmarks/results/transfer.md.
env: {observation: local}
loop: {n_train: 50000, n_max: 500000, schedule: paper, rollout_checks: every}
