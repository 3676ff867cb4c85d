Pendulum-cont:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 64
  batch_size: 128
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 3.0e-4
  policy_kwargs: "dict(net_arch=[64, 64])"
CartPole-cont:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 64
  batch_size: 128
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 64
  policy_kwargs: "dict(net_arch=[64, 64])"
LQR-uneven:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 64
  policy_kwargs: "dict(net_arch=[64, 64])"
MountainCar-cont@T200:
  env_kwargs: {horizon: 200, dt: 1, substeps: 2}
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 256
  policy_kwargs: "dict(net_arch=[64, 64])"
