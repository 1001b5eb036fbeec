"""Generate scenes/dual_gen3_satellite.xml: a 300 kg satellite with two Kinova Gen3 arms holding a 30 kg cube.

Run ``python tools/build_scene.py`` to regenerate the MJCF. The whole model is written from the Python
data below; the ``capture`` keyframe is then solved by damped-least-squares inverse kinematics with MuJoCo
itself, written into the XML and verified (tool/handle error, no contacts, zero weld residual).
"""

from __future__ import annotations

import sys
from pathlib import Path

import mujoco
import numpy as np

from detumble_jax import cli

XML_PATH = Path(__file__).resolve().parents[1] / "scenes" / "dual_gen3_satellite.xml"

# ----------------------------------------------------------------------------------------------------------
# Kinova Gen3 7-DoF chain (Kinova Gen3 user guide; table in docs/modelling.md). Each body is
# placed in its parent's frame; every joint rotates about its local z. Quaternions are
# w x y z (MuJoCo normalises "1 1 0 0").
# ----------------------------------------------------------------------------------------------------------
GEN3_CHAIN = [
    dict(name="base_link", pos=None, quat=None, range=None, mass=1.697,
         com=(-0.000648, -0.000166, 0.084487), inertia=(0.00462407, 0.00449437, 0.00207755),
         iquat=(0.999294, 0.00139618, -0.0118387, 0.035636)),
    dict(name="shoulder", pos=(0, 0, 0.15643), quat=(0, 1, 0, 0), range=None, mass=1.3773,
         com=(-2.3e-5, -0.010364, -0.07336), inertia=(0.00488868, 0.00457, 0.00135132),
         iquat=(0.707051, 0.0451246, -0.0453544, 0.704263)),
    dict(name="half_arm_1", pos=(0, 0.005375, -0.12838), quat=(1, 1, 0, 0), range=(-2.2497, 2.2497),
         mass=1.1636, com=(-4.4e-5, -0.09958, -0.013278), inertia=(0.0113017, 0.011088, 0.00102532),
         iquat=(0.482348, 0.516286, -0.516862, 0.483366)),
    dict(name="half_arm_2", pos=(0, -0.21038, -0.006375), quat=(1, -1, 0, 0), range=None, mass=1.1636,
         com=(-4.4e-5, -0.006641, -0.117892), inertia=(0.0111633, 0.010932, 0.00100671),
         iquat=(0.706144, 0.0213722, -0.0209128, 0.707437)),
    dict(name="forearm", pos=(0, 0.006375, -0.21038), quat=(1, 1, 0, 0), range=(-2.5796, 2.5796),
         mass=0.9302, com=(-1.8e-5, -0.075478, -0.015006), inertia=(0.00834839, 0.008147, 0.000598606),
         iquat=(0.483678, 0.515961, -0.515859, 0.483455)),
    dict(name="wrist_1", pos=(0, -0.20843, -0.006375), quat=(1, -1, 0, 0), range=None, mass=0.6781,
         com=(1e-6, -0.009432, -0.063883), inertia=(0.00165901, 0.001596, 0.000346988),
         iquat=(0.703558, 0.0707492, -0.0707492, 0.703558)),
    dict(name="wrist_2", pos=(0, 0.00017505, -0.10593), quat=(1, 1, 0, 0), range=(-2.0996, 2.0996),
         mass=0.6781, com=(1e-6, -0.045483, -0.00965), inertia=(0.00170087, 0.001641, 0.00035013),
         iquat=(0.44426, 0.550121, -0.550121, 0.44426)),
    dict(name="bracelet", pos=(0, -0.10593, -0.00017505), quat=(1, -1, 0, 0), range=None, mass=0.5,
         com=(0.000281, 0.011402, -0.029798), inertia=(0.000657336, 0.000587019, 0.000320645),
         iquat=(0.394358, 0.596779, -0.577293, 0.393789)),
]
FLANGE_POS = (0, 0, -0.061525)  # tool flange in the bracelet frame (z out of the wrist)
FLANGE_QUAT = (0, 1, 0, 0)
ARM_JOINTS = 7
TORQUE_LIMIT = (39, 39, 39, 39, 9, 9, 9)  # Nm, actuator ratings J1..J7

