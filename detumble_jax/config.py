"""The one config object: every constant of the paper, named once, with its unit."""

import math

from ml_collections import config_dict

from detumble_jax.backend import IMPLS

# Table II of the paper (reward weights); the sign is in the weight.
PAPER_REWARD_WEIGHTS = dict(
    w_v=5.0,  # linear velocity (wide)
    w_w=5.0,  # angular velocity (wide)
    w_v_fine=-0.5,  # linear velocity (fine)
    w_w_fine=-0.5,  # angular velocity (fine)
    w_qvel=-0.1,  # joint velocities
    w_torque=-0.001,  # joint torques
    w_jitter=-1.0,  # action jitter
    w_arms=-0.1,  # arm joint displacement
    w_thrust=-0.25,  # base thruster force
    w_wheel=-0.25,  # reaction wheel torque
    w_collision=-100.0,  # collision penalty
)

RATE_ENCODINGS = ("asinh", "linear")
MAX_HISTORY = 50  # frames of observation history (1 s at 50 Hz)
# Along replayed episodes at most 3 capsule-box pairs had overlapping bounding spheres (the
# only pairs that can touch); with the target pushed into the base, 6. k = 8 keeps every
# pair that can touch in both (metric broadphase_overflow counts any it would drop) and runs
# the capsule-box narrow phase on 8 of 22 pairs: --set env.solver.max_geom_pairs=8.
BROADPHASE_PAIRS = 8

# Datasheet units -> SI. Gyro datasheets give the angle random walk (ARW) in deg/sqrt(h),
# read off the Allan deviation at 1 s, and the bias instability in deg/h, its minimum
# (IEEE Std 952).
DEG = math.pi / 180.0  # rad
ARW_UNIT = DEG / 60.0  # 1 deg/sqrt(h) in rad/sqrt(s) (sqrt(3600 s) = 60 sqrt(s))
BIAS_UNIT = DEG / 3600.0  # 1 deg/h in rad/s
# Correlation time of the gyro bias's Gauss-Markov drift (s): an assumption, of the order of
# the averaging time at which these classes' Allan deviation reaches its minimum (10-1000 s).
GYRO_BIAS_TAU = 100.0

# Named gyro presets for the sensing group (with_flight_sensing). At the 20 ms policy step,
# ARW N gives a white rate noise of N / sqrt(0.02 s) per sample.
IMU_PRESETS = {
    # Tactical-grade MEMS IMU, the class of Sensonor STIM210/STIM300 and Analog Devices
    # ADIS1649x datasheets: ARW 0.1-0.3 deg/sqrt(h) (Sensonor: STIM210 0.10, STIM202 0.20),
    # bias instability 0.3-5 deg/h. 0.15 deg/sqrt(h) = 4.36e-5 rad/sqrt(s), 3.1e-4 rad/s per
    # 20 ms sample; 1 deg/h = 4.85e-6 rad/s.
    "tactical": dict(gyro_arw=0.15 * ARW_UNIT, gyro_bias_sigma=1.0 * BIAS_UNIT,
                     gyro_bias_tau=GYRO_BIAS_TAU),
    # Navigation-grade IMU, the class of ring-laser and fibre-optic gyro INS datasheets:
    # ARW ~0.002 deg/sqrt(h), bias instability ~0.01 deg/h. 0.002 deg/sqrt(h) = 5.8e-7
    # rad/sqrt(s), 4.1e-6 rad/s per 20 ms sample; 0.01 deg/h = 4.85e-8 rad/s.
    "navigation": dict(gyro_arw=0.002 * ARW_UNIT, gyro_bias_sigma=0.01 * BIAS_UNIT,
                       gyro_bias_tau=GYRO_BIAS_TAU),
}
# Kinova documents absolute joint position sensors (a magnetic sensor and an optical input
# encoder in the Gen3 user guide's actuator safeties) but no resolution: 2^18 counts per
# revolution (2.4e-5 rad a count) is an assumption, and so is a noise of one count.
GEN3_ENCODER_COUNTS = 2 ** 18
# The rest of the flight sensor set.
FLIGHT_SENSING = dict(
    base_velocity_sigma=2e-3,  # m/s, 1-sigma per axis: a relative-navigation filter's velocity
    encoder_counts=GEN3_ENCODER_COUNTS,
    encoder_noise=2.0 * math.pi / GEN3_ENCODER_COUNTS,  # rad, 1-sigma: one count
    target_latency_steps=5,  # 100 ms at 50 Hz: a vision pipeline's latency
)
# Thrusters as flown (all assumptions of the usual orders of magnitude for small
# thrusters): 5 ms minimum on-time (a 0.05 N s minimum impulse bit at 10 N, four on-time
# levels per 20 ms step), 2 % thrust magnitude error (1-sigma per thruster axis), 0.5 deg
# misalignment (1-sigma per axis of the rotation vector, thrusters and wheels), one step of
# command delay (the 20 ms of a sample-compute-actuate cycle).
FLIGHT_ACTUATION = dict(
    thruster_min_on_time=0.005,  # s
    thruster_scale_sigma=0.02,  # 1
    misalignment_sigma=0.5 * DEG,  # rad
    wrench_delay_steps=1,
)


