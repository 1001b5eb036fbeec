"""The paper experiment with rsl_rl's update structure and the k = 8 broad phase.

rsl_rl, which the paper ran, takes 4 minibatches x 5 epochs = 20 Adam steps per iteration;
`paper` keeps the paper's minibatch size (1024 envs x 24 steps) and so takes 16 x 5 = 80.
Here: 4 minibatches of 4096 envs x 24 steps, 20 steps per iteration, each on a four times
larger minibatch; otherwise `paper` as it was when this ran: 260 iterations (102 M env
steps), no system reward term and Brax's tanh_normal distribution.
Trained once (one H100, 2026-12-15, commit 7ab50bf, results/training/2026-12-15-rsl-k8):
102 M env steps, 454k env steps/s in steady epochs, last evaluation 366 s after the start.
The adaptive rate stayed at 1.7e-5 to 1.2e-4 (not at the 1e-5 floor) and the run was still
improving at its end, whose checkpoint scored best. Its 1000-episode replay: v_deb 8.6e-4,
v_base 1.18e-3, w_deb 1.12e-3 (all three below the paper's and the shipped policy's), but
w_base 9.95e-3, nine times the paper's: paper ratio 2.77 against the then-shipped 1.39, so it
was not shipped. It keeps the base turning while its arms hold the target still, and ends at
the same angular momentum, |L| 0.51 kg m^2/s, from any start (experiments/arm_hold.py: with
its arm commands zeroed, both bodies end near 4e-2 rad/s).
"""

from ml_collections import config_dict

from experiments import paper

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
