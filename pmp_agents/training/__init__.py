"""NeuralPMP's trainers: phase 1 (:class:`ForwardTrainer`), phase 2 (:class:`BackwardTrainer`),
the scale fitting and the replay data they share. Internal to :class:`~pmp_agents.NeuralPMP`;
they act on its :class:`~pmp_agents.policies.HamiltonianPolicy` and see the true system only
through :class:`~pmp_agents.envs.access.SystemAccess`."""

from pmp_agents.training.backward import BackwardTrainer
from pmp_agents.training.forward import ForwardTrainer

__all__ = ["BackwardTrainer", "ForwardTrainer"]
