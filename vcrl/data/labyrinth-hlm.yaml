# The high-level model of the paper's discrete labyrinth (Section 6.1, Figures 2 and 3).
# States are [x, y, d]: x east, y south, d 0=east 1=south 2=west 3=north.
# c6 and c7 form a cycle between the dead-end room's door and its far end.
name: labyrinth
delta: 0.05
initial_state: [1, 1, 0]
target: [[1, 18, 0], [1, 18, 1], [1, 18, 2], [1, 18, 3]]
subsystems:
  - {name: c0,  entry: [[1, 1, 0]],   exit: [[3, 5, 0]],   horizon: 100}
  - {name: c1,  entry: [[1, 1, 0]],   exit: [[5, 2, 1]],   horizon: 100}
  - {name: c2,  entry: [[5, 2, 1]],   exit: [[10, 5, 1]],  horizon: 100}
  - {name: c3,  entry: [[5, 2, 1]],   exit: [[14, 5, 1]],  horizon: 100}
  - {name: c4,  entry: [[3, 5, 0]],   exit: [[5, 10, 1]],  horizon: 100}
  - {name: c5,  entry: [[5, 10, 1]],  exit: [[3, 15, 1]],  horizon: 100}
  - {name: c6,  entry: [[10, 5, 1]],  exit: [[10, 13, 1]], horizon: 100}
  - {name: c7,  entry: [[10, 13, 1]], exit: [[10, 5, 1]],  horizon: 100}
  - {name: c8,  entry: [[14, 5, 1]],  exit: [[16, 15, 1]], horizon: 100}
  - {name: c9,  entry: [[3, 15, 1]],  exit: [[1, 18, 0], [1, 18, 1], [1, 18, 2], [1, 18, 3]], horizon: 100}
  - {name: c10, entry: [[16, 15, 1]], exit: [[10, 17, 2]], horizon: 100}
  - {name: c11, entry: [[10, 17, 2]], exit: [[1, 18, 0], [1, 18, 1], [1, 18, 2], [1, 18, 3]], horizon: 100}
