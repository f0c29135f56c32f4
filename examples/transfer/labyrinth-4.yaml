# Transfer labyrinth 4: a new arrangement whose route start -> pillars -> lava -> goal consists of
# subsystems trained in labyrinths 1 (start, goal), 2 (lava west-south) and 3 (pillars west-east):
# planned and verified before a single step.  The southern route through maze and hall is untrained.
name: transfer-4
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: pillars, at: [1, 0]}
  - {room: lava, at: [2, 0]}
  - {room: maze, at: [0, 1]}
  - {room: hall, at: [1, 1]}
  - {room: goal, at: [2, 1]}
connect:
  - [start.e, pillars.w]
  - [pillars.e, lava.w]
  - [lava.s, goal.n]
  - [start.s, maze.n]
  - [maze.e, hall.w]
  - [hall.e, goal.w]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
