"""The cases of docs/reliability.md: no command destroys a run, hangs silently, leaves a
directory that blocks recovery, or prints a traceback for what it can name.

Each test is one case of the table there (its number in the test's name's docstring). The
commands that must be stopped by a signal, or that wait for a coordinator, run as
subprocesses with short deadlines; none of them trains (a signal is sent during the
startup or the compile, before the first checkpoint).
"""

import contextlib
import hashlib
import io
import json
import os
import pathlib
import select
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments import registry
from detumble_jax import checkpoints, cli, eval as eval_lib, experiment, export, train

# the commands run as subprocesses (fork then exec) while JAX runs in this process: JAX's
# warning about fork and threads concerns code that runs in the child without exec
pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")
ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "paper"
# s: a command that should stop at once (one line) or be refused before its work; a
# generous bound on this 2-core machine, where a command's imports alone take 3-8 s
PROMPT_S = 60
EVAL_SHORT = ["--episodes", "1", "--steps", "5", "--workers", "1"]


# --- helpers -------------------------------------------------------------------------------
def env() -> dict:
  """A subprocess's environment: the CPU, the repository importable, and no persistent
  compile cache (the session's would let a training finish before the signal meant for its
  compile)."""
  path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
  cache = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
  return {**{k: v for k, v in os.environ.items() if k not in cache},
          "JAX_PLATFORMS": "cpu", "PYTHONPATH": path}