class ConfigValueError(ValueError):
  """An env config key or value that check_kinds or validate refuses."""


def default_config() -> config_dict.ConfigDict:
  """Returns a fresh config holding the paper's values as defaults."""
  c = config_dict.ConfigDict()
  c.scene = "dual_gen3_satellite.xml"  # file name under scenes/

  c.timing = config_dict.ConfigDict(dict(
      physics_dt=0.005,  # s, 200 Hz physics (must equal the scene's timestep)
      substeps=4,  # physics steps per policy step: 50 Hz policy
      episode_steps=750,  # policy steps: 15 s
  ))

  # MJX solver settings, written over the scene's <option> at load (model.load_model).
  c.solver = config_dict.ConfigDict(dict(
      iterations=4,  # Newton iterations (max; MJX stops early when all converge)
      ls_iterations=8,  # line-search iterations per Newton iteration (max)
      # MJX broad phase: per geom-type group of contact pairs, run the narrow phase only on
      # the k pairs whose bounding spheres are nearest (-1: all 51 pairs). C MuJoCo ignores
      # it and tests every pair. BROADPHASE_PAIRS is the k checked to drop no contact (none
      # dropped in four H100 runs with it); the paper experiment sets it (bench/README.md),
      # -1 stays the env's default, exact like C MuJoCo.
      max_geom_pairs=-1,
      # "jax" | "warp" | "auto" (Warp on a CUDA GPU with warp-lang installed, else JAX);
      # see backend.py. C MuJoCo (the replayer) ignores it.
      impl="auto",
      # Warp only: contact buffer shared by all envs of a batch (MJX-Warp's naconmax), and
      # constraint rows per env (njmax): 2 welds x 6 + joint limits + contacts. Contacts
      # exist only in penetration (margin 0), so 8 per env at 32768 envs leaves room.
      naconmax=262144,
      njmax=96,
  ))

  c.platform = config_dict.ConfigDict(dict(
      base_mass=300.0,  # kg
      target_mass=30.0,  # kg, centre of the randomized range
      f_max=10.0,  # N per axis, thrusters
      tau_max=5.0,  # N m per axis, reaction wheels
      # delivered / commanded wrench per axis (fx fy fz tx ty tz): 1 is a healthy actuator;
      # the robustness suite weakens one thruster axis. The policy is not told.
      wrench_efficiency=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
  ))

  c.action = config_dict.ConfigDict(dict(
      # rad per 20 ms policy step: at most 0.25 rad/s of commanded joint motion, a fifth
      # of the Gen3's slowest speed limit (1.2218 rad/s, J5-J7). The arms only need slow
      # compliant motion here; at 0.02 rad (1 rad/s) the first H100 run's exploration
      # noise shook the grasped target at ~0.3 m/s, 30 times the initial speeds.
      dq_max=0.005,
      # first-order wrench filter F_t = kappa F* + (1 - kappa) F_{t-1}, per policy step:
      # kappa 0.2 is a time constant of -dt / ln(1 - kappa) = 0.09 s, a thruster/wheel lag.
      kappa=0.2,
  ))

  c.initial = config_dict.ConfigDict(dict(
      v_max=0.01,  # m/s per axis, target initial linear velocity bound
      w_max=0.05,  # rad/s per axis, target initial angular velocity bound
      mass_scale=0.2,  # target mass ~ target_mass * U(1 - s, 1 + s)
      inertia_scale=0.2,  # each principal inertia ~ nominal * (m / m0) * U(1 - s, 1 + s)
      com_offset=0.02,  # m per axis, target CoM offset ~ U(-c, c) in the target frame
  ))

  c.curriculum = config_dict.ConfigDict(dict(
      # level reaches 1 at 70% of training (of initial.Schedule, the run state that the
      # training budget sets)
      end_fraction=0.7,
      # >= 0 pins the level; < 0 follows the schedule. The default, 1, is the full
      # distribution (an imported env, evaluation); training experiments set -1.
      fixed_level=1.0,
      # the sensors' noise (every normal of sensing.py and the target estimate's) times the
      # episode's curriculum level: quiet sensors while the targets are slow
      sensor_noise=False,
  ))

  c.noise = config_dict.ConfigDict(dict(
      v_deb=5e-4,  # m/s, 1-sigma per axis, target linear velocity estimate
      w_deb=1e-3,  # rad/s, 1-sigma per axis, target angular velocity estimate
  ))

  # How the policy sees the rates, obs[0:18] (velocities, accelerations): "asinh"
  # gives asinh(x / scale), linear within one scale of rest and logarithmic beyond, so a
  # residual of 1e-4 m/s is as visible as a tumble of 1e-2 (Brax's running normaliser,
  # cumulative over the run, would otherwise size them by the early, fast episodes);
  # "linear" gives Table I's raw SI values. observe.decode_rates inverts either.
  c.observation = config_dict.ConfigDict(dict(
      rate_encoding="asinh",
      v_scale=1e-4,  # m/s (the target estimate's scale is at least its noise, c.noise)
      w_scale=1e-4,  # rad/s
      a_scale=5e-3,  # m/s^2 (v_scale over one 20 ms policy step)
      alpha_scale=5e-3,  # rad/s^2
      # qdot (obs[32:46]) encoded too, with its own scale. Off in the shipped policy's run;
      # one H100 run with it on did not lower the residual w_deb (docs/experiments.md).
      encode_qdot=False,
      qdot_scale=1e-4,  # rad/s
      # What a flight controller has beyond one measurement (task.py, docs/modelling.md
      # "Memory, an estimator, a privileged critic"); the defaults are Table I's 66 floats.
      history=1,  # frames: the last k observations, newest first (1: the current one)
      estimator=False,  # + the momentum filter's estimate and 1-sigma (baseline.py's filter)
      # the value network also sees the exact state: the observation is a dict, "state"
      # (the policy's, what the sensors give) and "privileged_state" (the critic's)
      privileged_critic=False,
  ))

  c.reward = config_dict.ConfigDict(dict(
      **PAPER_REWARD_WEIGHTS,
      # Kernel widths (not in the paper): the squares of the largest per-axis initial
      # speeds, so r_wide is e^-1 at a speed of v_max (w_max) and near 1 at rest.
      sigma_v=1e-4,  # (m/s)^2
      sigma_w=2.5e-3,  # (rad/s)^2
      # Not in the paper: the system's CoM velocity P / M and rigid-body rate I_c^-1 L_c,
      # r_fine's square-root form (rewards.system_penalty); 0 keeps the paper's reward.
      w_v_sys=0.0,
      w_w_sys=0.0,
  ))

  # Sensors as flown (detumble_jax/sensing.py); every value 0 is Table I's observation: exact
  # base rates and joints, the target estimate without latency. Presets: IMU_PRESETS,
  # FLIGHT_SENSING (with_flight_sensing).
  c.sensing = config_dict.ConfigDict(dict(
      gyro_arw=0.0,  # rad/sqrt(s), base-rate angle random walk (white rate noise)
      gyro_bias_sigma=0.0,  # rad/s, 1-sigma per axis of the gyro bias (drawn per episode)
      gyro_bias_tau=GYRO_BIAS_TAU,  # s, correlation time of its Gauss-Markov drift
      base_velocity_sigma=0.0,  # m/s, 1-sigma per axis, white: the base velocity's noise
      encoder_counts=0,  # joint position sensor counts per revolution (0: not quantized)
      encoder_noise=0.0,  # rad, 1-sigma per joint
      target_latency_steps=0,  # policy steps by which the target estimate lags
  ))

  # Actuators as flown (detumble_jax/actuation.py); every value 0 is the continuous, exact,
  # immediate wrench. Preset: FLIGHT_ACTUATION (with_flight_actuation).
  c.actuation = config_dict.ConfigDict(dict(
      thruster_min_on_time=0.0,  # s, PWM quantum of a thruster valve's on-time (0: continuous)
      thruster_scale_sigma=0.0,  # 1, 1-sigma thrust magnitude error per axis (per episode)
      misalignment_sigma=0.0,  # rad, 1-sigma per axis of the force and torque directions' tilts
      wrench_delay_steps=0,  # policy steps between the wrench command and its action
  ))

  c.termination = config_dict.ConfigDict(dict(
      max_body_speed=1.0,  # m/s, any body faster is implausible: terminate
      max_body_rate=3.0,  # rad/s
      max_joint_speed=10.0,  # rad/s
  ))
  return c


