"""The paper's experiment (section III-A and the appendix), mapped onto Brax PPO.

Isaac Lab's "2000 iterations" (rsl_rl): each iteration collects 24 steps from every env,
then runs 5 epochs of 4 minibatches. In Brax's terms, with num_envs = 4096:
  batch_size * num_minibatches = 1024 * 4 = 4096 unrolls = one 24-step unroll per env,
  so one Brax training step = 4096 x 24 = 98,304 env steps = one rsl_rl iteration;
  num_timesteps = 2000 x 98,304 = 196,608,000 env steps; num_updates_per_batch = 5.
"""

from ml_collections import config_dict

from detumble_jax.config import default_config

NUM_ENVS = 4096
UNROLL = 24
ITERATIONS = 2000


def config() -> config_dict.ConfigDict:
  """Env, PPO and run settings of the paper experiment."""
  c = config_dict.ConfigDict()
  c.name = "paper"
  c.env = default_config()
  c.env.curriculum.fixed_level = -1.0  # the curriculum of section III-A
  c.network = config_dict.ConfigDict(dict(
      policy_hidden=(256, 256, 256), value_hidden=(256, 256, 256), activation="tanh"))
  c.ppo = config_dict.ConfigDict(dict(
      num_timesteps=ITERATIONS * NUM_ENVS * UNROLL,
      num_envs=NUM_ENVS,
      unroll_length=UNROLL,
      batch_size=NUM_ENVS // 4,
      num_minibatches=4,
      num_updates_per_batch=5,
      action_repeat=1,
      learning_rate=3e-4,
      entropy_cost=1e-3,
      discounting=0.99,
      gae_lambda=0.95,
      clipping_epsilon=0.2,
      max_grad_norm=1.0,
      normalize_observations=True,
      # Isaac Lab scales each step's reward by the policy dt (0.02 s).
      reward_scaling=0.02,
      num_evals=21,  # evaluations (and checkpoints) over the run, the first at step 0
      num_eval_envs=256,
      deterministic_eval=True,
      seed=0,
  ))
  c.run = config_dict.ConfigDict(dict(keep_checkpoints=3))
  return c
