"""Shared, expensive fixtures: one env, and the smoke, KL-probe, signal and multi-device runs
started in the background."""

import os
import pathlib
import pickle
import shutil
import subprocess
import sys
import tempfile
import threading
from typing import NamedTuple, Optional

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One BLAS thread, as detumble_jax.eval sets it for its own process: the episode engine's
# physics threads use the cores, and OpenBLAS threads spin-waiting beside them made the
# policy's float32 products 18 ms a step (test_shipped's 16 episodes: 20 s of CPU, not 3). A
# pytest plugin (jaxtyping's) has loaded numpy before this file, so the limit is set on the
# loaded library; the variables are for the processes that the tests start.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
  os.environ.setdefault(_var, "1")
import threadpoolctl  # pylint: disable=wrong-import-position
_BLAS_LIMIT = threadpoolctl.threadpool_limits(1, user_api="blas")
# The suite is compile-bound (tiny batches, MJX programs): suite_xla's compile options.
import suite_xla  # pylint: disable=wrong-import-position
os.environ["XLA_FLAGS"] = suite_xla.with_flags(os.environ.get("XLA_FLAGS", ""))
# and the flags that train.main adds before its backend starts: XLA reads them once, into
# every compile's options, so without them here the tests that train in this process would
# never find the programs that the background trainings compiled (other cache keys).
from detumble_jax import train as _train  # pylint: disable=wrong-import-position
_train.set_gpu_xla_flags()

import pytest  # pylint: disable=wrong-import-position


CACHE_MIN_COMPILE_S = 0.5
ROOT = pathlib.Path(__file__).parents[1]
# A persistent compile cache private to this test session (CPU programs compile slowly),
# set before anything compiles: JAX decides once, at its first compile, whether a cache is
# in use, and test collection compiles (a fixture would come too late).
XLA_CACHE = pathlib.Path(tempfile.mkdtemp(prefix="detumble-jax-xla-"))
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(XLA_CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(CACHE_MIN_COMPILE_S)
if "jax" in sys.modules:  # imported by a plugin before this file: its config is read already
  sys.modules["jax"].config.update("jax_compilation_cache_dir", str(XLA_CACHE))
  sys.modules["jax"].config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)


@pytest.fixture(scope="session", autouse=True)
def xla_cache() -> pathlib.Path:
  """This session's compile cache, shared with the background chains; removed at the end."""
  yield XLA_CACHE
  shutil.rmtree(XLA_CACHE, ignore_errors=True)


class Ran(NamedTuple):
  """One process of a job, after it ended or was killed at the job's deadline."""
  pid: int
  returncode: int
  stdout: str
  stderr: str
  timed_out: bool


# A job's command runs under this prelude: prctl(PR_SET_PDEATHSIG, SIGKILL) kills it when the
# session's job thread ends (pytest killed or interrupted), it takes its niceness, then it
# becomes the command. As a prelude, not a preexec_fn: that would make subprocess fork a
# process running JAX's threads.
DIE_WITH_PARENT = ("import ctypes, os, sys; ctypes.CDLL(None).prctl(1, 9, 0, 0, 0); "
                   "os.getppid() == int(sys.argv[1]) or sys.exit(1); os.nice(int(sys.argv[2])); "
                   "os.execvp(sys.argv[3], sys.argv[3:])")


def dies_with_parent(argv, nice: int = 0) -> list:
  """argv run at niceness `nice` so that it is killed when the thread that starts it ends
  (Linux)."""
  return [sys.executable, "-c", DIE_WITH_PARENT, str(os.getpid()), str(nice), *argv]


