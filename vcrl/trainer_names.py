"""The trainer names vcrl knows, and how each one's certified policy acts: a leaf module, imported by the CLI,
the configuration, the run records and the backends alike."""

#: the trainers vcrl names itself (beside sb3:ALGORITHM): JAX PPO, the value-iteration oracle, and model-based RL
#: on a tabular model (`vcrl.backends.model_based`)
BUILTIN_TRAINERS = ("ppo", "optimal", "model-based")

#: how each trainer's certified policy acts: what `Policy.__call__` does (summary.json's policy.kind says the
#: same).  SB3: actor-critic algorithms certify their sampling distribution, value methods (DQN, QR-DQN) the
#: greedy argmax-Q policy (`vcrl.learn.sb3.policy_kind`); an sb3 trainer not listed here samples.
POLICY_KINDS = {
    "ppo": "sampling",
    "optimal": "greedy",
    "model-based": "greedy",
    "sb3:PPO": "sampling",
    "sb3:A2C": "sampling",
    "sb3:DQN": "greedy",
    "sb3:QRDQN": "greedy",  # sb3_contrib
    "sb3:TRPO": "sampling",  # sb3_contrib
    "sb3:MaskablePPO": "sampling",  # sb3_contrib
    "sb3:ARS": "greedy",  # sb3_contrib: the argmax of a linear or MLP policy
}