# Collision capsule radius per link (m): ~0.09-0.10 m housings for the large actuators, ~0.08 m small ones.
LINK_RADIUS = dict(base_link=0.05, shoulder=0.05, half_arm_1=0.045, half_arm_2=0.045, forearm=0.045,
                   wrist_1=0.04, wrist_2=0.04, bracelet=0.04)

# Joint model. Armature = reflected rotor inertia of a ~100:1 harmonic-drive actuator, ~0.1 kg m^2.
ARMATURE = 0.1
# Position servos (Nm/rad, Nm s/rad), kv/kp = 0.15 s; kv is integrated implicitly by implicitfast. Checked by
# linearising one step at the keyframe (mjd_transitionFD): all |eig| <= 1; grasped, the least damped mode has
# zeta ~0.55; released, every arm mode is overdamped; a 1 cm target step settles (90%) in ~0.26 s, <1% overshoot.
# kp 200 saturates 39 Nm at ~0.2 rad error, kp 50 saturates 9 Nm at ~0.18 rad.
SERVO_KP = (200, 200, 200, 200, 50, 50, 50)
SERVO_KV = (30, 30, 30, 30, 7.5, 7.5, 7.5)

# Gripper stand-in (Robotiq 2F-85 class): 0.9 kg box on the flange, TCP 0.12 m beyond the flange.
GRIPPER_MASS = 0.9
GRIPPER_HALF = (0.03, 0.0425, 0.045)  # palm box half sizes; the fingers are not modelled
TCP_OFFSET = 0.12

# Base (servicer) satellite.
BASE_MASS = 300.0
BASE_HALF = 0.5  # 1.0 m cube
ARM_MOUNT_Y = 0.25  # left arm at +y, right at -y, both on the +x face
# base_link frame: z = world +x (out of the face), x = world +y, y = world +z. With this mount the Gen3
# chain (all link offsets lie in the local y-z planes) is mirror-symmetric: q_right = -q_left.
ARM_MOUNT_QUAT = (0.5, 0.5, 0.5, 0.5)

# Target debris.
TARGET_MASS = 30.0
TARGET_HALF = 0.2  # 0.4 m cube
TARGET_X = BASE_HALF + 0.7  # centre in front of the +x face
HANDLE_HALF = (0.015, 0.025, 0.06)  # bar: 3 cm wide (x), 5 cm stand-off (y), 12 cm long (z)
GRASP_DEPTH = 0.03  # grasp point this far out of the cube face (fingers wrap the bar)
# Handle site frames (x axis, y axis in the target frame): z points into the cube face; x along the bar.
HANDLE_XYAXES = {"left": (0, 0, 1, -1, 0, 0), "right": (0, 0, -1, -1, 0, 0)}

# Weld: soft (timeconst 0.02 s, critically damped) to stand for gripper/handle compliance; >= 2 dt.
WELD_SOLREF = (0.02, 1)

# Simulation options.
TIMESTEP = 0.005

# IK: elbow-up, elbow-bent seed for the left arm (the right arm uses its mirror image -seed). Picked once by
# an offline sweep of random IK starts: largest smallest Jacobian singular value among solutions keeping
# >= 0.7 rad from the J2/J4/J6 limits and >= 5 cm pair clearance (the sweep is not re-run here).
IK_SEED_LEFT = (-0.55, 1.15, 2.65, 1.7, 0.7, 1.4, 0.85)
IK_LIMIT_MARGIN = 0.2  # rad kept from the J2/J4/J6 limits
IK_NULL_GAIN = 0.2  # pull toward the seed in the task nullspace
IK_DAMPING = 1e-3
IK_MAX_ITERS = 2000
IK_TOL = 1e-12

# Acceptance thresholds.
MAX_POS_ERR = 1e-6
MAX_ROT_ERR = 1e-5
MAX_WELD_RESIDUAL = 1e-6

