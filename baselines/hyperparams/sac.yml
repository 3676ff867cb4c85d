# SAC hyperparameters for the pmp-agents control envs, in rl-baselines3-zoo's format (see
# ppo.yml for the keys, the `-time` / `-T200` ids and why there are no env_kwargs here).
#
# How these were tuned (2026-12-12, 1 torch thread, one run at a time on a shared 2-core
# machine; J = mean true-dynamics cost of the deterministic policy on the 2000 test states,
# oracle J* Pendulum 1.606, CartPole 2.63e-4). SAC does one gradient step per env step and
# costs ~4 ms per step on one thread with 64x64 nets (20k steps ≈ 75 s), so the budget of
# ~1 min per run allows ~10-20k steps. The env ends episodes with terminated=True at T.
#   Pendulum-cont with t/T (this config, 20k steps): J = 1.852. Learning curve (500 states):
#     2.5k 1.79, 5k 2.99, 10k 3.16, 15k 2.12, 20k 1.87. Every variant tried showed the same
#     shape, best right after ~1-1.5k gradient steps on the random warm-up data, then worse:
#     gamma 1.0 -> 2.23; gamma 1.0 + lr 3e-4 -> 2.96; ent_coef auto_0.1 (15k) -> 2.07;
#     auto_0.1 + train_freq 4/gradient_steps 2 -> 9.42; fixed ent_coef 0.01 / 0.1 / 0.3
#     (10k) -> 8.95 / 2.98 / 3.09; use_sde (10k) -> 2.49; 256x256 + lr 3e-4 (10k) -> 3.09;
#     learning_starts 5000 (10k) -> 2.92 / 4.17 (seeds 0/1); gamma 0.9 / 0.95 (10k) ->
#     3.16 / 3.64 (1.89 / 1.82 at 2.5k); stopping at 2.5k steps ->
#     1.69-2.72 over seeds (without t/T 2.00). PPO is the strong baseline here (1.607).
#   CartPole-cont with t/T: 10k steps 0.159 (60 s), 20k 0.131 (far from the oracle, as seen
#     before: SAC 0.13-0.27; PPO reaches 7.9e-4).
#   MountainCar-cont (T=1): 3k steps -> 1.7015 (≈ zero control 1.70; nothing is reachable).
#   LQR-uneven: short run, not tuned.
#   MountainCar-cont-T200 (horizon 200, dt 1, substeps 2), with t/T, 20k steps (152 s):
#     J = 713 on 200 test states (zero control 3862, oracle 58.5, SPEC 56.45); curve 24717
#     (2.5k) -> 1554 (5k) -> 1005 (10k) -> 754 (15k) -> 706 (20k): still improving; not tuned.
Pendulum-cont: &pendulum
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
CartPole-cont: &cartpole
  n_timesteps: 10000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont: &mountaincar
  n_timesteps: 3000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[64, 64])"
LQR-uneven: &lqr
  n_timesteps: 5000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 500
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont-T200: &mountaincar_t200
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 2000
  policy_kwargs: "dict(net_arch=[64, 64])"

# observe_time=True variants: the same settings (the t/T results above used them)
Pendulum-cont-time: *pendulum
CartPole-cont-time: *cartpole
MountainCar-cont-time: *mountaincar
LQR-uneven-time: *lqr
MountainCar-cont-T200-time: *mountaincar_t200

# The ids of the generality issue: NOT TUNED. They take Pendulum-cont's settings (20k env
# steps) and MountainCarLong-cont the long MountainCar's (it is that problem as its own id);
# the benchmark reports what these settings give, nothing was chosen on these envs.
MountainCarLong-cont: *mountaincar_t200
MountainCarLong-cont-time: *mountaincar_t200
CartPoleSwingUp-cont: *pendulum
CartPoleSwingUp-cont-time: *pendulum
Acrobot-cont: *pendulum
Acrobot-cont-time: *pendulum
Quadrotor2D-cont: *pendulum
Quadrotor2D-cont-time: *pendulum
DoubleIntegrator-cont: *pendulum
DoubleIntegrator-cont-time: *pendulum
LQR-n2: *pendulum
LQR-n2-time: *pendulum
LQR-n4: *pendulum
LQR-n4-time: *pendulum
LQR-n8: *pendulum
LQR-n8-time: *pendulum
LQR-n16: *pendulum
LQR-n16-time: *pendulum
LQR-n32: *pendulum
LQR-n32-time: *pendulum
LQR-n64: *pendulum
LQR-n64-time: *pendulum
