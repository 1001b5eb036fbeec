"""The run log's clock and lines, the caches' start line, and the notice of a run on the CPU:
worked arithmetic on given times, and JAX's own compile events."""

import sys
import time
import types

import jax
from jax import numpy as jp
import pytest

from detumble_jax import caches, runlog, train
from detumble_jax.experiments import registry


def test_union_length_counts_nested_and_overlapping_spans_once():
  spans = [(1.0, 5.0), (2.0, 3.0), (4.0, 6.0), (8.0, 9.0)]  # [1, 6] and [8, 9]
  assert runlog.union_length(spans) == pytest.approx(6.0)
  assert runlog.union_length(spans, 3.0, 8.5) == pytest.approx(3.5)  # [3, 6] and [8, 8.5]
  assert runlog.union_length([], 0.0, 1.0) == 0.0


def test_clock_counts_training_steps_only():
  """Started at 100 s; Brax's loop runs from 100.5 s (save(0) returned) to the first eval
  point at 110 s, 4 s of it compiling (a trace with a jit traced inside it, then the backend
  compile); the second interval, 112-120 s, has 1 s of compile."""
  clock = runlog.Clock(started=100.0)
  clock.resume(100.5)
  for span in [(101.0, 103.0), (101.5, 102.0), (103.0, 105.0)]:
    clock.on_span(runlog.COMPILE_EVENTS[0], *span)
  clock.on_span("/jax/some/other_event", 104.0, 109.0)  # not a compile
  clock.on_event("/jax/compilation_cache/cache_misses")
  clock.pause(110.0)
  assert clock.training_s == pytest.approx(9.5 - 4.0)
  assert clock.start_up[:2] == pytest.approx((0.5 + 4.0, 4.0))  # to the first training step
  clock.resume(112.0)
  clock.on_span(runlog.COMPILE_EVENTS[2], 113.0, 114.0)
  clock.on_event("/jax/compilation_cache/cache_hits")
  clock.pause(120.0)
  assert clock.training_s == pytest.approx(5.5 + 7.0)
  assert clock.start_up[:2] == pytest.approx((4.5, 4.0))  # the first interval's, kept
  assert clock.start_up_line() == ("start-up 4.5 s to the first training step (4.0 s of it "
                                   "compiling; XLA cache 0 hits, 1 misses)")
  clock.pause(121.0)  # no interval running: nothing changes
  assert clock.training_s == pytest.approx(12.5)


def test_clock_hears_jax_compile_events():
  """The event names are the installed JAX's: a fresh jit's trace, lowering and compile."""
  clock = runlog.Clock(started=0.0)
  clock.listen()
  try:
    jax.jit(lambda x: jp.sin(x) * 3.0 + 1.0)(jp.arange(7.0)).block_until_ready()
  finally:
    clock.unlisten()
  assert clock.compile_s() > 0.0 and len(clock.spans) >= 2
  n = len(clock.spans)
  jax.jit(lambda x: x - 2.0)(jp.arange(5.0)).block_until_ready()
  assert len(clock.spans) == n  # not listening any more


def test_progress_line_rate_and_eta():
  """400 of 1000 env steps at 10 steps/s of training: 600 to go, ETA 60 s."""
  row = {"env_steps": 400, "curriculum_level": 0.5, "eval/episode_reward": 12.25,
         "eval/episode_final/v_deb": 1e-4, "eval/episode_final/w_deb": 2e-4}
  line = runlog.progress_line(row, 1000, 10.0)
  assert line.startswith("steps 400/1000 (40%)  10 steps/s  ETA 1m00s  reward 12.2")
  assert "v_deb 1.00e-04" in line and line.endswith("level 0.50")
  assert "ETA -" in runlog.progress_line(row, 1000, 0.0)
  assert runlog.rate_text(1_378_000) == "1.38M steps/s"
  assert runlog.rate_text(412_400) == "412k steps/s"
  assert [runlog.steps_text(n) for n in (196_608_000, 12_345, 256)] == ["196.61M", "12.3k", "256"]


@pytest.mark.parametrize("seconds, text", [(460, "7m40s"), (3599, "59m59s"), (11_100, "3h05m"),
                                           (147_700, "1d17h"), (float("nan"), "-")])
def test_duration(seconds, text):
  assert runlog.duration(seconds) == text


def test_waiting_line_before_the_first_evaluation():
  assert runlog.waiting_line(120.0, 48.25, 19_660_800) == (
      "  2m00s since start, 48.2 s of it compiling; the first evaluation comes at 19.66M "
      "env steps")


def test_recorder_prints_waiting_lines_until_the_first_evaluation(tmp_path, capsys, monkeypatch):
  monkeypatch.setattr(runlog, "HEARTBEAT_S", 0.05)
  recorder = runlog.Recorder(registry.load("smoke"), tmp_path, 0, False, None, first_eval=128)
  try:
    assert recorder.stop_waiting.wait(0.0) is False
    time.sleep(1.0)  # about 20 periods
    recorder.save(0, None, None)  # Brax's start: the clock runs
    recorder.clock.pause(time.time())
    recorder.progress(128, {"eval/episode_reward": 1.0})  # the first eval point's row
    waited = capsys.readouterr().out
    time.sleep(0.2)
  finally:
    recorder.close()
  assert "the first evaluation comes at 128 env steps" in waited
  assert "start-up" in waited and "steps 128/256 (50%)" in waited
  assert "the first evaluation comes" not in capsys.readouterr().out  # none after it