class Jobs:
  """Steps run one after another in a thread of their own. A step launches a job (processes
  started together, with one deadline) and returns what the tests read; its result or
  exception is kept for them. kill() ends the running job and skips the steps not begun.

  The suite is compile-bound and XLA:CPU compiles mostly on one core: these jobs compile
  on the other core while the tests go on, their processes at niceness `nice`. Their
  outputs, and the log jobs.log, are under root.
  """

  def __init__(self, root: pathlib.Path, steps: dict, nice: int = 0):
    self.root, self.steps, self.nice = root, steps, nice
    self.done = {name: threading.Event() for name in steps}
    self.results, self.errors, self.procs, self.stopped = {}, {}, [], False
    self.lock = threading.Lock()  # kill() against launch() starting processes
    threading.Thread(target=self._run, daemon=True).start()

  def _run(self):
    import time  # pylint: disable=import-outside-toplevel
    try:
      with open(self.root / "jobs.log", "w") as log:
        for name, step in self.steps.items():
          if self.stopped:
            break
          t0 = time.monotonic()
          try:
            self.results[name] = step(self)
          except BaseException as e:  # pylint: disable=broad-except
            self.errors[name] = e
          log.write(f"{name}: {time.monotonic() - t0:.1f} s {self.errors.get(name, '')}\n")
          log.flush()
          self.done[name].set()
    finally:
      for event in self.done.values():  # the skipped steps too: their tests fail, not hang
        event.set()

  def wait(self, name: str):
    """Step `name`'s result once it has ended; its exception re-raised."""
    self.done[name].wait()
    if name in self.errors:
      raise self.errors[name]
    assert name in self.results, f"background step {name!r} did not run (the session ended)"
    return self.results[name]

  def launch(self, name: str, commands, timeout_s: Optional[float]) -> list:
    """Runs the (argv, cwd, env) commands together: [Ran] in their order, each killed
    (SIGKILL: JAX's preemption notifier catches SIGTERM) at timeout_s (None: no deadline).
    Their output is in root/name.i.out and .err."""
    import time  # pylint: disable=import-outside-toplevel
    with self.lock:
      if self.stopped:
        raise RuntimeError("the session ended")
      self.procs, files = [], []
      for i, (argv, cwd, env) in enumerate(commands):
        out, err = self.root / f"{name}.{i}.out", self.root / f"{name}.{i}.err"
        with open(out, "w") as o, open(err, "w") as e:
          self.procs.append(subprocess.Popen(dies_with_parent(argv, self.nice), cwd=cwd, env=env,
                                             stdout=o, stderr=e))
        files.append((out, err))
    procs = self.procs
    deadline = float("inf") if timeout_s is None else time.monotonic() + timeout_s
    while (not self.stopped and time.monotonic() < deadline
           and any(p.poll() is None for p in procs)):
      time.sleep(0.5)
    late = [p.poll() is None for p in procs]
    self._kill(procs)
    return [Ran(p.pid, p.returncode, o.read_text(), e.read_text(), t)
            for p, (o, e), t in zip(procs, files, late)]

  @staticmethod
  def _kill(procs):
    for p in procs:
      if p.poll() is None:
        p.kill()
        p.wait()

  def kill(self):
    """Ends the running job and skips the steps not begun."""
    with self.lock:
      self.stopped = True
      self._kill(self.procs)


def succeeded(runs) -> list:
  """runs, once every process exited 0; else RuntimeError with the first failure's stderr."""
  for r in runs:
    if r.returncode != 0:
      why = "killed at its deadline" if r.timed_out else f"exit code {r.returncode}"
      raise RuntimeError(f"pid {r.pid}: {why}\n{r.stderr[-3000:]}")
  return runs


def module_command(argv, cwd, env) -> tuple:
  """(argv, cwd, env) of `python -m argv`."""
  return [sys.executable, "-m", *argv], cwd, env


def python_module(jobs: Jobs, name: str, argv, env: dict) -> None:
  """Runs `python -m argv` in the repository as jobs' job name, without a deadline;
  RuntimeError (its stderr) unless it exits 0."""
  succeeded(jobs.launch(name, [module_command(argv, ROOT, env)], None))


def selected(request, name: str) -> bool:
  """Whether any selected test uses the fixture `name`."""
  return any(name in getattr(item, "fixturenames", ()) for item in request.session.items)


def background(request, tmp_path_factory, name: str, steps: dict, nice: int = 0):
  """For a session fixture (yield from): start_jobs' Jobs of the steps that the selected
  tests need (None when none), killed when the session ends."""
  jobs = start_jobs(request, tmp_path_factory, name, steps, nice)
  yield jobs
  if jobs is not None:
    jobs.kill()


# Niceness of the background processes. The cores are shared by more processes than they
# have throughout; pytest's own process (the tests and the commands they run, at niceness 0)
# has the most work that must run in order, so it keeps a core: Linux shares a core by
# weight, 1024 at niceness 0, 215 at 7, 70 at 12, and the four chain processes that run
# together after the smoke training weigh less than it. What gates work goes first: the
# smoke training (the KL probe and the multi-device jobs wait for it) and the flight smoke
# training (a test exports and replays its checkpoint, about 9 s of pytest's CPU) at
# CHAIN_NICE; the signal training and the bench's split, whose tests only read them, after.
CHAIN_NICE, ONE_STEP_NICE = 7, 12


