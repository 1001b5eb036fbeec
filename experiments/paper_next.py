"""The next GPU run's candidate: the paper experiment with the three changes not yet trained.

- env.observation.encode_qdot = True, for the shipped policy's w_deb bias;
- env.solver.max_geom_pairs = BROADPHASE_PAIRS (8), MJX's broad phase (README, Benchmark);
- 180 iterations (70.8 M env steps), where the 260-iteration runs had reached their best.
Why each, with the runs behind them: experiments/paper.py's docstring.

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