def with_flight_sensing(c: config_dict.ConfigDict, imu: str = "tactical") -> config_dict.ConfigDict:
  """c with the flight sensor set: IMU_PRESETS[imu] and FLIGHT_SENSING (changed in place)."""
  c.sensing.update({**IMU_PRESETS[imu], **FLIGHT_SENSING})
  return c


def with_flight_actuation(c: config_dict.ConfigDict) -> config_dict.ConfigDict:
  """c with FLIGHT_ACTUATION's thrusters (changed in place)."""
  c.actuation.update(FLIGHT_ACTUATION)
  return c


def kind_of(value) -> str:
  """The config kind of a value: 'bool', 'int', 'float', 'str', 'floats', 'ints' or 'none'."""
  if isinstance(value, (tuple, list)):
    return "ints" if value and all(kind_of(v) == "int" for v in value) else "floats"
  if value is None:
    return "none"
  names = {bool: "bool", int: "int", float: "float", str: "str"}
  return names.get(type(value), type(value).__name__)


def is_kind(value, kind: str) -> bool:
  """Whether a value fits a kind (an int is a float; a list or tuple is a sequence)."""
  number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
  if kind == "int":
    return isinstance(value, int) and not isinstance(value, bool)
  if kind == "float":
    return number(value)
  if kind in ("bool", "str"):
    return isinstance(value, {"bool": bool, "str": str}[kind])
  if kind in ("ints", "floats"):
    item = "int" if kind == "ints" else "float"
    return isinstance(value, (tuple, list)) and all(is_kind(v, item) for v in value)
  if kind.endswith("?"):  # may be None
    return value is None or is_kind(value, kind[:-1])
  return False


