"""The next GPU run's candidate: the paper experiment with the three changes not yet trained.

- env.observation.encode_qdot = True: the shipped policy (paper, raw qdot normalised) leaves
  the target turning steadily on the arms (w_deb 4.9e-3 rad/s), a joint-delta bias too small
  for the observation normaliser to show; qdot asinh-encoded like the body rates.
- env.solver.max_geom_pairs = BROADPHASE_PAIRS (8): MJX's broad phase, checked to drop no
  contact along replayed episodes (tests/test_replay.py); its speed-up is in the README's
  benchmark section (measured on one H200, not yet against every pair on the same card).
- 180 iterations (70.8 M env steps): both 260-iteration runs had their best evaluation at or
  after the curriculum's end (70 %), and the second's last 30 % did not improve on it.

Run with `make train EXP=paper_next`. If its best evaluation beats the shipped policy's paper
ratio (1.39), these values become the defaults of config.py and paper.py, so that plain
`make train` reproduces the shipped policy, and this file goes.
"""

from ml_collections import config_dict

from detumble_jax.config import BROADPHASE_PAIRS
from experiments import paper

ITERATIONS = 180


def config() -> config_dict.ConfigDict:
  """Paper settings plus qdot encoding, the k = 8 broad phase and 180 iterations."""
  c = paper.config()
  c.name = "paper_next"
  c.env.observation.encode_qdot = True
  c.env.solver.max_geom_pairs = BROADPHASE_PAIRS
  c.ppo.num_timesteps = ITERATIONS * paper.NUM_ENVS * paper.UNROLL
  return c
