# A small layout written as data: two rooms joined by a door, lava in the first.
name: two-rooms
map: |
  #######
  #S.#..#
  #..D..#
  #L.#.G#
  #######
slip: {probability: 0.1, convention: paper}   # paper: p/2 to each other action; uniform: redraw from all three
start_direction: east
target: goal                     # every direction at the G cells
horizon: 50                      # default T_c
subsystems:
  - {name: door, entry: start, exit: [[3, 2, 0]]}          # states are [x, y, d]; d 0 E, 1 S, 2 W, 3 N
  - {name: goal, entry: [[3, 2, 0]], exit: target}
