# One subsystem from the start to the goal beside a lava row, for the certificate's coverage tests: with slip
# and a tight horizon the oracle's policy succeeds with a probability well inside (0, 1) (computed exactly there).
name: one-room
map: |
  #######
  #S...G#
  #.LLL.#
  #######
slip: 0.2
start_direction: east
target: goal
delta: 0.1
horizon: 8
subsystems:
  - {name: go, entry: start, exit: target}