ARMS = ("left", "right")
TARGET_PAIR_LINKS = ("shoulder", "half_arm_1", "half_arm_2", "forearm", "wrist_1")
BASE_PAIR_LINKS = ("half_arm_1", "half_arm_2", "forearm", "wrist_1", "wrist_2", "bracelet", "gripper")
ARM_ARM_LINKS = ("half_arm_2", "forearm", "wrist_1", "wrist_2", "bracelet")


# ----------------------------------------------------------------------------------------------------------
# XML writing
# ----------------------------------------------------------------------------------------------------------
def fmt(values) -> str:
    """Format a number or a sequence with fixed 9-significant-digit precision."""
    if np.ndim(values) == 0:
        values = [values]
    return " ".join("0" if float(v) == 0 else f"{float(v):.9g}" for v in values)


def box_inertia(mass: float, half) -> tuple:
    """Principal inertia of a solid box with the given half sizes."""
    x, y, z = (2 * h for h in half)
    return (mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12)


def child_offset(index: int) -> tuple:
    """Position of the next frame (child body or flange) in link `index`'s frame."""
    return GEN3_CHAIN[index + 1]["pos"] if index + 1 < len(GEN3_CHAIN) else FLANGE_POS


def link_xml(p: str, index: int, indent: str) -> str:
    """Open tag, inertial, joint and collision capsule of one arm link (body left open)."""
    link = GEN3_CHAIN[index]
    name = link["name"]
    place = f' pos="{fmt(link["pos"])}" quat="{fmt(link["quat"])}"' if link["pos"] else ""
    lines = [f'{indent}<body name="{p}{name}"{place}>',
             f'{indent}  <inertial pos="{fmt(link["com"])}" quat="{fmt(link["iquat"])}" mass="{fmt(link["mass"])}"'
             f' diaginertia="{fmt(link["inertia"])}"/>']
    if index > 0:
        rng = f' range="{fmt(link["range"])}"' if link["range"] else ""
        lines.append(f'{indent}  <joint name="{p}j{index}" axis="0 0 1" armature="{fmt(ARMATURE)}"{rng}/>')
    lines.append(f'{indent}  <geom name="{p}{name}_geom" type="capsule" size="{fmt(LINK_RADIUS[name])}"'
                 f' fromto="0 0 0 {fmt(child_offset(index))}" contype="0" conaffinity="0" rgba="0.75 0.75 0.78 1"/>')
    return "\n".join(lines)


def gripper_xml(p: str, indent: str) -> str:
    """Gripper stand-in body welded to the flange, holding the tool site at the TCP."""
    inertia = box_inertia(GRIPPER_MASS, GRIPPER_HALF)
    return "\n".join([
        f'{indent}<body name="{p}gripper" pos="{fmt(FLANGE_POS)}" quat="{fmt(FLANGE_QUAT)}">',
        f'{indent}  <!-- no joint: rigidly attached to the bracelet flange; z points out of the flange -->',
        f'{indent}  <inertial pos="0 0 {fmt(GRIPPER_HALF[2])}" mass="{fmt(GRIPPER_MASS)}" '
        f'diaginertia="{fmt(inertia)}"/>',
        f'{indent}  <geom name="{p}gripper_geom" type="box" size="{fmt(GRIPPER_HALF)}" pos="0 0 {fmt(GRIPPER_HALF[2])}"'
        f' contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>',
        f'{indent}  <site name="{p}tool" pos="0 0 {fmt(TCP_OFFSET)}" size="0.01" rgba="1 0 0 1"/>',
        f'{indent}</body>'])


