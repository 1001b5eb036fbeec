"""tools.bench_replay end to end on a few episodes: the JSON it writes and its arithmetic."""

import json
import math

from tools import bench_replay


def test_bench_replay_writes_its_figures(tmp_path):
  args = ["--episodes", "2", "--ref-episodes", "2", "--workers", "2", "--eval-episodes", "0",
          "--suite-episodes", "0", "--out", str(tmp_path), "--tag", "test"]
  assert bench_replay.main(args) == 0
  (path,) = tmp_path.glob("CPU-*-replay-test.json")
  got = json.loads(path.read_text())
  assert got["workers"] == 2 and got["engine_episodes"] == 2 and got["reference_episodes"] == 2
  before, after = got["reference_s_per_episode_before_after"]
  assert math.isclose(got["reference_s_per_episode"], (before + after) / 2)
  assert math.isclose(got["ratio"], got["reference_s_per_episode"] / got["engine_s_per_episode"])
  for key in ("mj_step_us", "engine_s_per_episode", "physics_floor_s_per_episode"):
    assert math.isfinite(got[key]) and got[key] > 0, key
  assert "eval_wall_s" not in got and "suite_wall_s" not in got  # 0 skips them
