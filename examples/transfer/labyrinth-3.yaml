# Transfer labyrinth 3: three rooms wide.  start -> pillars -> maze -> goal trains two new
# subsystems (pillars west-east, maze west-south); start -> pillars -> lava -> goal would train three.
name: transfer-3
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: pillars, at: [1, 0]}
  - {room: maze, at: [2, 0]}
  - {room: lava, at: [1, 1]}
  - {room: goal, at: [2, 1]}
connect:
  - [start.e, pillars.w]
  - [pillars.e, maze.w]
  - [maze.s, goal.n]
  - [pillars.s, lava.n]
  - [lava.e, goal.w]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
