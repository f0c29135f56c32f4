# A room PPO learns slowly: the way from the north door to the south door zig-zags between two walls.
# Every policy that can reach the exit does so within the horizon (sigma* of n-s is 0.9999), but a
# random walk from the north door seldom gets there, so PPO (entropy 0) often turns deterministic first
# (measured: 3 of 10 seeds not within N_max, the others after several trainings, examples/suite/late.yaml).
# Only training shows it: a schedule must notice the stall, and may give up too early.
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
