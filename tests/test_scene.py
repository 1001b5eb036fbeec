"""Checks of the dual-Gen3 satellite scene (scenes/dual_gen3_satellite.xml) against its spec."""

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools import build_scene  # noqa: E402

XML = ROOT / "scenes" / "dual_gen3_satellite.xml"
ARMS = ("left", "right")
LINKS = ("base_link", "shoulder", "half_arm_1", "half_arm_2", "forearm", "wrist_1", "wrist_2", "bracelet")
# Kinova Gen3 figures, typed in from the Kinova Gen3 user guide (docs/modelling.md)
# (independent of build_scene's table).
LINK_MASS = dict(base_link=1.697, shoulder=1.3773, half_arm_1=1.1636, half_arm_2=1.1636, forearm=0.9302,
                 wrist_1=0.6781, wrist_2=0.6781, bracelet=0.5)
JOINT_RANGE = {2: 2.2497, 4: 2.5796, 6: 2.0996}
TORQUE = (39, 39, 39, 39, 9, 9, 9)
TARGET_V, TARGET_W = 0.01, 0.05


@pytest.fixture(scope="module")
def model():
    """The committed scene."""
    return mujoco.MjModel.from_xml_path(str(XML))


@pytest.fixture()
def data(model):
    """Data at the capture keyframe after mj_forward."""
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, model.key("capture").id)
    mujoco.mj_forward(model, d)
    return d


def tumbling(model):
    """Keyframe state with the target given 0.01 m/s and 0.05 rad/s per axis, servos holding the keyframe."""
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, model.key("capture").id)
    adr = model.jnt_dofadr[model.joint("target_free").id]
    d.qvel[adr:adr + 3], d.qvel[adr + 3:adr + 6] = TARGET_V, TARGET_W
    return d


def momentum(model, d):
    """Total linear momentum and angular momentum about the system CoM."""
    mujoco.mj_forward(model, d)
    mujoco.mj_subtreeVel(model, d)
    return d.subtree_linvel[0] * model.body_subtreemass[0], d.subtree_angmom[0].copy()


def test_xml_matches_regeneration():
    """The committed XML is exactly what build_xml() produces now."""
    assert XML.read_text() == build_scene.build_xml()


def test_dimensions_and_options(model):
    """qpos layout, sizes and simulation options."""
    assert (model.nq, model.nv, model.nu, model.neq) == (28, 26, 20, 2)
    names = [model.joint(i).name for i in range(model.njnt)]
    assert names == ["base_free"] + [f"{s}_j{i}" for s in ARMS for i in range(1, 8)] + ["target_free"]
    assert model.jnt_qposadr[model.joint("target_free").id] == 21
    assert model.opt.timestep == 0.005 and not model.opt.gravity.any()
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (model.opt.iterations, model.opt.ls_iterations, model.opt.disableflags) == (4, 8, 0)


def test_masses(model):
    """Base 300 kg, target 30 kg (handles massless), arm links as in the Gen3 table."""
    assert model.body("base").mass[0] == pytest.approx(300.0)
    assert model.body("target").mass[0] == pytest.approx(30.0)
    assert model.body("target").inertia == pytest.approx([0.8] * 3)
    for side in ARMS:
        for link, mass in LINK_MASS.items():
            assert model.body(f"{side}_{link}").mass[0] == pytest.approx(mass, abs=1e-12)


def test_joint_ranges(model):
    """J2/J4/J6 limited to the table's ranges, J1/J3/J5/J7 continuous, all hinges about local z."""
    for side in ARMS:
        for i in range(1, 8):
            j = model.joint(f"{side}_j{i}")
            assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE and list(j.axis) == [0, 0, 1]
            assert bool(j.limited[0]) == (i in JOINT_RANGE)
            if i in JOINT_RANGE:
                assert list(j.range) == pytest.approx([-JOINT_RANGE[i], JOINT_RANGE[i]], abs=1e-12)


def test_actuators(model):
    """14 position servos (39/9 Nm) in order, then the 6 base wrench motors at base_com."""
    names = [model.actuator(i).name for i in range(model.nu)]
    wrench = ["base_fx", "base_fy", "base_fz", "base_tx", "base_ty", "base_tz"]
    assert names == [f"{s}_j{i}" for s in ARMS for i in range(1, 8)] + wrench
    for k, side in enumerate(ARMS):
        for i in range(7):
            a = model.actuator(f"{side}_j{i + 1}")
            assert model.joint(a.trnid[0]).name == f"{side}_j{i + 1}" and a.forcelimited[0]
            assert list(a.forcerange) == [-TORQUE[i], TORQUE[i]]
            assert a.biasprm[1] == -a.gainprm[0] and a.biasprm[2] < 0  # position servo with kv
    site = model.site("base_com").id
    for k, name in enumerate(wrench):
        a = model.actuator(name)
        assert a.trntype[0] == mujoco.mjtTrn.mjTRN_SITE and a.trnid[0] == site and not a.ctrllimited[0]
        assert list(a.gear) == list(np.eye(6)[k])


