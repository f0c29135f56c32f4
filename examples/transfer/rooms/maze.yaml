# Inner walls: every path through the room turns at least twice.
name: maze
map: |
  ###D###
  #...#.#
  #.#.#.#
  D.#...D
  #.###.#
  #.....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3]}
horizon: 40
subsystems:
  - {entry: w, exit: e}
  - {entry: w, exit: s}
  - {entry: n, exit: e}
  - {entry: n, exit: s}