def leaves(node, prefix: str = "") -> dict:
  """{dotted key: value} of a nested dict or ConfigDict (sequences are leaves)."""
  out = {}
  for key, value in node.items():
    if hasattr(value, "items"):
      out.update(leaves(value, f"{prefix}{key}."))
    else:
      out[f"{prefix}{key}"] = value
  return out


def check_kinds(values: dict, kinds: dict, prefix: str = "") -> None:
  """ConfigValueError naming the first key of `values` (dotted) that `kinds` lacks or whose
  value is not of its kind; values and kinds are {dotted key: ...} without the prefix."""
  for key, value in values.items():
    if key not in kinds:
      raise ConfigValueError(f"unknown config key {prefix}{key}")
    if not is_kind(value, kinds[key]):
      expected = kinds[key].rstrip("?")
      raise ConfigValueError(f"bad value for {prefix}{key}: {value!r} (expected {expected})")


def non_finite(values: dict):
  """The first dotted key whose value is (or holds) a non-finite float, else None."""
  for key, value in values.items():
    items = value if isinstance(value, (tuple, list)) else (value,)
    if any(isinstance(v, float) and not math.isfinite(v) for v in items):
      return key
  return None


def env_kinds() -> dict:
  """{dotted key: kind} of the env config, from default_config()'s values."""
  return {k: kind_of(v) for k, v in leaves(default_config()).items()}


