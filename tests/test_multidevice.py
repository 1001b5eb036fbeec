"""Several devices and several processes on one CPU machine: Brax's sharded PPO, the
distributed start, process 0 alone writing the run, resume, and refusals before compiling.

The jobs run in the background from the session's start, in two chains (conftest's
two_devices_chain and two_processes_chain); these tests read what they left, and run last.
Two CPU devices in one process come from XLA_FLAGS --xla_force_host_platform_device_count=2;
two processes each have one CPU device, a coordinator on a free 127.0.0.1 port and Gloo
collectives (jax 0.9's CPU default).

What "equal to one process" can mean. Brax gives every device its own key for each epoch
(jax.random.split(epoch_key, local_devices)) and its own share of the envs, whose actions
and minibatch permutations it samples with that key, and averages the gradients over the
devices: the trained parameters of a 2-device run cannot equal a 1-device run's with the
same seed. What must hold, and is asserted: the same run directory (files, config, metrics
rows and their fields, checkpoint steps, the parameter tree's layout, checkpoint metadata),
a checkpoint that loads into the NumPy policy and replays in C MuJoCo, a checkpoint that
resumes under another device layout, and an evaluation that is the same number for number:
each evaluation runs on one device with a fixed key, so a resumed checkpoint gives the row
written for it before (by the 1-device run on two devices, by the straight run on two
processes).
"""

import json

import numpy as np
import pytest

from detumble_jax import checkpoints, distributed, experiment, replay, train

TIMING = ("eval/epoch_eval_time", "eval/sps", "eval/walltime")  # wall-clock, not results
HANDSHAKE = {"jit__identity_fn", "jit__psum"}  # distributed.initialize's sync, the plan's broadcast


# --- helpers -------------------------------------------------------------------------------
def rows(run):
  return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def row_keys(run) -> list:
  return [(r["source"], r["env_steps"]) for r in rows(run)]


def evaluation(row) -> dict:
  """A metrics row's evaluation results (its eval/ fields but the timings)."""
  return {k: v for k, v in row.items() if k.startswith("eval/") and k not in TIMING}


def outputs(run) -> list:
  """The names in a run directory but its TensorBoard event files (named by time and host)."""
  return sorted(p.name for p in run.iterdir() if not p.name.startswith("events.out.tfevents"))


def event_files(run) -> list:
  return sorted(run.glob("events.out.tfevents.*"))


def layout(tree) -> dict:
  """{key path: (shape, dtype)} of a params tree."""
  return {path: (v.shape, v.dtype) for path, v in distributed.flatten(tree).items()}


def shard_folders(run) -> set:
  """The ocdbt.process_* folders of every checkpoint of a run: which processes wrote arrays."""
  return {p.name for p in (run / "checkpoints").glob("*/params/ocdbt.process_*")}


def one_line(stderr: str) -> str:
  lines = stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), stderr[-2000:]
  return lines[0]


def assert_succeeded(runs):
  for r in runs:
    why = "killed at its deadline" if r.timed_out else f"exit code {r.returncode}"
    assert r.returncode == 0, f"pid {r.pid}: {why}\n{r.stderr[-3000:]}"


def assert_same_run_layout(run, reference):
  """The files, config, rows, checkpoints and parameter layout that `reference` has."""
  assert outputs(run) == outputs(reference)
  assert checkpoints.read_config(run) == checkpoints.read_config(reference)
  assert row_keys(run) == row_keys(reference)
  for got, want in zip(rows(run), rows(reference)):
    assert sorted(evaluation(got)) == sorted(evaluation(want)), got["env_steps"]
    if "training/sps" in got and "training/sps" in want:  # neither made up at a resume's start
      assert sorted(got) == sorted(want), got["env_steps"]
  assert checkpoints.steps(run) == checkpoints.steps(reference)
  step, tree, meta = checkpoints.latest(run)
  ref_step, ref_tree, ref_meta = checkpoints.latest(reference)
  assert step == ref_step and layout(tree) == layout(ref_tree)
  assert checkpoints.is_finite(tree)
  assert sorted(meta) == sorted(ref_meta)
  for key in ("env_steps", "num_timesteps", "curriculum_level"):
    assert meta[key] == ref_meta[key], key
  assert len(checkpoints.steps(run / checkpoints.BEST_DIR)) == 1


def assert_replays(run):
  """The newest checkpoint as the NumPy policy drives a C MuJoCo episode to its end."""
  pol = checkpoints.load_policy(run)
  cfg = experiment.from_dict(checkpoints.read_config(run)).env
  rp = replay.Replayer(cfg)
  rng = np.random.default_rng(0)
  ep = replay.run_episode(rp, rp.draw(rng.random(13)), pol, rng.normal(size=(21, 6)), steps=20)
  assert ep["steps"] == 20 and not ep["unstable"].any()
  assert np.all(np.isfinite(ep["reward"]))


# --- the jobs ----------------------------------------------------------------------------
def test_two_devices_refuse_a_split_that_does_not_divide(two_devices_refusal):
  """ppo.batch_size=3 on 2 devices: one error line, exit 2, nothing written, nothing compiled
  (the compile cache, which keeps every program, stays empty)."""
  ran, out_made, compiled = two_devices_refusal
  assert ran.returncode == 2
  assert one_line(ran.stderr) == (
      "error: ppo.batch_size=3 does not divide by the 2 devices that Brax's PPO splits it "
      "over (1 process x 2 local devices); use a multiple of 2")
  assert not out_made and compiled == []


