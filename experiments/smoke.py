"""A few seconds of training on the CPU, for tests: tiny batches, short episodes."""

from ml_collections import config_dict

from detumble_jax.experiments import paper


def config() -> config_dict.ConfigDict:
  """The paper experiment shrunk until it runs in seconds."""
  return shrunk(paper.config(), "smoke")


def shrunk(c: config_dict.ConfigDict, name: str) -> config_dict.ConfigDict:
  """An experiment's config (changed in place) with smoke's sizes: the same env and step,
  tiny networks, batches and episodes."""
  c.name = name
  c.env.timing.episode_steps = 20
  c.network.policy_hidden = (32, 32)
  c.network.value_hidden = (32, 32)
  c.ppo.update(dict(
      num_timesteps=256,  # 2 epochs x 4 training steps x (4 x 2 unrolls of 4 steps)
      num_envs=8, unroll_length=4, batch_size=4,
      num_minibatches=2, num_updates_per_batch=1,
      num_evals=3, num_eval_envs=4))
  return c
