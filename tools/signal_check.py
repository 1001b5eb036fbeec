"""The learning-signal check: trains `experiments/signal.py` and compares it with the zero action.

  python -m tools.signal_check [--seed S] [--params OUT.pkl]
trains it (Brax PPO, no checkpoints or evaluations) and prints the trained and step-0
policies' returns against the zero action's on the same replayed episodes (C MuJoCo).
"""

import pickle
import sys

import numpy as np

from detumble_jax import cli
from detumble_jax.experiments import signal

EPISODES = 64  # replayed episodes of the comparison, the protocol's draws 0..63 (seed 0)


def trained_params(cfg) -> list:
  """[(env_steps, params tree)] at each of cfg's eval points, step 0 first."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, compat, experiment, train  # pylint: disable=import-outside-toplevel
  experiment.validate(cfg)
  trees = []
  keep = lambda step, _, params: trees.append((int(step), checkpoints.params_to_tree(params)))
  with train.frozen_heap(), compat.compile_once():
    ppo.train(run_evals=False, num_timesteps=cfg.ppo.num_timesteps, num_evals=cfg.ppo.num_evals,
              policy_params_fn=keep, log_training_metrics=False, **train.ppo_train_args(cfg))
  return trees


def replay_returns(cfg, kind, mlp=None) -> np.ndarray:
  """Returns of episodes 0..EPISODES-1 of the protocol's draws (seed 0) on C MuJoCo, as
  `python -m detumble_jax.eval --policy KIND` plays and scores them (one physics thread)."""
  from ml_collections import config_dict  # pylint: disable=import-outside-toplevel
  from detumble_jax import episodes, policy  # pylint: disable=import-outside-toplevel
  env = cfg.env
  frozen = config_dict.FrozenConfigDict(env)
  with episodes.Engine(env) as engine:
    make = lambda: policy.make_policy(kind, frozen, engine.rp.model, mlp)
    cols = episodes.protocol(engine, make, EPISODES, 0, env.timing.episode_steps,
                             show_progress=False)
  return cols["return"]


def paired_gain(a, b) -> tuple:
  """Mean of a - b over the same episodes and its standard error."""
  d = np.asarray(a) - np.asarray(b)
  return float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d)))


def gains(cfg, trees) -> dict:
  """{'step0', 'trained'}: (gain over the zero action, its standard error) on the replay."""
  from detumble_jax import policy  # pylint: disable=import-outside-toplevel
  zero = replay_returns(cfg, "zero")
  return {name: paired_gain(replay_returns(cfg, "ppo", policy.from_tree(tree, cfg)), zero)
          for name, (_, tree) in (("step0", trees[0]), ("trained", trees[-1]))}


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  """Trains `signal`, optionally pickles the params, prints the gains over the zero action."""
  p = cli.Parser(description=__doc__.splitlines()[0])
  p.add_argument("--seed", type=int, default=0, help="PPO seed")
  p.add_argument("--params", help="pickle [(env_steps, params tree)] here, then stop")
  args = p.parse_args(argv)
  cfg = signal.config()
  cfg.ppo.seed = args.seed
  trees = trained_params(cfg)
  if args.params:
    with open(args.params, "wb") as f:
      pickle.dump(trees, f)
    return 0
  for name, (gain, se) in gains(cfg, trees).items():
    print(f"{name}: return - zero action's = {gain:.1f} +- {se:.1f} over {EPISODES} episodes")
  return 0


if __name__ == "__main__":
  sys.exit(main())