def start(module, *argv) -> subprocess.Popen:
  """`python -m module argv` in the repository, its output piped (text). SIGINT reaches it
  even where pytest runs as a shell's background job (which ignores SIGINT, and the command,
  as Python does, keeps a SIGINT that it finds ignored)."""
  return subprocess.Popen([sys.executable, "-m", module, *map(str, argv)], cwd=ROOT, env=env(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def finish(proc, timeout=PROMPT_S) -> tuple:
  """(exit code, stdout, stderr) of a started command; it is killed (and the test fails)
  if it runs past timeout."""
  try:
    out, err = proc.communicate(timeout=timeout)
  except subprocess.TimeoutExpired:
    proc.kill()
    out, err = proc.communicate()
    pytest.fail(f"still running after {timeout} s; stdout {out[-1000:]!r} stderr {err[-2000:]!r}")
  return proc.returncode, out, err


def wait_for_line(proc, text, timeout=PROMPT_S, required=True) -> str:
  """Reads proc's stdout until a line containing text (the test fails after timeout, and
  when the command ends first, unless not required); the lines read so far."""
  seen, t0, fd = b"", time.monotonic(), proc.stdout.fileno()
  while time.monotonic() - t0 < timeout:  # the pipe's own bytes: no buffer hides a line
    ready, _, _ = select.select([fd], [], [], max(0.0, t0 + timeout - time.monotonic()))
    chunk = os.read(fd, 65536) if ready else b""
    if not chunk:
      break
    seen += chunk
    if text.encode() in seen:
      return seen.decode(errors="replace")
  if not required:
    return seen.decode(errors="replace")
  proc.kill()
  pytest.fail(f"no line with {text!r} within {timeout} s: {seen[-2000:]!r} "
              f"{proc.stderr.read()[-2000:]!r}")
  return ""


def only_line(err, start_text) -> str:
  """The one line of err, which starts with start_text (no traceback, no other line)."""
  lines = err.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith(start_text), err[-3000:]
  return lines[0]


def md5(path) -> str:
  return hashlib.md5(pathlib.Path(path).read_bytes()).hexdigest()


def tree_md5(path) -> dict:
  """md5 of every file under path, by relative name."""
  path = pathlib.Path(path)
  return {str(p.relative_to(path)): md5(p) for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def shipped_config() -> str:
  """The shipped run's config as saved today (every group present: no migration line)."""
  with contextlib.redirect_stderr(io.StringIO()):  # the migration's line, once
    return experiment.to_json(experiment.from_dict(checkpoints.read_config(SHIPPED)))


@pytest.fixture
def run_copy(tmp_path, shipped_config) -> pathlib.Path:
  """A run directory: the shipped policy's checkpoint and its config, in tmp_path/run."""
  run = tmp_path / "run"
  shutil.copytree(SHIPPED / "checkpoints", run / "checkpoints")
  (run / "config.json").write_text(shipped_config)
  shutil.copy(SHIPPED / "metrics.jsonl", run / "metrics.jsonl")
  return run


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


# --- 1: data loss ----------------------------------------------------------------------------
@pytest.mark.parametrize("target, force", [
    ("config.json", False), ("config", False),  # the sidecar of RUN/config: RUN/config.json
    ("metrics.jsonl", False), ("checkpoints/p.npz", False), ("best/config.json", False),
    ("config.json", True),
])
def test_export_never_writes_a_runs_own_files(target, force, run_copy, capsys):
  """Case 1.1: export --out RUN/config.json overwrote the run's config (exit 0)."""
  (run_copy / "best").mkdir()
  (run_copy / "best" / "config.json").write_text((run_copy / "config.json").read_text())
  before = tree_md5(run_copy)
  argv = ["--checkpoint", run_copy, "--format", "npz", "--out", run_copy / target,
          "--check-steps", "0"] + (["--force"] if force else [])
  assert export.main([str(a) for a in argv]) == 2
  assert "belongs to run" in only_line(capsys.readouterr().err, "error: ")
  assert tree_md5(run_copy) == before


def test_export_refuses_an_existing_file_unless_forced(run_copy, tmp_path, capsys):
  """Case 1.2: export wrote over any existing file."""
  out = tmp_path / "policy.npz"
  out.write_text("mine")
  argv = ["--checkpoint", str(run_copy), "--format", "npz", "--out", str(out), "--check-steps", "0"]
  assert export.main(argv) == 2
  assert "exists (--force writes over it)" in only_line(capsys.readouterr().err, "error: ")
  assert out.read_text() == "mine" and not export.sidecar_path(out).exists()
  assert export.main(argv + ["--force"]) == 0
  assert export.load_npz_policy(out)(np.zeros(66)).shape == (20,)


def test_export_out_directory_is_one_line_naming_it(run_copy, tmp_path, capsys):
  """Case 7.2: export --out DIR named its temporary file (.DIR.tmp)."""
  argv = ["--checkpoint", str(run_copy), "--format", "npz", "--out", str(tmp_path), "--check-steps", "0"]
  assert export.main(argv) == 2
  line = only_line(capsys.readouterr().err, "error: ")
  assert f"--out {tmp_path} is a directory" in line and ".tmp" not in line


# --- 2: hangs --------------------------------------------------------------------------------
def test_coordinator_that_does_not_answer_is_one_line_after_the_stated_wait():
  """Case 2.1: process 1 without a peer printed nothing for 300 s, then a C++ abort."""
  address = f"127.0.0.1:{free_port()}"
  t0 = time.monotonic()
  rc, out, err = finish(start("detumble_jax.train", "--exp", "smoke", "--coordinator", address,
                              "--num-processes", 2, "--process-id", 1,
                              "--coordinator-timeout", 2))
  assert rc == 2 and time.monotonic() - t0 < PROMPT_S
  assert f"connecting to the coordinator at {address}" in out
  line = only_line(err, "error: process 1 of 2: ")
  assert f"the coordinator at {address} did not answer within 2 s" in line


def test_coordinator_host_that_does_not_resolve_is_one_line():
  """Case 2.2: an unresolvable coordinator host was silent for minutes."""
  rc, _, err = finish(start("detumble_jax.train", "--exp", "smoke", "--coordinator",
                            "no-such-host.invalid:1234", "--num-processes", 2, "--process-id", 1))
  assert rc == 2 and "does not resolve" in only_line(err, "error: coordinator ")


def test_interrupt_stops_a_process_blocked_in_the_coordinator_wait():
  """Case 2.3: an interrupt must always stop the command: here the main thread is blocked
  in C++ (jax.distributed's connect), where Python runs no signal handler."""
  proc = start("detumble_jax.train", "--exp", "smoke", "--coordinator", f"127.0.0.1:{free_port()}",
               "--num-processes", 2, "--process-id", 1)  # waits 60 s, the default
  wait_for_line(proc, "connecting to the coordinator", timeout=15, required=False)
  time.sleep(1.0)  # inside connect
  t0 = time.monotonic()
  proc.send_signal(signal.SIGINT)
  rc, _, err = finish(proc)
  assert rc == 128 + signal.SIGINT and time.monotonic() - t0 < PROMPT_S
  only_line(err, "interrupted (SIGINT): ")


def test_sigterm_stops_connected_distributed_processes(tmp_path):
  """Case 2.4: JAX's preemption service caught SIGTERM in a distributed run, which ran on.
  Process 1 is stopped first; process 0, whose collectives then fail, stops with one line of
  its own (its peer is gone) or, where the signal comes first, as interrupted."""
  address, out = f"127.0.0.1:{free_port()}", tmp_path / "run"
  procs = [start("detumble_jax.train", "--exp", "smoke", "--out", out, "--coordinator", address,
                 "--num-processes", 2, "--process-id", i) for i in (0, 1)]
  try:
    wait_for_line(procs[0], "tensorboard --logdir")  # both connected; process 0 started the run
    lines = {}  # exit code: the command's own lines
    for proc in reversed(procs):
      proc.send_signal(signal.SIGTERM)
      rc, _, err = finish(proc)
      lines[rc] = [l for l in err.splitlines() if l.startswith(("interrupted (", "error: "))]
      peer_gone = proc is procs[0] and rc == 2
      assert rc == 128 + signal.SIGTERM or peer_gone, err[-2000:]
      start_text = ("error: process 0 of 2: another process of the run stopped" if peer_gone
                    else "interrupted (SIGTERM): ")
      assert len(lines[rc]) == 1 and lines[rc][0].startswith(start_text), err[-2000:]
  finally:
    for proc in procs:
      if proc.poll() is None:
        proc.kill()
  # on a busy machine process 0 may have saved its first checkpoint meanwhile: then the run
  # is kept, and resumable; else nothing is left
  if out.is_dir() and checkpoints.saved_steps(out):
    assert (out / checkpoints.CONFIG_FILE).is_file()
  else:
    assert not out.exists(), sorted(map(str, out.rglob("*")))


def test_a_collective_whose_peer_stopped_is_one_line_of_its_own(monkeypatch):
  """Case 2.4, the other side: process 0's all-reduce failing as process 1 stops was a
  traceback with a request for a bug report."""
  import jax  # pylint: disable=import-outside-toplevel
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  gloo = jax.errors.JaxRuntimeError(  # as XLA:CPU's Gloo said it in that run
      "UNKNOWN: Gloo all-reduce failed: [external/gloo/gloo/transport/tcp/pair.cc:538] Read "
      "error [127.0.0.1]:52642: Connection reset by peer")
  assert distributed.peer_lost(gloo) is None  # one process: no peer to lose
  monkeypatch.setattr(distributed, "process_count", lambda: 2)
  monkeypatch.setattr(distributed, "process_index", lambda: 0)
  lost = distributed.peer_lost(gloo)
  assert isinstance(lost, distributed.PeerLost) and cli.is_named(lost)
  assert str(lost).startswith("process 0 of 2: another process of the run stopped")
  assert distributed.peer_lost(jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory")) is None
  assert distributed.peer_lost(ValueError("Gloo")) is None


# --- 3: unbounded sizes ----------------------------------------------------------------------
def test_export_check_steps_beyond_memory_is_refused_before_writing(run_copy, tmp_path, capsys):
  """Case 3.1: export --check-steps 100000000 grew to 22.8 GB and was killed."""
  out = tmp_path / "p.npz"
  argv = ["--checkpoint", str(run_copy), "--format", "npz", "--out", str(out),
          "--check-steps", "100000000"]
  assert export.main(argv) == 2
  line = only_line(capsys.readouterr().err, "error: --check-steps 100000000 needs about ")
  assert "bytes per policy step" in line and "available" in line and not out.exists()


@pytest.mark.parametrize("argv", [["--steps", "1000000000"], ["--episodes", "1000000000"]],
                         ids=["steps", "episodes"])
def test_eval_sizes_beyond_memory_are_refused_before_the_work(argv, run_copy, tmp_path, capsys):
  """Cases 3.2 and 3.3: eval --steps 1e9 ended in a MemoryError traceback, eval --episodes
  1e9 ran without a line."""
  out = tmp_path / "out"
  t0 = time.monotonic()
  assert eval_lib.main(["--checkpoint", str(run_copy), *argv, "--workers", "1", "--out", str(out)]) == 2
  assert time.monotonic() - t0 < PROMPT_S
  assert "needs about" in only_line(capsys.readouterr().err, "error: --episodes ")
  assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_eval_shows_progress_where_stderr_is_no_terminal(run_copy, tmp_path, monkeypatch, capsys):
  """Case 3.4: without a terminal (a log file) eval printed no progress at all."""
  from detumble_jax import cli  # pylint: disable=import-outside-toplevel
  monkeypatch.setattr(cli, "PROGRESS_S", 0.0)  # a line at every update
  argv = ["--checkpoint", str(run_copy), "--policy", "zero", "--episodes", "2", "--steps", "3",
          "--workers", "1", "--out", str(tmp_path / "out")]
  assert eval_lib.main(argv) == 0
  err = capsys.readouterr().err
  assert "episodes 2/2 (100%)" in err, err


# --- 4: leftover state -----------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_train_interrupted_before_its_first_checkpoint_leaves_nothing(sig, tmp_path):
  """Cases 4.1 and 6.2: SIGTERM before the first checkpoint left config.json, an empty
  checkpoints/ and a stale lock that neither --out nor --resume took; Ctrl-C during the XLA
  compile printed a 60-line KeyboardInterrupt traceback."""
  out = tmp_path / "run"
  proc = start("detumble_jax.train", "--exp", "smoke", "--out", out)
  wait_for_line(proc, "devices:")  # the line before ppo.train: tracing and compiling follow
  time.sleep(2.0)
  proc.send_signal(sig)
  rc, stdout, err = finish(proc)
  assert rc == 128 + sig, (stdout, err[-3000:])
  line = only_line(err, f"interrupted ({signal.Signals(sig).name}): ")
  assert "no checkpoint had been saved" in line and "the same command starts the run again" in line
  assert not out.exists()


def test_resume_of_a_run_stopped_before_its_first_checkpoint_starts_it_from_zero(
    tmp_path, monkeypatch, capsys):
  """Case 4.2: a run killed (SIGKILL) before its first checkpoint: --resume refused it as
  having no checkpoint, and --out as not empty."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  run = tmp_path / "run"
  (run / "checkpoints").mkdir(parents=True)
  (run / "config.json").write_text(experiment.to_json(registry.load("smoke")))
  (run / ".lock").write_text(f"{2 ** 22 + 12345} {socket.gethostname()}\n")  # a gone owner
  calls = []
  monkeypatch.setattr(ppo, "train", lambda **kwargs: calls.append(kwargs))
  assert train.main(["--resume", str(run), "--quiet"]) == 0
  (kwargs,) = calls
  assert kwargs["num_timesteps"] == registry.load("smoke").ppo.num_timesteps
  assert kwargs["restore_params"] is None
  assert "starting it from env step 0" in capsys.readouterr().err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_eval_interrupted_leaves_no_results_and_no_staging(sig, run_copy, tmp_path):
  """Cases 4.3 and 6.3: SIGTERM during eval left a hidden .OUT.partial-* directory; Ctrl-C
  printed a traceback."""
  out = tmp_path / "out"
  proc = start("detumble_jax.eval", "--checkpoint", run_copy, "--policy", "zero",
               "--episodes", 100000, "--steps", 750, "--workers", 1, "--out", out)
  t0 = time.monotonic()
  while not list(tmp_path.glob(".out.partial-*")) and time.monotonic() - t0 < PROMPT_S:
    time.sleep(0.2)
  time.sleep(1.0)  # into the episodes
  proc.send_signal(sig)
  rc, _, err = finish(proc)
  assert rc == 128 + sig
  assert "no results were written" in only_line(err, f"interrupted ({signal.Signals(sig).name}): ")
  assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_eval_sweeps_the_staging_directory_of_a_killed_eval(run_copy, tmp_path, capsys):
  """Case 4.4: nothing removed the staging directory that a killed eval left."""
  stale = tmp_path / ".out.partial-abc123"
  stale.mkdir()
  (stale / "episodes.npz").write_text("partial")
  out = tmp_path / "out"
  argv = ["--checkpoint", str(run_copy), "--policy", "zero", *EVAL_SHORT, "--out", str(out)]
  assert eval_lib.main(argv) == 0
  assert f"removed {stale}" in capsys.readouterr().err
  assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "run"]


# --- 5: silent wrong behaviour ---------------------------------------------------------------
def test_a_saved_config_missing_a_group_is_refused(run_copy, tmp_path, capsys):
  """Case 5.1: a config.json without env.timing was filled with today's defaults: a 20-step
  run was evaluated as 750-step episodes."""
  saved = json.loads((run_copy / "config.json").read_text())
  del saved["env"]["timing"]
  (run_copy / "config.json").write_text(json.dumps(saved))
  out = tmp_path / "out"
  assert eval_lib.main(["--checkpoint", str(run_copy), *EVAL_SHORT, "--out", str(out)]) == 2
  line = only_line(capsys.readouterr().err, "error: ")
  assert f"{run_copy / 'config.json'} has no env.timing group" in line and not out.exists()


def test_a_saved_config_missing_a_migrated_group_is_migrated_with_one_line(monkeypatch, capsys):
  """Case 5.2: the groups added later (env.sensing, env.actuation) were filled in silently;
  they are the documented migration (experiment.LEGACY_GROUPS), said in one line."""
  saved = json.loads(experiment.to_json(registry.load("paper")))
  for group in ("sensing", "actuation"):
    del saved["env"][group]
  monkeypatch.setattr(experiment, "_noted", set(), raising=False)  # no line printed before
  cfg = experiment.from_dict(saved)
  assert cfg.env.sensing.to_dict() == registry.load("paper").env.sensing.to_dict()
  line = only_line(capsys.readouterr().err, "note: ")
  assert "predates env.actuation, env.sensing" in line and "exact sensors" in line
  experiment.from_dict(saved)  # once per process and source
  assert capsys.readouterr().err == ""


# --- 6: tracebacks instead of one line -------------------------------------------------------
def _npz_variants(good: dict) -> dict:
  last = int(good["n_layers"]) - 1
  return {
      "wrong sizes": {**good, "kernel_1": good["kernel_1"][:10]},
      "wrong names": {("obs_mean" if k == "mean" else k): v for k, v in good.items()},
      "missing array": {k: v for k, v in good.items() if k != "bias_2"},
      "unknown activation": {**good, "activation": np.str_("mish")},
      "wrong action size": {**good, f"kernel_{last}": good[f"kernel_{last}"][:, :15],
                            f"bias_{last}": good[f"bias_{last}"][:15]},
  }


@pytest.mark.parametrize("case", ["wrong sizes", "wrong names", "missing array",
                                  "unknown activation", "wrong action size", "truncated",
                                  "not an npz"])
def test_an_exported_npz_that_does_not_fit_is_one_line(case, run_copy, tmp_path, capsys):
  """Cases 6.1 and 7.1: an exported policy that loads but does not fit printed a traceback;
  a file that is no npz gave a line naming no file."""
  good_path = tmp_path / "good.npz"
  mlp, cfg = export.load_checkpoint(run_copy)
  export.write_export(mlp, cfg, run_copy, "npz", good_path)
  bad = tmp_path / "bad.npz"
  if case == "truncated":
    bad.write_bytes(good_path.read_bytes()[: good_path.stat().st_size // 2])
  elif case == "not an npz":
    bad.write_text("not an archive")
  else:
    with np.load(good_path) as z:
      good = {k: z[k] for k in z.files}
    np.savez(bad, **_npz_variants(good)[case])
  out = tmp_path / "out"
  argv = ["--checkpoint", str(run_copy), "--policy", f"npz:{bad}", *EVAL_SHORT, "--out", str(out)]
  assert eval_lib.main(argv) == 2
  assert str(bad) in only_line(capsys.readouterr().err, "error: ")
  assert not out.exists()


@pytest.mark.parametrize("case", ["wrong tensor names", "wrong action size"])
def test_an_exported_onnx_that_does_not_fit_is_one_line(case, run_copy, tmp_path, capsys):
  """Case 6.1, ONNX: a graph with other tensor names or another output size."""
  onnx = pytest.importorskip("onnx")
  pytest.importorskip("onnxruntime")
  from onnx import helper  # pylint: disable=import-outside-toplevel
  inp, outp, width = ("x", "y", 20) if case == "wrong tensor names" else ("obs", "action", 15)
  graph = helper.make_graph(
      [helper.make_node("Slice", [inp, "s0", "s1", "ax"], [outp])], "g",
      [helper.make_tensor_value_info(inp, onnx.TensorProto.FLOAT, ["batch", 66])],
      [helper.make_tensor_value_info(outp, onnx.TensorProto.FLOAT, ["batch", width])],
      initializer=[onnx.numpy_helper.from_array(np.array([v], np.int64), n)
                   for n, v in (("s0", 0), ("s1", width), ("ax", 1))])
  model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
  bad = tmp_path / "bad.onnx"
  bad.write_bytes(model.SerializeToString())
  out = tmp_path / "out"
  argv = ["--checkpoint", str(run_copy), "--policy", f"onnx:{bad}", *EVAL_SHORT, "--out", str(out)]
  assert eval_lib.main(argv) == 2
  assert "does not fit the policy's interface" in only_line(capsys.readouterr().err, "error: ")
  assert not out.exists()


FULL_DISK_TRAIN = """
import resource, sys
import numpy as np
from brax.training.agents.ppo import train as ppo
from detumble_jax import checkpoints, train
_, tree, _ = checkpoints.latest(sys.argv[2])
params = checkpoints.tree_to_params(tree)

def fake_train(policy_params_fn, num_timesteps, **kwargs):
  policy_params_fn(0, None, params)
  # the disk is full from here on: no file may grow beyond 16 kB
  resource.setrlimit(resource.RLIMIT_FSIZE, (16384, resource.RLIM_INFINITY))
  policy_params_fn(num_timesteps // 2, None, params)

ppo.train = fake_train
sys.exit(train.main(["--exp", "smoke", "--out", sys.argv[1], "--quiet"]))
"""


def test_train_on_a_full_disk_is_one_line(run_copy, tmp_path):
  """Case 6.4: a full disk at a checkpoint gave 367 lines of Orbax errors. The disk is made
  full by RLIMIT_FSIZE (writes past 16 kB fail, EFBIG) when training has started; ppo.train
  is replaced by its two calls of the checkpoint callback, with the shipped parameters."""
  out = tmp_path / "new"
  proc = subprocess.run([sys.executable, "-c", FULL_DISK_TRAIN, str(out), str(run_copy)],
                        cwd=ROOT, env=env(), capture_output=True, text=True, timeout=300,
                        check=False)
  assert proc.returncode == 2, proc.stderr[-3000:]
  line = only_line(proc.stderr, "error: checkpoint ")
  assert "not saved" in line and "File too large" in line
  assert not out.exists()  # no checkpoint was saved: the new run left nothing


FULL_DISK_EVAL = """
import resource, sys
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.RLIM_INFINITY))
from detumble_jax import eval as eval_lib
sys.exit(eval_lib.main(sys.argv[1:]))
"""


def test_eval_on_a_full_disk_is_one_line(run_copy, tmp_path):
  """Case 6.5: a full disk gave three chained tracebacks in eval."""
  out = tmp_path / "out"
  proc = subprocess.run([sys.executable, "-c", FULL_DISK_EVAL, "--checkpoint", str(run_copy),
                         "--policy", "zero", *EVAL_SHORT, "--out", str(out)], cwd=ROOT,
                        env=env(), capture_output=True, text=True, timeout=300, check=False)
  assert proc.returncode == 2
  assert "File too large: " in only_line(proc.stderr, "error: ")
  assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_the_second_eval_into_one_out_is_refused_before_its_work(run_copy, tmp_path, capsys):
  """Case 6.6: the loser of two evals into one --out failed only after all its work."""
  out = tmp_path / "out"
  first = start("detumble_jax.eval", "--checkpoint", run_copy, "--policy", "zero",
                "--episodes", 100000, "--workers", 1, "--out", out)
  try:
    t0 = time.monotonic()
    while not list(tmp_path.glob(".out.partial-*")) and time.monotonic() - t0 < PROMPT_S:
      time.sleep(0.2)
    t0 = time.monotonic()
    argv = ["--checkpoint", str(run_copy), "--policy", "zero", *EVAL_SHORT, "--out", str(out)]
    assert eval_lib.main(argv) == 2
    assert time.monotonic() - t0 < PROMPT_S
    line = only_line(capsys.readouterr().err, f"error: --out {out} is in use by pid ")
    assert f"it holds {tmp_path / '.out.lock'}" in line
  finally:
    first.kill()
    first.communicate()


def test_a_config_that_is_not_text_is_one_line(run_copy, capsys):
  """Case 6.7: a config.json of binary bytes gave a UnicodeDecodeError traceback in train."""
  (run_copy / "config.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
  assert train.main(["--resume", str(run_copy), "--quiet"]) == 2
  assert "is not UTF-8 text" in only_line(capsys.readouterr().err, "error: ")


def test_a_platform_that_cannot_start_is_one_line(tmp_path):
  """Case 6.8: JAX_PLATFORMS naming a platform this machine lacks gave a RuntimeError
  traceback from jax in train."""
  proc = subprocess.run([sys.executable, "-m", "detumble_jax.train", "--exp", "smoke", "--out",
                         str(tmp_path / "run")], cwd=ROOT, env={**env(), "JAX_PLATFORMS": "tpu"},
                        capture_output=True, text=True, timeout=PROMPT_S, check=False)
  assert proc.returncode == 2
  assert "Unable to initialize backend 'tpu'" in only_line(proc.stderr, "error: JAX cannot start")
  assert not (tmp_path / "run").exists()


def test_the_rule_is_one_mechanism_every_entry_point_runs_under(monkeypatch):
  """The rule is enforced by cli.run_main alone: every command's main() runs under it."""
  import importlib  # pylint: disable=import-outside-toplevel
  from detumble_jax import cli  # pylint: disable=import-outside-toplevel
  seen = []
  monkeypatch.setattr(cli, "run_main", lambda body, argv=None, **kwargs: seen.append(argv) or 0)
  commands = ["detumble_jax.train", "detumble_jax.eval", "detumble_jax.export",
              "detumble_jax.view", *(f"tools.{p.stem}" for p in sorted((ROOT / "tools").glob("*.py"))
                                     if p.stem != "__init__")]
  for i, name in enumerate(commands):
    assert importlib.import_module(name).main([f"--probe-{i}"]) == 0, name
  assert seen == [[f"--probe-{i}"] for i in range(len(commands))]


@pytest.mark.parametrize("module, argv, message", [
    ("detumble_jax.export", ["--format", "npz", "--out", "RUN/config.json"], "belongs to run"),
    ("detumble_jax.eval", ["--episodes", "0"], "--episodes must be >= 1"),
    ("detumble_jax.view", ["--episodes", "0"], "--episodes must be >= 1"),
])
def test_a_commands_own_error_is_one_line_when_run_as_a_module(module, argv, message, run_copy):
  """Case 6.9: a class that a command defines (ExportError, EvalError, ViewError) is named
  where the command runs as `python -m` (its module is __main__ then)."""
  argv = [a.replace("RUN", str(run_copy)) for a in argv]
  proc = subprocess.run([sys.executable, "-m", module, "--checkpoint", str(run_copy), *argv],
                        cwd=ROOT, env=env(), capture_output=True, text=True, timeout=PROMPT_S,
                        check=False)
  assert proc.returncode == 2 and message in only_line(proc.stderr, "error: ")


def test_a_report_line_follows_the_traceback_of_a_bug(run_copy, tmp_path, monkeypatch, capsys):
  """The rule's last part: an error the command cannot name (a bug) prints its traceback and
  a line asking for a report, exit code 1 (not 2)."""
  from detumble_jax import metrics  # pylint: disable=import-outside-toplevel

  def bug(*args, **kwargs):
    raise TypeError("a bug")

  monkeypatch.setattr(metrics, "summarize", bug)
  argv = ["--checkpoint", str(run_copy), "--policy", "zero", *EVAL_SHORT, "--out", str(tmp_path / "o")]
  assert eval_lib.main(argv) == 1
  err = capsys.readouterr().err
  assert "Traceback" in err and "TypeError: a bug" in err
  assert err.strip().splitlines()[-1].startswith("this is a bug in detumble_jax")
  assert not (tmp_path / "o").exists()
