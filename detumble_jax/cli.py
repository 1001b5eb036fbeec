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
fd (signal.set_wakeup_fd) as it arrives. Where the handler raised and the command runs on,
the watcher signals the main thread again every POKE_S, and the handler raises again unless
the command is unwinding (it handles the interrupt). Where the handler has not run GRACE_S
after a signal, SWALLOWED_S after it first raised, or at a second signal, the watcher runs
the guards' cleanups itself, prints the line and ends the process (os._exit).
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
POKE_S = 0.5  # s between the watcher's pokes of a main thread that swallowed the interrupt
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
  """SIGINT or SIGTERM, raised in the main thread."""

  def __init__(self, signum: int):
    super().__init__(signal.Signals(signum).name)
    self.signum = signum


class Parser(argparse.ArgumentParser):
  """argparse whose errors are one UsageError line instead of usage plus message."""

  def error(self, message):
    raise UsageError(message)


def drop_closed_loop_noise(unraisable, default=sys.unraisablehook):
  """Drops the 'Event loop is closed' errors Orbax's threads raise after a failed restore,
  and an interrupt raised into a finalizer (__del__), where Python can only print it: the
  watcher's next poke raises it again (_Signals)."""
  exc = unraisable.exc_value
  if isinstance(exc, KeyboardInterrupt):
    return
  if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
    return
  default(unraisable)


# --- what an error line says ----------------------------------------------------------------
def is_named(e: BaseException) -> bool:
  """Whether an exception is one the command names in one line (the module docstring)."""
  if isinstance(e, (OSError, MemoryError)):
    return True
  module = type(e).__module__
  if module == "__main__":  # a class of the command run as `python -m detumble_jax.export`
    module = getattr(getattr(sys.modules.get("__main__"), "__spec__", None), "name", "") or ""
  return isinstance(e, Exception) and module.split(".")[0] in PACKAGES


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
_notes = []  # the notes of the guards that an interrupted command left, innermost first
_cleaning = 0  # guard cleanups running: the handler raises no interrupt into them
_lock = threading.RLock()  # the main thread's unwinding against the watcher's forced stop


class Guard:
  """A cleanup (run once, on any exception, or by the watcher) and the note of what stays."""

  def __init__(self, note, cleanup):
    self.note_fn, self.cleanup_fn, self.cleaned = note, cleanup, False

  def cleanup(self):
    global _cleaning  # pylint: disable=global-statement
    with _lock:
      if not self.cleaned and self.cleanup_fn is not None:
        self.cleaned = True
        _cleaning += 1
        try:
          self.cleanup_fn()
        finally:
          _cleaning -= 1

  def note(self) -> str:
    return self.note_fn() if callable(self.note_fn) else self.note_fn


@contextlib.contextmanager
def guard(note, cleanup=None):
  """Within: an exception runs cleanup() (once); an interrupt (whatever exception a library
  made of it) is reported with the innermost guard's note: a string, or a function giving
  it after the cleanup (None: the next guard out says it)."""
  g = Guard(note, cleanup)
  _guards.append(g)
  try:
    yield g
  except BaseException as e:
    g.cleanup()
    if isinstance(e, KeyboardInterrupt) or _interrupt_pending():
      text = g.note()
      if text is not None:
        _notes.append(text)
    raise
  finally:
    _guards.remove(g)


def _unwinding(exc) -> bool:
  """Whether exc (the exception being handled) is a KeyboardInterrupt or was raised while
  handling one (its __context__ chain)."""
  seen = 0
  while exc is not None and seen < 100:
    if isinstance(exc, KeyboardInterrupt):
      return True
    exc, seen = exc.__context__, seen + 1
  return False


def _interrupt_pending() -> bool:
  """Whether a signal reached this command (the handler ran, or the watcher read it)."""
  return bool(_active) and _active[0] is not None and _active[0].signalled()


def _forced_note(signum: int) -> str:  # pylint: disable=unused-argument
  """The watcher's stop: every guard's cleanup (innermost first), then the innermost note."""
  notes = list(_notes)
  for g in reversed(list(_guards)):
    try:
      g.cleanup()
      text = g.note()
    except Exception as e:  # pylint: disable=broad-except
      text = f"cleanup failed: {message(e)}"
    if text is not None:
      notes.append(text)
  return notes[0] if notes else "stopped"


def interrupted_line(signum: int, note) -> str:
  return f"interrupted ({signal.Signals(signum).name}): {note or 'stopped'}"


