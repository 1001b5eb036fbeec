"""tools.run_timing's figures from a run's evaluation rows, by worked arithmetic."""

import json

import pytest

from detumble_jax import metrics
from tools import run_timing


def row(steps, wall, sps, scale, eval_time=2.0):
  """An evaluation row whose final residuals are `scale` times the paper's means."""
  finals = {f"eval/episode_final/{k}": scale * metrics.PAPER[k][0] for k in metrics.RESIDUALS}
  return {"source": "eval", "env_steps": steps, "wall_s": wall, "training/sps": sps,
          "eval/epoch_eval_time": eval_time, **finals}


def test_figures_worked(tmp_path):
  rows = [row(100, 40.0, 10.0, 5.0), row(200, 52.0, 9.0, 2.0), row(300, 64.0, 10.0, 0.5),
          row(400, 76.0, 11.0, 0.1)]
  lines = [json.dumps(r) for r in reversed(rows)] + ['{"source": "train"}', '{"partial']
  (tmp_path / "metrics.jsonl").write_text("\n".join(lines))
  got = run_timing.timing(run_timing.eval_rows(tmp_path / "metrics.jsonl"))
  assert got["steady_env_steps_per_s"] == 10.0  # median of 9, 10, 11
  assert got["startup_s"] == pytest.approx(40.0 - 2.0 - 100 / 10.0)
  assert got["paper_quality_s"] == 64.0 and got["paper_quality_env_steps"] == 300
  assert got["paper_ratio_each_eval"] == pytest.approx([5.0, 2.0, 0.5, 0.1])
  assert got["total_s"] == 76.0


def test_a_missing_file_is_one_error_line(tmp_path, capsys):
  assert run_timing.main([str(tmp_path)]) == 2
  err = capsys.readouterr().err
  assert err.startswith("error: ") and err.count("\n") == 1
