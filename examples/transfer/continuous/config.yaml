# The run configuration of every labyrinth of the continuous transfer sequence: room-relative policies
# (observation local); the loop and PPO settings are the continuous labyrinth's (vcrl/data/ball-defaults.yaml).
env: {observation: local}
loop: {schedule: paper}  # Algorithm 1's schedule: reproduces benchmarks/results/ball-transfer.md