def test_process_0_refusal_stops_every_process(process_0_refusal):
  """ppo.num_envs=3 on 2 processes: process 0 refuses in one line, process 1 stops with it
  (no hang), both exit 2; no run directory, and nothing compiled but the handshake."""
  runs, cwds, compiled = process_0_refusal
  assert [r.returncode for r in runs] == [2, 2]
  assert one_line(runs[0].stderr) == (
      "error: ppo.num_envs=3 does not divide by the 2 devices that Brax's PPO splits it "
      "over (2 processes x 1 local device); use a multiple of 2")
  assert one_line(runs[1].stderr) == (
      "error: process 1 of 2: process 0 refused the run (its error line says why)")
  assert all(list(cwd.iterdir()) == [] for cwd in cwds)
  assert set(compiled) <= HANDSHAKE


def test_two_processes_resume_a_one_process_run_and_process_0_alone_writes(
    two_processes_resumed_run, smoke_run):
  """The one-process smoke run, killed after its first checkpoint, resumed by two processes
  (settings from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID) with its 4+4
  envs: process 0 alone reads and writes the run, evaluates that checkpoint into the row the
  one-process run wrote for it, leaves the directory that run left and releases its lock;
  process 1, in a folder it cannot write to, got all it trained on from process 0 (its
  --resume path does not exist), writes nothing, and Orbax holds no arrays of its."""
  runs, cwds = two_processes_resumed_run
  assert_succeeded(runs)
  out0, out1 = (r.stdout.splitlines() for r in runs)
  assert "devices: 2 (2 processes x 1 local device), 4 envs each" in out0
  assert out0[-1] == "run directory: resumed"
  assert out1[-1] == "process 1 of 2: trained; process 0 wrote the run"
  assert list(cwds[1].iterdir()) == []
  run = cwds[0] / "resumed"
  assert not (run / ".lock").exists()
  assert_same_run_layout(run, smoke_run)
  first, last = rows(run)
  ref_first, _ = rows(smoke_run)
  assert evaluation(first) == evaluation(ref_first)  # the same checkpoint, the same numbers
  assert evaluation(last) != evaluation(ref_first)
  assert shard_folders(run) == {"ocdbt.process_0"}
  assert len(event_files(run)) == 2  # the copied run's, and the resume's
  assert_replays(run)


def test_two_devices_resume_a_one_device_run_and_write_what_it_writes(two_devices_resumed_run,
                                                                      smoke_run):
  """The 1-device smoke run, killed after its first checkpoint, resumed with its 4+4 envs on
  two devices: it evaluates that checkpoint into the row the 1-device run wrote for it, trains
  the second epoch over both devices and leaves the directory that the 1-device run left."""
  ran, run = two_devices_resumed_run
  assert_succeeded([ran])
  assert "devices: 2 (1 process x 2 local devices), 4 envs each" in ran.stdout.splitlines()
  assert_same_run_layout(run, smoke_run)
  first, last = rows(run)
  ref_first, _ = rows(smoke_run)
  assert evaluation(first) == evaluation(ref_first)  # the same checkpoint, the same numbers
  assert evaluation(last) != evaluation(ref_first)
  assert len(event_files(run)) == 2  # the copied run's, and the resume's
  assert_replays(run)


# --- the settings, without a job ------------------------------------------------------------
def test_distributed_settings_come_from_flags_over_jax_variables():
  env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4",
         "JAX_PROCESS_ID": "3"}
  assert distributed.settings(environ={}) is None  # none set: one process, no coordinator
  assert distributed.settings(environ=env) == ("10.0.0.1:1234", 4, 3)
  assert distributed.settings("h:9", 2, 0, environ=env) == ("h:9", 2, 0)
  assert distributed.settings(process_id=1, environ={}) == (None, None, 1)  # JAX finds the rest


@pytest.mark.parametrize("argv, env, message", [
    (["--coordinator", "10.0.0.1"], {}, "coordinator '10.0.0.1' is not HOST:PORT"),
    (["--coordinator", "h:99999"], {}, "is not HOST:PORT"),
    (["--num-processes", "0"], {}, "the number of processes must be at least 1, not 0"),
    (["--num-processes", "2", "--process-id", "2"], {}, "process id 2 is not below"),
    (["--process-id", "-1"], {}, "a process id must be 0 or more"),
    ([], {"JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES='two' is not an integer"),
    (["--num-processes", "x"], {}, "--num-processes: invalid int value"),
])
def test_bad_distributed_settings_are_one_line_before_jax_connects(argv, env, message, tmp_path,
                                                                   capsys, monkeypatch):
  for name, value in env.items():
    monkeypatch.setenv(name, value)
  out = tmp_path / "run"
  assert train.main(["--exp", "smoke", "--out", str(out), "--quiet", *argv]) == 2
  assert message in one_line(capsys.readouterr().err)
  assert not out.exists()


def test_a_plan_survives_its_byte_form():
  """flatten/unflatten, as the plan's parameters travel (npz of the leaves, keys in JSON)."""
  tree = {"normalizer": {"mean": np.arange(3.0, dtype=np.float32), "count_hi": np.uint32(7)},
          "policy": {"params": {"hidden_0": {"kernel": np.ones((2, 3), np.float32)}}}}
  back = distributed.unflatten(distributed.flatten(tree))
  assert layout(back) == layout(tree)
  assert all(np.array_equal(a, b) for a, b in zip(distributed.flatten(back).values(),
                                                  distributed.flatten(tree).values()))
