"""The suite's background jobs (tests/conftest.py's Jobs) end with the pytest that started
them: killed or interrupted, it leaves no training running."""

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# A pytest-like parent: starts a Jobs step whose process sleeps, prints that process's pid,
# then waits to be signalled. It takes Python's own SIGINT handler, as a pytest started from a
# terminal has it: a pytest started in the background of a script inherits SIGINT ignored, and
# so would this parent, which then never ends on SIGINT.
PARENT = textwrap.dedent("""
    import pathlib, signal, sys, tempfile, time
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.path.insert(0, {tests!r})
    import conftest
    root = pathlib.Path(tempfile.mkdtemp())
    jobs = conftest.Jobs(root, {{"sleeper": lambda jobs: jobs.launch(
        "sleeper", [(["sleep", "60"], None, None)], None)}})
    while not jobs.procs:
      time.sleep(0.05)
    print(jobs.procs[0].pid, flush=True)
    time.sleep(60)
""")


def alive(pid: int) -> bool:
  """Whether pid runs (a zombie, reaped by nobody yet, does not)."""
  try:
    state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
  except (FileNotFoundError, IndexError):
    return False
  return state != "Z"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_a_killed_session_leaves_no_job_running(sig):
  parent = subprocess.Popen([sys.executable, "-c", PARENT.format(tests=str(ROOT / "tests"))],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env=dict(os.environ, JAX_PLATFORMS="cpu"))
  try:
    child = int(parent.stdout.readline())
    assert alive(child)
    parent.send_signal(sig)
    parent.wait(timeout=30)
    deadline = time.monotonic() + 10
    while alive(child) and time.monotonic() < deadline:
      time.sleep(0.05)
    assert not alive(child), f"job process {child} outlived its session ({sig.name})"
  finally:
    parent.kill()


def test_a_jobs_processes_run_at_its_niceness(tmp_path):
  import conftest  # pylint: disable=import-outside-toplevel  # this session's, on pytest's path
  argv = [sys.executable, "-c", "import os; print(os.nice(0))"]
  jobs = conftest.Jobs(tmp_path, {"niceness": lambda jobs: jobs.launch(
      "niceness", [(argv, None, None)], 30)}, nice=3)
  (ran,) = jobs.wait("niceness")
  assert ran.returncode == 0 and int(ran.stdout) == os.nice(0) + 3
