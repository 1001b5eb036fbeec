"""TensorBoard event files: metrics.jsonl rows as scalars at env_steps, and runlog.Recorder's hook."""

import math

import pytest

from detumble_jax import logging_tb

EVAL_ROW = {"source": "eval", "env_steps": 3_000, "wall_s": 12.5, "curriculum_level": 0.25,
            "eval/episode_reward": -41.75, "eval/episode_final/v_deb": 1.5e-3,
            "training/sps": 4.0e5, "note": "not a number", "eval/nan": math.nan}
TRAIN_ROW = {"source": "train", "env_steps": 3_000, "wall_s": 12.75, "curriculum_level": 0.25,
             "episode/sum_reward": -50.5, "episode/final/w_deb": 2.5e-3}


def test_rows_come_back_as_scalars_at_env_steps(tmp_path):
  w = logging_tb.ScalarWriter(tmp_path)
  w.write(EVAL_ROW)
  w.write(TRAIN_ROW)
  w.write({**EVAL_ROW, "env_steps": 6_000, "eval/episode_reward": -20.0})
  w.close()
  got = logging_tb.read_scalars(tmp_path)
  assert got["eval/episode_reward"] == [(3_000, -41.75), (6_000, -20.0)]
  assert got["episode/sum_reward"] == [(3_000, -50.5)]
  (step, value), = got["episode/final/w_deb"]
  assert step == 3_000 and value == pytest.approx(2.5e-3, rel=1e-6)  # float32 in the file
  assert [s for s, _ in got["training/sps"]] == [3_000, 6_000]
  # the row fields without a namespace once per step, from the eval rows
  assert got["wall_s"] == [(3_000, 12.5), (6_000, 12.5)]
  assert "note" not in got and "eval/nan" not in got
  assert "source" not in got and "env_steps" not in got


def test_scalars_of_keeps_numeric_fields_only():
  assert logging_tb.scalars_of(TRAIN_ROW) == {"episode/sum_reward": -50.5,
                                              "episode/final/w_deb": 2.5e-3}
  assert set(logging_tb.scalars_of(EVAL_ROW)) == {
      "wall_s", "curriculum_level", "eval/episode_reward", "eval/episode_final/v_deb",
      "training/sps"}


def test_a_damaged_event_file_is_an_error(tmp_path):
  w = logging_tb.ScalarWriter(tmp_path)
  w.write(EVAL_ROW)
  w.close()
  (f,) = tmp_path.glob("events.out.tfevents.*")
  data = bytearray(f.read_bytes())
  data[-6] ^= 0xFF  # inside the last record's payload
  f.write_bytes(bytes(data))
  with pytest.raises(ValueError, match="CRC"):
    logging_tb.read_scalars(f)


def test_recorder_writes_event_files_and_names_tensorboard(tmp_path, capsys):
  from detumble_jax.experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import runlog  # pylint: disable=import-outside-toplevel
  cfg = registry.load("smoke")
  recorder = runlog.Recorder(cfg, tmp_path, 0, False, None)
  assert f"tensorboard --logdir {tmp_path}" in capsys.readouterr().out
  recorder.progress(1_024, {"eval/episode_reward": 7.5, "training/sps": 100.0})
  recorder.progress(1_024, {"episode/sum_reward": 3.0})  # Brax's training-episode logger
  recorder.close()
  got = logging_tb.read_scalars(tmp_path)
  assert got["eval/episode_reward"] == [(1_024, 7.5)]
  assert got["episode/sum_reward"] == [(1_024, 3.0)]
  assert [s for s, _ in got["curriculum_level"]] == [1_024]


def test_tensorboard_reads_the_file_where_installed(tmp_path):
  event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
  w = logging_tb.ScalarWriter(tmp_path)
  w.write(EVAL_ROW)
  w.close()
  acc = event_accumulator.EventAccumulator(str(tmp_path))
  acc.Reload()
  (event,) = acc.Scalars("eval/episode_reward")
  assert event.step == 3_000 and event.value == pytest.approx(-41.75)
