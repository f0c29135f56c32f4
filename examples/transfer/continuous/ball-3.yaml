# The continuous version of transfer labyrinth 3 (../labyrinth-3.yaml): the same rooms, a ball in MuJoCo.
# One wall box per wall cell (walls: cells), so that a room's walls are the same wherever it is placed;
# the physics, conditions and reward are labyrinth-continuous's (vcrl/envs/layouts/labyrinth-continuous.yaml).
name: ball-transfer-3
layout: ../labyrinth-3.yaml
physics: {cell: 2.0, mass: 1.0, radius: 0.25, timestep: 0.02, decision_steps: 5, damping: 0.5, force: 1.0,
  action: disc, walls: cells}
entry: {radius: 0.5, speed: 0.5}
exit: {radius: 0.5, speed: 0.5}
reward: {success: 1.0, lava: -1.0, distance: 1.0e-4, progress: 0.3, brake: 1.0}
horizon: 250
task_horizon: 2000
