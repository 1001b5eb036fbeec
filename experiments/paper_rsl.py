"""Candidate for the next GPU run: paper with rsl_rl's update structure and the k = 8 broad phase.

Not yet trained (2026-12-15: of twelve requests one machine started, and it was taken back
before the job finished). What it tests: in all four 260- and 180-iteration H100 runs of
`paper` the adaptive learning rate fell to its floor (1e-5) by 10-30 M env steps and stayed
there, with the mean per-minibatch KL at 0.010-0.015 whatever the rate (0.016 at 2.2e-4,
0.011 at 1.5e-5). At 1e-5 Adam moves a parameter by about 1e-5 per step at most, so the
14,400-20,800 Adam steps of a run cannot undo what the first millions of steps learnt: the
shipped policy's deterministic arm command over the last 5 s is the same vector in each of
the protocol's first three episodes (0.24, -0.21, ..., -0.82 of dq_max, varying by at most
0.15 over time), and that command leaves most of its w_deb residual (experiments/arm_hold.py).
rsl_rl, which the paper ran, takes 4 minibatches x 5 epochs = 20 Adam steps per iteration;
`paper` takes 16 x 5 = 80 (the same minibatch size, four times the steps). Brax measures each
minibatch's KL against the rollout's policy, so it grows with the steps taken since the
rollout; why it stays above the target even at the floor is not known (the state-dependent
std of the tanh_normal policy is another suspect). Here: 4 minibatches of 4096 envs x 24
steps, 20 Adam steps per iteration, everything else as `paper`.
It wins if its 1000-episode replay beats the shipped paper ratio, 1.39; the run's
metrics.jsonl shows whether the rate stays above its floor.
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
