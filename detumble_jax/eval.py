"""Evaluate a policy on the C MuJoCo replayer: the paper's protocol, its table, Fig. 2 and 3.

  python -m detumble_jax.eval [--checkpoint DIR] [--episodes N] [--policy ppo|baseline|zero]
                              [--seed S] [--out DIR] [--workers W] [--nominal] [--video]
                              [--steps T] [--suite protocol|robustness|flight]
                              [--conditions NAME ...]

The episodes run on the episode engine (episodes.py) in blocks, their physics on --workers
threads. Episode i draws its target and its observation noise from
np.random.default_rng([seed, i]), so results do not depend on the number of workers.
Results go to a hidden directory beside --out that is renamed to --out once complete: a
failed run leaves no partial results.
"""

import os

# One BLAS thread, set before numpy loads: the physics threads (--workers) use the cores,
# and OpenBLAS threads spin-waiting beside them made the policy's batched forward pass ten
# times slower on a shared 2-core machine.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
  os.environ.setdefault(_var, "1")

# pylint: disable=wrong-import-position
import argparse
import pathlib
import sys
import time

import numpy as np

from detumble_jax import (cli, episodes, metrics, policy as policy_lib, replay, report,
                          robustness, rundir, video)

DEFAULT_CHECKPOINT = rundir.SHIPPED_CHECKPOINT


class EvalError(ValueError):
  """Bad command-line input."""


EXPORTED = ("onnx", "npz")  # --policy FORMAT:FILE, a policy written by detumble_jax.export


def policy_kind(text: str) -> str:
  """--policy's value: a policy kind, or FORMAT:FILE of an exported policy."""
  fmt, sep, path = text.partition(":")
  if text in policy_lib.KINDS or (sep and fmt in EXPORTED and path):
    return text
  raise argparse.ArgumentTypeError(
      f"invalid choice {text!r} (choose from {', '.join(policy_lib.KINDS)}, onnx:FILE, npz:FILE)")


def exported_policy(text: str):
  """The obs -> action callable of an exported FORMAT:FILE policy (ExportError: one line)."""
  from detumble_jax import export  # pylint: disable=import-outside-toplevel
  fmt, _, path = text.partition(":")
  if not pathlib.Path(path).is_file():
    raise EvalError(f"--policy {text}: no file {path}")
  return export.load_onnx_policy(path) if fmt == "onnx" else export.load_npz_policy(path)


def parse_args(argv):
  """Command-line arguments, checked."""
  p = cli.Parser(prog="python -m detumble_jax.eval", description=__doc__.split("\n")[0])
  p.add_argument("--checkpoint", default=None,
                 help=f"run directory (config.json + checkpoints/); default {DEFAULT_CHECKPOINT}")
  p.add_argument("--episodes", type=int, default=None,
                 help="random episodes (default 1000; per condition and policy with a "
                      "--suite, default 100)")
  p.add_argument("--suite", default="protocol", choices=("protocol",) + tuple(robustness.SUITES),
                 help="the paper's protocol, or every policy under the robustness conditions "
                      "or the sensors and actuators as flown (detumble_jax/robustness.py)")
  p.add_argument("--conditions", nargs="+", default=None, metavar="NAME",
                 help="with --suite: these of its conditions only")
  p.add_argument("--policy", default="ppo", type=policy_kind,
                 help=f"{', '.join(policy_lib.KINDS)}, or an exported file: "
                      f"{', '.join(f'{f}:FILE' for f in EXPORTED)} (python -m detumble_jax.export)")
  p.add_argument("--seed", type=int, default=0, help="seed of the episode draws (>= 0)")
  p.add_argument("--out", default=None, help="new results directory (default runs/eval-<policy>-<time>)")
  p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                 help="threads stepping the physics (mujoco.rollout)")
  p.add_argument("--nominal", action="store_true", help="nominal target inertia (no randomization)")
  p.add_argument("--video", action="store_true", help="MP4 of the qualitative episode")
  p.add_argument("--steps", type=int, default=None,
                 help="policy steps per episode (default: the config's timing.episode_steps)")
  args = p.parse_args(argv)
  if args.episodes is None:
    args.episodes = 1000 if args.suite == "protocol" else 100
  for name, low in (("episodes", 1), ("workers", 1), ("seed", 0), ("steps", 1)):
    value = getattr(args, name)
    if value is not None and value < low:
      raise EvalError(f"--{name} must be >= {low}, got {value}")
  if args.conditions and args.suite == "protocol":
    raise EvalError("--conditions needs --suite robustness or flight")
  if args.conditions:
    robustness.chosen(robustness.SUITES[args.suite], args.conditions)  # SuiteError: one line
  return args


