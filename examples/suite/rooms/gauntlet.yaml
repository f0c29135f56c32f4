# The hard room: lava beside every way through, so that no policy does better than about 0.988 from
# west to east within the horizon (sigma*), and a route that needs it near that value is a trap.
name: gauntlet
map: |
  ###D###
  #L...L#
  #.L.L.#
  D.....D
  #.L.L.#
  #L...L#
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
