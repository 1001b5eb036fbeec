"""The paper's experiment (section III-A and the appendix), mapped onto Brax PPO.

The env of detumble_jax.config.default_config() (Tables I and II) and the network, PPO and
run settings of detumble_jax.experiment's defaults (the paper's, in Brax's terms: the
mapping of rsl_rl's iterations onto Brax's training steps is that module's docstring), with
the curriculum of section III-A on. Two settings go beyond the paper: the reward's system
term at r_fine's weight (rewards.system_penalty: the coupled system's P / M and I_c^-1 L_c),
and MJX-JAX's broad phase at k = 8 pairs per group (config.BROADPHASE_PAIRS; MJX-Warp
ignores it). What each of these changed, run by run: docs/experiments.md.
"""

from ml_collections import config_dict

from detumble_jax import experiment
from detumble_jax.config import BROADPHASE_PAIRS, default_config

SYSTEM_WEIGHT = -0.5  # the system term, at r_fine's weight (w_v_fine, w_w_fine)


def config() -> config_dict.ConfigDict:
  """Env, network, PPO and run settings of the paper experiment."""
  c = config_dict.ConfigDict()
  c.name = "paper"
  c.env = default_config()
  c.env.curriculum.fixed_level = -1.0  # the curriculum of section III-A
  c.env.solver.max_geom_pairs = BROADPHASE_PAIRS
  c.env.reward.w_v_sys = c.env.reward.w_w_sys = SYSTEM_WEIGHT
  c.network = experiment.default_network()
  c.ppo = experiment.default_ppo()
  c.run = experiment.default_run()
  return c
