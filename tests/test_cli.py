"""cli.run_main, the one mechanism of docs/reliability.md: named errors, bugs, interrupts in
Python code, in a main thread blocked in C, swallowed by a callback, and a second signal.

The interrupt cases run a small command in a subprocess (a signal to pytest's own process
would stop the suite); each stops within its stated bound or the test fails.
"""

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from detumble_jax import cli

# the commands run as subprocesses (fork then exec) while JAX runs in this process: JAX's
# warning about fork and threads concerns code that runs in the child without exec
pytestmark = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")
ROOT = pathlib.Path(__file__).resolve().parents[1]

# The command of the interrupt cases: body(mode) under run_main, a guard whose cleanup and
# note show in the output; "ready" on stdout once the body runs.
COMMAND = textwrap.dedent("""
    import signal, sys, time
    from detumble_jax import cli

    def body(argv):
      mode = argv[0]

      def cleanup():
        if mode == "error":  # a slow cleanup of an error, which the signal comes into
          for _ in range(20):
            time.sleep(0.1)
        print("cleaned", flush=True)

      with cli.guard(lambda: "the note", cleanup):
        print("ready", flush=True)
        if mode == "error":  # a collective whose peer process the signal stopped first
          raise RuntimeError("peer gone")
        if mode == "python":  # Python code: the handler runs at once
          time.sleep(60)
        elif mode == "blocked":  # a main thread that never sees a signal (as in an XLA compile)
          signal.pthread_sigmask(signal.SIG_BLOCK, cli.SIGNALS)
          time.sleep(60)
        elif mode == "swallowed":  # a callback's wrapper that catches the interrupt, once
          try:
            time.sleep(60)
          except KeyboardInterrupt:
            print("swallowed", flush=True)
          time.sleep(60)
        elif mode == "converted":  # a wrapper that turns it into its own error
          try:
            time.sleep(60)
          except KeyboardInterrupt:
            raise RuntimeError("callback failed") from None
        elif mode == "unwinding":  # a slow cleanup: a second poke must not cut it short
          try:
            time.sleep(60)
          finally:
            for _ in range(20):
              time.sleep(0.1)
            print("finally done", flush=True)
        elif mode == "finalizer":  # the handler runs in a __del__, where Python prints it only
          class Slow:
            def __del__(self):
              time.sleep(5)
          Slow()
          time.sleep(60)
        elif mode == "stubborn":  # swallows every interrupt: only the deadline stops it
          while True:
            try:
              time.sleep(60)
            except KeyboardInterrupt:
              pass
      return 0

    sys.exit(cli.run_main(body))
""")


def interrupted(mode, sig=signal.SIGINT, second=False) -> tuple:
  """(exit code, stdout lines, stderr, seconds from the signal to the end) of COMMAND."""
  proc = subprocess.Popen([sys.executable, "-c", COMMAND, mode], cwd=ROOT, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)),
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
  assert proc.stdout.readline() == "ready\n"
  time.sleep(0.3)  # into the body's wait
  t0 = time.monotonic()
  proc.send_signal(sig)
  if second:
    time.sleep(0.3)
    proc.send_signal(sig)
  try:
    out, err = proc.communicate(timeout=60)
  except subprocess.TimeoutExpired:
    proc.kill()
    pytest.fail(f"{mode}: still running 60 s after the signal")
  return proc.returncode, out.splitlines(), err, time.monotonic() - t0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_is_one_line_after_the_cleanup(sig):
  rc, out, err, took = interrupted("python", sig)
  assert rc == 128 + sig and out == ["cleaned"] and took < cli.GRACE_S
  assert err == f"interrupted ({signal.Signals(sig).name}): the note\n"


def test_a_main_thread_blocked_in_c_is_stopped_by_the_watcher():
  rc, out, err, took = interrupted("blocked")
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n"
  assert cli.GRACE_S <= took < cli.GRACE_S + 5  # the watcher's wait, then the stop


def test_a_swallowed_interrupt_is_raised_again():
  rc, out, err, took = interrupted("swallowed")
  assert rc == 130 and out == ["swallowed", "cleaned"] and err == "interrupted (SIGINT): the note\n"
  assert took < cli.GRACE_S  # at the watcher's next poke (POKE_S)


def test_an_interrupt_swallowed_by_a_finalizer_is_raised_again_without_noise():
  rc, out, err, took = interrupted("finalizer")
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n", err
  assert took < cli.GRACE_S


def test_an_interrupt_that_a_library_turned_into_its_error_is_an_interrupt():
  rc, out, err, _ = interrupted("converted")
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n"


def test_the_pokes_do_not_cut_a_cleanup_short():
  rc, out, err, took = interrupted("unwinding")
  assert rc == 130 and out == ["finally done", "cleaned"], (out, err)
  assert err == "interrupted (SIGINT): the note\n" and took >= 2.0


def test_a_signal_into_the_cleanup_of_an_error_lets_it_finish_and_is_the_exit():
  rc, out, err, took = interrupted("error")
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n", (out, err)
  assert took < cli.GRACE_S


def test_a_second_signal_stops_at_once():
  rc, out, err, took = interrupted("stubborn", second=True)
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n"
  assert took < cli.GRACE_S


def test_an_interrupt_that_is_always_swallowed_is_stopped_at_the_deadline():
  rc, out, err, took = interrupted("stubborn")
  assert rc == 130 and out == ["cleaned"] and err == "interrupted (SIGINT): the note\n"
  assert cli.SWALLOWED_S <= took < cli.SWALLOWED_S + 5


# --- errors ------------------------------------------------------------------------------------
@pytest.mark.parametrize("error, line", [
    (cli.UsageError("bad flag\nsecond line"), "error: bad flag"),
    (FileNotFoundError(2, "No such file or directory", "/x/y"), "error: No such file or directory: /x/y"),
    (MemoryError(), "error: out of memory"),
])
def test_a_named_error_is_one_line_and_exit_2(error, line, capsys):
  def body(argv):
    raise error
  assert cli.run_main(body, []) == cli.EXIT_BAD_INPUT
  assert capsys.readouterr().err == line + "\n"


def test_a_bug_is_its_traceback_and_a_report_line(capsys):
  def body(argv):
    return {}["missing"]
  assert cli.run_main(body, []) == cli.EXIT_BUG
  err = capsys.readouterr().err
  assert "Traceback" in err and "KeyError: 'missing'" in err
  assert err.splitlines()[-1] == cli.REPORT_LINE


def test_a_guard_cleans_up_on_any_error_once(capsys):
  cleaned = []

  def body(argv):
    with cli.guard("kept", lambda: cleaned.append(1)):
      raise cli.UsageError("no")
  assert cli.run_main(body, []) == 2 and cleaned == [1]
  assert capsys.readouterr().err == "error: no\n"


def test_run_main_restores_the_signal_handlers():
  before = {s: signal.getsignal(s) for s in cli.SIGNALS}
  assert cli.run_main(lambda argv: 0, []) == 0
  assert {s: signal.getsignal(s) for s in cli.SIGNALS} == before


def test_the_parser_is_one_usage_error():
  p = cli.Parser(prog="x")
  p.add_argument("--n", type=int)
  with pytest.raises(cli.UsageError, match="argument --n: invalid int value"):
    p.parse_args(["--n", "abc"])


def test_memory_refusal_states_the_estimate():
  with pytest.raises(cli.SizeError, match=r"--x needs about 1,000.0 GB of memory \(why\), more than"):
    cli.check_memory("--x", 1e12, "why")
  cli.check_memory("--x", 1e3)  # fits
