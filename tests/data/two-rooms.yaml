# A small layout for the ICRL tests: a start room above a goal room, two routes.
#   left:  a (start -> door (2, 4) facing south), b (door (2, 4) -> goal)
#   right: c (start -> door (6, 4) facing south, through the door (4, 2)), d (door (6, 4) -> goal)
name: two-rooms
map: |
  #########
  #S..#...#
  #...D...#
  #...#...#
  ##D###D##
  #.......#
  #G......#
  #########
slip: 0.1
start_direction: east
target: goal
delta: 0.1
horizon: 30
task_horizon: 120
subsystems:
  - {name: a, entry: start,       exit: [[2, 4, 1]]}
  - {name: b, entry: [[2, 4, 1]], exit: target}
  - {name: c, entry: start,       exit: [[6, 4, 1]]}
  - {name: d, entry: [[6, 4, 1]], exit: target}
