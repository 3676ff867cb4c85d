Pendulum-cont:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  learning_rate: 1.0e-3
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
CartPole-cont:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 1.0e-3
  learning_starts: 1000
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont:
  n_timesteps: 5000
  policy: MlpPolicy
  learning_starts: 1000
  policy_kwargs: "dict(net_arch=[64, 64])"
LQR-uneven:
  n_timesteps: 5000
  policy: MlpPolicy
  learning_starts: 500
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont@T200:
  env_kwargs: {horizon: 200, dt: 1, substeps: 2}
  n_timesteps: 50000
  policy: MlpPolicy
  learning_starts: 2000
  policy_kwargs: "dict(net_arch=[64, 64])"
