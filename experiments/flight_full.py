"""Every input of a flight controller at once, and quiet sensors while the targets are slow.

experiments/flight_estimator.py (the filter's estimate, the privileged critic), the memory of
experiments/flight_history.py, and curriculum.sensor_noise: each training episode's sensor
noise is its curriculum level times the flight sensors' (the evaluation's level is 1).
"""

from ml_collections import config_dict

from detumble_jax.experiments import flight_estimator, flight_history


def config() -> config_dict.ConfigDict:
  """flight_estimator, with history and the sensor-noise curriculum."""
  c = flight_estimator.config()
  c.name = "flight_full"
  c.env.observation.history = flight_history.HISTORY
  c.env.curriculum.sensor_noise = True
  return c
