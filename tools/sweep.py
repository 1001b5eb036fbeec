"""A small sweep: one experiment trained under several sets of overrides, timed alike.

  python -m tools.sweep --exp fast --out runs/sweep \
      --point base --point end03:env.curriculum.end_fraction=0.3 \
      --point envs8k:ppo.num_envs=8192,ppo.batch_size=512 [--seed S]

Each point is NAME or NAME:KEY=VALUE[,KEY=VALUE...] (train's --set syntax). The points train
one after another with `python -m detumble_jax.train --exp EXP --out OUT/NAME --set ...`
(a process each, so that each start-up is measured as a user meets it), then
tools.run_timing reads each run; OUT/sweep.json holds every point's overrides, exit code
and figures, and the table printed last ranks them by the wall time to the paper's quality.
"""

import argparse
import json
import pathlib
import subprocess
import sys
import time

from detumble_jax import cli
from tools import run_timing


class SweepError(ValueError):
  """A sweep that cannot start (repeated point names, an existing --out)."""


def parse_point(text: str):
  """(name, [KEY=VALUE, ...]) of a --point."""
  name, _, sets = text.partition(":")
  if not name or not name.replace("_", "").replace("-", "").isalnum():
    raise argparse.ArgumentTypeError(f"bad point name in {text!r} (letters, digits, - and _)")
  overrides = [s for s in sets.split(",") if s]
  bad = [s for s in overrides if "=" not in s]
  if bad:
    raise argparse.ArgumentTypeError(f"bad override {bad[0]!r} in {text!r} (KEY=VALUE)")
  return name, overrides


def train_command(exp, out, overrides, seed, extra) -> list:
  """The train command of one point."""
  cmd = [sys.executable, "-m", "detumble_jax.train", "--exp", exp, "--out", str(out), "--quiet"]
  if seed is not None:
    cmd += ["--seed", str(seed)]
  for o in overrides:
    cmd += ["--set", o]
  return cmd + list(extra)


def run_point(exp, out, name, overrides, seed, extra) -> dict:
  """Trains one point (its log in OUT/NAME.log) and returns its record."""
  run = out / name
  log = out / f"{name}.log"
  t0 = time.time()
  with open(log, "w") as f:
    code = subprocess.call(train_command(exp, run, overrides, seed, extra), stdout=f,
                           stderr=subprocess.STDOUT)
  record = {"name": name, "overrides": overrides, "returncode": code,
            "process_s": time.time() - t0, "run_dir": str(run)}
  try:
    record.update(run_timing.timing(run_timing.eval_rows(run / "metrics.jsonl")))
  except (OSError, ValueError, KeyError) as e:
    record["error"] = str(e)
  return record


def table(records) -> list:
  """Lines ranking the points by the wall time to the paper's quality (none: last)."""
  key = lambda r: (r.get("paper_quality_s") is None, r.get("paper_quality_s") or 0.0)
  lines = [f"{'point':14}{'quality s':>10}{'at M steps':>11}{'start s':>9}{'M steps/s':>10}"
           f"{'last ratio':>11}{'total s':>9}"]
  for r in sorted(records, key=key):
    if "error" in r:
      lines.append(f"{r['name']:14}  failed (exit {r['returncode']}): {r['error']}")
      continue
    q = r["paper_quality_s"]
    at = r["paper_quality_env_steps"]
    lines.append(f"{r['name']:14}{q if q is None else round(q, 1)!s:>10}"
                 f"{'-' if at is None else f'{at / 1e6:.1f}':>11}{r['startup_s']:>9.1f}"
                 f"{r['steady_env_steps_per_s'] / 1e6:>10.3f}"
                 f"{r['paper_ratio_each_eval'][-1]:>11.3g}{r['total_s']:>9.1f}")
  return lines


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  ap = cli.Parser(prog="python -m tools.sweep", description=__doc__.split("\n")[0])
  ap.add_argument("--exp", required=True, help="experiment name (experiments registry)")
  ap.add_argument("--out", type=pathlib.Path, required=True, help="a new directory")
  ap.add_argument("--point", dest="points", type=parse_point, action="append", required=True,
                  help="NAME or NAME:KEY=VALUE[,KEY=VALUE...]")
  ap.add_argument("--seed", type=int, default=None)
  args, extra = ap.parse_known_args(argv)
  names = [n for n, _ in args.points]
  if len(set(names)) != len(names):
    raise SweepError(f"point names repeat: {', '.join(names)}")
  if args.out.exists():
    raise SweepError(f"--out {args.out} exists (a sweep writes a new directory)")
  args.out.mkdir(parents=True)
  records = []
  for name, overrides in args.points:
    records.append(run_point(args.exp, args.out, name, overrides, args.seed, extra))
    (args.out / "sweep.json").write_text(json.dumps({"exp": args.exp, "points": records},
                                                    indent=1) + "\n")
    print("\n".join(table(records[-1:])[1:]), flush=True)
  print("\n".join(table(records)))
  return 0


if __name__ == "__main__":
  sys.exit(main())
