"""The jax/brax compatibility shim: device_put_replicated exists and replicates."""

import types

from brax.envs.base import Env, State
from brax.envs.wrappers import training as brax_wrappers
from brax.training import acting
import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax.experiments import registry
from detumble_jax import compat, policy, train


def test_present_after_import():
  import detumble_jax.env  # noqa: F401  # pylint: disable=import-outside-toplevel,unused-import
  assert callable(jax.device_put_replicated)


def test_restored_when_jax_lacks_it(monkeypatch):
  """A jax without the public function (>= 0.10) gets it back."""
  bare = types.SimpleNamespace(tree=jax.tree)
  monkeypatch.setattr(compat, "jax", bare)
  source = compat.ensure_device_put_replicated()
  assert source in ("jax._src.api", "fallback")
  out = bare.device_put_replicated({"a": jp.arange(3.0)}, jax.local_devices())
  assert out["a"].shape == (len(jax.local_devices()), 3)


def test_fallback_stacks_one_copy_per_device():
  devices = jax.local_devices() * 2
  out = compat.device_put_replicated_fallback({"w": np.ones((2, 2)), "b": 3.0}, devices)
  assert out["w"].shape == (2, 2, 2) and out["b"].shape == (2,)
  np.testing.assert_array_equal(out["w"][1], np.ones((2, 2)))


def test_compile_once_replicates_on_the_pmap_axis_and_is_undone():
  saved = jax.device_put_replicated, acting.Evaluator
  with compat.compile_once():
    out = jax.device_put_replicated({"w": np.arange(4.0)}, jax.local_devices())
    assert issubclass(acting.Evaluator, saved[1])
  assert (jax.device_put_replicated, acting.Evaluator) == saved
  assert out["w"].sharding.mesh.axis_names == (compat.PMAP_AXIS,)
  np.testing.assert_array_equal(out["w"], np.arange(4.0)[None].repeat(len(jax.local_devices()), 0))


def test_compile_once_in_a_process_that_never_imported_the_env():
  """compile_once reads jax.device_put_replicated, which jax >= 0.10 raises on until
  ensure_device_put_replicated has put it back (importing detumble_jax.env does)."""
  import subprocess  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  code = ("import sys; from detumble_jax import compat\n"
          "with compat.compile_once(): pass\n"
          "assert 'detumble_jax.env' not in sys.modules")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       check=False, env={"JAX_PLATFORMS": "cpu", "PATH": ""})
  assert out.returncode == 0, out.stderr[-2000:]


def test_pmap_axis_is_brax_ppo_s():
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  assert compat.PMAP_AXIS == ppo._PMAP_AXIS_NAME  # pylint: disable=protected-access


class Drift(Env):
  """One float that the action moves: the smallest env Brax's Evaluator runs."""

  def reset(self, rng):
    return State(pipeline_state=None, obs=jp.zeros(1), reward=jp.zeros(()), done=jp.zeros(()))

  def step(self, state, action):
    obs = state.obs + action
    return state.replace(obs=obs, reward=-jp.sum(obs ** 2))

  @property
  def observation_size(self):
    return 1

  @property
  def action_size(self):
    return 1

  @property
  def backend(self):
    return "none"


def on_the_evaluation_device(p):
  """p committed to the evaluation's device, one array each."""
  return jax.device_put(p, compat.evaluation_device())


def on_a_pmap_mesh(p):
  """p laid out over a one-device mesh of the pmap axis, as Brax's training returns it."""
  from jax.sharding import Mesh, NamedSharding, PartitionSpec  # pylint: disable=import-outside-toplevel
  mesh = Mesh(np.array([compat.evaluation_device()]), (compat.PMAP_AXIS,))
  return jax.device_put(p, NamedSharding(mesh, PartitionSpec()))


