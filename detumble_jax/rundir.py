"""Output directories: the one place that creates a new, empty one, and the owner lock.

A directory is owned by one process at a time: `locked(path)` holds an exclusive
fcntl.flock on path/.lock, whose text names the owner ("pid host"). The kernel drops the
flock when its process dies (kill -9 included), so a .lock file that can be locked but still
names an owner was left by a process that is gone: it is taken over, and reported.
"""

import contextlib
import datetime
import errno
import fcntl
import os
import pathlib
import socket

LOCK_FILE = ".lock"
# What a run writes into its directory (besides TensorBoard's event files and the lock):
# a new run that stops before its first checkpoint removes them, and export never writes
# over them.
RUN_OUTPUTS = ("config.json", "best", "checkpoints", "metrics.jsonl", "training_curve.png")
DEFAULT_PARENT = pathlib.Path("runs")
PROJECT_ROOT = pathlib.Path(__file__).resolve().parent.parent
SHIPPED_CHECKPOINT = PROJECT_ROOT / "checkpoints" / "paper"  # the shipped policy


class RunDirError(ValueError):
  """A directory that is in use by another process, or not usable as a new one."""


def default_path(stem: str, parent=DEFAULT_PARENT) -> pathlib.Path:
  """parent/<stem>-<YYYYmmdd-HHMMSS>, local time."""
  return pathlib.Path(parent) / f"{stem}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def is_empty(path) -> bool:
  """Whether a directory holds nothing but (maybe) its lock file."""
  return all(p.name == LOCK_FILE for p in pathlib.Path(path).iterdir())


def new_directory(path, default_stem: str) -> pathlib.Path:
  """A new, writable, empty directory: `path`, or runs/<default_stem>-<time> when path is None.

  Raises FileExistsError for a path that holds anything (results are never overwritten)
  or is not a directory; a default path already in use gets a suffix -2, -3, ...
  """
  if path is None:
    base = default_path(default_stem)
    path, n = base, 1
    while path.exists() and not (path.is_dir() and is_empty(path)):
      n += 1
      path = base.with_name(f"{base.name}-{n}")
  path = pathlib.Path(path)
  if path.exists() and not path.is_dir():
    raise FileExistsError(f"{path} exists and is not a directory")
  if path.exists() and not is_empty(path):
    raise FileExistsError(f"directory {path} is not empty")
  path.mkdir(parents=True, exist_ok=True)
  probe = path / ".write-test"
  probe.write_text("")
  probe.unlink()
  return path


def owner_text() -> str:
  """This process as a lock file names it: 'pid host'."""
  return f"{os.getpid()} {socket.gethostname()}"


def describe_owner(text: str) -> str:
  """'pid 123 on host h' from a lock file's 'pid host' text (the text itself if malformed)."""
  parts = text.split()
  if len(parts) == 2 and parts[0].isdigit():
    return f"pid {parts[0]} on {parts[1]}"
  return repr(text.strip()) if text.strip() else "an unknown process"


def pid_alive(pid: int) -> bool:
  """Whether a process with this pid exists on this host."""
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # it exists, owned by another user
    return True
  return True


def _read(fd) -> str:
  return os.pread(fd, 4096, 0).decode(errors="replace")


def _flock_or_owner_check(fd, path, file, what):
  """Takes the flock without waiting; RunDirError naming the owner if another holds it.

  Where the file system has no flock (ENOLCK, EOPNOTSUPP), a lock naming a live pid of
  this host counts as held.
  """
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return
  except BlockingIOError:
    held = True
  except OSError as e:
    if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
      raise
    parts = _read(fd).split()
    held = (len(parts) == 2 and parts[0].isdigit() and parts[1] == socket.gethostname()
            and int(parts[0]) != os.getpid() and pid_alive(int(parts[0])))
  if held:
    raise RunDirError(f"{what} is in use by {describe_owner(_read(fd))} (it holds {file})")


class Lock:
  """A held lock on a directory; `stale_owner` names the gone owner it took over, if any."""

  def __init__(self, path, fd, stale_owner, file=None):
    self.path, self.fd, self.stale_owner = pathlib.Path(path), fd, stale_owner
    self.file = self.path / LOCK_FILE if file is None else pathlib.Path(file)

  def release(self):
    """Removes the lock file (while still holding it) and drops the flock."""
    if self.fd is None:
      return
    with contextlib.suppress(FileNotFoundError):
      os.unlink(self.file)
    os.close(self.fd)
    self.fd = None


def acquire(path, file=None, what=None) -> Lock:
  """The exclusive lock of an existing directory (its lock file: path/LOCK_FILE, or file);
  RunDirError, naming what (default: path), if a live process holds it."""
  path = pathlib.Path(path)
  file = path / LOCK_FILE if file is None else pathlib.Path(file)
  while True:
    fd = os.open(file, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      _flock_or_owner_check(fd, path, file, path if what is None else what)
      # the owner before us unlinks the file on release: a lock on that unlinked file
      # would be no lock at all, so take the one now at the path
      if os.fstat(fd).st_ino == os.stat(file).st_ino:
        break
    except FileNotFoundError:
      pass
    except BaseException:
      os.close(fd)
      raise
    os.close(fd)
  previous = _read(fd).strip()
  os.ftruncate(fd, 0)
  os.pwrite(fd, (owner_text() + "\n").encode(), 0)
  os.fsync(fd)
  return Lock(path, fd, describe_owner(previous) if previous else None, file)


@contextlib.contextmanager
def locked(path):
  """Holds the directory's lock within; yields the Lock. RunDirError if another holds it."""
  lock = acquire(path)
  try:
    yield lock
  finally:
    lock.release()


def recorded_path(path) -> str:
  """path as results record it: relative to the project's root where it lies inside it
  (checkpoints/paper), else absolute, so that a record of the project's own files names no
  machine's folders."""
  full = pathlib.Path(path).resolve()
  try:
    return str(full.relative_to(PROJECT_ROOT))
  except ValueError:
    return str(full)
