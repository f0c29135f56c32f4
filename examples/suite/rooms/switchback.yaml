# A room PPO does not learn: the way from the north door to the south door zig-zags between two walls.
# Every policy that can reach the exit does so within the horizon (sigma* of n-s is 0.9999), but a
# random walk from the north door almost never gets there, so PPO (entropy 0) turns deterministic first.
# Only training shows it: the schedule must notice the stall.
name: switchback
map: |
  ###D###
  #.....#
  ####..#
  #.....#
  #..####
  #.....#
  ###D###
doors: {n: [3, 0], s: [3, 6]}
horizon: 40
subsystems:
  - {entry: n, exit: s}
  - {entry: s, exit: n}
