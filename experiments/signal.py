"""The CPU learning-signal configuration (tests/test_learning_signal.py): a tiny setting in
which PPO, from about the zero action, beats the zero action within 48,000 env steps.

  python -m experiments.signal [--seed S] [--params OUT.pkl]
trains it (Brax PPO, no checkpoints or evaluations) and prints the trained and step-0
policies' returns against the zero action's on the same replayed episodes.

Under the paper's reward the zero action is already near the optimum of a short episode:
once the arms hold the target, the coupled system moves at about a tenth of the target's
initial speed, inside the reward kernels (`smoke` with 25-step episodes: zero action 474.6
of at most 500), and the CPU probes in the README never beat it. Here the env is the same
scene and code with these changes (README, "Why the arms hold a command", has the probes):
  - kernel widths a tenth of the paper's in speed (sigma_v 1e-6 (m/s)^2, sigma_w 2.5e-5
    (rad/s)^2): the post-capture rates sit at the kernels' edge, and the zero action scores
    about 270 of 500 over 25 steps (0.5 s). A hand-written damping of the base rates
    (thrust and wheel torque against v_b, w_b) scores about 370 on the same episodes;
  - the arms inert (action.dq_max 1e-6 rad per step): only the 6-D base wrench acts. With
    the arms live, the 50,000-step runs let their commands drift, shaking the target, and
    ended below the zero action. The jitter and arm penalties keep the paper's weights (they
    now charge only the policy's own exploration noise); with both at 0 the same seeds
    gained 103.5, 66.3 and 122.1 instead;
  - a coarser solver (1 Newton iteration, 2 line searches, one contact pair per broad-phase
    group): 1.75x the env steps/s on the CPU; the C MuJoCo returns of the zero action and
    the damping policy are the same as with the default solver to 0.1;
  - PPO: 64 envs x 25-step unrolls (one episode each), 4 minibatches x 8 passes, the
    adaptive rate aiming at KL 0.03, discount 0.95 and GAE lambda 0.9 (shorter credit
    horizons, less variance), the policy's output layer at 0.01 of Brax's init.
On 2 CPU cores (2026-12-16) the 48,000 steps take about 15 s after a compile of about 50 s;
over 64 replayed episodes the trained return beat the zero action's by 60.1, 38.8 and
88.9 (+- 2.6, 3.8, 3.0, standard errors of the paired difference) for seeds 0, 1, 2; the
untrained policy (step 0) scores 1.2 +- 0.4 below it.
Not a detumbling result: a check that the training loop learns from the reward.
"""

import argparse
import pickle
import sys

from ml_collections import config_dict
import numpy as np

from experiments import smoke

EPISODES = 64  # replayed episodes of the comparison, the protocol's draws 0..63 (seed 0)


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


def trained_params(cfg) -> list:
  """[(env_steps, params tree)] at each of cfg's eval points, step 0 first."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, compat, experiment, train  # pylint: disable=import-outside-toplevel
  experiment.validate(cfg)
  train.schedule(cfg, 0)
  trees = []
  keep = lambda step, _, params: trees.append((int(step), checkpoints.params_to_tree(params)))
  with compat.compile_once():
    ppo.train(run_evals=False, num_timesteps=cfg.ppo.num_timesteps, num_evals=cfg.ppo.num_evals,
              policy_params_fn=keep, log_training_metrics=False, **train.ppo_train_args(cfg))
  return trees


def replay_returns(cfg, kind, mlp=None) -> np.ndarray:
  """Returns of episodes 0..EPISODES-1 of the protocol's draws (seed 0) on C MuJoCo, as
  `python -m detumble_jax.eval --policy KIND` plays and scores them (one process)."""
  from detumble_jax import eval as eval_lib  # pylint: disable=import-outside-toplevel
  init_args = (cfg.env.to_dict(), kind, mlp, cfg.env.timing.episode_steps, 0, False)
  return eval_lib.collect(eval_lib.run_episodes(init_args, EPISODES, 1))["return"]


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
  """Trains `signal`, optionally pickles the params, prints the gains over the zero action."""
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--seed", type=int, default=0, help="PPO seed")
  p.add_argument("--params", help="pickle [(env_steps, params tree)] here, then stop")
  args = p.parse_args(argv)
  cfg = config()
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
