"""Which MJX implementation steps the physics: MJX's JAX code or its Warp kernels.

`solver.impl` is "jax", "warp" or "auto". "auto" is Warp where a CUDA device and
warp-lang are both present (Warp's kernels step this scene about four times faster on a
GPU) and JAX elsewhere, so the CPU tests and CI run unchanged on JAX.
"""

import importlib.util

IMPLS = ("auto", "jax", "warp")


class BackendError(ValueError):
  """The requested implementation cannot run here."""


def start() -> list:
  """JAX's devices, its backend started now; BackendError (one line) where it cannot start
  (JAX_PLATFORMS naming a platform that this machine lacks)."""
  import jax  # pylint: disable=import-outside-toplevel
  try:
    return jax.devices()
  except RuntimeError as e:  # jax raises RuntimeError for a backend that does not start
    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise BackendError(f"JAX cannot start its backend: {first}") from None


def warp_installed() -> bool:
  """True if the warp-lang package can be imported."""
  return importlib.util.find_spec("warp") is not None


def cuda_device() -> bool:
  """True if JAX's default backend is a CUDA GPU."""
  import jax  # pylint: disable=import-outside-toplevel
  return any(d.platform == "gpu" for d in jax.devices()) and jax.default_backend() == "gpu"


def resolve(impl: str) -> str:
  """The implementation to use: "jax" or "warp" (BackendError if "warp" cannot run)."""
  if impl not in IMPLS:
    raise BackendError(f"solver.impl must be one of {', '.join(IMPLS)}, got {impl!r}")
  if impl == "auto":
    return "warp" if warp_installed() and cuda_device() else "jax"
  if impl == "warp" and not warp_installed():
    raise BackendError("solver.impl = 'warp' needs warp-lang (pip install -e '.[gpu]')")
  return impl


def device(impl: str):
  """The device for impl's MJX model and data: the one MJX picks by default (for Warp a CUDA
  GPU, else JAX's default device), taken from this process's own devices.

  MJX's default, jax.devices()[0], is process 0's device on every process of a distributed
  run: the other processes' envs would hold arrays they cannot use (Brax's reset fails:
  "Closing over jax.Array that spans non-addressable (non process local) devices").
  """
  import jax  # pylint: disable=import-outside-toplevel
  from mujoco.mjx._src import io  # pylint: disable=import-outside-toplevel
  _, default = io._resolve_impl_and_device(impl)  # pylint: disable=protected-access
  if default.process_index == jax.process_index():
    return default
  return jax.local_devices(backend=default.platform)[0]