def one_step_chain(request, tmp_path_factory, step, nice: int = ONE_STEP_NICE):
  """background() of the one step `step`, named as the fixture that reads it, at `nice`."""
  yield from background(request, tmp_path_factory, step.__name__, {step.__name__: step}, nice)


SIGNAL_PARAMS = "params.pkl"  # the signal training's pickled trees, in its chain's root


@pytest.fixture(scope="session", autouse=True)
def signal_chain(request, tmp_path_factory):
  """The `signal` training, started in a subprocess with the session.

  It runs at optimisation level 1 (suite_xla.SIGNAL_LEVEL_FLAG), not the suite's level 0,
  which saves seconds of compile but runs MJX about four times slower. Not started when no
  selected test needs it.
  """
  flags = os.environ.get("XLA_FLAGS", "").replace(suite_xla.OPTIMISATION_FLAG,
                                                  suite_xla.SIGNAL_LEVEL_FLAG)
  env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip())

  def signal_training(jobs):
    params = jobs.root / SIGNAL_PARAMS
    python_module(jobs, "signal", ["tools.signal_check", "--params", str(params)], env)
    with open(params, "rb") as f:
      return pickle.load(f)

  yield from one_step_chain(request, tmp_path_factory, signal_training)


@pytest.fixture(scope="session")
def signal_training(signal_chain) -> list:
  """[(env_steps, params tree)] of the `signal` training, step 0 first."""
  return signal_chain.wait("signal_training")


FLIGHT_SMOKE = "flight_full_smoke"  # every input of the flight variants, smoke's sizes


@pytest.fixture(scope="session", autouse=True)
def flight_smoke_chain(request, tmp_path_factory):
  """`--exp flight_full_smoke` training (history, the filter's estimate, the privileged
  critic, the noise curriculum), started with the session when a selected test needs it."""
  env = dict(os.environ, JAX_PLATFORMS="cpu")

  def flight_smoke_run(jobs):
    run = jobs.root / SMOKE_RUN
    python_module(jobs, "flight_smoke", ["detumble_jax.train", "--exp", FLIGHT_SMOKE, "--out",
                                         str(run), "--quiet"], env)
    return run

  yield from one_step_chain(request, tmp_path_factory, flight_smoke_run, CHAIN_NICE)


@pytest.fixture(scope="session")
def flight_smoke_run(flight_smoke_chain) -> pathlib.Path:
  """The flight_full_smoke run directory."""
  return flight_smoke_chain.wait("flight_smoke_run")


@pytest.fixture(scope="session", autouse=True)
def bench_chain(request, tmp_path_factory):
  """`python -m tools.bench --split` on the smoke experiment (8 envs, 3 epochs), started with
  the session when a selected test needs it. Its training program (one training step an
  epoch) is its own, so compiled and dumped; its evaluation is the smoke run's, from the
  session's cache once that run has compiled it."""
  env = dict(os.environ, JAX_PLATFORMS="cpu")

  def split_bench(jobs):
    import json  # pylint: disable=import-outside-toplevel
    out = jobs.root / "bench"
    python_module(jobs, "bench", ["tools.bench", "--exp", "smoke", "--envs", "--ppo-envs", "8",
                                  "--ppo-iterations", "3", "--split", "--out", str(out),
                                  "--tag", "split"], env)
    (path,) = out.glob("*-split.json")
    return json.loads(path.read_text())

  yield from one_step_chain(request, tmp_path_factory, split_bench)


@pytest.fixture(scope="session")
def split_bench(bench_chain) -> dict:
  """The JSON that `tools.bench --split` wrote."""
  return bench_chain.wait("split_bench")


SMOKE_RUN, KL_PROBE_JSON = "run", "kl.json"  # the smoke chain's outputs, in its root
KL_PROBE_VARIANTS = ("2:1e-6", "2:1e-2")  # minibatches:learning rate, a slow and a fast one


