# The start room: the agent starts in the north-west corner, facing east.
name: start
map: |
  ###D###
  #.....#
  #.....#
  D.....D
  #.....#
  #.....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3]}
points: {start: {cell: [1, 1], direction: east}}
horizon: 40
subsystems:
  - {entry: start, exit: e}
  - {entry: start, exit: s}
