# Gymnasium's FrozenLake 8x8, slippery (each move goes sideways with probability 2/3), as a vcrl system.
# vcrl reads its exact model from env.unwrapped.P, so verification is exact.  From the start, the best any
# policy can do is 0.9132 within 200 steps and 0.9989 within 500 (sigma*, finite-horizon value iteration):
# with T_c = 500 the task (0.95) is satisfiable; examples/frozenlake-200.yaml asks the same within 200 steps,
# and the run ends `infeasible` with that reason.
name: frozenlake-8x8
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
  - {name: walk, entry: start, exit: goal, horizon: 500}
