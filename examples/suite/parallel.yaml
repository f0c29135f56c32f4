# Schedule suite 3: many parallel rooms.  A 3 x 3 grid from the start in the north-west to the goal in
# the south-east, neighbours connected wherever both have a door: four routes of five subsystems (and
# longer ones that turn north), through easy rooms, the gauntlet (sigma* below 1) and the switchback
# (which PPO learns slowly; it has only a north and a south door).
name: parallel
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: hall1, at: [1, 0]}
  - {room: gauntlet, at: [2, 0]}
  - {room: switchback, at: [0, 1]}
  - {room: hall2, at: [1, 1]}
  - {room: hall3, at: [2, 1]}
  - {room: hall4, at: [0, 2]}
  - {room: hall5, at: [1, 2]}
  - {room: goal, at: [2, 2]}
connect:
  - [start.e, hall1.w]
  - [hall1.e, gauntlet.w]
  - [hall2.e, hall3.w]
  - [hall4.e, hall5.w]
  - [hall5.e, goal.w]
  - [start.s, switchback.n]
  - [switchback.s, hall4.n]
  - [hall1.s, hall2.n]
  - [hall2.s, hall5.n]
  - [gauntlet.s, hall3.n]
  - [hall3.s, goal.n]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