def test_keyframe_grasp(model, data):
    """Tool sites coincide with handle sites (position and orientation) at the keyframe."""
    for side in ARMS:
        tool, handle = model.site(f"{side}_tool").id, model.site(f"{side}_handle").id
        assert np.linalg.norm(data.site_xpos[tool] - data.site_xpos[handle]) < 1e-6
        rel = data.site_xmat[handle].reshape(3, 3).T @ data.site_xmat[tool].reshape(3, 3)
        angle = np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
        assert angle < 1e-5
    key = model.key("capture")
    assert list(key.qpos[:7]) == [0, 0, 0, 1, 0, 0, 0] and not key.qvel.any()
    assert list(key.ctrl) == list(key.qpos[7:21]) + [0] * 6


def test_no_contacts_at_keyframe(model, data):
    """No pair touches at the keyframe (and every pair keeps some clearance)."""
    assert data.ncon == 0
    fromto = np.zeros(6)
    for i in range(model.npair):
        assert mujoco.mj_geomDistance(model, data, model.pair_geom1[i], model.pair_geom2[i], 1.0, fromto) > 0.05


def test_weld_residual(model, data):
    """Both welds are active and exactly satisfied at the keyframe."""
    assert [model.equality(i).name for i in range(model.neq)] == ["left_grasp", "right_grasp"]
    assert all(model.eq_type == mujoco.mjtEq.mjEQ_WELD) and all(model.eq_active0)
    rows = data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    assert rows.sum() == 12
    assert np.max(np.abs(data.efc_pos[: data.nefc][rows])) < 1e-6


def test_geoms_only_collide_through_pairs(model):
    """Every geom has contype = conaffinity = 0, and every pair is frictionless (condim 1)."""
    assert not model.geom_contype.any() and not model.geom_conaffinity.any()
    assert all(model.pair_dim == 1)


def test_contact_pairs_are_groups_a_to_d(model):
    """The pair list is exactly target-base, target-arm, base-arm and arm-arm as specified, with names."""
    target_links = ("shoulder", "half_arm_1", "half_arm_2", "forearm", "wrist_1")
    base_links = ("half_arm_1", "half_arm_2", "forearm", "wrist_1", "wrist_2", "bracelet", "gripper")
    arm_links = ("half_arm_2", "forearm", "wrist_1", "wrist_2", "bracelet")
    want = [("target_geom", "base_geom")]
    want += [("target_geom", f"{s}_{k}_geom") for s in ARMS for k in target_links]
    want += [("base_geom", f"{s}_{k}_geom") for s in ARMS for k in base_links]
    want += [(f"left_{a}_geom", f"right_{b}_geom") for a in arm_links for b in arm_links]
    names = {frozenset(p): f"c_{p[0]}__{p[1]}" for p in want}
    # the compiler may swap geom1/geom2, so compare unordered pairs
    got = [frozenset((model.geom(model.pair_geom1[i]).name, model.geom(model.pair_geom2[i]).name))
           for i in range(model.npair)]
    assert len(got) == len(set(got)) == len(want) == 50 and set(got) == set(names)
    assert [model.pair(i).name for i in range(model.npair)] == [names[g] for g in got]


def test_momentum_conserved(model):
    """Total momentum stays constant with zero base wrench and servos holding (internal forces only)."""
    d = tumbling(model)
    p0, _ = momentum(model, d)
    for _ in range(100):  # first 0.5 s: the soft welds catch the target
        mujoco.mj_step(model, d)
    p1, l1 = momentum(model, d)
    for _ in range(200):  # next 1 s
        mujoco.mj_step(model, d)
    p2, l2 = momentum(model, d)
    assert p0 == pytest.approx([30 * TARGET_V] * 3)
    # semi-implicit Euler's O(dt) error during the catch transient (RK4 gives ~4e-8): loose bound there
    assert np.linalg.norm(p1 - p0) < 1e-5 * np.linalg.norm(p0)
    assert np.linalg.norm(p2 - p1) < 1e-6 * np.linalg.norm(p1)
    assert np.linalg.norm(l2 - l1) < 1e-6 * np.linalg.norm(l1)
    assert np.all(np.isfinite(d.qpos))


def test_holding_tumbling_target_is_stable(model):
    """3 s of C-MuJoCo from a tumbling target: welds hold (< 5 mm), no contact, torques within limits."""
    d = tumbling(model)
    d.ctrl[:] = model.key("capture").ctrl
    limit = model.actuator_forcerange[:14, 1]
    tools = [model.site(f"{s}_tool").id for s in ARMS]
    handles = [model.site(f"{s}_handle").id for s in ARMS]
    for _ in range(600):
        mujoco.mj_step(model, d)
        assert d.ncon == 0
        assert np.max(np.linalg.norm(d.site_xpos[tools] - d.site_xpos[handles], axis=1)) < 5e-3
        assert np.all(np.abs(d.actuator_force[:14]) < 0.5 * limit)
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))


def test_mjx_put_model(model):
    """MJX accepts the model (pairs, site welds, servos, site motors)."""
    mjx = pytest.importorskip("mujoco.mjx")
    mx = mjx.put_model(model)
    assert mx.nq == 28 and mx.nu == 20