@pytest.fixture(scope="session", autouse=True)
def smoke_chain(request, tmp_path_factory, xla_cache):
  """`--exp smoke` training, then the KL probe from it, started with the session.

  They share this session's compile cache, so the tests that load or resume the smoke
  run find its evaluation program compiled. Not started when no selected test needs them.
  """
  env = dict(os.environ, JAX_PLATFORMS="cpu")

  def smoke_run(jobs):
    run = jobs.root / SMOKE_RUN
    python_module(jobs, "smoke", ["detumble_jax.train", "--exp", "smoke", "--out", str(run),
                                  "--quiet"], env)
    return run

  def kl_probe_run(jobs):
    run, out = jobs.wait("smoke_run"), jobs.root / KL_PROBE_JSON
    python_module(jobs, "kl_probe", ["tools.kl_probe", "--checkpoint", str(run), "--envs", "8",
                                     "--iterations", "1", "--variant", *KL_PROBE_VARIANTS,
                                     "--out", str(out)], env)
    return out

  assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(xla_cache)  # the jobs inherit it
  yield from background(request, tmp_path_factory, "smoke",
                        {"smoke_run": smoke_run, "kl_probe_run": kl_probe_run}, CHAIN_NICE)


@pytest.fixture(scope="session")
def env():
  """The default DetumbleEnv (full initial-velocity ranges)."""
  import detumble_jax  # pylint: disable=import-outside-toplevel
  return detumble_jax.DetumbleEnv()


def committed(fn):
  """fn with every argument committed to the device, so that jit compiles it once per shape.

  jit compiles again for each new mix of committed and uncommitted arguments: a state made
  eagerly or by another jit, then the state that the step itself returns, would cost two.
  """
  import jax  # pylint: disable=import-outside-toplevel
  device = jax.devices()[0]
  return lambda *args: fn(*jax.device_put(args, device))


@pytest.fixture(scope="session")
def step(env):
  """jit(env.step), compiled once for every test module."""
  import jax  # pylint: disable=import-outside-toplevel
  return committed(jax.jit(env.step))


# XLA:CPU's default level, for the one program that runs long: test_env and test_baseline step
# 8 envs through two 750-step episodes, where level 0's code runs 5.7 times slower (0.080 s
# against 0.014 s a step on a 2-core machine) and level 3 compiles 11 s longer (43 s).
RUNTIME_BOUND = {"xla_backend_optimization_level": 3}


@pytest.fixture(scope="session")
def vstep(env):
  """jit(vmap(env.step)), compiled optimised once per batch size for every test module."""
  import jax  # pylint: disable=import-outside-toplevel
  return committed(jax.jit(jax.vmap(env.step), compiler_options=RUNTIME_BOUND))


@pytest.fixture(scope="session")
def vreset(env):
  """jit(vmap(env.reset))."""
  import jax  # pylint: disable=import-outside-toplevel
  return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="session")
def smoke_run(smoke_chain) -> pathlib.Path:
  """The run directory of `python -m detumble_jax.train --exp smoke` (a few seconds of PPO)."""
  return smoke_chain.wait("smoke_run")


@pytest.fixture(scope="session")
def kl_probe_run(smoke_chain) -> pathlib.Path:
  """The JSON that `python -m tools.kl_probe` wrote for KL_PROBE_VARIANTS on the smoke run."""
  return smoke_chain.wait("kl_probe_run")


# --- several devices, several processes (test_multidevice.py) --------------------------------
TWO_DEVICES_FLAG = "--xla_force_host_platform_device_count=2"
TRAIN_TIMEOUT_S = 1200  # a training job (its processes together), killed beyond it: a hang
REFUSAL_TIMEOUT_S = 180  # a job refused before it trains
SMOKE_TRAIN = ["--exp", "smoke", "--out", "run"]  # relative: in each process's own folder


def free_port() -> int:
  """A TCP port free on 127.0.0.1 now (the coordinator binds it a moment later)."""
  import socket  # pylint: disable=import-outside-toplevel
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def job_env(*xla_flags, **extra) -> dict:
  """A job's environment: this session's (its compile cache included), the CPU, the
  repository importable from any working directory, more XLA flags and `extra`."""
  path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
  flags = " ".join((os.environ.get("XLA_FLAGS", ""),) + xla_flags).strip()
  return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=path, XLA_FLAGS=flags, **extra)