def arm_xml(side: str, indent: str) -> str:
    """Nested body tree of one Gen3 arm mounted on the base's +x face."""
    p = f"{side}_"
    y = ARM_MOUNT_Y if side == "left" else -ARM_MOUNT_Y
    first = GEN3_CHAIN[0]
    lines, depth = [], 0
    for index in range(len(GEN3_CHAIN)):
        ind = indent + "  " * depth
        text = link_xml(p, index, ind)
        if index == 0:
            text = text.replace(f'<body name="{p}{first["name"]}"',
                                f'<body name="{p}{first["name"]}" pos="{fmt((BASE_HALF, y, 0))}"'
                                f' quat="{fmt(ARM_MOUNT_QUAT)}"', 1)
        lines.append(text)
        depth += 1
    lines.append(gripper_xml(p, indent + "  " * depth))
    for d in reversed(range(depth)):
        lines.append(f'{indent}{"  " * d}</body>')
    return "\n".join(lines)


def base_xml() -> str:
    """Free-floating servicer base body with both arms."""
    half = (BASE_HALF,) * 3
    return "\n".join([
        '    <body name="base">',
        '      <freejoint name="base_free"/>',
        f'      <inertial pos="0 0 0" mass="{fmt(BASE_MASS)}" diaginertia="{fmt(box_inertia(BASE_MASS, half))}"/>',
        f'      <geom name="base_geom" type="box" size="{fmt(half)}" contype="0" conaffinity="0" '
        'rgba="0.8 0.65 0.3 1"/>',
        '      <site name="base_com" pos="0 0 0" size="0.02"/>',
        arm_xml("left", "      "),
        arm_xml("right", "      "),
        '    </body>'])


def handle_xml(side: str) -> str:
    """Handle geom and grasp site on the target's +y (left) or -y (right) face."""
    s = 1 if side == "left" else -1
    geom_pos = (0, s * (TARGET_HALF + HANDLE_HALF[1]), 0)
    site_pos = (0, s * (TARGET_HALF + GRASP_DEPTH), 0)
    return "\n".join([
        f'      <geom name="handle_{side}_geom" type="box" size="{fmt(HANDLE_HALF)}" pos="{fmt(geom_pos)}"'
        ' contype="0" conaffinity="0" rgba="0.9 0.1 0.1 1"/>',
        f'      <site name="{side}_handle" pos="{fmt(site_pos)}" xyaxes="{fmt(HANDLE_XYAXES[side])}" size="0.01"/>'])


def target_xml() -> str:
    """Free-floating target cube with two handles; explicit inertial so the handles add no mass."""
    half = (TARGET_HALF,) * 3
    return "\n".join([
        f'    <body name="target" pos="{fmt((TARGET_X, 0, 0))}">',
        '      <freejoint name="target_free"/>',
        f'      <inertial pos="0 0 0" mass="{fmt(TARGET_MASS)}" diaginertia="{fmt(box_inertia(TARGET_MASS, half))}"/>',
        f'      <geom name="target_geom" type="box" size="{fmt(half)}" contype="0" conaffinity="0" '
        'rgba="0.5 0.55 0.6 1"/>',
        handle_xml("left"),
        handle_xml("right"),
        '    </body>'])


def contact_pairs() -> list[tuple[str, str]]:
    """Explicit collision pairs: (a) target-base, (b) target-arm, (c) base-arm, (d) arm-arm."""
    pairs = [("target_geom", "base_geom")]
    pairs += [("target_geom", f"{s}_{k}_geom") for s in ARMS for k in TARGET_PAIR_LINKS]
    pairs += [("base_geom", f"{s}_{k}_geom") for s in ARMS for k in BASE_PAIR_LINKS]
    pairs += [(f"left_{a}_geom", f"right_{b}_geom") for a in ARM_ARM_LINKS for b in ARM_ARM_LINKS]
    return pairs


def contact_xml() -> str:
    """Frictionless (condim 1) contact pairs, named c_<geom1>__<geom2>."""
    rows = [f'    <pair name="c_{g1}__{g2}" geom1="{g1}" geom2="{g2}" condim="1"/>' for g1, g2 in contact_pairs()]
    return "\n".join(["  <contact>", *rows, "  </contact>"])