# --- inputs -----------------------------------------------------------------------------
def load_env_config(args):
  """(env config at level 1, checkpoint dir or None, where the config came from)."""
  from detumble_jax.experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, config as config_lib, experiment  # pylint: disable=import-outside-toplevel
  given = args.checkpoint is not None
  ckpt = pathlib.Path(args.checkpoint) if given else DEFAULT_CHECKPOINT
  if not given and not ckpt.exists() and args.policy != "ppo":
    cfg, ckpt, source = registry.load("paper").env, None, "experiments/paper.py"
  else:
    if not ckpt.is_dir():
      hint = "" if given else " (the shipped policy is not in this checkout; pass --checkpoint)"
      raise checkpoints.CheckpointError(f"checkpoint directory {ckpt} does not exist{hint}")
    full = checkpoints.read_experiment(ckpt)  # ConfigError: one line
    experiment.validate(full)
    cfg, source = full.env, rundir.recorded_path(ckpt / checkpoints.CONFIG_FILE)
  cfg.curriculum.fixed_level = 1.0  # the full ranges, no curriculum
  try:
    config_lib.validate(cfg)
  except (KeyError, AttributeError, TypeError) as e:
    raise EvalError(f"{source} is not a usable env config: {type(e).__name__}: {e}") from e
  return cfg, ckpt, source


def prepare(args):
  """Everything that can fail on bad input, before any result is written."""
  from ml_collections import config_dict  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  cfg, ckpt, source = load_env_config(args)
  mlp = checkpoints.load_policy(ckpt) if args.policy == "ppo" else None
  try:
    rp = replay.Replayer(cfg)
  except (KeyError, AttributeError, TypeError) as e:
    raise EvalError(f"{source} is not a usable env config: {type(e).__name__}: {e}") from e
  frozen = config_dict.FrozenConfigDict(cfg)
  if args.policy in policy_lib.KINDS:
    pol = policy_lib.make_policy(args.policy, frozen, rp.model, mlp)
  else:
    pol = exported_policy(args.policy)
    if pol.obs_size != rp.obs_size:
      raise EvalError(f"--policy {args.policy} takes {pol.obs_size}-float observations, the "
                      f"config of {source} gives {rp.obs_size} (observation.history, "
                      f"observation.estimator): evaluate it with the config it was exported from")
  steps = args.steps or cfg.timing.episode_steps
  check_memory(rp, args.episodes, steps, policies=1)
  claim = report.prepare_out(args.out, args.policy.partition(":")[0])
  return dict(cfg=cfg, ckpt=ckpt, source=source, mlp=mlp, rp=rp, policy=pol, steps=steps,
              claim=claim)


def prepare_suite(args):
  """A suite's inputs (config, checkpoint, PPO policy, results directory)."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  cfg, ckpt, _ = load_env_config(args)
  mlp = checkpoints.load_policy(ckpt)
  suite = robustness.chosen(robustness.SUITES[args.suite], args.conditions)
  steps = args.steps or max(cond.env(cfg).timing.episode_steps for cond in suite)
  check_memory(replay.Replayer(cfg), args.episodes, steps, policies=len(robustness.POLICIES))
  claim = report.prepare_out(args.out, args.suite)
  return dict(cfg=cfg, ckpt=ckpt, mlp=mlp, claim=claim)


def check_memory(rp, n, steps, policies=1) -> None:
  """cli.SizeError unless n episodes of `steps` policy steps (under each of `policies`
  policies) fit in memory: the qualitative episode's records, a block's records and inputs,
  and each episode's residual norms (episodes.npz) for every step."""
  nq, nv = rp.model.nq, rp.model.nv
  inputs = cli.bytes_per_step(lambda t: episodes.qualitative_inputs(rp, 0, t))  # noise, normals
  everything = cli.bytes_per_step(lambda t: replay.records(t, nq, nv, rp.obs_size))
  summary = cli.bytes_per_step(lambda t: episodes.block_records(1, t, nq, nv, episodes.SUMMARY,
                                                                rp.obs_size))
  norms = len(metrics.RESIDUALS) * np.dtype(np.float32).itemsize  # episodes.npz's norms
  block = min(n * policies, episodes.BLOCK)
  per_step = everything + inputs + block * (summary + inputs) + n * policies * norms
  cli.check_memory(f"--episodes {n} --steps {steps}", float(per_step) * (steps + 1),
                   f"{per_step} bytes per policy step: the records of a block of {block} "
                   f"episodes and {norms} bytes for each episode's residual norms")


