# The goal room: the target cell is south-east of the centre.
name: goal
map: |
  ###D###
  #.....#
  #.....#
  D.....D
  #.....#
  #.....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3]}
points: {goal: [4, 4]}
horizon: 40
subsystems:
  - {entry: n, exit: goal}
  - {entry: w, exit: goal}
  - {entry: s, exit: goal}
  - {entry: e, exit: goal}
