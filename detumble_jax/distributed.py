"""Several processes training one run: jax.distributed's setup and process 0's plan for the others.

Every process runs the same `train` command with its own process id (several hosts, or several
processes of one host). JAX connects them through a coordinator (jax.distributed.initialize)
and Brax's PPO shards the environments over every device of every process. Process 0 alone
reads and writes the run directory: it makes every check, takes the run's lock, then sends
the other processes its plan (the config, the env steps done, the parameters to restore)
in a collective broadcast, so that they need no access to the run directory at all.

Settings, a flag winning over its environment variable:
  --coordinator HOST:PORT   JAX_COORDINATOR_ADDRESS   process 0's address and a free port
  --num-processes N         JAX_NUM_PROCESSES
  --process-id I            JAX_PROCESS_ID            0 .. N-1; 0 writes the run
Any one of them set makes the run distributed; JAX finds the missing ones on Slurm, Open MPI,
Kubernetes and Cloud TPU. The coordinator listens on every interface of process 0's host
unless JAX_COORDINATOR_BIND_ADDRESS (read by JAX) names one.

Connecting waits at most --coordinator-timeout seconds (CONNECT_TIMEOUT_S) for every process,
with a progress line every PROGRESS_S; then one error line names the address that did not
answer. JAX's own wait would end the process with a C++ abort, so a watchdog thread ends it
first, before JAX's longer deadline.
"""

import contextlib
import dataclasses
import io
import json
import os
import socket
import sys
import threading
import time
import warnings
from typing import NamedTuple, Optional

import numpy as np

ENV_VARS = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
            "process_id": "JAX_PROCESS_ID"}
TRAIN, DONE, REFUSED = "train", "done", "refused"  # process 0's word to the others
CONNECT_TIMEOUT_S = 60.0  # s for every process to reach the coordinator (--coordinator-timeout)
PROGRESS_S = 10.0  # s between the lines of a process waiting for the others
# s beyond our own deadline given to JAX's: its end of the wait is a C++ abort (a 14-line
# trace, "another task died"), which our watchdog's line and exit come before
JAX_DEADLINE_MARGIN_S = 30


class DistributedError(ValueError):
  """Bad distributed settings, or processes that could not connect."""


class PeerLost(DistributedError):
  """A collective failed because another process of the run stopped."""


# what XLA's CPU collectives (Gloo) and the coordination service say when a peer has gone
PEER_LOST_MARKS = ("Gloo", "Connection reset by peer", "Connection closed by peer",
                   "another task", "heartbeat")


def peer_lost(e: BaseException) -> Optional[PeerLost]:
  """PeerLost for a JAX runtime error of a distributed run whose peer stopped, else None."""
  import jax  # pylint: disable=import-outside-toplevel
  if process_count() < 2 or not isinstance(e, jax.errors.JaxRuntimeError):
    return None
  text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
  if not any(mark in text for mark in PEER_LOST_MARKS):
    return None
  return PeerLost(f"{describe()}: another process of the run stopped, so this one stops too "
                  f"({text})")


class Stop(Exception):
  """Process 0 sent no plan: its run was refused (`refused`) or had nothing left to train."""

  def __init__(self, refused: bool):
    super().__init__(REFUSED if refused else DONE)
    self.refused = refused


class Settings(NamedTuple):
  """jax.distributed.initialize's arguments; None: JAX's cluster detection finds it."""
  coordinator: Optional[str]
  num_processes: Optional[int]
  process_id: Optional[int]


class Plan(NamedTuple):
  """What process 0 trains, as every process must: the same config, steps and parameters."""
  config: str  # experiment.to_json of the training config
  done_before: int  # env steps of the checkpoint resumed from (0 for a new run)
  remaining: int  # env steps to train
  restore: Optional[dict]  # the checkpoint's params tree (checkpoints.params_to_tree), or None


_word = []  # process 0's word, once sent or received: one per process and run