# --- signals ----------------------------------------------------------------------------------
class _Signals:
  """SIGINT and SIGTERM raise Interrupted in the main thread; a watcher thread makes sure
  that the command stops (the module docstring)."""

  def __init__(self):
    self.first = None  # (signum, time) of the first signal
    self.raised = None  # time the handler first raised
    self.handled = self.poked = -math.inf  # times the handler last ran, the watcher last poked
    self.pokes = 0  # the watcher's pokes not yet read back from the wakeup fd
    self.done = False  # the command caught the interrupt (or ended): no more raising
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

  def signalled(self) -> bool:
    """Whether SIGINT or SIGTERM reached the command: an error after it is its consequence
    (a peer process that the signal stopped, a wait that it cut short)."""
    return self.raised is not None or self.first is not None

  def handler(self, signum, frame):
    """Raises Interrupted, once; again where the first was swallowed (the main thread runs
    on, handling no KeyboardInterrupt), not while it unwinds (handling one)."""
    self.handled = time.monotonic()
    if self.done or (frame is not None and frame.f_code is drop_closed_loop_noise.__code__):
      return  # ended, or in the hook that drops an interrupt swallowed by a finalizer
    if self.raised is not None and (_unwinding(sys.exc_info()[1]) or _cleaning):
      return  # unwinding: the guards' cleanups run
    if _cleaning:  # an error unwinds (a collective whose peer stopped): its cleanup finishes,
      self.raised = self.handled  # and the command ends as interrupted (_run); pokes follow
      return
    if self.raised is None:
      self.raised = self.handled
    raise Interrupted(signum)

  def watch(self):
    """Reads the signals from the wakeup fd; pokes the main thread while the command has
    not stopped; stops it (force) where it does not."""
    while True:
      ready, _, _ = select.select([self.read_fd], [], [], None if self.first is None else POKE_S)
      if ready:
        data = os.read(self.read_fd, 64)
        if not data:  # closed: the command ended
          os.close(self.read_fd)
          return
        for signum in data:
          if signum not in SIGNALS:
            continue
          if self.pokes:
            self.pokes -= 1
          elif self.first is None:
            self.first = (signum, time.monotonic())
          else:
            self.force(signum)  # a second signal: stop now
      if self.first is not None and not self.done:
        self.check(self.first[0])

  def check(self, signum):
    """Forces the stop of a main thread that has not taken the handler for GRACE_S, or not
    ended SWALLOWED_S after it raised; else pokes it (the handler raises again where the
    interrupt was swallowed)."""
    now = time.monotonic()
    if self.raised is None:
      if now - self.first[1] > GRACE_S:
        self.force(signum)
      return
    if now - self.raised > SWALLOWED_S or (self.handled < self.poked
                                           and now - self.poked > GRACE_S):
      self.force(signum)
    elif self.handled >= self.poked:
      # a real signal, to the main thread: it ends a wait in a system call (time.sleep), where
      # _thread.interrupt_main would only be seen after it
      self.poked, self.pokes = now, self.pokes + 1
      signal.pthread_kill(threading.main_thread().ident, signum)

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

  argv None: sys.argv[1:]. prefix: before 'error:' (a tool's name). exit_now(code): whether
  to end the process at once after the line (os._exit: other processes wait in collectives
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
    code, line = _run(body, argv, prefix, _active[-1] if outer else None)
  finally:
    if outer:
      signals = _active.pop()
      if signals is not None:
        with _lock:
          signals.close()
  if line is not None:
    print(line, file=sys.stderr, flush=True)
    if exit_now is not None and exit_now(code):
      sys.stdout.flush()
      os._exit(code)  # pylint: disable=protected-access
  return code


def _run(body, argv, prefix, signals):
  """(exit code, line to print or None) of body(argv)."""
  del _notes[:]
  try:
    return body(argv), None
  except SystemExit:
    raise
  except BaseException as e:  # pylint: disable=broad-except
    if signals is not None:
      signals.done = True  # caught: the handler raises no more
    # an interrupt, or what a library made of it (a callback's wrapper turns it into its error)
    if isinstance(e, KeyboardInterrupt) or (signals is not None and signals.signalled()):
      signum = getattr(e, "signum", None) or (signals.first[0] if signals and signals.first
                                              else signal.SIGINT)
      return 128 + signum, interrupted_line(signum, _notes[0] if _notes else None)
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


def bytes_per_step(make) -> int:
  """Bytes per step of what make(steps) returns (arrays, in dicts and tuples): make(2)'s
  less make(1)'s, for sizes linear in the steps."""
  def size(x):
    if isinstance(x, dict):
      return sum(size(v) for v in x.values())
    if isinstance(x, tuple):
      return sum(size(v) for v in x)
    return getattr(x, "nbytes", 0)
  return size(make(2)) - size(make(1))


def gigabytes(n: float) -> str:
  """'22.8 GB', '1,203.5 GB', '65.2 MB'."""
  return f"{n / 1e9:,.1f} GB" if n >= 1e8 else f"{n / 1e6:,.1f} MB"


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
