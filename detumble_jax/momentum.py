"""The coupled system's momentum as linear maps of the rates the policy observes.

At the capture keyframe (C MuJoCo, float64, the nominal target), with the target carried
rigidly by both grippers: base-frame [v_b, w_b, qdot] (20) -> base-frame linear momentum
and angular momentum about the combined CoM. The baseline controller damps these; the
reward's optional system term (rewards.system_penalty) reads them as rates.
"""

import mujoco
import numpy as np

from detumble_jax import model as model_lib
from detumble_jax.control import N_JOINTS

TOOL_SITES = ("left_tool", "right_tool")  # weld site1 of each grasp (on the grippers)
N_RATES = 6 + N_JOINTS  # v_b, w_b, qdot


def skew(r):
  """The matrix [r]x with [r]x y = r x y."""
  return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def keyframe_data(mj_model):
  """C MuJoCo data at the capture keyframe, kinematics computed."""
  d = mujoco.MjData(mj_model)
  mujoco.mj_resetDataKeyframe(mj_model, d, mj_model.key(model_lib.KEYFRAME).id)
  mujoco.mj_forward(mj_model, d)
  return d


def body_jacobians(m, d, body):
  """World-frame (3, nv) Jacobians of a body's CoM linear velocity and of its angular velocity."""
  jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  mujoco.mj_jacBodyCom(m, d, jacp, jacr, body)
  return jacp, jacr


def combined_com(m, d):
  """Total mass (kg) and CoM (m, world) of every body."""
  mass = m.body_mass[1:]
  return mass.sum(), (mass[:, None] * d.xipos[1:]).sum(0) / mass.sum()


def world_inertia(m, d, body):
  """A body's inertia about its CoM in world axes (kg m^2)."""
  rot = d.ximat[body].reshape(3, 3)
  return rot @ np.diag(m.body_inertia[body]) @ rot.T


def momentum_jacobian(m, d):
  """(6, nv) world-frame [linear momentum; angular momentum about the combined CoM] from qvel."""
  _, com = combined_com(m, d)
  a = np.zeros((6, m.nv))
  for b in range(1, m.nbody):
    jacp, jacr = body_jacobians(m, d, b)
    a[:3] += m.body_mass[b] * jacp
    a[3:] += world_inertia(m, d, b) @ jacr + m.body_mass[b] * skew(d.xipos[b] - com) @ jacp
  return a


def composite_inertia(m, d):
  """Inertia (kg m^2, world axes) of all bodies, frozen, about the combined CoM (parallel axis)."""
  _, com = combined_com(m, d)
  inertia = np.zeros((3, 3))
  for b in range(1, m.nbody):
    r = d.xipos[b] - com
    inertia += world_inertia(m, d, b) + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
  return inertia


def site_twist_jacobian(m, d, site, point):
  """(6, nv) world twist [velocity of `point` moving with the site's body; rate] from qvel."""
  jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  sid = m.site(site).id
  mujoco.mj_jacSite(m, d, jacp, jacr, sid)
  return np.concatenate([jacp - skew(point - d.site_xpos[sid]) @ jacr, jacr])


def rates_to_qvel(m, d, idx):
  """(nv, 20) qvel from base-frame [v_b, w_b, qdot], the target carried rigidly by the grippers."""
  rot = d.xmat[idx.base_body].reshape(3, 3)  # base to world
  ipos = m.body_ipos[idx.base_body]
  e = np.zeros((m.nv, N_RATES))
  # free joint: world velocity of the body origin = R (v_b - w_b x ipos); body-frame rate = w_b
  e[idx.base_qvel[:3], :3] = rot
  e[idx.base_qvel[:3], 3:6] = rot @ skew(ipos)
  e[idx.base_qvel[3:], 3:6] = np.eye(3)
  e[idx.arm_qvel, 6:] = np.eye(N_JOINTS)
  # target: the mean twist of both tool sites (each a rigid weld), at the target origin
  origin = d.xpos[idx.target_body]
  twist = sum(site_twist_jacobian(m, d, s, origin) for s in TOOL_SITES) / len(TOOL_SITES)
  t_rot = d.xmat[idx.target_body].reshape(3, 3)
  e[idx.target_qvel[:3]] = twist[:3] @ e
  e[idx.target_qvel[3:]] = t_rot.T @ twist[3:] @ e  # free-joint rate is in the target frame
  return e


def base_frame_momentum_map(m, d, idx):
  """(6, 20) base-frame [P; L_c] from base-frame [v_b, w_b, qdot] at the keyframe."""
  rt = d.xmat[idx.base_body].reshape(3, 3).T
  a = momentum_jacobian(m, d) @ rates_to_qvel(m, d, idx)
  return np.concatenate([rt @ a[:3], rt @ a[3:]])


def base_frame_inertia(m, d, idx):
  """(3, 3) kg m^2: the frozen system's inertia about the combined CoM, base axes."""
  rt = d.xmat[idx.base_body].reshape(3, 3).T
  return rt @ composite_inertia(m, d) @ rt.T


def system_rate_map(mj_model):
  """(6, 20) base-frame [P / M (m/s); I_c^-1 L_c (rad/s)] from [v_b, w_b, qdot] at the keyframe."""
  idx = model_lib.scene_index(mj_model)
  d = keyframe_data(mj_model)
  mass, _ = combined_com(mj_model, d)
  h = base_frame_momentum_map(mj_model, d, idx)
  inertia = base_frame_inertia(mj_model, d, idx)
  return np.concatenate([h[:3] / mass, np.linalg.solve(inertia, h[3:])])
