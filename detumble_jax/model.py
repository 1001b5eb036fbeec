"""Loads the scene and finds bodies, joints and actuators by name."""

import dataclasses
import importlib.resources
import pathlib

import mujoco
import numpy as np

ARM_JOINTS = tuple(f"{side}_j{i}" for side in ("left", "right") for i in range(1, 8))
WRENCH_ACTUATORS = ("base_fx", "base_fy", "base_fz", "base_tx", "base_ty", "base_tz")
KEYFRAME = "capture"


class SceneError(ValueError):
  """The scene file is missing or does not match the config."""


@dataclasses.dataclass(frozen=True)
class SceneIndex:
  """Static indices into qpos, qvel and the model, as numpy int arrays."""
  base_body: int
  target_body: int
  base_qpos: np.ndarray
  base_qvel: np.ndarray
  target_qpos: np.ndarray
  target_qvel: np.ndarray
  arm_qpos: np.ndarray
  arm_qvel: np.ndarray
  servo_actuators: np.ndarray
  wrench_actuators: np.ndarray
  keyframe: int
  pair_geoms: np.ndarray  # (npair, 2) geom ids of the counted contact pairs


def scene_path(name: str) -> pathlib.Path:
  """Absolute path of a scene file of detumble_jax.scenes (scenes/, installed as package data)."""
  return pathlib.Path(str(importlib.resources.files("detumble_jax.scenes") / name))


def load_model(cfg) -> mujoco.MjModel:
  """The MjModel of cfg.scene, the target compiled as a general body, cfg.solver applied.

  MuJoCo compiles a free body whose CoM is its frame origin as 'simple': a constant diagonal
  mass matrix, a sparsity without rotation-translation coupling, and xipos = xpos. The
  per-episode target mass, inertia and CoM offset written into the model would then be
  silently wrong (momentum drifts by ~1% in 0.2 s with a 5 mm offset), in C MuJoCo and in
  MJX alike, so the target is compiled with simple = 0 and its frames marked general.
  """
  path = scene_path(cfg.scene)
  if not path.is_file():
    raise SceneError(f"scene file not found: {path}")
  try:
    spec = mujoco.MjSpec.from_file(str(path))
    spec.body("target").simple = 0
    if cfg.solver.max_geom_pairs >= 1:  # read by MJX's collision driver only
      spec.add_numeric(name="max_geom_pairs", data=[cfg.solver.max_geom_pairs])
    model = spec.compile()
  except ValueError as e:
    raise SceneError(f"scene {path} does not compile: {e}") from e
  _general_frames(model, model.body("target").id)
  model.opt.iterations = cfg.solver.iterations
  model.opt.ls_iterations = cfg.solver.ls_iterations
  check_model(model, cfg)
  return model


def pair_lookup(model: mujoco.MjModel) -> np.ndarray:
  """(ngeom, ngeom) table from a sorted geom-id pair to its contact pair index."""
  table = np.zeros((model.ngeom, model.ngeom), np.int32)
  for i, (a, b) in enumerate(zip(model.pair_geom1, model.pair_geom2)):
    table[min(a, b), max(a, b)] = i
  return table


def _general_frames(m, body):
  """Marks a body's inertial, geom and site frames as not coinciding with the body frame."""
  none = int(mujoco.mjtSameFrame.mjSAMEFRAME_NONE)
  m.body_sameframe[body] = none
  m.geom_sameframe[m.geom_bodyid == body] = none
  m.site_sameframe[m.site_bodyid == body] = none


def _free_dofs(model, joint_name):
  jid = model.joint(joint_name).id
  return (np.arange(model.jnt_qposadr[jid], model.jnt_qposadr[jid] + 7),
          np.arange(model.jnt_dofadr[jid], model.jnt_dofadr[jid] + 6))


