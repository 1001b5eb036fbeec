"""The commands' entry points: one parser and one rule for errors and interrupts.

Every command (train, eval, export, view and the tools) runs its body under run_main, which
enforces the rule of docs/reliability.md:
  - an error the command can name (an exception of this project's own classes, every one a
    refusal of bad input or of a state it cannot go on from; an OSError; a MemoryError) is
    one line `error: ...` on stderr and exit code 2;
  - an interrupt (SIGINT, SIGTERM) is one line `interrupted (SIGINT): ...` saying what was
    kept, after the command's guards (guard()) cleaned up; exit code 128 + the signal;
  - anything else is a bug: its traceback, then one line asking for a report; exit code 1.

An interrupt always stops the command. Python runs a signal's handler in the main thread
only between bytecodes, so a main thread blocked in C++ (an XLA compile, a collective, the
coordinator's connect) would not see it, and code that catches KeyboardInterrupt (a
callback's wrapper) could swallow it. A watcher thread reads every signal from the wakeup
fd (signal.set_wakeup_fd) as it arrives; where the command has not stopped GRACE_S after it
(SWALLOWED_S where the handler ran), or at a second signal, the watcher runs the guards'
cleanups itself, prints the line and ends the process (os._exit).
"""

import argparse
import contextlib
import math
import os
import select
import signal
import sys
import threading
import time
import traceback

EXIT_BAD_INPUT = 2
EXIT_BUG = 1
SIGNALS = (signal.SIGINT, signal.SIGTERM)
# s: a main thread that runs Python code takes a handler within milliseconds; one that has
# not after GRACE_S is blocked in C++, and the watcher stops the command itself.
GRACE_S = 3.0
# s: from the handler's exception to the end of the command (the guards' cleanups, closing
# Orbax's threads); beyond it the exception was swallowed.
SWALLOWED_S = 10.0
LOCK_WAIT_S = 5.0  # s the watcher waits for a cleanup that the main thread is running
PACKAGES = ("detumble_jax", "tools", "experiments")  # whose exception classes are named errors
PROGRESS_S = 30.0  # s between progress lines where stderr is not a terminal
REPORT_LINE = ("this is a bug in detumble_jax, not a problem with your input: please report it "
               "with the command line and the traceback above")


class UsageError(ValueError):
  """A bad command line."""


class SizeError(ValueError):
  """A size that cannot fit in this machine's memory."""


class Interrupted(KeyboardInterrupt):
  """SIGINT or SIGTERM, raised in the main thread; note: what the guards kept (guard())."""

  def __init__(self, signum: int):
    super().__init__(signal.Signals(signum).name)
    self.signum, self.note = signum, None


class Parser(argparse.ArgumentParser):
  """argparse whose errors are one UsageError line instead of usage plus message."""

  def error(self, message):
    raise UsageError(message)


def drop_closed_loop_noise(unraisable, default=sys.unraisablehook):
  """Drops the 'Event loop is closed' errors Orbax's threads raise after a failed restore."""
  exc = unraisable.exc_value
  if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
    return
  default(unraisable)


# --- what an error line says ----------------------------------------------------------------
def is_named(e: BaseException) -> bool:
  """Whether an exception is one the command names in one line (the module docstring)."""
  if isinstance(e, (OSError, MemoryError)):
    return True
  return isinstance(e, Exception) and type(e).__module__.split(".")[0] in PACKAGES


def message(e: BaseException) -> str:
  """One line for a named error: an OSError's reason and file(s), else its first line."""
  if isinstance(e, OSError) and e.strerror:
    files = [str(f) for f in (e.filename, e.filename2) if f is not None]
    return f"{e.strerror}: {' -> '.join(files)}" if files else e.strerror
  if isinstance(e, MemoryError):
    return f"out of memory{': ' + str(e) if str(e) else ''}"
  text = str(e).strip()
  return text.splitlines()[0] if text else type(e).__name__


# --- guards: what an interrupted or failed command cleans up, and says it kept ---------------
_guards = []  # innermost last: [Guard]
_lock = threading.RLock()  # the main thread's unwinding against the watcher's forced stop


class Guard:
  """A cleanup (run once, on any exception, or by the watcher) and the note of what stays."""

  def __init__(self, note, cleanup):
    self.note_fn, self.cleanup_fn, self.cleaned = note, cleanup, False

  def cleanup(self):
    with _lock:
      if not self.cleaned and self.cleanup_fn is not None:
        self.cleaned = True
        self.cleanup_fn()

  def note(self) -> str:
    return self.note_fn() if callable(self.note_fn) else self.note_fn


