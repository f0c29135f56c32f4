# MiniGrid-FourRooms-v0 with reset seed 0, room to room through its hallways.
# Written by examples/make_fourrooms.py from the generated grid (grid.encode()). Legend: # wall,
# . empty, G goal, N/S/W/E the hallways, the arrow the agent at its start (x right, y down, from 0):
#
#   ###################
#   #........#........#
#   #........#........#
#   #........#........#
#   #........#........#
#   #........#........#
#   #........#........#
#   #........N........#
#   #........#........#
#   ######W#######E####
#   #........#........#
#   #........#........#
#   #........S...G....#
#   #........#........#
#   #........#........#
#   #..<.....#........#
#   #........#........#
#   #........#........#
#   ###################
#
# T_c (horizon) is vcrl's subsystem horizon, independent of MiniGrid's max_steps (100 here).
name: fourrooms
env: {id: MiniGrid-FourRooms-v0, seed: 0}
model: minigrid                 # exact: MiniGrid's own step from every (x, y, d), with the slip below
slip: {probability: 0.1, convention: paper}   # paper: p/2 to each other action
delta: 0.05
horizon: 30                     # default T_c
initial: start
target: goal
regions:
  start: {states: [[3, 15, 2]]}   # the agent's (x, y, d) after reset
  east: {cells: [[14, 9]]}        # hallway between rooms ne and se
  north: {cells: [[9, 7]]}        # hallway between rooms nw and ne
  south: {cells: [[9, 12]]}       # hallway between rooms sw and se
  west: {cells: [[6, 9]]}         # hallway between rooms nw and sw
  goal: {cells: [[13, 12]]}       # in room se; every direction
subsystems:
  - {name: start_to_south, entry: start, exit: south}
  - {name: south_to_goal, entry: south, exit: goal}
  - {name: start_to_west, entry: start, exit: west}
  - {name: west_to_north, entry: west, exit: north}
  - {name: north_to_east, entry: north, exit: east}
  - {name: east_to_goal, entry: east, exit: goal}