def scene_index(model: mujoco.MjModel) -> SceneIndex:
  """Indices of the named parts of the scene."""
  base_qpos, base_qvel = _free_dofs(model, "base_free")
  target_qpos, target_qvel = _free_dofs(model, "target_free")
  joints = [model.joint(n).id for n in ARM_JOINTS]
  return SceneIndex(
      base_body=model.body("base").id,
      target_body=model.body("target").id,
      base_qpos=base_qpos, base_qvel=base_qvel,
      target_qpos=target_qpos, target_qvel=target_qvel,
      arm_qpos=np.asarray(model.jnt_qposadr[joints]),
      arm_qvel=np.asarray(model.jnt_dofadr[joints]),
      servo_actuators=np.asarray([model.actuator(n).id for n in ARM_JOINTS]),
      wrench_actuators=np.asarray([model.actuator(n).id for n in WRENCH_ACTUATORS]),
      keyframe=model.key(KEYFRAME).id,
      pair_geoms=np.stack([model.pair_geom1, model.pair_geom2], axis=1),
  )


def check_model(model: mujoco.MjModel, cfg) -> None:
  """Raises SceneError where the scene disagrees with the config."""
  idx = scene_index(model)
  expect = [
      ("timestep", model.opt.timestep, cfg.timing.physics_dt),
      ("base mass", model.body_mass[idx.base_body], cfg.platform.base_mass),
      ("target mass", model.body_mass[idx.target_body], cfg.platform.target_mass),
  ]
  for what, got, want in expect:
    if not np.isclose(got, want, rtol=1e-9):
      raise SceneError(f"scene {cfg.scene}: {what} is {got}, config says {want}")
  if model.nu != len(ARM_JOINTS) + len(WRENCH_ACTUATORS):
    raise SceneError(f"scene {cfg.scene}: {model.nu} actuators, expected 20")
  if np.any(idx.servo_actuators != np.arange(14)) or np.any(idx.wrench_actuators != np.arange(14, 20)):
    raise SceneError(f"scene {cfg.scene}: actuators must be the 14 servos then the 6 wrench axes")


def nominal_target_inertia(model: mujoco.MjModel) -> np.ndarray:
  """The scene's principal inertia of the target (kg m^2)."""
  return np.array(model.body_inertia[model.body("target").id])


def subtree_mass_map(model: mujoco.MjModel, body: int):
  """(base, per_kg): body_subtreemass = base + per_kg * m for a body of mass m (kg).

  per_kg is 1 on the body and its ancestors (the world included), 0 elsewhere.
  """
  per_kg = np.zeros(model.nbody)
  b = body
  while True:
    per_kg[b] = 1.0
    if b == 0:
      break
    b = int(model.body_parentid[b])
  return np.array(model.body_subtreemass) - per_kg * model.body_mass[body], per_kg


def base_com(model: mujoco.MjModel) -> np.ndarray:
  """The base's CoM in its body frame (m)."""
  return np.array(model.body_ipos[model.body("base").id])


def broadphase_groups(model: mujoco.MjModel) -> list:
  """Pair indices grouped as MJX's collision driver groups them: by geom types and condim."""
  groups = {}
  for i, (g1, g2) in enumerate(zip(model.pair_geom1, model.pair_geom2)):
    key = (*sorted((int(model.geom_type[g1]), int(model.geom_type[g2]))), int(model.pair_dim[i]))
    groups.setdefault(key, []).append(i)
  return [np.asarray(groups[k]) for k in sorted(groups)]


def sphere_gaps(xpos, pair_geoms, rbound, xp=np):
  """Per pair, centre distance minus the bounding radii (m): < 0 where the pair may touch."""
  a, b = pair_geoms[:, 0], pair_geoms[:, 1]
  return xp.linalg.norm(xpos[a] - xpos[b], axis=-1) - rbound[a] - rbound[b]


def broadphase_overflow(gaps, groups, k, xp=np):
  """Pairs that may touch beyond the k per group that MJX's broad phase keeps (0: exact)."""
  if k < 1:
    return xp.zeros(())
  return sum(xp.maximum(xp.sum(gaps[g] < 0) - k, 0) for g in groups)


def colliding_pairs_cpu(model: mujoco.MjModel, data: mujoco.MjData) -> int:
  """Number of counted pairs in penetration (distance < 0) in a C MuJoCo state."""
  pairs = set()
  for i in range(data.ncon):
    c = data.contact[i]
    if c.dist < 0:
      pairs.add((min(c.geom1, c.geom2), max(c.geom1, c.geom2)))
  return len(pairs)
