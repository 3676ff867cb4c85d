# NeuralPMP settings for rl-baselines3-zoo (`pmp-baselines train --algo neuralpmp ...`; the
# zoo's own `python -m rl_zoo3.train` cannot take --algo neuralpmp, see
# pmp_agents.baselines.zoo). Format and ids as in ppo.yml.
#
# NeuralPMP's own defaults (preset "ours") are its settings; n_timesteps is its budget in
# counted evaluations of the dynamics f (SPEC §8: values, rollouts, differences all count),
# about what learn(None) spends (Pendulum 144k, CartPole 158k). One env: NeuralPMP samples
# its own start states and batches them itself. LQR-uneven (r = 0: no quadratic control
# weight, NeuralPMP refuses it) is DiscretePMP's problem and has no entry here.
Pendulum-cont: &pendulum
  n_timesteps: 150000
  policy: HamiltonianPolicy
CartPole-cont: &cartpole
  n_timesteps: 160000
  policy: HamiltonianPolicy
MountainCar-cont: &mountaincar
  n_timesteps: 150000
  policy: HamiltonianPolicy
MountainCar-cont-T200: &mountaincar_t200
  n_timesteps: 1000000
  policy: HamiltonianPolicy

Pendulum-cont-time: *pendulum
CartPole-cont-time: *cartpole
MountainCar-cont-time: *mountaincar
MountainCar-cont-T200-time: *mountaincar_t200
