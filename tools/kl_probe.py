"""Probe: how far PPO's updates move a trained policy, per learning rate and minibatch count.

  python -m tools.kl_probe [--checkpoint DIR] [--envs 256] [--iterations 3]
                                 [--variant MINIBATCHES:LR ...] [--out F.json]
Restores a run's networks and normaliser (Brax's restore_params) and runs a few PPO
iterations from them at one learning rate (the adaptive schedule with both bounds set to it),
the full initial distribution, and the run's own settings otherwise; reports Brax's
per-iteration training/kl_mean (the mean over the iteration's minibatch steps and samples of
the KL to the rollout's policy, summed over the 20 action dimensions). It tells where the
adaptive-KL schedule (target ppo.desired_kl; the rate falls above twice it, rises below half)
settles for that policy.
"""

import argparse
import json
import pathlib
import sys

from detumble_jax import checkpoints, cli, eval as eval_lib, rundir, train


def parse_variant(text):
  """'16:1e-5' -> (16, 1e-5)."""
  try:
    mb, lr = text.split(":")
    mb, lr = int(mb), float(lr)
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"expected MINIBATCHES:LR, got {text!r}") from e
  if mb < 1 or lr <= 0:
    raise argparse.ArgumentTypeError(f"need MINIBATCHES >= 1 and LR > 0, got {text!r}")
  return mb, lr


def kl_rows(cfg, restore, num_envs, iterations, minibatches, lr):
  """Per-iteration training metrics (kl_mean, std, rate) of PPO from restore at a constant rate."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  cfg = cfg.copy_and_resolve_references()
  cfg.env.curriculum.fixed_level = 1.0
  p = cfg.ppo
  p.num_envs, p.num_minibatches, p.batch_size = num_envs, minibatches, num_envs // minibatches
  # the adaptive-KL schedule pinned to one rate: as in training, Brax then updates the
  # normaliser after the minibatch steps, so their KL sees the rollout's normaliser (with a
  # constant-rate schedule it is updated first, and the KL would include its shift)
  p.learning_rate, p.learning_rate_schedule = lr, "ADAPTIVE_KL"
  p.learning_rate_schedule_min_lr = p.learning_rate_schedule_max_lr = lr
  p.num_timesteps = num_envs * p.unroll_length * iterations
  rows = []
  keep = ("training/kl_mean", "training/policy_dist_mean_std", "training/learning_rate")
  with train.frozen_heap():
    ppo.train(num_timesteps=p.num_timesteps, num_evals=iterations + 1, restore_params=restore,
              run_evals=False, log_training_metrics=False,
              progress_fn=lambda _, m: rows.append({k: float(m[k]) for k in keep if k in m}),
              **train.ppo_train_args(cfg))
  return rows


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'kl_probe: error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv, prefix="kl_probe: ")


def _main(argv) -> int:
  """Prints (and with --out writes) the KL per iteration of each variant."""
  p = cli.Parser(prog="python -m tools.kl_probe", description=__doc__.splitlines()[0])
  p.add_argument("--checkpoint", help=f"run directory; default {eval_lib.DEFAULT_CHECKPOINT}")
  p.add_argument("--envs", type=int, default=256)
  p.add_argument("--iterations", type=int, default=3)
  p.add_argument("--variant", type=parse_variant, nargs="+",
                 default=[(16, 1e-5), (4, 1e-5), (16, 1e-4), (16, 1e-6)])
  p.add_argument("--out", help="JSON file to write (must not exist)")
  a = p.parse_args(argv)
  if a.out and pathlib.Path(a.out).exists():
    raise cli.UsageError(f"{a.out} exists; give a new path")
  if a.envs < 1 or a.iterations < 1:
    raise cli.UsageError("--envs and --iterations must be at least 1")
  for mb, _ in a.variant:  # checked before any variant trains, so none is lost to a later one
    if a.envs % mb:
      raise cli.UsageError(f"--envs {a.envs} is not a multiple of {mb} minibatches")
  run_dir = pathlib.Path(a.checkpoint) if a.checkpoint else eval_lib.DEFAULT_CHECKPOINT
  cfg = checkpoints.read_experiment(run_dir)
  _, tree, _ = checkpoints.latest(run_dir)
  restore = checkpoints.tree_to_params(tree)
  results = [{"minibatches": mb, "learning_rate": lr,
              "rows": kl_rows(cfg, restore, a.envs, a.iterations, mb, lr)}
             for mb, lr in a.variant]
  for r in results:
    kl = "  ".join(f"{row.get('training/kl_mean', float('nan')):.4f}" for row in r["rows"])
    print(f"minibatches {r['minibatches']:3d}  lr {r['learning_rate']:.0e}  kl_mean {kl}")
  if a.out:
    pathlib.Path(a.out).write_text(json.dumps(
        {"checkpoint": rundir.recorded_path(run_dir), "envs": a.envs,
         "iterations": a.iterations,
         "variants": results}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
