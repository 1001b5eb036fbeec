"""tools.bench's split of PPO's wall: its arithmetic on worked events, and end to end on the
smoke experiment (a profiler trace of Brax's own training program on the CPU)."""

import math
import os
import subprocess
import sys


from tools import bench

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_sweep_adds_busy_time_and_the_idle_time_before_each_op():
  # (start, end) in ns; one run; the third op overlaps the second by 10 ns
  events = [(0, 100, 1), (150, 200, 1), (190, 260, 1), (1000, 1100, 2)]
  wall, busy = bench.sweep(events, ["rollout", "loss", "loss", "normalizer"])
  ns = 1e-9
  assert math.isclose(busy["rollout"], 100 * ns) and math.isclose(wall["rollout"], 100 * ns)
  # b: 50 idle + 50 busy; c: 60 busy beyond b's end
  assert math.isclose(busy["loss"], 110 * ns) and math.isclose(wall["loss"], 160 * ns)
  # the second run starts its own clock: the 740 ns between runs belong to neither
  assert math.isclose(wall["normalizer"], 100 * ns)
  assert math.isclose(sum(wall.values()), (260 + 100) * ns)


def test_unnamed_ops_take_the_piece_around_them_where_it_agrees():
  got = bench.fill_pieces(["rollout", None, "rollout", None, "loss", None])
  assert got == ["rollout", "rollout", "rollout", None, "loss", None]


def test_pieces_by_name_stack_through_transforms():
  assert bench.piece_of("jit(_fun)/while/body/bench_rollout/while/body/dot_general") == "rollout"
  assert bench.piece_of("jit(_fun)/while/body/transpose(jvp(bench_loss))/mul") == "loss"
  assert bench.piece_of("jit(_fun)/while/body/bench_normalizer/add") == "normalizer"
  assert bench.piece_of("jit(_fun)/while/body/while/body/sub") == "update_other"


def test_hlo_opcode_skips_tuple_shapes():
  assert bench.hlo_opcode("(s32[], (f32[2]{0}, f32[])) while(%tuple), condition=%c") == "while"
  assert bench.hlo_opcode("f32[512,256]{1,0} fusion(%dot), kind=kLoop") == "fusion"


def test_named_pieces_are_undone():
  from brax.training import acting  # pylint: disable=import-outside-toplevel
  before = acting.generate_unroll
  with bench.named_pieces():
    assert acting.generate_unroll is not before
  assert acting.generate_unroll is before


def test_a_split_without_a_dumped_program_says_why(tmp_path):
  split = bench.split_from_trace(tmp_path / "trace", tmp_path / "dump", [])
  assert split == {"error": "XLA dumped no program: a program that a compile cache "
                            "($JAX_COMPILATION_CACHE_DIR) holds is loaded, not compiled, so not "
                            "dumped"}


def test_bad_override_is_one_error_line(tmp_path):
  out = subprocess.run([sys.executable, "-m", "tools.bench", "--envs", "--ppo-envs",
                        "--ppo-variant", "run.no_such_key=1", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, check=False)
  assert out.returncode == 2, out.stderr
  assert out.stderr.strip().splitlines() == ["error: unknown config key 'run.no_such_key'"]
  assert not list(tmp_path.iterdir())


def test_split_of_a_cpu_training_step(split_bench):
  (ppo,) = split_bench["backends"]["jax"]["ppo"]
  split = ppo["split"]
  assert "error" not in split, split
  wall = split["wall_s_per_training_step"]
  assert set(wall) == {"rollout", "normalizer", "loss", "update_other", "unattributed"}
  assert wall["rollout"] > 0 and wall["loss"] > 0 and wall["normalizer"] > 0
  assert math.isclose(sum(wall.values()), split["program_wall_s_per_training_step"])
  for piece, busy in split["busy_s_per_training_step"].items():
    assert 0 <= busy <= wall[piece] + 1e-12, piece
  # the program's wall from its first op to its last is inside Brax's timing of the epoch
  assert split["program_wall_s_per_training_step"] <= split["epoch_wall_s_per_training_step"]
  assert split["unattributed_events"] <= split["unnamed_events"] < split["events"]
  assert len(split["training_programs"]) == 1  # the dump holds this run's programs only
  top = split["top_ops"]
  assert top and {piece for piece, _, _, _ in top} <= set(wall)
  assert [s for _, _, s, _ in top] == sorted((s for _, _, s, _ in top), reverse=True)
  assert any(piece == "rollout" for piece, _, _, _ in top)
  ev = split["evaluation"]
  assert ev["s_per_evaluation"] > 0 and ev["evaluations_per_run"] == 2
  assert math.isclose(ev["s_per_training_step"],
                      ev["s_per_evaluation"] * 2 / ev["training_steps_per_run"])
  shares = split["share_of_wall"]
  assert math.isclose(sum(shares.values()), 1.0)
  assert all(v >= 0 for v in shares.values())
