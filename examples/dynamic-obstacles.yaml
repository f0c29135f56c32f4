# MiniGrid-Dynamic-Obstacles-5x5-v0 (MiniGrid's own environment, unchanged): two obstacles move at random
# every step, and walking into one (or into a wall) ends the episode. vcrl has no model of it: the system is
# statistical. Two routes from the start (1, 1) to the goal (3, 3), through the north-east or the south-west
# corner; policies see the full grid (MiniGrid's own wrappers).
name: dynamic-obstacles
description: MiniGrid-Dynamic-Obstacles-5x5, two routes of two subsystems, verified from rollouts
env: {id: MiniGrid-Dynamic-Obstacles-5x5-v0, seed: 0}
delta: 0.25
horizon: 20
initial: start
target: goal
state: agent
set_state: agent
observation:
  - minigrid.wrappers:FullyObsWrapper
  - minigrid.wrappers:ImgObsWrapper
  - gymnasium.wrappers:FlattenObservation
regions:
  start: {cells: [[1, 1]], reset: env}
  north-east: {cells: [[3, 1]]}
  south-west: {cells: [[1, 3]]}
  goal: {cells: [[3, 3]]}
subsystems:
  - {name: start-ne, entry: start, exit: north-east}
  - {name: ne-goal, entry: north-east, exit: goal}
  - {name: start-sw, entry: start, exit: south-west}
  - {name: sw-goal, entry: south-west, exit: goal}
