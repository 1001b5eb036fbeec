"""The paper experiment with rsl_rl's update structure and the k = 8 broad phase.

rsl_rl, which the paper ran, takes 4 minibatches x 5 epochs = 20 Adam steps per iteration;
`paper` keeps the paper's minibatch size (1024 envs x 24 steps) and so takes 16 x 5 = 80.
Here: 4 minibatches of 4096 envs x 24 steps, 20 steps per iteration, each on a four times
larger minibatch; otherwise `paper` as it was when this config was trained: 260 iterations
(102 M env steps), no system reward term and Brax's tanh_normal distribution. Its run and
why it was not shipped: docs/experiments.md (results/training/2026-12-15-rsl-k8).
"""

from ml_collections import config_dict

from detumble_jax.experiments import paper

MINIBATCHES = 4
ITERATIONS = 260


def config() -> config_dict.ConfigDict:
  """The paper experiment with 4 minibatches per epoch, as trained on 2026-12-15."""
  c = paper.config()
  c.name = "paper_rsl"
  c.env.reward.w_v_sys = c.env.reward.w_w_sys = 0.0
  c.network.distribution = "tanh_normal"
  c.ppo.num_timesteps = ITERATIONS * c.ppo.num_envs * c.ppo.unroll_length
  c.ppo.num_minibatches = MINIBATCHES
  c.ppo.batch_size = c.ppo.num_envs // MINIBATCHES
  return c
