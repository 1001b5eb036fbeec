"""The flight experiment with an asymmetric actor-critic: the critic sees the exact state.

Everything of experiments/flight.py; the value network also reads the privileged entries
(task.critic_observation: Table I's noise-free frame, the system's exact rates, the target's
draw, the gyro bias, the thrust errors), while the policy, exported and replayed, reads what
the flight sensors give (observation.privileged_critic).
"""

from ml_collections import config_dict

from detumble_jax.experiments import flight


def config() -> config_dict.ConfigDict:
  """flight, with the privileged critic."""
  c = flight.config()
  c.name = "flight_critic"
  c.env.observation.privileged_critic = True
  return c