def evaluation_compiles(evaluator_cls, make_policy=None, params=None, places=None):
  """How many programs evaluations with committed params (as Brax's) compiled: three with the
  same params, or one with each of a list of params (as they come from training steps);
  places[i] puts the i-th on its device (on_the_evaluation_device without places)."""
  env = brax_wrappers.EpisodeWrapper(brax_wrappers.VmapWrapper(Drift()), 5, 1)
  if make_policy is None:
    make_policy = lambda gain: (lambda obs, key: (-gain * obs, {}))
    params = [jp.float32(0.5)] * 3
  ev = evaluator_cls(env, make_policy, num_eval_envs=2, episode_length=5, action_repeat=1,
                     key=jax.random.PRNGKey(0))
  for p, place in zip(params, places or [on_the_evaluation_device] * len(params)):
    ev.run_evaluation(place(p), {})
  return ev._generate_eval_unroll._cache_size()  # pylint: disable=protected-access


def test_committed_evaluator_compiles_its_evaluation_once():
  assert evaluation_compiles(acting.Evaluator) == 2  # Brax's own: the first call, then the rest
  assert evaluation_compiles(compat.committed_evaluator(acting.Evaluator)) == 1


def test_committed_evaluator_is_one_program_for_parameters_of_either_layout():
  """Parameters laid out over the pmap mesh (as Brax's training returns them, and as the
  benchmark evaluates them) and a run's, one array each on the device, run one program."""
  layouts = [on_a_pmap_mesh, on_the_evaluation_device, on_a_pmap_mesh]
  evaluator = compat.committed_evaluator(acting.Evaluator)
  assert evaluation_compiles(evaluator, places=layouts) == 1
  assert evaluation_compiles(acting.Evaluator, places=layouts) == 3  # Brax's own


@pytest.mark.parametrize("distribution", policy.DISTRIBUTIONS)
def test_policy_init_is_strongly_typed_so_evaluation_compiles_once(distribution):
  """Brax's 'normal' policy inits its log std weak-typed and an update makes it strong, so
  its evaluation compiled twice (jit keys on weak types); train.network_factory's init
  (compat.strongly_typed) is not weak-typed anywhere."""
  from brax.training.acme import running_statistics, specs  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  net = registry.load("smoke").network
  net.distribution = distribution
  nets = train.network_factory(net)(1, 1)
  params = nets.policy_network.init(jax.random.PRNGKey(0))
  assert not any(jax.typeof(x).weak_type for x in jax.tree.leaves(params))
  norm = running_statistics.init_state(specs.Array((1,), jp.float32))
  updated = lambda p: jax.tree.map(lambda x: x + np.float32(0.0), p)  # strong, as Adam's
  evaluator = compat.committed_evaluator(acting.Evaluator)
  make_policy = ppo_networks.make_inference_fn(nets)
  runs = [(norm, params), (norm, updated(params)), (norm, updated(params))]
  assert evaluation_compiles(evaluator, make_policy, runs) == 1
  if distribution == "normal":  # the cause: Brax's own init, evaluated before and after
    brax_params = ppo_networks.make_ppo_networks(
        1, 1, distribution_type=distribution, noise_std_type="log").policy_network.init(
            jax.random.PRNGKey(0))
    runs = [(norm, brax_params), (norm, updated(brax_params))]
    assert evaluation_compiles(evaluator, make_policy, runs) == 2


COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


def pmap_compiles(replicate):
  """How many programs three chained calls of a pmap compile, from replicate's arrays."""
  f = jax.pmap(lambda x: jax.tree.map(lambda v: v * 2.0, x), axis_name=compat.PMAP_AXIS)
  x = replicate({"w": np.ones(3, np.float32)}, jax.local_devices())
  counting, events = [True], []
  jax.monitoring.register_event_duration_secs_listener(
      lambda name, _secs, **_kw: events.append(name) if counting[0] and name == COMPILE_EVENT else None)
  for _ in range(3):
    x = f(x)
  counting[0] = False
  return len(events)


def test_replicated_on_the_pmap_axis_compiles_brax_s_epoch_once():
  compat.ensure_device_put_replicated()
  assert pmap_compiles(jax.device_put_replicated) == 2  # jax's own: the first call, then the rest
  assert pmap_compiles(compat.device_put_replicated_on_pmap_axis) == 1
