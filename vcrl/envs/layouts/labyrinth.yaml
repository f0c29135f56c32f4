# The discrete labyrinth of the paper (Neary et al., Figures 2 and 3; Section 6.1).
#
# Coordinates: x grows east (column), y grows south (row), (0, 0) is the top-left
# corner.  A state is [x, y, d] with d 0 = east, 1 = south, 2 = west, 3 = north.
# Map characters: '#' wall, '.' floor, 'D' open door (floor), 'L' lava (absorbing
# failure), 'S' start cell, 'G' goal cell.
#
# c7 leaves the dead-end room (x 9..12, y 6..14) through its only door (10, 5)
# facing south, which is c6's entry: the c6/c7 cycle of the paper's Figure 2.
# (The authors' code gave c7 the exit (10, 5, 3) instead.)
name: labyrinth
map: |
  ####################
  #S...#.............#
  #....D.............#
  #....#.............#
  #....#.............#
  ###D######D###D#####
  #.......#....#.....#
  #.LLL...#....#.....#
  #.....LL#....#.....#
  #.......#....#.....#
  #####D###....#.....#
  #.......#....#.....#
  #..LL...#....#.....#
  #.......#....#.....#
  #.....LL#....#.....#
  ###D############D###
  #..................#
  #..................#
  #G.................#
  ####################
slip:
  probability: 0.1
  convention: paper      # paper: p/2 to each other action; uniform: redraw from all three w.p. p
start_direction: east    # the initial state is the S cell facing east: [1, 1, 0]
target: goal             # every direction at the G cell: [1, 18, d] for d = 0..3
delta: 0.05
horizon: 100             # T_c of every subsystem below that does not set its own
task_horizon: 1600       # episode length in task mode (initial state to target); 4 x 20 x 20
subsystems:
  - {name: c0,  entry: [[1, 1, 0]],   exit: [[3, 5, 0]]}
  - {name: c1,  entry: [[1, 1, 0]],   exit: [[5, 2, 1]]}
  - {name: c2,  entry: [[5, 2, 1]],   exit: [[10, 5, 1]]}
  - {name: c3,  entry: [[5, 2, 1]],   exit: [[14, 5, 1]]}
  - {name: c4,  entry: [[3, 5, 0]],   exit: [[5, 10, 1]]}
  - {name: c5,  entry: [[5, 10, 1]],  exit: [[3, 15, 1]]}
  - {name: c6,  entry: [[10, 5, 1]],  exit: [[10, 13, 1]]}
  - {name: c7,  entry: [[10, 13, 1]], exit: [[10, 5, 1]]}
  - {name: c8,  entry: [[14, 5, 1]],  exit: [[16, 15, 1]]}
  - {name: c9,  entry: [[3, 15, 1]],  exit: target}
  - {name: c10, entry: [[16, 15, 1]], exit: [[10, 17, 2]]}
  - {name: c11, entry: [[10, 17, 2]], exit: target}
