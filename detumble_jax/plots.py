"""Figures: the training curve and the paper's Fig. 2 / Fig. 3 for one episode."""

import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # pylint: disable=wrong-import-position


def read_jsonl(path):
  """Rows of a JSON-lines file."""
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def training_curve(metrics_path, png_path):
  """Episode reward, final residual speeds and curriculum level against env steps."""
  rows = read_jsonl(metrics_path)
  steps = [r["env_steps"] / 1e6 for r in rows]
  fig, ax = plt.subplots(1, 3, figsize=(15, 4))
  ax[0].plot(steps, [r.get("eval/episode_reward", float("nan")) for r in rows])
  ax[0].set(xlabel="env steps (M)", ylabel="episode return (eval, full ranges)")
  for key in ("v_deb", "v_base", "w_deb", "w_base"):
    ax[1].semilogy(steps, [r.get(f"eval/episode_final/{key}", float("nan")) for r in rows],
                   label=key)
  ax[1].set(xlabel="env steps (M)", ylabel="residual at 15 s (m/s, rad/s)")
  ax[1].legend()
  ax[2].plot(steps, [r["curriculum_level"] for r in rows])
  ax[2].set(xlabel="env steps (M)", ylabel="curriculum level")
  fig.tight_layout()
  fig.savefig(png_path, dpi=100)
  plt.close(fig)
