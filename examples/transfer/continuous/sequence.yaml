# Task transfer in the continuous labyrinth: the four labyrinths of ../sequence.yaml with a ball in MuJoCo.
# Each subsystem trains and is certified in its room's local model (vcrl.envs.ball_local) and observes the
# ball relative to its room, so a later labyrinth reuses it wherever the room's fingerprint is the same.
# Run: vcrl transfer examples/transfer/continuous/sequence.yaml
name: ball-transfer
labyrinths: [ball-1.yaml, ball-2.yaml, ball-3.yaml, ball-4.yaml]
config: config.yaml