def equality_xml() -> str:
    """Site-based welds of each tool site onto its handle site."""
    rows = [f'    <weld name="{s}_grasp" site1="{s}_tool" site2="{s}_handle" solref="{fmt(WELD_SOLREF)}"/>'
            for s in ARMS]
    return "\n".join(["  <equality>", *rows, "  </equality>"])


def actuator_xml() -> str:
    """14 joint position servos (left j1..j7, right j1..j7) then the 6-D base wrench motors."""
    rows = []
    for s in ARMS:
        for i in range(ARM_JOINTS):
            link, lim = GEN3_CHAIN[i + 1], TORQUE_LIMIT[i]
            ctrl = f' ctrlrange="{fmt(link["range"])}"' if link["range"] else ""
            rows.append(f'    <position name="{s}_j{i + 1}" joint="{s}_j{i + 1}" kp="{fmt(SERVO_KP[i])}"'
                        f' kv="{fmt(SERVO_KV[i])}"{ctrl} forcelimited="true" forcerange="{fmt((-lim, lim))}"/>')
    for k, axis in enumerate(("fx", "fy", "fz", "tx", "ty", "tz")):
        gear = [0] * 6
        gear[k] = 1
        rows.append(f'    <motor name="base_{axis}" site="base_com" gear="{fmt(gear)}" ctrllimited="false"/>')
    return "\n".join(["  <actuator>", *rows, "  </actuator>"])


def keyframe_xml(qpos, ctrl) -> str:
    """The capture keyframe (qvel zero)."""
    return "\n".join(["  <keyframe>",
                      f'    <key name="capture" qpos="{fmt(qpos)}" ctrl="{fmt(ctrl)}"/>',
                      "  </keyframe>"])


def header_comment() -> str:
    """XML comment documenting the modelling choices (generated from the constants above)."""
    kp, kv = SERVO_KP, SERVO_KV
    return f"""  <!--
    GENERATED by tools/build_scene.py - do not edit by hand; run `python tools/build_scene.py`.
    Dual Kinova Gen3 servicer ({fmt(BASE_MASS)} kg, {fmt(2 * BASE_HALF)} m cube) holding a {fmt(TARGET_MASS)} kg,
    {fmt(2 * TARGET_HALF)} m target cube by two handles; the capture keyframe is solved by IK in the script.
    * Every geom has contype=conaffinity=0: collisions come only from the explicit <pair> list, all
      condim=1 (frictionless). They exist to count/penalise collisions and stop interpenetration;
      condim 1 keeps the constraint rows small for MJX.
    * Joint armature {fmt(ARMATURE)} kg m^2 = reflected rotor inertia of a ~100:1 harmonic-drive actuator. No
      passive joint damping: the servos' kv provides it, and extra passive damping would be an unmodelled
      energy sink in a detumbling task.
    * Position servos: kp {fmt(kp[0])} / kv {fmt(kv[0])} (J1-J4), kp {fmt(kp[4])} / kv {fmt(kv[4])} (J5-J7); kv is
      implicit under implicitfast. Checked at dt {fmt(TIMESTEP)} by linearising one step at the keyframe: all
      |eig| <= 1, least damped grasped mode zeta ~0.55, released arm modes overdamped.
      Torque limits {fmt(TORQUE_LIMIT[0])} Nm (J1-J4) and {fmt(TORQUE_LIMIT[4])} Nm (J5-J7) via forcerange.
    * Welds are site-based (tool site onto handle site; MJX supports these), soft (solref {fmt(WELD_SOLREF)}:
      time constant {fmt(WELD_SOLREF[0] / TIMESTEP)} dt, critically damped) to stand for gripper/handle compliance.
    * Base wrench motors act at base_com in the base frame; unbounded here (the env clips to 10 N / 5 Nm).
  -->"""


