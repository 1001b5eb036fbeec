"""Probe: how much of a PPO policy's residual its arm commands cause.

  python -m tools.arm_hold [--checkpoint DIR] [--episodes 50] [--hold-after 5 10] [--out F.json]
Replays the protocol's episodes (eval's draws, CPU MuJoCo) as the policy acts, then again
with its 14 arm commands set to zero from each --hold-after time on (dq = 0: the servos hold
the measured posture) while the base wrench stays the policy's. A diagnostic, not a policy
to ship: it tells whether the next run should work on the arms' command.
It also reports, at the end of the first episode, how the arm command depends on the
previous action the policy observes (obs[46:66]): the command with that input zeroed, and
where the loop a <- policy(obs with prev action a) settles from a = 0 with the rest of the
observation held.
"""

import argparse
import json
import os
import pathlib
import sys

import numpy as np

from detumble_jax import checkpoints, cli, control, episodes, eval as eval_lib, metrics
from detumble_jax import observe, rewards, rundir


def with_arms_zeroed(policy, from_step):
  """The policy, with its arm commands zero from policy step from_step on (a fresh counter).

  Each call is one policy step: of one observation, or of a block of them when the policy
  takes blocks (episodes.block_policy), and then so does the result.
  """
  count = [0]

  def act(obs):
    action = np.array(policy(obs), np.float64)
    if count[0] >= from_step:
      action[..., :control.N_JOINTS] = 0.0
    count[0] += 1
    return action
  act.batched = episodes.is_block_policy(policy)
  return act


PREV_ACTION = slice(observe.OBS_SIZE - control.N_JOINTS - control.N_WRENCH, observe.OBS_SIZE)


def prev_action_loop(policy, obs, iterations=200):
  """Arm commands at obs: as observed, with the previous action zeroed, and the loop's end."""
  with_prev = lambda a: np.concatenate([obs[:PREV_ACTION.start], a])
  zero = np.zeros(control.N_JOINTS + control.N_WRENCH)
  a = zero
  for _ in range(iterations):
    a = np.clip(np.asarray(policy(with_prev(a)), np.float64), -1.0, 1.0)
  arms = lambda x: np.asarray(x, np.float64)[:control.N_JOINTS].tolist()
  return {"observed_prev_action": arms(obs[PREV_ACTION]), "command": arms(policy(obs)),
          "command_prev_action_zero": arms(policy(with_prev(zero))),
          f"loop_end_{iterations}": arms(a)}


def final_observation(engine, policy, seed):
  """The observation after the last step of the protocol's first episode under policy."""
  rp = engine.rp
  draw, noise, flight = episodes.episode_inputs(rp, seed, 0, rp.cfg.timing.episode_steps)
  return episodes.one(engine, draw, noise, policy, keep=("obs",), flight=flight)["obs"][-1]


KEEP = ("v_deb", "w_deb", "v_base", "w_base", "reward", "reward_terms")


def episode_means(engine, make_policy, episodes_, seed):
  """Means over the protocol's episodes: final residual norms, the return, each reward term,
  and the coupled system's angular momentum at the start and the end (kg m^2/s, world)."""
  steps = engine.rp.cfg.timing.episode_steps
  finals, returns, terms, l0, l1 = [], [], [], [], []
  for ix, rec in episodes.run(engine, make_policy, episodes_, seed, steps, keep=KEEP,
                              show_progress=False):
    for b in range(len(ix)):
      ep = episodes.episode(rec, b)
      finals.append(metrics.residual_norms(ep)[-1])
      returns.append(ep["reward"].sum())
      terms.append(ep["reward_terms"].sum(axis=0))
      l0.append(ep["L0"])
      l1.append(ep["L_final"])
  row = dict(zip(metrics.RESIDUALS, np.mean(finals, axis=0).tolist()))
  row["|L0|"] = float(np.mean(np.linalg.norm(l0, axis=1)))
  row["|L_final|"] = float(np.mean(np.linalg.norm(l1, axis=1)))
  row["L_final"] = np.mean(l1, axis=0).tolist()
  row["L_final_std"] = np.std(l1, axis=0).tolist()
  row["return"] = float(np.mean(returns))
  row.update({f"return/{t}": float(v) for t, v in zip(rewards.TERMS, np.mean(terms, axis=0))})
  return row


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'arm_hold: error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv, prefix="arm_hold: ")


def _main(argv) -> int:
  """Prints (and with --out writes) residuals and returns of the policy and each arm hold."""
  p = cli.Parser(prog="python -m tools.arm_hold", description=__doc__.splitlines()[0])
  p.add_argument("--checkpoint", help=f"run directory; default {eval_lib.DEFAULT_CHECKPOINT}")
  p.add_argument("--episodes", type=int, default=50)
  p.add_argument("--hold-after", type=float, nargs="+", default=[5.0, 10.0], help="s")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                 help="threads stepping the physics")
  p.add_argument("--out", help="JSON file to write (must not exist)")
  a = p.parse_args(argv)
  if a.out and pathlib.Path(a.out).exists():
    raise cli.UsageError(f"{a.out} exists; give a new path")
  if a.episodes < 1 or a.workers < 1:
    raise cli.UsageError("--episodes and --workers must be at least 1")
  args = argparse.Namespace(checkpoint=a.checkpoint, policy="ppo")
  cfg, ckpt, _ = eval_lib.load_env_config(args)
  policy = checkpoints.load_policy(ckpt)
  with episodes.Engine(cfg, a.workers) as engine:
    rows = {"policy": episode_means(engine, lambda: policy, a.episodes, a.seed)}
    for t in a.hold_after:
      step = int(round(t / engine.rp.policy_dt))
      rows[f"arms zero after {t:g} s"] = episode_means(
          engine, lambda step=step: with_arms_zeroed(policy, step), a.episodes, a.seed)
    loop = prev_action_loop(policy, final_observation(engine, policy, a.seed))
  for name, r in rows.items():
    print(f"{name:24s}" + "  ".join(f"{k} {r[k]:.2e}" for k in metrics.RESIDUALS)
          + f"  |L| {r['|L0|']:.3f} -> {r['|L_final|']:.3f}  return {r['return']:.1f}")
  for name, arms in loop.items():
    print(f"arm command, {name:26s}" + " ".join(f"{x:+.2f}" for x in arms))
  if a.out:
    pathlib.Path(a.out).write_text(json.dumps(
        {"checkpoint": rundir.recorded_path(ckpt), "episodes": a.episodes, "seed": a.seed,
         "means": rows,
         "prev_action_loop_first_episode_end": loop}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
