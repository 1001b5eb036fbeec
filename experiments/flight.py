"""The paper experiment with sensing and actuation as flown, randomized per episode.

Everything of experiments/paper.py (PPO, network, budget, curriculum, reward) with the
flight sensor set and thrusters of detumble_jax/config.py:
  sensing    IMU_PRESETS["tactical"] (gyro white noise and a Gauss-Markov bias drawn per
             episode), FLIGHT_SENSING (base velocity noise, quantized and noisy joint
             encoders with rates from their differences, the target estimate 5 steps late);
  actuation  FLIGHT_ACTUATION (PWM thrusters with a 5 ms minimum on-time, a thrust
             magnitude error and a misalignment drawn per episode, one step of delay).
Each episode draws its own bias, thrust errors and misalignment: the policy is trained on
the whole distribution and never told the draw. The tactical IMU is the harder of the two
presets; the navigation-grade one is an evaluation condition (detumble_jax/robustness.py).
"""

from ml_collections import config_dict

from detumble_jax.config import with_flight_actuation, with_flight_sensing
from detumble_jax.experiments import paper


def config() -> config_dict.ConfigDict:
  """Env, PPO and run settings of the flight experiment."""
  c = paper.config()
  c.name = "flight"
  with_flight_sensing(c.env, imu="tactical")
  with_flight_actuation(c.env)
  return c
