# Transfer labyrinth 2: the lava room takes the hall's place, and the hall moves south.
# start -> lava -> goal reuses start and goal from labyrinth 1 and trains the lava room only;
# start -> hall -> goal (south, then east) would train three new subsystems.
name: transfer-2
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: lava, at: [1, 0]}
  - {room: hall, at: [0, 1]}
  - {room: goal, at: [1, 1]}
connect:
  - [start.e, lava.w]
  - [lava.s, goal.n]
  - [start.s, hall.n]
  - [hall.e, goal.w]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
