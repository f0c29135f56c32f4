# An easy room: walls only, every subsystem's sigma* is 1.
name: hall1
map: |
  ###D###
  #.....#
  #...#.#
  D.....D
  #.....#
  #.....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3]}
horizon: 40
subsystems:  # eastward, or south or north within a column: no route can cycle
  - {entry: w, exit: e}
  - {entry: w, exit: s}
  - {entry: w, exit: n}
  - {entry: n, exit: e}
  - {entry: n, exit: s}
  - {entry: s, exit: e}
  - {entry: s, exit: n}