def scene_xml(keyframe: str = "") -> str:
    """Full MJCF text, with an optional keyframe block."""
    parts = [
        '<mujoco model="dual_gen3_satellite">',
        header_comment(),
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{fmt(TIMESTEP)}" gravity="0 0 0" integrator="implicitfast" solver="Newton"'
        ' iterations="4" ls_iterations="8" cone="pyramidal"/>',
        '  <worldbody>',
        '    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>',
        base_xml(),
        target_xml(),
        '  </worldbody>',
        contact_xml(),
        equality_xml(),
        actuator_xml(),
    ]
    if keyframe:
        parts.append(keyframe)
    parts.append("</mujoco>")
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------------------------------------
# Inverse kinematics
# ----------------------------------------------------------------------------------------------------------
def arm_addresses(model: mujoco.MjModel, side: str) -> tuple[np.ndarray, np.ndarray]:
    """qpos and dof addresses of one arm's 7 joints."""
    jids = [model.joint(f"{side}_j{i}").id for i in range(1, ARM_JOINTS + 1)]
    return model.jnt_qposadr[jids], model.jnt_dofadr[jids]


def pose_error(data: mujoco.MjData, tool: int, handle: int) -> np.ndarray:
    """World-frame [position; rotation-vector] error taking the tool site onto the handle site."""
    dp = data.site_xpos[handle] - data.site_xpos[tool]
    rmat = data.site_xmat[handle].reshape(3, 3) @ data.site_xmat[tool].reshape(3, 3).T
    quat, rot = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, rmat.ravel())
    mujoco.mju_quat2Vel(rot, quat, 1.0)
    return np.concatenate([dp, rot])


def joint_bounds(model: mujoco.MjModel, side: str, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Lower/upper IK bounds (limited joints shrunk by margin, continuous ones unbounded)."""
    jids = [model.joint(f"{side}_j{i}").id for i in range(1, ARM_JOINTS + 1)]
    lim = model.jnt_limited[jids].astype(bool)
    lo = np.where(lim, model.jnt_range[jids, 0] + margin, -np.inf)
    hi = np.where(lim, model.jnt_range[jids, 1] - margin, np.inf)
    return lo, hi


def ik_step(model, data, side, seed) -> tuple[np.ndarray, np.ndarray]:
    """One damped-least-squares step with a nullspace pull toward the seed; returns (dq, error)."""
    qadr, dadr = arm_addresses(model, side)
    tool, handle = model.site(f"{side}_tool").id, model.site(f"{side}_handle").id
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, tool)
    jac = np.vstack([jacp, jacr])[:, dadr]
    err = pose_error(data, tool, handle)
    dq = jac.T @ np.linalg.solve(jac @ jac.T + IK_DAMPING**2 * np.eye(6), err)
    null = np.eye(ARM_JOINTS) - np.linalg.pinv(jac) @ jac
    dq += null @ (IK_NULL_GAIN * (np.asarray(seed) - data.qpos[qadr]))
    return dq, err


def solve_arm_ik(model: mujoco.MjModel, data: mujoco.MjData, side: str, seed) -> np.ndarray:
    """Solve one arm's joints so its tool site coincides with its handle site (in place in data)."""
    qadr, _ = arm_addresses(model, side)
    lo, hi = joint_bounds(model, side, IK_LIMIT_MARGIN)
    data.qpos[qadr] = seed
    for _ in range(IK_MAX_ITERS):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        dq, err = ik_step(model, data, side, seed)
        if np.linalg.norm(err) < IK_TOL and np.linalg.norm(dq) < IK_TOL:
            break
        scale = min(1.0, 0.2 / max(np.linalg.norm(dq), 1e-300))
        data.qpos[qadr] = np.clip(data.qpos[qadr] + scale * dq, lo, hi)
    else:
        raise RuntimeError(f"IK for {side} arm did not converge (err {np.linalg.norm(err):.3g})")
    return data.qpos[qadr].copy()


def round_fmt(values) -> np.ndarray:
    """Round values exactly as they will be written to the XML."""
    return np.array([float(s) for s in fmt(values).split()])


def solve_capture() -> tuple[np.ndarray, np.ndarray]:
    """IK for both arms on the keyframe-less scene; returns (qpos, ctrl) rounded as written."""
    model = mujoco.MjModel.from_xml_string(scene_xml())
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)  # base at origin, target at its placed pose (qpos0)
    seeds = {"left": np.array(IK_SEED_LEFT), "right": -np.array(IK_SEED_LEFT)}
    arm_q = [solve_arm_ik(model, data, side, seeds[side]) for side in ARMS]
    qpos = round_fmt(data.qpos)
    ctrl = np.concatenate([round_fmt(np.concatenate(arm_q)), np.zeros(6)])
    return qpos, ctrl


