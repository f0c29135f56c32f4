# The transfer sequence of sequence.yaml, certified statistically (config-rollouts.yaml).
name: paper-transfer-rollouts
labyrinths: [labyrinth-1.yaml, labyrinth-2.yaml, labyrinth-3.yaml, labyrinth-4.yaml]
config: config-rollouts.yaml
