"""tools/sweep.py: its points, its ranking and its refusals (the trainings themselves are
train's, tested in test_train.py)."""

import argparse

import pytest

from tools import sweep


def test_a_point_is_a_name_and_its_overrides():
  assert sweep.parse_point("base") == ("base", [])
  assert sweep.parse_point("e3:env.curriculum.end_fraction=0.3,ppo.seed=2") == (
      "e3", ["env.curriculum.end_fraction=0.3", "ppo.seed=2"])
  for bad in ("", ":ppo.seed=1", "a b:ppo.seed=1", "x:ppo.seed"):
    with pytest.raises(argparse.ArgumentTypeError):
      sweep.parse_point(bad)


def test_the_command_of_a_point():
  cmd = sweep.train_command("fast", "runs/s/a", ["ppo.seed=1"], 3, ["--verbose"])
  assert cmd[1:] == ["-m", "detumble_jax.train", "--exp", "fast", "--out", "runs/s/a", "--quiet",
                     "--seed", "3", "--set", "ppo.seed=1", "--verbose"]


def record(name, quality, steps=None):
  return {"name": name, "returncode": 0, "paper_quality_s": quality,
          "paper_quality_env_steps": steps, "startup_s": 12.0, "steady_env_steps_per_s": 1.4e6,
          "paper_ratio_each_eval": [3.0, 0.5], "total_s": 80.0}


def test_the_table_ranks_by_the_time_to_paper_quality():
  rows = sweep.table([record("slow", 70.0, 6e7), record("never", None),
                      record("fast", 41.5, 3.2e7),
                      {"name": "broken", "returncode": 2, "error": "no metrics"}])
  names = [line.split()[0] for line in rows[1:]]
  assert names == ["fast", "slow", "never", "broken"]
  assert rows[1].split()[1:3] == ["41.5", "32.0"]  # s, and M env steps
  assert "failed (exit 2): no metrics" in rows[-1]


def test_repeated_names_and_an_existing_directory_are_refused(tmp_path, capsys):
  assert sweep.main(["--exp", "smoke", "--out", str(tmp_path / "s"), "--point", "a",
                     "--point", "a:ppo.seed=1"]) == 2
  assert "repeat" in capsys.readouterr().err
  assert sweep.main(["--exp", "smoke", "--out", str(tmp_path), "--point", "a"]) == 2
  assert "exists" in capsys.readouterr().err
