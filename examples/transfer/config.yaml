# The run configuration of every labyrinth of the transfer sequence: the paper's loop settings, and the
# room-local observation that lets a policy run wherever its room is placed.
env: {observation: local}
loop: {n_train: 50000, n_max: 500000}
