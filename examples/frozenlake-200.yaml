# FrozenLake 8x8, slippery, within 200 steps: sigma* from the start is 0.9132 < 0.95, so no policy can
# reach 1 - delta and the run ends `infeasible`, naming the sigma* cap (examples/frozenlake.yaml: 500 steps).
env: {id: FrozenLake-v1, kwargs: {map_name: 8x8, is_slippery: true}}
model: toy-text
delta: 0.05
initial: start
target: goal
failure: holes                   # FrozenLake ends the episode in a hole: absorbing failure states
regions:
  start: {states: [0]}           # states are FrozenLake's integers: row * 8 + column
  goal: {states: [63]}
  holes: {states: [19, 29, 35, 41, 42, 46, 49, 52, 54, 59]}
subsystems:
  - {name: walk, entry: start, exit: goal, horizon: 200}