# --- runs ---------------------------------------------------------------------------------
def evaluate(args, s):
  """Runs the protocol and the qualitative episode; writes the results into the claim's
  staging directory."""
  t0 = time.time()
  steps, stage = s["steps"], s["claim"].staging
  workers = min(args.workers, args.episodes)
  with episodes.Engine(s["cfg"], workers) as engine, cli.progress(args.episodes, steps) as bar:
    draw, noise, flight = episodes.qualitative_inputs(engine.rp, args.seed, steps)
    # the qualitative episode steps while the protocol's physics runs
    qualitative = engine.side(draw, noise, s["policy"], flight=flight)
    cols = episodes.protocol(engine, lambda: s["policy"], args.episodes, args.seed, steps,
                             args.nominal, bar=bar, side=qualitative)
    ep = qualitative.result()
    episodes_wall = time.time() - t0
  report.write_npz(stage / "qualitative.npz", {k: np.asarray(v) for k, v in ep.items()})
  try:
    figs = report.figures(ep, stage)
  except (ImportError, OSError, ValueError) as e:
    print(f"warning: figures not written: {e}", file=sys.stderr)
    figs = []
  mp4 = None
  if args.video:
    try:
      video.render_video(s["rp"], ep, stage / "qualitative.mp4")
      mp4 = "qualitative.mp4"
    except video.VideoError as e:
      print(f"warning: video not written: {e}", file=sys.stderr)

  cols["time"] = ep["time"]
  report.write_npz(stage / "episodes.npz", cols)
  rp = s["rp"]
  res = {
      "episodes": args.episodes, "policy": args.policy,
      "checkpoint": rundir.recorded_path(s["ckpt"]) if s["ckpt"] else None,
      "checkpoint_step": getattr(s["mlp"], "step", None), "config_source": s["source"],
      "seed": args.seed, "nominal_inertia": args.nominal, "steps": steps,
      "t_final_s": steps * rp.policy_dt, "workers": workers,
      **metrics.summarize(cols),
      "paper": {k: {"mean": m, "std": sd} for k, (m, sd) in metrics.PAPER.items()},
      "qualitative": {**report.qualitative_summary(ep, draw, rp), "figures": figs, "video": mp4},
      "definitions": report.DEFINITIONS, "env_config": s["cfg"].to_dict(),
      "episodes_wall_s": episodes_wall,
  }
  res["wall_s"] = time.time() - t0
  report.write_json(stage / "eval.json", res)
  return res


def run_suite(args, s):
  """The chosen suite's conditions into the claim's staging directory; returns its summary."""
  t0 = time.time()
  suite = robustness.chosen(robustness.SUITES[args.suite], args.conditions)
  results = robustness.run_suite(s["cfg"], s["mlp"], args.episodes, args.seed, args.workers,
                                 args.steps, suite)
  summary = {"suite": args.suite, "episodes_per_run": args.episodes, "seed": args.seed,
             "checkpoint": rundir.recorded_path(s["ckpt"]), "checkpoint_step": s["mlp"].step,
             "conditions": [c.name for c in suite],
             "policies": list(robustness.POLICIES), "results": results,
             "wall_s": time.time() - t0}
  robustness.write(s["claim"].staging, summary)
  return summary


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input; an
  interrupt leaves no results and no staging directory."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  args = parse_args(argv)
  s = prepare(args) if args.suite == "protocol" else prepare_suite(args)
  claim = s["claim"]
  note = f"no results were written (--out {claim.out} is as it was)"
  with cli.guard(note, lambda: report.abandon(claim)), report.published(claim):
    res = evaluate(args, s) if args.suite == "protocol" else run_suite(args, s)
  if args.suite != "protocol":
    print("\n".join(robustness.table_lines(res["results"])))
    print(f"results: {claim.out} ({res['wall_s']:.0f} s)")
  else:
    print("\n".join(report.report_lines(res)))
    print(f"results: {claim.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
