# Schedule suite 1: a short route through a hard room against a long easy one.
# start -> hall1 -> gauntlet -> hall2 -> goal needs 5 subsystems; for 1 - delta = 0.95 each must reach
# about 0.99, and the gauntlet's west-east crossing cannot do better than 0.988 (sigma*), so the short
# route asks the gauntlet for nearly its optimum.  The long way, start -> hall3 -> ... -> hall7 -> goal,
# needs 7 subsystems whose sigma* is 1.
name: shortcut
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: hall1, at: [1, 0]}
  - {room: gauntlet, at: [2, 0]}
  - {room: hall2, at: [3, 0]}
  - {room: goal, at: [4, 0]}
  - {room: hall3, at: [0, 1]}
  - {room: hall4, at: [1, 1]}
  - {room: hall5, at: [2, 1]}
  - {room: hall6, at: [3, 1]}
  - {room: hall7, at: [4, 1]}
connect:
  - [start.e, hall1.w]
  - [hall1.e, gauntlet.w]
  - [gauntlet.e, hall2.w]
  - [hall2.e, goal.w]
  - [start.s, hall3.n]
  - [hall3.e, hall4.w]
  - [hall4.e, hall5.w]
  - [hall5.e, hall6.w]
  - [hall6.e, hall7.w]
  - [hall7.n, goal.s]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
