# Settings of a continuous-labyrinth run (a ball file) where the user's configuration sets none
# (vcrl.experiment).  The loop certifies from MuJoCo rollouts; N_max is the paper's 250k (Section 6.3).
# certify_margin 0.01: an attempt draws enough rollouts to pass with probability 0.9 when the composed system
# succeeds with 0.96 (5,242 composite rollouts for the first attempt; 21,751 at the default 0.005).  The
# working values are at most 1 - margin, so a route of n subsystems can be planned only if
# (1 - margin)^n >= 0.95: 0.99^5 = 0.951 for the five-subsystem route (0.985^4 = 0.941 would block both).
# PPO: 64 balls x 64 decisions per rollout (4096 steps), the paper's other hyperparameters.
# schedule paper: the continuous results (benchmarks/results/ball-*.md) were measured with Algorithm 1's
# schedule; the ball has no sigma* (no tabular model), so the discrete default (adaptive) would add only
# its stall rule, which is not benchmarked here yet.
ppo: {n_envs: 64, n_steps: 64}
loop: {estimator: rollouts, n_max: 250000, certify_margin: 0.01, schedule: paper}
