"""The reward of eq. (1)-(3), the safety term and the system term, one pure function per term.

Every function takes numpy or jax.numpy arrays, of one episode or of a block of episodes
(leading axes; a term is then one value per episode). Velocities are true (noise-free),
world frame, at the CoM: m/s and rad/s. Weights carry their sign (Table II).
Squared norms are used for the regularisation and energy sums (Isaac Lab's
joint_vel_l2 / joint_torques_l2 / action_rate_l2 convention, which the paper's
weights were tuned with); the energy terms use the normalised commands (unit range),
since in newtons the thruster term alone would outweigh the whole detumble reward.
The system term (system_penalty) is not in the paper; config.py's default weights are 0.
"""

from detumble_jax.arrays import matvec, sq_norm, transpose, xp_of

# Bound on each action entry in the penalty terms (unit range): a Gaussian policy's
# exploration beyond the env's clip to [-1, 1] is still charged, up to 3 times the range,
# and no action (inf, 1e20) makes a penalty non-finite or dominate every other term.
PENALTY_ACTION_BOUND = 3.0

TERMS = ("wide", "fine", "qvel", "torque", "jitter", "arms", "thrust", "wheel", "collision",
         "system")


def detumble_wide(v_b, w_b, v_deb, w_deb, w_v, w_w, sigma_v, sigma_w):
  """r_wide = sum_i w_v exp(-|v_i|^2 / sigma_v) + w_w exp(-|w_i|^2 / sigma_w), i in {b, deb}."""
  xp = xp_of(v_b, w_b, v_deb, w_deb)
  lin = xp.exp(-sq_norm(v_b) / sigma_v) + xp.exp(-sq_norm(v_deb) / sigma_v)
  ang = xp.exp(-sq_norm(w_b) / sigma_w) + xp.exp(-sq_norm(w_deb) / sigma_w)
  return w_v * lin + w_w * ang


def detumble_fine(v_b, w_b, v_deb, w_deb, w_v_fine, w_w_fine):
  """r_fine = sum_i w_v,fine sum |v_i|^0.5 + w_w,fine sum |w_i|^0.5 (per-axis roots)."""
  xp = xp_of(v_b, w_b, v_deb, w_deb)
  root = lambda x: xp.sum(xp.sqrt(xp.abs(x)), axis=-1)
  return w_v_fine * (root(v_b) + root(v_deb)) + w_w_fine * (root(w_b) + root(w_deb))


def system_rates(kin, rate_map):
  """(v_c m/s, w_c rad/s), base frame: the coupled system's P / M and I_c^-1 L_c.

  rate_map (6, 20) is the capture keyframe's, nominal target (momentum.system_rate_map):
  exact at rest, where both are zero, and a first-order estimate while the arms move.
  """
  xp = xp_of(kin.v_base, kin.qdot, rate_map)
  rt = transpose(kin.rot_base)  # world -> base frame
  x = xp.concatenate([matvec(rt, kin.v_base), matvec(rt, kin.w_base), kin.qdot], axis=-1)
  h = matvec(xp.asarray(rate_map), x)
  return h[..., :3], h[..., 3:]


def system_penalty(v_c, w_c, w_v_sys, w_w_sys):
  """w_v,sys sum |v_c|^0.5 + w_w,sys sum |w_c|^0.5: r_fine's form on the system's rates.

  Not in the paper (weights 0 by default). Only the thrusters and wheels change the
  system's momentum, so this term speaks to them alone, where the body rates of r_wide and
  r_fine can also be lowered by the arms holding the target against a turning base.
  """
  xp = xp_of(v_c, w_c)
  root = lambda x: xp.sum(xp.sqrt(xp.abs(x)), axis=-1)
  return w_v_sys * root(v_c) + w_w_sys * root(w_c)


def joint_velocity_penalty(qdot, w_qvel):
  """w_qdot * sum qdot^2 (rad/s)."""
  return w_qvel * sq_norm(qdot)


def joint_torque_penalty(tau, w_torque):
  """w_tau * sum tau^2 (N m), the servo torques actually applied."""
  return w_torque * sq_norm(tau)


def penalty_action(action):
  """The action as the penalty terms read it: NaN -> 0, clipped to +-PENALTY_ACTION_BOUND."""
  xp = xp_of(action)
  return xp.clip(xp.where(xp.isnan(action), 0.0, action), -PENALTY_ACTION_BOUND,
                 PENALTY_ACTION_BOUND)


def jitter_penalty(action, prev_action, w_jitter):
  """w_jitter * ||a_t - a_{t-1}||^2 over the whole 20-vector."""
  return w_jitter * sq_norm(action - prev_action)


def arm_energy(dq_unit, w_arms):
  """w_arms * sum dq^2, joint deltas in unit range (the command before the env's clip)."""
  return w_arms * sq_norm(dq_unit)


def thrust_energy(unit_wrench, w_thrust):
  """w_th * sum f_b^2, applied (filtered) thrust as a fraction of f_max."""
  return w_thrust * sq_norm(unit_wrench[..., 0:3])


def wheel_energy(unit_wrench, w_wheel):
  """w_rt * sum tau_b^2, applied (filtered) wheel torque as a fraction of tau_max."""
  return w_wheel * sq_norm(unit_wrench[..., 3:6])


def collision_penalty(n_collisions, w_collision):
  """w_C * n_C."""
  return w_collision * n_collisions


def reward_terms(kin, tau, action, prev_action, unit_wrench, n_collisions, rw, rate_map):
  """All terms by name (see TERMS); rw is the reward config.

  action and prev_action are the policy's 20-vectors as it sent them, before the env clips
  them to [-1, 1] (Isaac Lab's action_rate_l2 takes the raw action too): a Gaussian policy
  cannot lower the jitter of its own exploration noise by pushing its mean into the clip.
  The jitter and arm terms read them through penalty_action (NaN as 0, each entry within
  +-PENALTY_ACTION_BOUND), so every term is finite for any action, inf and NaN included.
  tanh_normal actions lie in [-1, 1], where raw, bounded and clipped agree.
  """
  action, prev_action = penalty_action(action), penalty_action(prev_action)
  v_c, w_c = system_rates(kin, rate_map)
  return {
      "wide": detumble_wide(kin.v_base, kin.w_base, kin.v_deb, kin.w_deb,
                            rw.w_v, rw.w_w, rw.sigma_v, rw.sigma_w),
      "fine": detumble_fine(kin.v_base, kin.w_base, kin.v_deb, kin.w_deb,
                            rw.w_v_fine, rw.w_w_fine),
      "qvel": joint_velocity_penalty(kin.qdot, rw.w_qvel),
      "torque": joint_torque_penalty(tau, rw.w_torque),
      "jitter": jitter_penalty(action, prev_action, rw.w_jitter),
      "arms": arm_energy(action[..., 0:14], rw.w_arms),
      "thrust": thrust_energy(unit_wrench, rw.w_thrust),
      "wheel": wheel_energy(unit_wrench, rw.w_wheel),
      "collision": collision_penalty(n_collisions, rw.w_collision),
      "system": system_penalty(v_c, w_c, rw.w_v_sys, rw.w_w_sys),
  }


def total_reward(terms):
  """R = R_detumble + R_reg + R_energy + R_safe."""
  return sum(terms[name] for name in TERMS)
