# NeuralPMP settings for rl-baselines3-zoo (`pmp-baselines train --algo neuralpmp ...`; the
# zoo's own `python -m rl_zoo3.train` cannot take --algo neuralpmp, see
# pmp_agents.baselines.zoo). Format and ids as in ppo.yml.
#
# NeuralPMP's own defaults (preset "ours") are its tuned settings; n_timesteps is its budget
# in env queries (SPEC §8), about what the preset's iteration counts spent in
# docs/benchmarks.md (Pendulum 0.90M, CartPole 0.69M, MountainCar 0.95M queries). One env:
# NeuralPMP samples its own start states and batches them itself.
Pendulum-cont: &pendulum
  n_timesteps: 900000
  policy: HamiltonianPolicy
CartPole-cont: &cartpole
  n_timesteps: 700000
  policy: HamiltonianPolicy
MountainCar-cont: &mountaincar
  n_timesteps: 950000
  policy: HamiltonianPolicy
LQR-uneven: &lqr
  n_timesteps: 100000
  policy: HamiltonianPolicy
MountainCar-cont-T200: &mountaincar_t200
  n_timesteps: 950000
  policy: HamiltonianPolicy

Pendulum-cont-time: *pendulum
CartPole-cont-time: *cartpole
MountainCar-cont-time: *mountaincar
LQR-uneven-time: *lqr
MountainCar-cont-T200-time: *mountaincar_t200
