"""Array-namespace dispatch and the rigid-body math shared by MJX and C MuJoCo.

Every function takes one episode's arrays or a block of them: vectors and matrices are the
last one or two axes, any axes before them are episodes (numpy or jax.numpy).
"""

import numpy as np


def xp_of(*arrays):
  """Returns jax.numpy if any argument is a JAX array (or tracer), else numpy."""
  for a in arrays:
    if type(a).__module__.startswith(("jax", "jaxlib")):
      import jax.numpy as jp  # pylint: disable=import-outside-toplevel
      return jp
  return np


def quat_to_mat(q):
  """Rotation matrix (..., 3, 3) (body to world) of unit quaternions (..., 4), w x y z."""
  xp = xp_of(q)
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  xx, yy, zz = x * x, y * y, z * z
  xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
  rows = [[1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
          [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
          [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)]]
  if xp is np:  # one array from the nine entries: 3x faster than stacking in the replay loop
    m = np.array(rows)  # (3, 3, ...)
    return m.transpose(tuple(range(2, m.ndim)) + (0, 1))
  return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def cross(a, b):
  """a x b of 3-vectors (..., 3) (np.cross is slow on single vectors)."""
  xp = xp_of(a, b)
  if xp is np:
    c = [a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
         a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]]
    return np.array(c) if np.ndim(c[0]) == 0 else np.stack(c, axis=-1)
  return xp.cross(a, b)


def matvec(m, v):
  """m v of matrices (..., n, k) and vectors (..., k), broadcast over the leading axes."""
  if m.ndim == 2 and v.ndim == 1:
    return m @ v
  return (m @ v[..., None])[..., 0]


def sq_norm(v):
  """|v|^2 over the last axis."""
  return xp_of(v).sum(v * v, axis=-1)


def transpose(m):
  """The transposes of matrices (..., n, k)."""
  return xp_of(m).swapaxes(m, -1, -2)


def free_body_velocity(qvel6, quat, com_local):
  """World-frame CoM linear velocity (m/s) and angular velocity (rad/s) of a free body.

  MuJoCo's free-joint qvel holds the world-frame velocity of the body origin and the
  angular velocity in the body frame; com_local is the CoM in the body frame (m).
  """
  return rotated_body_velocity(qvel6, quat_to_mat(quat), com_local)


def rotated_body_velocity(qvel6, rot, com_local):
  """free_body_velocity of a body whose rotation matrix (body to world) is rot."""
  w_world = matvec(rot, qvel6[..., 3:6])
  v_com = qvel6[..., 0:3] + cross(w_world, matvec(rot, com_local))
  return v_com, w_world


def free_joint_qvel(v_com, w_world, quat, com_local):
  """Free-joint qvel (origin velocity, body-frame rate) giving a CoM velocity and rate."""
  xp = xp_of(v_com, w_world, quat, com_local)
  rot = quat_to_mat(quat)
  v_origin = v_com - cross(w_world, matvec(rot, com_local))
  return xp.concatenate([v_origin, matvec(transpose(rot), w_world)], axis=-1)