def test_first_eval_step_is_a_whole_number_of_training_steps():
  """smoke: 256 env steps, 3 evals (2 after the start), training steps of 4 x 2 unrolls of
  4 steps = 32 env steps: 128 per epoch. paper: 19,660,800 = 50 training steps of 393,216."""
  p = registry.load("smoke").ppo
  assert train.first_eval_step(p, 0, p.num_timesteps, p.num_evals) == 128
  assert train.first_eval_step(p, 64, 192, 3) == 64 + 96  # ceil(192 / (2 x 32)) = 3 steps
  q = registry.load("paper").ppo
  assert train.first_eval_step(q, 0, q.num_timesteps, q.num_evals) == 19_660_800


def test_cpu_notice_for_a_long_budget_only():
  """The paper's 196.6 M env steps at 1331 env steps/s: 147,700 s, 1 day 17 h."""
  paper = registry.load("paper").ppo.num_timesteps
  lines = train.cpu_notice(paper, "cpu")
  assert len(lines) == 2 and all(line.startswith("warning: ") for line in lines)
  assert "no GPU found" in lines[0] and "196.6M env steps" in lines[0] and "1d17h" in lines[0]
  assert train.CPU_PPO_SOURCE in lines[0] and "make train EXP=smoke" in lines[1]
  assert train.cpu_notice(paper, "gpu") == []
  assert train.cpu_notice(registry.load("smoke").ppo.num_timesteps, "cpu") == []


class _Config:
  """jax.config's update, recorded."""

  def __init__(self):
    self.values = {}

  def update(self, key, value):
    self.values[key] = value


def test_xla_cache_in_the_per_user_folder_warm_or_cold(tmp_path, monkeypatch):
  monkeypatch.setenv(caches.ROOT_ENV, str(tmp_path / "c"))
  fake_jax = types.SimpleNamespace(config=_Config())
  assert caches.enable_xla(fake_jax, "cpu").path is None and fake_jax.config.values == {}
  cold = caches.enable_xla(fake_jax, "gpu")
  assert fake_jax.config.values == {"jax_compilation_cache_dir": str(tmp_path / "c" / "xla"),
                                    "jax_persistent_cache_min_compile_time_secs": 1.0}
  assert cold.entries_before == 0 and "cold (empty)" in cold.describe()
  (tmp_path / "c" / "xla").mkdir(parents=True)
  for name in ("jit_a-cache", "jit_a-atime", "jit_b-cache"):
    (tmp_path / "c" / "xla" / name).write_text("x")
  warm = caches.enable_xla(fake_jax, "gpu")
  assert warm.describe() == f"XLA {tmp_path / 'c' / 'xla'} warm (3 entries)"
  line = caches.line([warm, caches.Cache("Warp", None, None, "not installed")])
  assert line == f"caches: XLA {tmp_path / 'c' / 'xla'} warm (3 entries); Warp not installed"


def test_cache_root_defaults(monkeypatch, tmp_path):
  monkeypatch.delenv(caches.ROOT_ENV, raising=False)
  monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
  assert caches.root() == tmp_path / "detumble_jax"
  monkeypatch.delenv("XDG_CACHE_HOME")
  monkeypatch.setenv("HOME", str(tmp_path / "home"))
  assert caches.root() == tmp_path / "home" / ".cache" / "detumble_jax"


def test_warp_configuration_is_a_no_op_without_warp(monkeypatch):
  monkeypatch.setitem(sys.modules, "warp", None)  # `import warp` raises ImportError
  monkeypatch.setattr(caches, "_warp", [])
  found = caches.configure_warp(verbose=False)
  assert found.path is None and found.describe() == "Warp not installed"


def test_warp_kernel_cache_and_quiet_set_before_it_initialises(tmp_path, monkeypatch):
  """A stand-in warp module: its config gets the cache folder (per Warp version) and quiet;
  the folder is counted once, by the first call."""
  monkeypatch.setenv(caches.ROOT_ENV, str(tmp_path))
  fake = types.ModuleType("warp")
  fake.config = types.SimpleNamespace(version="1.19.1", kernel_cache_dir=None, quiet=False)
  monkeypatch.setitem(sys.modules, "warp", fake)
  monkeypatch.setattr(caches, "_warp", [])
  (tmp_path / "warp" / "1.19.1" / "wp_module_a").mkdir(parents=True)
  found = caches.configure_warp(verbose=False)
  assert fake.config.kernel_cache_dir == str(tmp_path / "warp" / "1.19.1")
  assert fake.config.quiet is True and found.entries_before == 1
  (tmp_path / "warp" / "1.19.1" / "wp_module_b").mkdir()  # compiled after the start
  assert caches.configure_warp() == found and fake.config.quiet is True  # None: left as set
  assert caches.configure_warp(verbose=True).entries_before == 1 and fake.config.quiet is False
