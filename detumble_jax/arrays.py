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
  return xp.stack([
      xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
      xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
      xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
  ])


def free_body_velocity(qvel6, quat, com_local):
  """World-frame CoM linear velocity (m/s) and angular velocity (rad/s) of a free body.

  MuJoCo's free-joint qvel holds the world-frame velocity of the body origin and the
  angular velocity in the body frame; com_local is the CoM in the body frame (m).
  """
  xp = xp_of(qvel6, quat, com_local)
  rot = quat_to_mat(quat)
  w_world = rot @ qvel6[3:6]
  v_com = qvel6[0:3] + xp.cross(w_world, rot @ com_local)
  return v_com, w_world


def free_joint_qvel(v_com, w_world, quat, com_local):
  """Free-joint qvel (origin velocity, body-frame rate) giving a CoM velocity and rate."""
  xp = xp_of(v_com, w_world, quat, com_local)
  rot = quat_to_mat(quat)
  v_origin = v_com - xp.cross(w_world, rot @ com_local)
  return xp.concatenate([v_origin, rot.T @ w_world])
