# Transfer labyrinth 1 (of 4): nothing is trained yet.  One route of three rooms:
# start -> hall -> goal (east, then south); the fourth grid cell is solid rock.
name: transfer-1
rooms: rooms
place:
  - {room: start, at: [0, 0]}
  - {room: hall, at: [1, 0]}
  - {room: goal, at: [1, 1]}
connect:
  - [start.e, hall.w]
  - [hall.s, goal.n]
start: start.start
goal: goal.goal
slip: {probability: 0.1, convention: paper}
delta: 0.05