def settings(coordinator=None, num_processes=None, process_id=None,
             environ=os.environ) -> Optional[Settings]:
  """The distributed settings from flags, else from ENV_VARS; None when none is set.

  DistributedError for a malformed address, a non-integer or out-of-range count or id.
  """
  coordinator = coordinator or environ.get(ENV_VARS["coordinator"]) or None
  if num_processes is None:
    num_processes = _env_int(environ, ENV_VARS["num_processes"])
  if process_id is None:
    process_id = _env_int(environ, ENV_VARS["process_id"])
  if coordinator is None and num_processes is None and process_id is None:
    return None
  if coordinator is not None:
    check_address(coordinator)
  if num_processes is not None and num_processes < 1:
    raise DistributedError(f"the number of processes must be at least 1, not {num_processes}")
  if process_id is not None and process_id < 0:
    raise DistributedError(f"a process id must be 0 or more, not {process_id}")
  if None not in (num_processes, process_id) and process_id >= num_processes:
    raise DistributedError(f"process id {process_id} is not below the number of processes "
                           f"{num_processes} (ids run from 0)")
  return Settings(coordinator, num_processes, process_id)


def _env_int(environ, name) -> Optional[int]:
  """An environment variable's integer value; None when unset or empty."""
  text = environ.get(name, "").strip()
  if not text:
    return None
  try:
    return int(text)
  except ValueError:
    raise DistributedError(f"{name}={text!r} is not an integer") from None


def check_address(address: str) -> None:
  """DistributedError unless address is HOST:PORT with a port in 1..65535."""
  host, _, port = address.rpartition(":")
  if not host or not port.isdigit() or not 0 < int(port) < 65536:
    raise DistributedError(f"coordinator {address!r} is not HOST:PORT (e.g. 10.0.0.1:1234)")


