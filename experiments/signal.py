"""The CPU learning-signal configuration: a tiny setting in which PPO, from about the zero
action, beats the zero action within 48,000 env steps (tests/test_learning_signal.py;
`python -m tools.signal_check` trains it and prints the comparison).

Under the paper's reward the zero action is already near the optimum of a short episode: once
the arms hold the target, the coupled system moves at about a tenth of the target's initial
speed, inside the reward kernels. Here the env is the same scene and code with these changes
(docs/experiments.md has the probes behind them):
  - kernel widths a tenth of the paper's in speed (sigma_v 1e-6 (m/s)^2, sigma_w 2.5e-5
    (rad/s)^2): the post-capture rates sit at the kernels' edge, so damping pays;
  - the arms inert (action.dq_max 1e-6 rad per step): only the 6-D base wrench acts;
  - a coarser solver (1 Newton iteration, 2 line searches, one contact pair per broad-phase
    group), for speed on the CPU;
  - PPO: 64 envs x 25-step unrolls (one episode each), 4 minibatches x 8 passes, the
    adaptive rate aiming at KL 0.03, discount 0.95 and GAE lambda 0.9 (shorter credit
    horizons, less variance), the policy's output layer at 0.01 of Brax's init.
Not a detumbling result: a check that the training loop learns from the reward.
"""

from ml_collections import config_dict

from detumble_jax.experiments import smoke


def config() -> config_dict.ConfigDict:
  """smoke, with the reward, actions, solver and PPO settings of the module docstring."""
  c = smoke.config()
  c.name = "signal"
  c.env.timing.episode_steps = 25
  c.env.curriculum.fixed_level = 1.0  # the full initial distribution, no curriculum
  c.env.reward.sigma_v = 1e-6  # (m/s)^2: e^-1 at 1 mm/s
  c.env.reward.sigma_w = 2.5e-5  # (rad/s)^2: e^-1 at 5 mrad/s
  c.env.action.dq_max = 1e-6  # rad per policy step: the arms hold the capture pose
  c.env.solver.update(dict(max_geom_pairs=1, iterations=1, ls_iterations=2))
  c.network.policy_head_init_scale = 0.01  # start at about the zero action
  c.ppo.update(dict(
      num_timesteps=48000,  # 30 iterations of 64 envs x 25 steps
      num_envs=64, unroll_length=25, batch_size=16, num_minibatches=4,
      num_updates_per_batch=8, learning_rate=1e-3, desired_kl=0.03,
      discounting=0.95, gae_lambda=0.9,
      num_evals=4, num_eval_envs=4))
  return c
