"""Initial-state sampling, the curriculum level and the target's inertial randomization."""

from typing import NamedTuple

from detumble_jax.arrays import xp_of

N_UNIFORMS = 13  # 3 v + 3 w + 1 mass + 3 inertia + 3 CoM


class TargetDraw(NamedTuple):
  """One episode's target: initial CoM velocity and rate (world), inertial parameters."""
  v0: object  # m/s, world
  w0: object  # rad/s, world
  mass: object  # kg
  inertia: object  # kg m^2, principal, target frame
  com: object  # m, CoM in the target frame (nominal is the origin)


class Schedule(NamedTuple):
  """The curriculum's run state: set by the training budget and the resume point, not by
  the config (which holds the curriculum's shape: end_fraction, fixed_level)."""
  total_steps_per_env: int = 1  # policy steps each env takes in the whole run
  start_steps_per_env: int = 0  # policy steps each env had taken when this training started


def schedule(num_timesteps: int, num_envs: int, done_steps: int = 0) -> Schedule:
  """The Schedule of a run of num_timesteps env steps over num_envs envs, of which
  done_steps were done before this training (a resume's checkpoint)."""
  return Schedule(max(1, num_timesteps // num_envs), done_steps // num_envs)


def curriculum_level(progress_steps, cfg, run: Schedule = Schedule()):
  """Level in [0, 1]: linear in this env's policy steps until end_fraction of the run."""
  c = cfg.curriculum
  if c.fixed_level >= 0:
    return c.fixed_level + 0.0 * progress_steps
  xp = xp_of(progress_steps)
  ramp = c.end_fraction * run.total_steps_per_env
  return xp.clip(progress_steps / ramp, 0.0, 1.0)


def draw_target(u, level, nominal_inertia, cfg):
  """Maps 13 uniforms in [0, 1) to a TargetDraw; velocities are scaled by the level."""
  xp = xp_of(u, level, nominal_inertia)
  ini = cfg.initial
  sym = 2.0 * u - 1.0  # uniform in [-1, 1)
  mass_ratio = 1.0 + ini.mass_scale * sym[6]
  return TargetDraw(
      v0=level * ini.v_max * sym[0:3],
      w0=level * ini.w_max * sym[3:6],
      mass=cfg.platform.target_mass * mass_ratio,
      inertia=xp.asarray(nominal_inertia) * mass_ratio * (1.0 + ini.inertia_scale * sym[7:10]),
      com=ini.com_offset * sym[10:13],
  )


def nominal_draw(v0, w0, nominal_inertia, cfg):
  """The nominal target (no inertial randomization) with the given initial velocities."""
  xp = xp_of(v0, w0, nominal_inertia)
  return TargetDraw(xp.asarray(v0), xp.asarray(w0), xp.asarray(cfg.platform.target_mass),
                    xp.asarray(nominal_inertia), xp.zeros(3))
