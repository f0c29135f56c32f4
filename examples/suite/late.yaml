# Schedule suite 2: the hard room comes late, and only training shows that it is hard.
# start -> hall1 -> hall2 -> switchback -> goal (5 subsystems) reaches the switchback, a room whose
# sigma* is 0.9999 but which PPO learns slowly (after several trainings, or not within N_max), last.  The long way,
# start -> hall3 -> hall4 -> hall5 -> hall6 -> hall7 -> goal, needs 7 easy subsystems.
name: late
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: hall1, at: [1, 0]}
  - {room: hall2, at: [2, 0]}
  - {room: switchback, at: [2, 1]}
  - {room: goal, at: [2, 2]}
  - {room: hall3, at: [0, 1]}
  - {room: hall4, at: [0, 2]}
  - {room: hall5, at: [0, 3]}
  - {room: hall6, at: [1, 3]}
  - {room: hall7, at: [2, 3]}
connect:
  - [start.e, hall1.w]
  - [hall1.e, hall2.w]
  - [hall2.s, switchback.n]
  - [switchback.s, goal.n]
  - [start.s, hall3.n]
  - [hall3.s, hall4.n]
  - [hall4.s, hall5.n]
  - [hall5.e, hall6.w]
  - [hall6.e, hall7.w]
  - [hall7.n, goal.s]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
