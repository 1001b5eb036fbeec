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
  rows = [r for r in read_jsonl(metrics_path) if r.get("source", "eval") == "eval"]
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


def _components(ax, time, vectors, title, ylabel):
  """x, y, z components of a signal on one axis: (T+1, 3) samples, or (T, 3) held per step."""
  for i, name in enumerate("xyz"):
    if len(vectors) == len(time) - 1:  # piecewise constant over [t_k, t_k+1)
      ax.stairs(vectors[:, i], time, baseline=None, label=name)
    else:
      ax.plot(time, vectors[:, i], label=name)
  ax.set(title=title, xlabel="time (s)", ylabel=ylabel)
  ax.grid(alpha=0.3)
  ax.legend()


def velocity_figure(time, v_deb, w_deb, v_base, w_base, png_path):
  """Fig. 2: linear and angular velocity components (world, at the CoMs) of target and base."""
  fig, ax = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
  _components(ax[0, 0], time, v_deb, "target debris, linear", "v (m/s)")
  _components(ax[0, 1], time, w_deb, "target debris, angular", "omega (rad/s)")
  _components(ax[1, 0], time, v_base, "base platform, linear", "v (m/s)")
  _components(ax[1, 1], time, w_base, "base platform, angular", "omega (rad/s)")
  fig.tight_layout()
  fig.savefig(png_path, dpi=100, format="png")
  plt.close(fig)


def wrench_figure(time, wrench, png_path):
  """Fig. 3: base thrust forces (N) and wheel torques (N m), base frame; time has T+1 edges."""
  fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
  _components(ax[0], time, wrench[:, 0:3], "thrusters", "force (N)")
  _components(ax[1], time, wrench[:, 3:6], "reaction wheels", "torque (N m)")
  fig.tight_layout()
  fig.savefig(png_path, dpi=100, format="png")
  plt.close(fig)


def robustness_figure(conditions, mean_residual, success, png_path):
  """Grouped bars per condition: mean of the four residuals (log) and success rate."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  kinds = list(mean_residual)
  x = np.arange(len(conditions))
  width = 0.8 / len(kinds)
  fig, ax = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
  for j, kind in enumerate(kinds):
    ax[0].bar(x + j * width, mean_residual[kind], width, label=kind)
    ax[1].bar(x + j * width, [100 * s for s in success[kind]], width, label=kind)
  ax[0].set_yscale("log")
  ax[0].axhline(1e-3, color="k", lw=0.8, ls="--")
  ax[0].set_ylabel("mean of |v_deb|, |v_base|, |w_deb|, |w_base|\nat 15 s (m/s, rad/s)")
  ax[0].legend()
  ax[1].set_ylabel("episodes with all four < 1e-3 (%)")
  ax[1].set_xticks(x + width * (len(kinds) - 1) / 2, conditions, rotation=20)
  fig.tight_layout()
  fig.savefig(png_path, dpi=100, format="png")
  plt.close(fig)
