"""The MJX-Warp backend without a GPU: its collision counter on contact buffers made by
hand, one env and a vmapped batch, and the choice of implementation with its errors."""

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import backend, env as env_lib, train

# Five geoms and three counted pairs: (0, 1) -> pair 0, (1, 2) -> pair 1, (3, 4) -> pair 2.
PAIRS = ((0, 1), (1, 2), (3, 4))


def pair_table():
  """(ngeom, ngeom) sorted geom pair -> pair index, as model.pair_lookup builds it."""
  table = np.zeros((5, 5), np.int32)
  for i, (a, b) in enumerate(PAIRS):
    table[a, b] = i
  return table


def contact_buffer(contacts, size=8):
  """Warp's contact fields from [(geom1, geom2, dist (m), world)]: the valid contacts first,
  the rest of the buffer filled with contacts that must be ignored (deep, but beyond nacon)."""
  rows = list(contacts) + [(1, 2, -1.0, 0)] * (size - len(contacts))
  geom = jp.asarray([[a, b] for a, b, _, _ in rows], jp.int32)
  dist = jp.asarray([d for _, _, d, _ in rows], jp.float32)
  world = jp.asarray([w for _, _, _, w in rows], jp.int32)
  return geom, dist, world, jp.asarray([len(contacts)], jp.int32)


# World 0: pair 0 touched twice, the closer contact 1 cm deep (its geoms in either order);
# pair 1 2 mm apart; pair 2 1 mm deep: 2 pairs in penetration. World 1: pair 1 3 cm deep,
# pair 2 exactly touching (0 m, not penetrating): 1. World 2: nothing: 0.
CONTACTS = [(1, 0, 0.02, 0), (0, 1, -0.01, 0), (1, 2, 0.002, 0), (4, 3, -0.001, 0),
            (2, 1, -0.03, 1), (3, 4, 0.0, 1)]
PER_WORLD = [2.0, 1.0, 0.0]


def test_warp_counter_of_one_env_counts_its_pairs_in_penetration():
  """One env (no vmap): every valid contact is its own, the world ids are not read."""
  count = env_lib.warp_collision_counter(pair_table(), len(PAIRS))
  world0 = [c for c in CONTACTS if c[3] == 0]
  geom, dist, world, nacon = contact_buffer(world0)
  assert float(count(geom, dist, world, nacon, jp.zeros(()))) == PER_WORLD[0]
  geom, dist, world, nacon = contact_buffer([])
  assert float(count(geom, dist, world, nacon, jp.zeros(()))) == 0.0


def test_warp_counter_under_vmap_counts_each_world_from_the_shared_buffer():
  """A batch of 3 envs shares one buffer (contact__worldid says whose each contact is); the
  count is batched through the per-env anchor, the time; a batched buffer is refused."""
  count = env_lib.warp_collision_counter(pair_table(), len(PAIRS))
  geom, dist, world, nacon = contact_buffer(CONTACTS)
  per_env = jax.vmap(count, in_axes=(None, None, None, None, 0))
  got = per_env(geom, dist, world, nacon, jp.zeros(3))
  np.testing.assert_array_equal(np.asarray(got), PER_WORLD)
  np.testing.assert_array_equal(np.asarray(jax.jit(per_env)(geom, dist, world, nacon,
                                                            jp.zeros(3))), PER_WORLD)
  with pytest.raises(ValueError, match="batch-shared"):
    jax.vmap(count, in_axes=(0, None, None, None, 0))(jp.stack([geom] * 3), dist, world,
                                                      nacon, jp.zeros(3))


def test_penetrating_pairs_takes_each_pairs_closest_valid_contact():
  """The reduction both backends share: a pair counts once, by its closest valid contact."""
  geom = jp.asarray([[0, 1], [1, 0], [3, 4], [1, 2]], jp.int32)
  dist = jp.asarray([0.01, -0.002, -0.5, -0.1], jp.float32)
  world = jp.asarray([0, 0, 1, 1], jp.int32)
  valid = jp.asarray([True, True, True, False])  # the last is beyond the buffer's contacts
  got = env_lib.penetrating_pairs(geom, dist, world, valid, pair_table(), len(PAIRS), 2)
  np.testing.assert_array_equal(np.asarray(got), [1.0, 1.0])


def test_auto_is_warp_only_with_warp_lang_and_a_cuda_device(monkeypatch):
  for installed, cuda, want in ((True, True, "warp"), (True, False, "jax"),
                                (False, True, "jax"), (False, False, "jax")):
    monkeypatch.setattr(backend, "warp_installed", lambda v=installed: v)
    monkeypatch.setattr(backend, "cuda_device", lambda v=cuda: v)
    assert backend.resolve("auto") == want, (installed, cuda)
    assert backend.resolve("jax") == "jax"


def test_warp_without_warp_lang_and_an_unknown_impl_are_errors(monkeypatch):
  monkeypatch.setattr(backend, "warp_installed", lambda: False)
  with pytest.raises(backend.BackendError, match=r"solver.impl = 'warp' needs warp-lang"):
    backend.resolve("warp")
  with pytest.raises(backend.BackendError,
                     match=r"solver.impl must be one of auto, jax, warp, got 'cuda'"):
    backend.resolve("cuda")
  # MJX-Warp also runs on a CPU device: with warp-lang, "warp" is not refused for want of a GPU
  monkeypatch.setattr(backend, "warp_installed", lambda: True)
  monkeypatch.setattr(backend, "cuda_device", lambda: False)
  assert backend.resolve("warp") == "warp"


def test_training_with_warp_but_no_warp_lang_is_one_line(monkeypatch, tmp_path, capsys):
  """Refused while the env is built, before the run directory is made."""
  monkeypatch.setattr(backend, "warp_installed", lambda: False)
  out = tmp_path / "run"
  assert train.main(["--exp", "smoke", "--set", "env.solver.impl=warp", "--out", str(out),
                     "--quiet"]) == 2
  err = capsys.readouterr().err.strip()
  assert err == "error: solver.impl = 'warp' needs warp-lang (pip install -e '.[gpu]')", err
  assert not out.exists()
