"""The flight experiment with memory: the policy sees its last HISTORY observations.

Everything of experiments/flight.py, and observation.history = HISTORY: the 66-float frame now
and the three before it (task.policy_observation), so that the MLP can average the base
velocity's 2 mm/s white noise and difference its rates over 60 ms. The critic sees the same.
"""

from ml_collections import config_dict

from detumble_jax.experiments import flight

HISTORY = 4  # frames: 80 ms at 50 Hz


def config() -> config_dict.ConfigDict:
  """flight, with the last HISTORY observations stacked."""
  c = flight.config()
  c.name = "flight_history"
  c.env.observation.history = HISTORY
  return c
