"""The persistent compile caches of a training, in one per-user place.

  <root>/xla             XLA's compilation cache (jax_compilation_cache_dir), on accelerators
  <root>/warp/<version>  Warp's kernel cache (warp.config.kernel_cache_dir), for MJX-Warp
<root> is $DETUMBLE_JAX_CACHE, else $XDG_CACHE_HOME/detumble_jax, else ~/.cache/detumble_jax.
A second training of the same shapes loads its programs and kernels from there instead of
compiling them. Not XLA's on the CPU: XLA:CPU's cached AOT results warn about host features
at every load (the test suite sets its own cache).
"""

import os
import pathlib
from typing import NamedTuple, Optional

ROOT_ENV = "DETUMBLE_JAX_CACHE"
# A program that compiles faster than this is not written to XLA's cache (JAX's own default
# is 1 s too): the training programs take tens of seconds.
XLA_MIN_COMPILE_S = 1.0


def root() -> pathlib.Path:
  """The caches' folder (the module docstring)."""
  if os.environ.get(ROOT_ENV):
    return pathlib.Path(os.environ[ROOT_ENV]).expanduser()
  base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
  return pathlib.Path(base).expanduser() / "detumble_jax"


def entries(path) -> int:
  """Entries (files or folders) directly in a cache folder; 0 if it does not exist."""
  try:
    return sum(1 for _ in pathlib.Path(path).iterdir())
  except (FileNotFoundError, NotADirectoryError):
    return 0


class Cache(NamedTuple):
  """One cache as found at start: its folder and how many entries it held (None: unused)."""
  name: str  # "XLA" or "Warp"
  path: Optional[pathlib.Path]
  entries_before: Optional[int]
  why_unused: str = ""  # when path is None

  def describe(self) -> str:
    """'XLA ~/.cache/detumble_jax/xla warm (183 entries)' or why it is unused."""
    if self.path is None:
      return f"{self.name} {self.why_unused}"
    state = (f"warm ({self.entries_before} entries)" if self.entries_before else "cold (empty)")
    return f"{self.name} {_short(self.path)} {state}"


def _short(path: pathlib.Path) -> str:
  """path with the home folder as ~."""
  home = pathlib.Path.home()
  try:
    return f"~/{path.relative_to(home)}"
  except ValueError:
    return str(path)


def enable_xla(jax_module, backend: str) -> Cache:
  """XLA's persistent compilation cache in <root>/xla; unused on the CPU (the module
  docstring). Before the first compile that it should serve."""
  if backend == "cpu":
    return Cache("XLA", None, None, "cache off on the CPU")
  path = root() / "xla"
  before = entries(path)
  jax_module.config.update("jax_compilation_cache_dir", str(path))
  jax_module.config.update("jax_persistent_cache_min_compile_time_secs", XLA_MIN_COMPILE_S)
  return Cache("XLA", path, before)


_warp = []  # the Cache that this process's first configure_warp found


def configure_warp(verbose: Optional[bool] = None) -> Cache:
  """Warp's kernel cache in <root>/warp/<version>, and its module-load lines (one per
  module, about 40 at MJX-Warp's start) silenced unless verbose (None: left as they are).
  Without warp-lang it does nothing. The cache folder is set (and its entries counted) by
  the process's first call, which must come before Warp initialises (MJX-Warp's first
  kernel); later calls return what it found.

  Warp reads warp.config.kernel_cache_dir when it initialises; warp.config.quiet gates its
  initialisation and module-load messages (errors and warnings stay).
  """
  try:
    import warp  # pylint: disable=import-outside-toplevel
  except ImportError:
    return Cache("Warp", None, None, "not installed")
  if not _warp:
    path = root() / "warp" / str(getattr(warp.config, "version", "unknown"))
    _warp.append(Cache("Warp", path, entries(path)))
    warp.config.kernel_cache_dir = str(path)
  if verbose is not None:
    warp.config.quiet = not verbose
  return _warp[0]


def line(caches) -> str:
  """The start line: 'caches: XLA ... warm (183 entries); Warp ... cold (empty)'."""
  return "caches: " + "; ".join(c.describe() for c in caches)
