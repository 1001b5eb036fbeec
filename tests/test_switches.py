"""detumble_jax.switches: each switch reaches the program it changes, and one PPO training
iteration with it on gives the parameters that it gives with it off."""

from brax.envs.base import Env, State
from brax.training.agents.ppo import losses
from brax.training.agents.ppo import train as ppo
import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax.experiments import registry
from detumble_jax import compat, experiment, switches, train


class Drift(Env):
  """Three floats that the action pushes through a matmul: PPO's smallest full iteration."""

  def reset(self, rng):
    obs = jax.random.uniform(rng, (3,), minval=-1.0, maxval=1.0)
    return State(pipeline_state=None, obs=obs, reward=jp.zeros(()), done=jp.zeros(()))

  def step(self, state, action):
    obs = 0.9 * state.obs + action @ jp.eye(2, 3)
    return state.replace(obs=obs, reward=-jp.sum(obs ** 2))

  @property
  def observation_size(self):
    return 3

  @property
  def action_size(self):
    return 2

  @property
  def backend(self):
    return "none"


def smoke(*overrides):
  cfg = registry.load("smoke")
  for o in overrides:
    experiment.apply_override(cfg, o)
  experiment.validate(cfg)
  return cfg


def one_iteration(cfg):
  """The (normaliser, policy, value) params after one training step of smoke's PPO on Drift."""
  p = cfg.ppo
  args = {k: v for k, v in p.items() if k not in ("num_timesteps", "num_evals")}
  per_iter = p.batch_size * p.num_minibatches * p.unroll_length
  with compat.compile_once(), switches.applied(cfg):  # as train.train_with_brax runs it
    _, params, _ = ppo.train(environment=Drift(), num_timesteps=per_iter, num_evals=1,
                             run_evals=False, episode_length=cfg.env.timing.episode_steps,
                             network_factory=train.network_factory(cfg.network), **args)
  return params


@pytest.fixture(scope="module")
def baseline():
  return one_iteration(smoke())


def leaves_differ(a, b) -> float:
  return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_unrolled_gae_is_brax_gae_without_its_loop(baseline):
  args = (jp.zeros((24, 5)), jp.zeros((24, 5)), jp.ones((24, 5)), jp.ones((24, 5)), jp.ones(5))
  rolled = jax.jit(losses.compute_gae).lower(*args).as_text()
  with switches.unrolled_gae():
    unrolled = jax.jit(losses.compute_gae).lower(*args).as_text()
    got = jax.jit(losses.compute_gae)(*args)
  assert "stablehlo.while" in rolled and "stablehlo.while" not in unrolled
  for x, y in zip(got, jax.jit(losses.compute_gae)(*args)):
    np.testing.assert_array_equal(x, y)
  assert losses.compute_gae.__name__ == "compute_gae" and not hasattr(losses.compute_gae,
                                                                      "__wrapped__")
  # one PPO iteration: the same parameters, bit for bit on XLA:CPU
  assert leaves_differ(one_iteration(smoke("run.unroll_gae=true")), baseline) == 0.0


def network_dots(precision) -> list:
  """The dot_general lines of the smoke policy's and value function's lowered apply."""
  from brax.training.acme import running_statistics, specs  # pylint: disable=import-outside-toplevel
  cfg = smoke(f"network.matmul_precision={precision}")
  nets = train.network_factory(cfg.network)(3, 2)
  norm = running_statistics.init_state(specs.Array((3,), jp.float32))
  dots = []
  for net in (nets.policy_network, nets.value_network):
    params = net.init(jax.random.PRNGKey(0))
    text = jax.jit(net.apply).lower(norm, params, jp.ones((4, 3))).as_text()
    dots += [line for line in text.splitlines() if "stablehlo.dot_general" in line]
  return dots


def test_matmul_precision_reaches_the_networks_dots(baseline):
  layers = 2 * (len(smoke().network.policy_hidden) + 1)
  dots = network_dots("BF16_BF16_F32")
  assert len(dots) == layers
  assert all("lhs_precision_type = bf16" in d and "accumulation_type = f32" in d for d in dots)
  assert all("HIGHEST" not in d and "algorithm" not in d for d in network_dots(None))
  dots = network_dots("float32")
  assert len(dots) == layers and all("precision = [HIGHEST, HIGHEST]" in d for d in dots)
  # XLA:CPU computes float32 dots in float32 whatever is asked: the same parameters (its
  # emitter for small dots at optimisation level 0 refuses BF16_BF16_F32, so float32 here)
  assert leaves_differ(one_iteration(smoke("network.matmul_precision=float32")), baseline) == 0.0


def test_off_by_default_and_a_bad_precision_is_refused():
  cfg = registry.load("paper")
  assert switches.matmul_precision(cfg.network) is None and not switches.unroll_gae(cfg)
  with pytest.raises(experiment.ConfigError, match="network.matmul_precision"):
    smoke("network.matmul_precision=float16")
  # a config saved before the keys existed runs with them off
  d = experiment.json.loads(experiment.to_json(registry.load("smoke")))
  del d["network"]["matmul_precision"], d["run"]["unroll_gae"]
  old = experiment.from_dict(d)
  experiment.validate(old)
  assert switches.matmul_precision(old.network) is None and not switches.unroll_gae(old)
