"""How long a training run took to start, to reach the paper's quality and to finish.

  python -m tools.run_timing RUN_DIR [--out FILE.json]

Reads RUN_DIR/metrics.jsonl (the evaluation rows of `make train`; wall_s counts from the
process's start) and prints, with the JSON it writes to --out:
  steady_env_steps_per_s   the median of training/sps over the intervals after the first
                           (the first one holds the compile);
  startup_s                process start to the first training step: the first row's wall
                           time less its evaluation and less its env steps at the steady
                           rate (an estimate: the first interval's steps may run slower);
  paper_quality_s          wall time of the first evaluation whose paper ratio (its mean
                           final residuals over the paper's) is below 1, and its env steps;
                           the evaluations' spacing bounds its resolution;
  total_s                  the last evaluation's wall time (the run's end less writing
                           the curve).
"""

import json
import math
import pathlib
import sys

import numpy as np

from detumble_jax import cli, metrics


def eval_rows(path) -> list:
  """The evaluation rows of a metrics.jsonl, in order of env steps."""
  rows = []
  for line in pathlib.Path(path).read_text().splitlines():
    try:
      row = json.loads(line)
    except json.JSONDecodeError:  # a run killed mid-write leaves a partial last line
      continue
    if isinstance(row, dict) and row.get("source") == "eval":
      rows.append(row)
  return sorted(rows, key=lambda r: r["env_steps"])


def row_ratio(row) -> float:
  """The paper ratio of an evaluation row's mean final residuals (inf when one is missing)."""
  finals = {k: row.get(f"eval/episode_final/{k}", math.inf) for k in metrics.RESIDUALS}
  return metrics.paper_ratio(finals)


def timing(rows) -> dict:
  """The figures of the module docstring from a run's evaluation rows (two or more)."""
  if len(rows) < 2:
    raise ValueError("need two evaluation rows or more (the first interval holds the compile)")
  steady = float(np.median([r["training/sps"] for r in rows[1:]]))
  first = rows[0]
  startup = first["wall_s"] - first.get("eval/epoch_eval_time", 0.0) - first["env_steps"] / steady
  ratios = [row_ratio(r) for r in rows]
  good = [i for i, x in enumerate(ratios) if x < 1.0]
  return {
      "steady_env_steps_per_s": steady,
      "startup_s": startup,
      "paper_quality_s": rows[good[0]]["wall_s"] if good else None,
      "paper_quality_env_steps": rows[good[0]]["env_steps"] if good else None,
      "paper_ratio_each_eval": ratios,
      "total_s": rows[-1]["wall_s"],
      "env_steps": rows[-1]["env_steps"],
  }


class TimingError(ValueError):
  """A metrics.jsonl that gives no timing figures."""


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  ap = cli.Parser(prog="python -m tools.run_timing", description=__doc__.split("\n")[0])
  ap.add_argument("run_dir", type=pathlib.Path)
  ap.add_argument("--out", type=pathlib.Path, help="JSON file to write the figures to")
  args = ap.parse_args(argv)
  path = args.run_dir / "metrics.jsonl"
  try:
    figures = timing(eval_rows(path))
  except (OSError, ValueError, KeyError) as e:
    raise TimingError(f"{path}: {cli.message(e)}") from e
  figures = {"run_dir": str(args.run_dir), **figures}
  for k, v in figures.items():
    if k != "paper_ratio_each_eval":
      print(f"{k:26} {v:.4g}" if isinstance(v, float) else f"{k:26} {v}")
  if args.out:
    args.out.write_text(json.dumps(figures, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
