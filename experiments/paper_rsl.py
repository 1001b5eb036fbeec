"""Candidate for the next GPU run: paper with rsl_rl's update structure and the k = 8 broad phase.

Not yet trained (2026-12-15: of twelve requests one machine started, and it was taken back
before the job finished). rsl_rl, which the paper ran, takes 4 minibatches x 5 epochs = 20
Adam steps per iteration; `paper` keeps the paper's minibatch size (1024 envs x 24 steps) and
so takes 16 x 5 = 80. Here: 4 minibatches of 4096 envs x 24 steps, 20 steps per iteration,
each on a four times larger (less noisy) minibatch; everything else as `paper`.
What is known before it runs: in all four `paper` runs the adaptive rate sat at its floor
(1e-5) from 10-30 M env steps on, with the KL inside the schedule's dead band; from the
shipped policy, experiments/kl_probe.py measures a KL per iteration of 0.016-0.017 at 1e-5
with 16 minibatches and 0.011-0.014 with 4 (results/kl_probe.json), so the rate will likely
stay near 1e-5 here too. The shipped policy's arm command at rest, the same vector in each of
the protocol's first three episodes, leaves most of its w_deb residual (experiments/arm_hold.py).
It wins if its 1000-episode replay beats the shipped paper ratio, 1.39.
"""

from ml_collections import config_dict

from detumble_jax.config import BROADPHASE_PAIRS
from experiments import paper

MINIBATCHES = 4


def config() -> config_dict.ConfigDict:
  """The paper experiment with 4 minibatches per epoch and the k = 8 broad phase."""
  c = paper.config()
  c.name = "paper_rsl"
  c.env.solver.max_geom_pairs = BROADPHASE_PAIRS
  c.ppo.num_minibatches = MINIBATCHES
  c.ppo.batch_size = c.ppo.num_envs // MINIBATCHES
  return c
