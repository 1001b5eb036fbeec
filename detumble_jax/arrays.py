"""Array-namespace dispatch and the rigid-body math shared by MJX and C MuJoCo."""

import numpy as np


def xp_of(*arrays):
  """Returns jax.numpy if any argument is a JAX array (or tracer), else numpy."""
  for a in arrays:
    if type(a).__module__.startswith(("jax", "jaxlib")):
      import jax.numpy as jp  # pylint: disable=import-outside-toplevel
      return jp
  return np


def quat_to_mat(q):
  """Rotation matrix (body to world) of a unit quaternion w x y z."""
  xp = xp_of(q)
  w, x, y, z = q[0], q[1], q[2], q[3]
  if xp is np:  # one array from Python floats: 3x faster than stacking in the replay loop
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
  return xp.stack([
      xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
      xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
      xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
  ])


def cross(a, b):
  """a x b of two 3-vectors (np.cross is slow on single vectors)."""
  xp = xp_of(a, b)
  if xp is np:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])
  return xp.cross(a, b)


def free_body_velocity(qvel6, quat, com_local):
  """World-frame CoM linear velocity (m/s) and angular velocity (rad/s) of a free body.

  MuJoCo's free-joint qvel holds the world-frame velocity of the body origin and the
  angular velocity in the body frame; com_local is the CoM in the body frame (m).
  """
  rot = quat_to_mat(quat)
  w_world = rot @ qvel6[3:6]
  v_com = qvel6[0:3] + cross(w_world, rot @ com_local)
  return v_com, w_world


def free_joint_qvel(v_com, w_world, quat, com_local):
  """Free-joint qvel (origin velocity, body-frame rate) giving a CoM velocity and rate."""
  xp = xp_of(v_com, w_world, quat, com_local)
  rot = quat_to_mat(quat)
  v_origin = v_com - cross(w_world, rot @ com_local)
  return xp.concatenate([v_origin, rot.T @ w_world])