def private_cache(root: pathlib.Path) -> dict:
  """job_env's variables for a compile cache of its own in root/cache that keeps every
  program, so that cache_entries lists what a job compiled."""
  (root / "cache").mkdir(parents=True)
  return dict(JAX_COMPILATION_CACHE_DIR=str(root / "cache"),
              JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")


def cache_entries(root: pathlib.Path) -> list:
  """The programs in root/cache ('jit__psum', ...), sorted (its files: NAME-KEY-cache)."""
  return sorted(p.name.rsplit("-", 2)[0] for p in (root / "cache").iterdir())


def train_command(argv, cwd, env) -> tuple:
  """(argv, cwd, env) of `python -m detumble_jax.train argv`."""
  return module_command(["detumble_jax.train", *argv], cwd, env)


def two_processes(argv, cwds, env, by_flags=True) -> list:
  """The train commands of processes 0 and 1 of one job, in the folders `cwds`, with their
  coordinator on a free 127.0.0.1 port; the settings by flags or by the JAX_* variables."""
  address = f"127.0.0.1:{free_port()}"
  env = {**env, "JAX_COORDINATOR_BIND_ADDRESS": address}  # this host only, not every interface
  commands = []
  for i, cwd in enumerate(cwds):
    cwd.mkdir(parents=True, exist_ok=True)
    if by_flags:
      flags = ["--coordinator", address, "--num-processes", str(len(cwds)), "--process-id", str(i)]
      commands.append(train_command([*argv, *flags], cwd, env))
    else:
      commands.append(train_command(argv, cwd, {
          **env, "JAX_COORDINATOR_ADDRESS": address, "JAX_NUM_PROCESSES": str(len(cwds)),
          "JAX_PROCESS_ID": str(i)}))
  return commands


def killed_after_first_checkpoint(run: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
  """A copy of a finished run as if killed while evaluating its first checkpoint: the later
  checkpoints and the rows from the first checkpoint's step on are gone."""
  import json  # pylint: disable=import-outside-toplevel
  shutil.copytree(run, dst)
  steps = sorted(int(p.name) for p in (dst / "checkpoints").iterdir() if p.name.isdigit())
  for step in steps[1:]:
    shutil.rmtree(dst / "checkpoints" / str(step))
  rows = [json.loads(line) for line in (dst / "metrics.jsonl").read_text().splitlines()]
  (dst / "metrics.jsonl").write_text(
      "".join(json.dumps(r) + "\n" for r in rows if r["env_steps"] < steps[0]))
  return dst


def two_devices_steps(smoke_chain) -> dict:
  """The two-device chain's steps, by the fixture names that test_multidevice.py reads."""

  def two_devices_refusal(jobs):
    """(Ran, whether --out was made, the programs compiled) of ppo.batch_size=3 on 2 devices."""
    root, out = jobs.root / "refused", jobs.root / "refused" / "run"
    env = job_env(TWO_DEVICES_FLAG, **private_cache(root))
    argv = ["--exp", "smoke", "--out", str(out), "--set", "ppo.num_envs=6",
            "--set", "ppo.batch_size=3", "--quiet"]
    (ran,) = jobs.launch("refused", [train_command(argv, ROOT, env)], REFUSAL_TIMEOUT_S)
    return ran, out.exists(), cache_entries(root)

  def two_devices_resumed_run(jobs):
    """(Ran, run) of the smoke run, killed after its first checkpoint, resumed on 2 devices."""
    if smoke_chain is None:
      raise RuntimeError("the smoke chain was not started")
    run = killed_after_first_checkpoint(smoke_chain.wait("smoke_run"), jobs.root / "resumed")
    env = job_env(TWO_DEVICES_FLAG)  # the session's cache: it holds no two-device program before
    (ran,) = jobs.launch("resumed", [train_command(["--resume", str(run)], ROOT, env)],
                         TRAIN_TIMEOUT_S)
    return ran, run

  return {"two_devices_refusal": two_devices_refusal,
          "two_devices_resumed_run": two_devices_resumed_run}


def two_processes_steps(smoke_chain) -> dict:
  """The two-process chain's steps, by the fixture names that test_multidevice.py reads."""

  def process_0_refusal(jobs):
    """([Ran], working folders, the programs compiled) of ppo.num_envs=3 on 2 processes."""
    root = jobs.root / "refused"
    cwds = [root / "p0", root / "p1"]
    argv = [*SMOKE_TRAIN, "--set", "ppo.num_envs=3", "--set", "ppo.batch_size=3", "--quiet"]
    runs = jobs.launch("refused", two_processes(argv, cwds, job_env(**private_cache(root))),
                       REFUSAL_TIMEOUT_S)
    return runs, cwds, cache_entries(root)

  def two_processes_resumed_run(jobs):
    """([Ran], working folders [p0, p1]) of p0/resumed: the one-process smoke run, killed
    after its first checkpoint, resumed by two processes with the JAX_* settings (the
    flags' path is the refusal's); p1 is read-only and p1/resumed does not exist."""
    if smoke_chain is None:
      raise RuntimeError("the smoke chain was not started")
    cwds = [jobs.root / "p0", jobs.root / "p1"]
    cwds[0].mkdir(parents=True)
    killed_after_first_checkpoint(smoke_chain.wait("smoke_run"), cwds[0] / "resumed")
    commands = two_processes(["--resume", "resumed"], cwds, job_env(), by_flags=False)
    cwds[1].chmod(0o555)
    return jobs.launch("resumed", commands, TRAIN_TIMEOUT_S), cwds

  return {"process_0_refusal": process_0_refusal,
          "two_processes_resumed_run": two_processes_resumed_run}


# the steps of each chain, by the fixture names that test_multidevice.py reads
JOB_CHAINS = {"two_devices_chain": ("two_devices_refusal", "two_devices_resumed_run"),
              "two_processes_chain": ("process_0_refusal", "two_processes_resumed_run")}
JOB_FIXTURES = tuple(step for steps in JOB_CHAINS.values() for step in steps)


# What the tests read of the background chains, by when it starts: the first runs with the
# session, the later ones once smoke_run is there (the one-step chains, niced more, may still
# end after them).
FIRST_RUNS = ("smoke_run", "signal_training", "flight_smoke_run", "split_bench")
LATER_RUNS = ("kl_probe_run", *JOB_FIXTURES)


def wave(item) -> int:
  """0 for a test that reads no background run, 1 for one that reads only the first runs,
  2 for one that reads a later one."""
  names = set(getattr(item, "fixturenames", ()))
  return 2 if names & set(LATER_RUNS) else 1 if names & set(FIRST_RUNS) else 0


def pytest_collection_modifyitems(items):
  """The tests that read background runs run after those that do not, and those that read
  the later runs last: the tests run while the runs train, and none waits for a run while
  others could go on (the order within each wave is pytest's)."""
  items.sort(key=wave)


@pytest.hookimpl(wrapper=True)
def pytest_runtestloop(session):  # pylint: disable=unused-argument
  """The tests run in train.frozen_heap, as a training traces: what pytest, the libraries and
  the test modules hold once collected is out of the garbage collector's passes. The tests
  trace MJX programs, whose short-lived objects start the collector often, and each full
  pass would walk that whole heap (about 2 s of this process's CPU)."""
  with _train.frozen_heap():
    return (yield)


NEEDS = {"kl_probe_run": "smoke_run"}  # a step, and the step of its chain whose result it reads


def start_jobs(request, tmp_path_factory, name: str, steps: dict, nice: int = 0):
  """Jobs of the steps that the selected tests need, and of the steps these read (NEEDS),
  at niceness `nice`; None when they need none."""
  wanted = {s for s in steps if selected(request, s)}
  wanted |= {NEEDS[s] for s in wanted if s in NEEDS}
  if not wanted:
    return None
  return Jobs(tmp_path_factory.mktemp(name), {s: f for s, f in steps.items() if s in wanted},
              nice)


@pytest.fixture(scope="session", autouse=True)
def two_devices_chain(request, tmp_path_factory, smoke_chain, xla_cache):
  """One process with two CPU devices: a refused start, then, once the smoke run is there,
  its resume; started with the session. None when no selected test needs them."""
  assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(xla_cache)  # the jobs inherit it
  yield from background(request, tmp_path_factory, "two-devices", two_devices_steps(smoke_chain),
                        CHAIN_NICE)


@pytest.fixture(scope="session", autouse=True)
def two_processes_chain(request, tmp_path_factory, smoke_chain, xla_cache):
  """Two processes of one CPU device each: a refused start, then, once the smoke run is
  there, its resume; started with the session. None when no selected test needs them."""
  assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(xla_cache)  # the jobs inherit it
  jobs = start_jobs(request, tmp_path_factory, "two-processes", two_processes_steps(smoke_chain),
                    CHAIN_NICE)
  yield jobs
  if jobs is not None:
    jobs.kill()
    for p in jobs.root.rglob("*"):  # p1 is read-only: writable again for pytest to remove
      if p.is_dir():
        p.chmod(0o755)


def job_fixture(chain: str, step: str):
  """The session fixture `step`: what that step of the background chain `chain` left."""
  def fixture(request):
    return request.getfixturevalue(chain).wait(step)
  fixture.__name__, fixture.__doc__ = step, f"What {chain}'s step {step} left."
  return pytest.fixture(scope="session", name=step)(fixture)


for _chain, _steps in JOB_CHAINS.items():
  for _step in _steps:
    globals()[_step] = job_fixture(_chain, _step)
