# two-rooms.yaml with horizons too short for the slip: no policy reaches 0.9 on either route.
# sigma* (value iteration): a 0.5905, b 0.9054, c 0.6393, d 0.7533, so the routes allow
# at most 0.5346 (a-b) and 0.4816 (c-d) < 1 - delta = 0.9: ICRL must end infeasible at once.
name: two-rooms-tight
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
task_horizon: 120
subsystems:
  - {name: a, entry: start,       exit: [[2, 4, 1]], horizon: 6}
  - {name: b, entry: [[2, 4, 1]], exit: target,      horizon: 6}
  - {name: c, entry: start,       exit: [[6, 4, 1]], horizon: 13}
  - {name: d, entry: [[6, 4, 1]], exit: target,      horizon: 10}
