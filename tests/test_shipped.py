"""The shipped policy and the baseline by their values: a fixed draw of the paper's protocol on
the episode engine, against figures recorded from this code.

Every other test of checkpoints/paper compares two implementations (the engine against the
reference loop, ONNX against NumPy), so a change to code they share could break the policy's
science and pass them all; these figures hold the README's results table.

How the figures were recorded: episodes 0..15 of the protocol (seed 0, full initial ranges,
randomized target, 750 steps), the shipped policy and the baseline in one
episodes.compare (the same draws, one lane each), metrics.summarize's means, printed to ten
digits at commit 009315e on the CPU (numpy float64 physics; the policy's MLP float32).
"""

import numpy as np
import pytest
from ml_collections import config_dict

from detumble_jax import checkpoints, episodes, eval as eval_lib, metrics
from detumble_jax import policy as policy_lib

EPISODES, SEED = 16, 0
# {figure: mean over the 16 episodes}; final residuals at t = 15 s (m/s, rad/s), time to
# detumble (s), impulse over |p0| and |L0|
RECORDED = {
    "ppo": {"final_v_deb": 2.3205051420e-06, "final_v_base": 1.0265060834e-06,
            "final_w_deb": 9.7045949960e-06, "final_w_base": 3.6272081654e-06,
            "time_to_detumble": 0.21875, "thrust_ratio": 1.3832894859,
            "wheel_ratio": 1.3622335016},
    "baseline": {"final_v_deb": 1.8586103970e-10, "final_v_base": 4.2319913251e-12,
                 "final_w_deb": 5.5990615014e-09, "final_w_base": 2.9855036819e-11,
                 "time_to_detumble": 0.655, "thrust_ratio": 1.0017049071,
                 "wheel_ratio": 1.1419073194},
}
# The tolerances, from the spread of these figures when only round-off changes: the same 16
# episodes one at a time (replay.run_episode) against this block, and in blocks of 4, 8 and 16.
# The float32 MLP rounds a row of a batch differently (~1e-7 of an action): the PPO residual
# means moved by at most 1.4e-5 (relative; 2.4e-4 in one episode), the impulse ratios by 1.2e-7,
# the time to detumble not at all. The baseline's residuals are float64 round-off (1e-12 to
# 1e-8 m/s, rad/s): the means moved by up to 4.3 % (51 % in one episode) when the block's
# array functions rounded differently from one episode's (1e-16); its impulse ratios by 2e-10.
# The bounds are 10 to 15 times those spreads.
RTOL = {
    "ppo": {"residual": 2e-4, "time_to_detumble": 1e-9, "ratio": 2e-6},
    "baseline": {"residual": 0.5, "time_to_detumble": 1e-9, "ratio": 3e-9},
}


@pytest.fixture(scope="module")
def shipped_columns():
  """episodes.npz's columns of the shipped policy and the baseline on the same 16 episodes."""
  args = eval_lib.parse_args(["--policy", "baseline"])
  cfg, ckpt, _ = eval_lib.load_env_config(args)  # checkpoints/paper's config at level 1
  assert ckpt == eval_lib.DEFAULT_CHECKPOINT
  ppo = checkpoints.load_policy(ckpt)
  with episodes.Engine(cfg, threads=2) as engine:
    baseline = lambda: policy_lib.make_policy("baseline", config_dict.FrozenConfigDict(cfg),
                                               engine.rp.model)
    return episodes.compare(engine, {"ppo": lambda: ppo, "baseline": baseline}, EPISODES, SEED,
                            cfg.timing.episode_steps, show_progress=False)


def rtol_of(policy, figure):
  kind = "residual" if figure.startswith("final_") else (
      "ratio" if figure.endswith("_ratio") else figure)
  return RTOL[policy][kind]


@pytest.mark.parametrize("policy", sorted(RECORDED))
def test_policy_replays_its_recorded_figures(shipped_columns, policy):
  """Every episode detumbled (all four residuals below 1e-3 at 15 s, none unstable, no
  collision), and the figures' means as recorded."""
  cols = shipped_columns[policy]
  stats = metrics.summarize(cols)
  assert stats["success_rate"] == 1.0 and stats["unstable"] == 0
  assert stats["collisions"]["pair_steps"] == 0
  for figure, want in RECORDED[policy].items():
    got = float(np.mean(cols[figure]))
    assert got == pytest.approx(want, rel=rtol_of(policy, figure)), (
        f"{policy} {figure}: {got:.10e}, recorded {want:.10e}")