@contextlib.contextmanager
def guard(note, cleanup=None):
  """Within: an exception runs cleanup() (once), and an interrupt is reported with note
  (a string, or a function giving it after the cleanup) unless a guard inside gave one."""
  g = Guard(note, cleanup)
  _guards.append(g)
  try:
    yield g
  except BaseException as e:
    g.cleanup()
    if isinstance(e, Interrupted) and e.note is None:
      e.note = g.note()
    raise
  finally:
    _guards.remove(g)


def _forced_note(signum: int) -> str:
  """The watcher's stop: every guard's cleanup (innermost first), then the innermost note."""
  note = None
  for g in reversed(list(_guards)):
    try:
      g.cleanup()
      note = note or g.note()
    except Exception as e:  # pylint: disable=broad-except
      note = note or f"cleanup failed: {message(e)}"
  return note or "stopped"


def interrupted_line(signum: int, note) -> str:
  return f"interrupted ({signal.Signals(signum).name}): {note or 'stopped'}"


# --- signals ----------------------------------------------------------------------------------
class _Signals:
  """SIGINT and SIGTERM raise Interrupted in the main thread; a watcher thread makes sure
  that the command stops (the module docstring)."""

  def __init__(self):
    self.first = None  # (signum, time) of the first signal
    self.raised = None  # time the handler raised
    self.done = False
    self.read_fd, self.write_fd = os.pipe()
    os.set_blocking(self.write_fd, False)
    # a signal that the parent had ignored (a shell's background job: SIGINT) stays so
    self.old = {s: signal.getsignal(s) for s in SIGNALS
                if signal.getsignal(s) is not signal.SIG_IGN}
    for s in self.old:
      signal.signal(s, self.handler)
    self.old_fd = signal.set_wakeup_fd(self.write_fd, warn_on_full_buffer=False)
    self.thread = threading.Thread(target=self.watch, name="detumble_jax signals", daemon=True)
    self.thread.start()

  def handler(self, signum, frame):  # pylint: disable=unused-argument
    if self.raised is not None or self.done:
      return  # the command is stopping: its cleanups run; a second signal is the watcher's
    self.raised = time.monotonic()
    raise Interrupted(signum)

  def watch(self):
    while True:
      wait = None
      if self.first is not None:
        limit = SWALLOWED_S if self.raised is not None else GRACE_S
        start = self.raised if self.raised is not None else self.first[1]
        wait = max(0.0, start + limit - time.monotonic())
      ready, _, _ = select.select([self.read_fd], [], [], wait)
      if not ready:
        if self.raised is None or time.monotonic() >= self.raised + SWALLOWED_S:
          self.force(self.first[0])
        continue
      data = os.read(self.read_fd, 64)
      if not data:  # closed: the command ended
        os.close(self.read_fd)
        return
      for signum in data:
        if signum not in SIGNALS:
          continue
        if self.first is None:
          self.first = (signum, time.monotonic())
        else:
          self.force(signum)

  def force(self, signum):
    """Stops the command from this thread: the guards' cleanups, the line, os._exit.

    os.write, not print: the main thread may hold sys.stderr's lock where it is stuck."""
    locked = _lock.acquire(timeout=LOCK_WAIT_S)  # not held for ever by a stuck cleanup
    if self.done:
      if locked:
        _lock.release()
      return
    note = _forced_note(signum) if locked else "stopped (its cleanup did not finish)"
    os.write(2, (interrupted_line(signum, note) + "\n").encode())
    os._exit(128 + signum)  # pylint: disable=protected-access

  def close(self):
    self.done = True
    signal.set_wakeup_fd(self.old_fd)
    for s, old in self.old.items():
      signal.signal(s, old)
    os.close(self.write_fd)  # the watcher reads EOF and ends
    self.thread.join(timeout=5.0)


_active = []  # the outermost run_main's _Signals (None off the main thread)