def validate(c: config_dict.ConfigDict) -> None:
  """Raises ConfigValueError naming the first unknown key, wrongly typed, non-finite or
  out-of-range value."""
  values = leaves(c)
  check_kinds(values, env_kinds())
  missing = sorted(set(env_kinds()) - set(values))
  if missing:
    raise ConfigValueError(f"config has no {missing[0]}")
  bad = non_finite(values)
  if bad is not None:
    raise ConfigValueError(f"config value not finite: {bad} = {values[bad]!r}")
  checks = [
      ("timing.physics_dt", c.timing.physics_dt > 0),
      ("timing.substeps", c.timing.substeps >= 1),
      ("timing.episode_steps", c.timing.episode_steps >= 1),
      ("solver.iterations", c.solver.iterations >= 1),
      ("solver.ls_iterations", c.solver.ls_iterations >= 1),
      ("solver.max_geom_pairs", c.solver.max_geom_pairs == -1 or c.solver.max_geom_pairs >= 1),
      ("solver.impl", c.solver.impl in IMPLS),
      ("solver.naconmax", c.solver.naconmax >= 1),
      ("solver.njmax", c.solver.njmax >= 1),
      ("platform.f_max", c.platform.f_max > 0),
      ("platform.tau_max", c.platform.tau_max > 0),
      ("platform.wrench_efficiency", len(c.platform.wrench_efficiency) == 6
       and all(0.0 <= e <= 1.0 for e in c.platform.wrench_efficiency)),
      ("action.dq_max", c.action.dq_max > 0),
      ("action.kappa", 0.0 < c.action.kappa <= 1.0),
      ("initial.v_max", c.initial.v_max >= 0),
      ("initial.w_max", c.initial.w_max >= 0),
      ("initial.mass_scale", 0.0 <= c.initial.mass_scale < 1.0),
      ("initial.inertia_scale", 0.0 <= c.initial.inertia_scale < 1.0),
      ("initial.com_offset", c.initial.com_offset >= 0),
      ("curriculum.end_fraction", 0.0 < c.curriculum.end_fraction <= 1.0),
      ("curriculum.fixed_level", c.curriculum.fixed_level <= 1.0),
      ("noise.v_deb", c.noise.v_deb >= 0),
      ("noise.w_deb", c.noise.w_deb >= 0),
      ("observation.rate_encoding", c.observation.rate_encoding in RATE_ENCODINGS),
      ("observation.v_scale", c.observation.v_scale > 0),
      ("observation.w_scale", c.observation.w_scale > 0),
      ("observation.a_scale", c.observation.a_scale > 0),
      ("observation.alpha_scale", c.observation.alpha_scale > 0),
      ("observation.qdot_scale", c.observation.qdot_scale > 0),
      ("observation.history", 1 <= c.observation.history <= MAX_HISTORY),
      ("sensing.gyro_arw", c.sensing.gyro_arw >= 0),
      ("sensing.gyro_bias_sigma", c.sensing.gyro_bias_sigma >= 0),
      ("sensing.gyro_bias_tau", c.sensing.gyro_bias_tau > 0),
      ("sensing.base_velocity_sigma", c.sensing.base_velocity_sigma >= 0),
      ("sensing.encoder_counts", c.sensing.encoder_counts >= 0),
      ("sensing.encoder_noise", c.sensing.encoder_noise >= 0),
      ("sensing.target_latency_steps",
       0 <= c.sensing.target_latency_steps < c.timing.episode_steps),
      ("actuation.thruster_min_on_time", 0.0 <= c.actuation.thruster_min_on_time
       <= c.timing.physics_dt * c.timing.substeps),
      # beyond 1/3 a thruster's factor 1 + sigma n would often be negative
      ("actuation.thruster_scale_sigma", 0.0 <= c.actuation.thruster_scale_sigma <= 1.0 / 3.0),
      ("actuation.misalignment_sigma", 0.0 <= c.actuation.misalignment_sigma <= 0.1),
      ("actuation.wrench_delay_steps",
       0 <= c.actuation.wrench_delay_steps < c.timing.episode_steps),
      ("reward.sigma_v", c.reward.sigma_v > 0),
      ("reward.sigma_w", c.reward.sigma_w > 0),
      ("reward.w_v_sys", c.reward.w_v_sys <= 0),
      ("reward.w_w_sys", c.reward.w_w_sys <= 0),
  ]
  for name, ok in checks:
    if not ok:
      raise ConfigValueError(f"config value out of range: {name} = {lookup(c, name)!r}")


def lookup(node, dotted: str):
  """The value at a dotted path of a ConfigDict or a nested dict; KeyError if absent."""
  for part in dotted.split("."):
    try:
      node = node[part]
    except (KeyError, TypeError, AttributeError, IndexError):
      raise KeyError(dotted) from None
  return node
