# A room with three lava cells near the paths through it.
name: lava
map: |
  ###D###
  #.....#
  #..L..#
  D.....D
  #...L.#
  #L....#
  ###D###
doors: {n: [3, 0], e: [6, 3], s: [3, 6], w: [0, 3]}
horizon: 40
subsystems:
  - {entry: w, exit: e}
  - {entry: w, exit: s}
  - {entry: n, exit: e}
  - {entry: n, exit: s}