def initialize(s: Settings, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
  """jax.distributed.initialize with these settings; before anything starts a JAX backend.

  DistributedError (one line) when JAX refuses them or the coordinator's host does not
  resolve; a process whose peers do not all connect within timeout_s ends with one line
  naming the coordinator's address (connect_watchdog).
  """
  import jax  # pylint: disable=import-outside-toplevel
  # JAX's preemption service catches SIGTERM for its sync points (which train does not use),
  # and with it the command's own stop (cli.run_main): off, so that SIGTERM stops a process
  jax.config.update("jax_enable_preemption_service", False)
  who = (f"process {s.process_id} of {s.num_processes}"
         if None not in (s.process_id, s.num_processes) else "this process")
  connected = threading.Event()
  if s.coordinator is not None:
    threading.Thread(target=connect_watchdog, args=(connected, s, who, timeout_s),
                     name="coordinator watchdog", daemon=True).start()
  try:
    if s.coordinator is not None:
      check_resolves(s.coordinator)  # DistributedError, as it is
    jax.distributed.initialize(coordinator_address=s.coordinator, num_processes=s.num_processes,
                               process_id=s.process_id,
                               initialization_timeout=int(timeout_s) + JAX_DEADLINE_MARGIN_S)
  except DistributedError:
    raise
  except (ValueError, TypeError, RuntimeError) as e:  # JaxRuntimeError is a RuntimeError
    first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise DistributedError(f"jax.distributed.initialize failed: {first}") from e
  finally:
    connected.set()
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  # On the CPU, Gloo's first collective over a set of devices waits at most 30 s for every
  # process to arrive; the later ones wait as long as they need. Made now, while every
  # process is at the same point: process 0's checks, builds and evaluations may then keep
  # the others waiting for minutes.
  multihost_utils.sync_global_devices("detumble_jax.distributed: connected")
  if jax.process_count() > 1:
    use_legacy_pmap()  # before Brax's first pmap


def check_resolves(address: str) -> None:
  """DistributedError unless the coordinator's host name resolves."""
  host, _, port = address.rpartition(":")
  try:
    socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
  except (socket.gaierror, UnicodeError) as e:
    raise DistributedError(f"coordinator {address}: host {host!r} does not resolve "
                           f"({getattr(e, 'strerror', None) or e})") from None


def connect_watchdog(connected: threading.Event, s: Settings, who: str, timeout_s: float):
  """While this process connects: a line every PROGRESS_S, then, at timeout_s, the error
  line and the end of the process (exit code 2; nothing was written yet)."""
  from detumble_jax import cli  # pylint: disable=import-outside-toplevel
  t0 = time.monotonic()
  print(f"{who}: connecting to the coordinator at {s.coordinator} (waiting up to "
        f"{timeout_s:g} s for {s.num_processes or 'every'} processes)", flush=True)
  while not connected.wait(min(PROGRESS_S, max(0.0, t0 + timeout_s - time.monotonic()))):
    waited = time.monotonic() - t0
    if waited >= timeout_s:
      if s.process_id == 0:
        why = (f"not every one of the {s.num_processes} processes connected to the "
               f"coordinator at {s.coordinator} (this process) within {timeout_s:g} s")
      else:
        why = (f"the coordinator at {s.coordinator} did not answer within {timeout_s:g} s "
               "(is process 0 running, and is the address reachable from here?)")
      os.write(2, f"error: {who}: {why}; --coordinator-timeout sets the wait\n".encode())
      sys.stdout.flush()
      os._exit(cli.EXIT_BAD_INPUT)  # pylint: disable=protected-access
    print(f"{who}: still waiting for the coordinator at {s.coordinator} ({waited:.0f} s of "
          f"{timeout_s:g} s)", flush=True)


def use_legacy_pmap() -> bool:
  """Turns on jax's legacy pmap where jax still has it (0.9); whether it did.

  jax 0.9's pmap, built on shard_map, gives each of several processes outputs that no later
  jit takes ("CopyArrays only supports destination device list of the same size as the
  array device lists", at Brax's first jnp.mean of the epoch's metrics; seen with two CPU
  processes). The legacy pmap runs Brax's PPO there. jax 0.10 removed the switch.
  """
  import jax  # pylint: disable=import-outside-toplevel
  if not hasattr(jax.config, "jax_pmap_shmap_merge"):
    return False
  with warnings.catch_warnings():  # its deprecation is known: this is the switch's last jax
    warnings.simplefilter("ignore", DeprecationWarning)
    jax.config.update("jax_pmap_shmap_merge", False)
  return True


def process_index() -> int:
  """This process's index (0 when not distributed)."""
  import jax  # pylint: disable=import-outside-toplevel
  return jax.process_index()


def process_count() -> int:
  """The number of processes (1 when not distributed)."""
  import jax  # pylint: disable=import-outside-toplevel
  return jax.process_count()


def describe() -> str:
  """'process 1 of 2'."""
  return f"process {process_index()} of {process_count()}"


def training_devices(max_devices_per_host=None) -> tuple:
  """(all devices, local devices) that Brax's ppo.train shards the environments over."""
  import jax  # pylint: disable=import-outside-toplevel
  local = jax.local_device_count()
  if max_devices_per_host:
    local = min(local, max_devices_per_host)
  return local * jax.process_count(), local


# --- process 0's plan, broadcast to the others ------------------------------------------------
def send_plan(plan: Plan) -> None:
  """Process 0: sends the plan to every other process (nothing to do on one process)."""
  if process_count() > 1:
    _send({"word": TRAIN, "config": plan.config, "done_before": plan.done_before,
           "remaining": plan.remaining}, plan.restore)


def send_stop(refused: bool) -> None:
  """Process 0: tells the others there is nothing to train, unless a plan went already."""
  if process_count() > 1 and not _word:
    _send({"word": REFUSED if refused else DONE}, None)


def receive_plan() -> Plan:
  """Any other process: process 0's plan; Stop if it sent none."""
  header, tree = _receive()
  _word.append(header["word"])
  if header["word"] != TRAIN:
    raise Stop(refused=header["word"] == REFUSED)
  return Plan(header["config"], header["done_before"], header["remaining"], tree)


def training_began() -> bool:
  """Whether this process sent or received a plan: the processes are training together."""
  return _word == [TRAIN]


def ends_at_once(code: int) -> bool:
  """Whether a process that ends with this exit code after its error or interrupt line
  must end at once (os._exit): once training began, the others wait in collectives that it
  will never join; after an interrupt, a normal exit would wait in jax.distributed's
  shutdown barrier for processes that are not stopping."""
  if training_began():
    return True
  interrupted = code > 128
  return interrupted and "jax" in sys.modules and sys.modules["jax"].distributed.is_initialized()


def _send(header: dict, tree) -> None:
  """Two broadcasts: the header as JSON (with the tree's key paths), the leaves as npz."""
  _word.append(header["word"])
  leaves = flatten(tree) if tree is not None else {}
  header = {**header, "keys": list(leaves), "tree": tree is not None}
  arrays = io.BytesIO()
  np.savez(arrays, *leaves.values())
  broadcast_bytes(json.dumps(header).encode())
  broadcast_bytes(arrays.getvalue())


def _receive():
  """(header, tree or None) of _send's two broadcasts."""
  header = json.loads(broadcast_bytes(None).decode())
  with np.load(io.BytesIO(broadcast_bytes(None))) as arrays:
    leaves = {tuple(k): arrays[f"arr_{i}"] for i, k in enumerate(header["keys"])}
  return header, unflatten(leaves) if header["tree"] else None


def broadcast_bytes(data: Optional[bytes]) -> bytes:
  """Process 0's bytes on every process (a collective: every process calls it in turn)."""
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  size = np.int32(len(data) if data is not None else 0)  # jax's default ints: 32 bits
  size = int(multihost_utils.broadcast_one_to_all(size))
  payload = np.frombuffer(data, np.uint8) if data is not None else np.zeros(size, np.uint8)
  return multihost_utils.broadcast_one_to_all(payload).astype(np.uint8).tobytes()


def flatten(tree, prefix=()) -> dict:
  """{key path tuple: numpy array} of a nested dict of arrays."""
  if isinstance(tree, dict):
    out = {}
    for key, value in tree.items():
      out.update(flatten(value, prefix + (key,)))
    return out
  return {prefix: np.asarray(tree)}


def unflatten(leaves: dict) -> dict:
  """The nested dict that flatten made these leaves of."""
  tree = {}
  for path, value in leaves.items():
    node = tree
    for key in path[:-1]:
      node = node.setdefault(key, {})
    node[path[-1]] = value
  return tree


# --- Orbax on process 0 alone -------------------------------------------------------------------
@contextlib.contextmanager
def checkpoints_on_this_process():
  """Within: every Orbax CheckpointManager works for this process alone.

  Orbax's managers hold every process at a barrier in each save and restore, but Brax calls
  policy_params_fn (which saves) on process 0 only: the others never come, and process 0
  would wait for them until Orbax's timeout.
  """
  import jax  # pylint: disable=import-outside-toplevel
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  if jax.process_count() == 1:
    yield
    return
  alone = ocp.options.MultiprocessingOptions(primary_host=jax.process_index(),
                                             active_processes={jax.process_index()})
  shared = ocp.CheckpointManager

  class ThisProcessOnly(shared):

    def __init__(self, directory, *args, options=None, **kwargs):
      options = dataclasses.replace(options or ocp.CheckpointManagerOptions(),
                                    multiprocessing_options=alone)
      super().__init__(directory, *args, options=options, **kwargs)

  ocp.CheckpointManager = ThisProcessOnly
  try:
    yield
  finally:
    ocp.CheckpointManager = shared
