"""The flight experiment with the baseline's momentum filter in the observation.

Everything of experiments/flight_critic.py (the privileged critic), and observation.estimator:
the Kalman filter of the flight baseline (baseline.py: the system's momentum from the base
rates and the joint encoders, predicted with the wrench that acted) runs inside the step, and
the policy sees its estimate of (v_c, w_c) = (P / M, I_c^-1 L_c) and their 1-sigma
(task.estimate_entries), where one raw measurement carries 2 mm/s of noise.
"""

from ml_collections import config_dict

from detumble_jax.experiments import flight_critic


def config() -> config_dict.ConfigDict:
  """flight_critic, with the filter's estimate in the observation."""
  c = flight_critic.config()
  c.name = "flight_estimator"
  c.env.observation.estimator = True
  return c
