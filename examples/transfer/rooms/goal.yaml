# The goal room: the goal cell is (4, 4); it is entered from the north or the west.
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