def run_main(body, argv=None, prefix="", exit_now=None) -> int:
  """body(argv) -> exit code under the rule of the module docstring.

  argv None: sys.argv[1:]. prefix: before 'error:' (a tool's name). exit_now(): whether to
  end the process at once after the line (os._exit: other processes wait in collectives
  that this one will never join, and a normal exit would wait for them).
  """
  argv = sys.argv[1:] if argv is None else list(argv)
  if sys.unraisablehook is not drop_closed_loop_noise:  # so a corrupt checkpoint is one line
    sys.unraisablehook = drop_closed_loop_noise
  outer = not _active
  if outer:
    main_thread = threading.current_thread() is threading.main_thread()
    _active.append(_Signals() if main_thread else None)
  try:
    code, line = _run(body, argv, prefix)
  finally:
    if outer:
      signals = _active.pop()
      if signals is not None:
        with _lock:
          signals.close()
  if line is not None:
    print(line, file=sys.stderr, flush=True)
    if exit_now is not None and exit_now():
      sys.stdout.flush()
      os._exit(code)  # pylint: disable=protected-access
  return code


def _run(body, argv, prefix):
  """(exit code, line to print or None) of body(argv)."""
  try:
    return body(argv), None
  except KeyboardInterrupt as e:  # Interrupted, or a KeyboardInterrupt of another origin
    signum = getattr(e, "signum", signal.SIGINT)
    return 128 + signum, interrupted_line(signum, getattr(e, "note", None))
  except SystemExit:
    raise
  except BaseException as e:  # pylint: disable=broad-except
    if is_named(e):
      return EXIT_BAD_INPUT, f"{prefix}error: {message(e)}"
    traceback.print_exc()
    return EXIT_BUG, REPORT_LINE


# --- sizes ------------------------------------------------------------------------------------
def available_memory() -> int:
  """Bytes this process can still allocate: MemAvailable (Linux), under the cgroup's limit;
  the physical memory where /proc/meminfo is absent."""
  avail = None
  with contextlib.suppress(OSError, ValueError):
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          avail = int(line.split()[1]) * 1024
  if avail is None:
    avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
  with contextlib.suppress(OSError, ValueError):
    limit = open("/sys/fs/cgroup/memory.max").read().strip()
    used = int(open("/sys/fs/cgroup/memory.current").read().strip())
    if limit != "max":
      avail = min(avail, int(limit) - used)
  return avail


def gigabytes(n: float) -> str:
  """'22.8 GB'."""
  return f"{n / 1e9:.3g} GB" if n >= 1e8 else f"{n / 1e6:.3g} MB"


def check_memory(what: str, needed: float, detail: str = "") -> None:
  """SizeError unless `needed` bytes fit in the memory available now."""
  avail = available_memory()
  if not math.isfinite(needed) or needed > avail:
    raise SizeError(f"{what} needs about {gigabytes(needed)} of memory"
                    f"{' (' + detail + ')' if detail else ''}, more than the "
                    f"{gigabytes(avail)} available")


# --- progress -------------------------------------------------------------------------------
class Lines:
  """A progress counter that prints a line to stderr every `every_s` seconds: the progress
  of a long command where stderr is no terminal (a log file), which tqdm leaves silent."""

  def __init__(self, total, unit_scale=1.0, desc="episodes", every_s=None):
    self.total, self.scale, self.desc = total, unit_scale, desc
    self.every_s = PROGRESS_S if every_s is None else every_s
    self.n, self.t0 = 0, time.monotonic()
    self.last = self.t0

  def update(self, n=1):
    self.n += n
    now = time.monotonic()
    if now - self.last >= self.every_s:
      self.last = now
      print(self.line(now), file=sys.stderr, flush=True)

  def line(self, now) -> str:
    done, total, elapsed = self.n * self.scale, self.total * self.scale, now - self.t0
    left = elapsed * (self.total - self.n) / self.n if self.n else math.nan
    eta = f", about {left:.0f} s left" if math.isfinite(left) else ""
    return (f"{self.desc} {done:.0f}/{total:.0f} ({100 * self.n / max(self.total, 1):.0f}%), "
            f"{elapsed:.0f} s{eta}")

  def close(self):
    pass

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


def progress(episodes: int, steps: int, desc="episodes"):
  """A progress bar of episodes advanced by policy steps: tqdm on a terminal, else Lines."""
  if sys.stderr.isatty():
    from tqdm import tqdm  # pylint: disable=import-outside-toplevel
    return tqdm(total=episodes * steps, unit="ep", unit_scale=1.0 / steps, desc=desc,
                file=sys.stderr, smoothing=0.05,
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} [{elapsed}<{remaining}, {rate_fmt}]")
  return Lines(episodes * steps, 1.0 / steps, desc)
