# The continuous labyrinth of the paper (Neary et al., Section 6.3, Figure 5): the discrete labyrinth's
# map, lava and twelve subsystems, with a ball rolled by a horizontal force (vcrl.envs.ball, MuJoCo).
#
# The paper's facts: force magnitude <= 1 N, entry uniform within 0.5 m of the entry point, exit within
# 0.5 m of the exit point at a speed <= 0.5 m/s, reward -distance/10000 per step, +1 on success, -1 on
# lava; the authors' Unity code: 5 physics steps of 0.02 s per decision.  vcrl's own choices: a cell of
# 2 m (so that a 0.5 m entry disc around a door keeps a 0.25 m ball clear of the door's walls), a 1 kg
# ball, rolling friction 0.5 N s/m (top speed 2 m/s), entry speed <= 0.5 m/s (the exit's: composable),
# T_c = 250 decisions (25 s), and a shaped training reward: the paper's terms plus potential-based
# shaping (vcrl.envs.ball.Reward) for progress along the shortest path around walls and lava, and for
# slowing down within a cell of the exit.  Measured (c0, c3: 100k-150k PPO steps, the mean policy from
# 200 sampled entry states): the paper's reward alone reached c0's exit 0/200 times after 100k steps;
# progress 0.3 alone 198/200 on c0 but 0/200 on c3 (it stops 0.9 m short); with brake 1.0, 200/200 on c3.
name: labyrinth-continuous
layout: labyrinth
physics:
  cell: 2.0
  mass: 1.0
  radius: 0.25
  timestep: 0.02
  decision_steps: 5
  damping: 0.5
  force: 1.0
  action: disc
entry: {radius: 0.5, speed: 0.5}
exit: {radius: 0.5, speed: 0.5}
reward: {success: 1.0, lava: -1.0, distance: 1.0e-4, progress: 0.3, brake: 1.0}
horizon: 250
task_horizon: 2000
