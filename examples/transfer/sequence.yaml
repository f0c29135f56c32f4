# Task transfer (the paper's Section 6.4, Figure 6): four labyrinths built from six rooms, solved in order.
# Each labyrinth reuses every subsystem (room, entry door, exit door) that an earlier one trained, where its
# room's local dynamics are the same; labyrinth 4 needs no training.  Run: vcrl transfer examples/transfer/sequence.yaml
name: paper-transfer
labyrinths: [labyrinth-1.yaml, labyrinth-2.yaml, labyrinth-3.yaml, labyrinth-4.yaml]
config: config.yaml
