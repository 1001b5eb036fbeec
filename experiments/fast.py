"""Paper quality in far fewer env steps: the paper experiment with a short budget and a
curriculum to match (the paper's protocol, experiments/paper.py, is unchanged).

In the paper experiment the in-run paper ratio falls below 1 at 98 M env steps, when the
curriculum's level is 0.71 (it reaches 1 at 70 % of the 196.6 M steps): the evaluation
draws targets from the full range, so the ratio waits for the curriculum, not for PPO
(docs/experiments.md). Here the budget is ITERATIONS training steps of the paper's 16384
envs x 24 steps and the level reaches 1 at END_FRACTION of it; everything else is the
paper's. These first values follow from the paper run's curve (level 1 well before the
budget's end, about 49 M env steps: 36 s at the paper run's 1.38 M env steps/s on one
H100); tools/sweep.py is the tool to tune them on a GPU (docs/experiments.md, "Time to a
policy").
"""

from ml_collections import config_dict

from detumble_jax.experiments import paper

ITERATIONS = 125  # 49.2 M env steps
END_FRACTION = 0.5  # the curriculum's level reaches 1 at 24.6 M env steps


def config() -> config_dict.ConfigDict:
  """The paper experiment with the fast budget and curriculum."""
  c = paper.config()
  c.name = "fast"
  c.ppo.num_timesteps = ITERATIONS * c.ppo.num_envs * c.ppo.unroll_length
  c.env.curriculum.end_fraction = END_FRACTION
  return c