def build_xml() -> str:
    """Full MJCF text including the IK-solved capture keyframe (deterministic)."""
    qpos, ctrl = solve_capture()
    return scene_xml(keyframe_xml(qpos, ctrl))


# ----------------------------------------------------------------------------------------------------------
# Verification
# ----------------------------------------------------------------------------------------------------------
def capture_data(model: mujoco.MjModel) -> mujoco.MjData:
    """MjData reset to the capture keyframe, after mj_forward."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("capture").id)
    mujoco.mj_forward(model, data)
    return data


def grasp_errors(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, tuple[float, float]]:
    """Per-arm (position m, orientation rad) error between tool and handle sites."""
    out = {}
    for side in ARMS:
        err = pose_error(data, model.site(f"{side}_tool").id, model.site(f"{side}_handle").id)
        out[side] = (float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])))
    return out


def weld_residual(data: mujoco.MjData) -> float:
    """Largest |efc_pos| over the equality constraint rows."""
    rows = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    return float(np.max(np.abs(data.efc_pos[: data.nefc][rows]), initial=0.0))


def min_pair_distance(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[float, str]:
    """Smallest signed distance over all contact pairs, and that pair's name."""
    best, name, fromto = np.inf, "", np.zeros(6)
    for i in range(model.npair):
        dist = mujoco.mj_geomDistance(model, data, model.pair_geom1[i], model.pair_geom2[i], 1.0, fromto)
        if dist < best:
            best, name = dist, model.pair(i).name
    return float(best), name


def joint_limit_margin(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Smallest distance (rad) of a limited arm joint from its range bounds."""
    lim = np.nonzero(model.jnt_limited)[0]
    q = data.qpos[model.jnt_qposadr[lim]]
    return float(np.min(np.minimum(q - model.jnt_range[lim, 0], model.jnt_range[lim, 1] - q)))


def verify(xml: str) -> bool:
    """Print the keyframe checks for an MJCF string; True when all pass."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = capture_data(model)
    ok = True
    for side, (perr, rerr) in grasp_errors(model, data).items():
        print(f"{side:5s} arm: tool-vs-handle position error {perr:.3e} m, orientation error {rerr:.3e} rad")
        ok &= perr <= MAX_POS_ERR and rerr <= MAX_ROT_ERR
    res = weld_residual(data)
    dist, pair = min_pair_distance(model, data)
    print(f"weld residual {res:.3e}; contacts {data.ncon}; min pair clearance {dist:.4f} m ({pair}); "
          f"min joint-limit margin {joint_limit_margin(model, data):.3f} rad")
    ok &= res <= MAX_WELD_RESIDUAL and data.ncon == 0 and dist > 0
    ok &= joint_limit_margin(model, data) >= IK_LIMIT_MARGIN - 1e-9
    print(f"nq={model.nq} nv={model.nv} nu={model.nu} neq={model.neq} npair={model.npair}")
    ok &= (model.nq, model.nv, model.nu, model.neq) == (28, 26, 20, 2)
    return bool(ok)


def main(argv=None) -> int:
    """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
    return cli.run_main(_main, argv)


def _main(argv) -> int:
    """Regenerate the XML file and verify it; non-zero exit on failure."""
    cli.Parser(prog="python tools/build_scene.py", description=__doc__.split("\n")[0]).parse_args(argv)
    xml = build_xml()
    if not verify(xml):
        print("FAILED: keyframe checks did not pass; XML not written")
        return 1
    XML_PATH.write_text(xml)
    mujoco.MjModel.from_xml_path(str(XML_PATH))
    print(f"wrote {XML_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
