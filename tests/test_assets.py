"""The G1 model and scene against the paper's table "PD gains and action scales" (tab:appendix_actuation; FORMATS.md "Model")."""
import math

import mujoco
import numpy as np
import pytest

from conftest import ROOT

SCENE = ROOT / "assets" / "scene.xml"

# motor: (armature I, tau_max, joints (suffixes of *_joint)); the paper's Table of PD gains and action scales
MOTORS = {
    "7520-14": (0.0101775, 88.0, ["hip_pitch", "hip_yaw", "waist_yaw"]),
    "7520-22": (0.0251019, 139.0, ["hip_roll", "knee"]),
    "2x5020": (0.0072194, 50.0, ["ankle_pitch", "ankle_roll", "waist_roll", "waist_pitch"]),
    "5020": (0.0036097, 25.0, ["shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll"]),
    "4010": (0.00425, 5.0, ["wrist_pitch", "wrist_yaw"]),
}
# the paper's rounded values: (kp, kd, alpha) per motor, mechanics-based profile
PAPER_MECHANICS = {"7520-14": (40.18, 2.56, 0.548), "7520-22": (99.10, 6.31, 0.351), "2x5020": (28.50, 1.81, 0.439),
                   "5020": (14.25, 0.91, 0.439), "4010": (16.78, 1.07, 0.075)}
JOINTS = ["left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
          "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
          "waist_yaw", "waist_roll", "waist_pitch", "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw",
          "left_elbow", "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
          "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll", "right_wrist_pitch",
          "right_wrist_yaw"]


def motor_of(joint: str) -> str:
    for motor, (_, _, suffixes) in MOTORS.items():
        if any(joint.endswith(s) for s in suffixes):
            return motor
    raise KeyError(joint)


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(SCENE))


def test_joint_order_is_motor_order(model):
    assert model.nq == 36 and model.nv == 35 and model.nu == 29
    names = [model.joint(i + 1).name for i in range(29)]
    assert names == [j + "_joint" for j in JOINTS]
    # actuator i drives joint i (qpos 7 + i)
    for i in range(29):
        assert model.actuator_trnid[i, 0] == i + 1
        assert model.jnt_qposadr[model.actuator_trnid[i, 0]] == 7 + i


def test_mechanics_gains_armature_effort_match_the_paper(model):
    w0, zeta = 2 * math.pi * 10, 2.0
    for i, joint in enumerate(JOINTS):
        motor = motor_of(joint)
        inertia, tau_max, _ = MOTORS[motor]
        kp, kd = model.actuator_gainprm[i, 0], -model.actuator_biasprm[i, 2]
        assert model.dof_armature[6 + i] == pytest.approx(inertia, rel=1e-6)
        assert kp == pytest.approx(inertia * w0**2, rel=1e-5)
        assert -model.actuator_biasprm[i, 1] == pytest.approx(kp, rel=1e-9)
        assert kd == pytest.approx(2 * zeta * inertia * w0, rel=1e-5)
        assert tuple(model.actuator_forcerange[i]) == (-tau_max, tau_max)
        assert model.actuator_forcelimited[i]
        paper_kp, paper_kd, paper_alpha = PAPER_MECHANICS[motor]
        assert kp == pytest.approx(paper_kp, abs=0.006)
        assert kd == pytest.approx(paper_kd, abs=0.006)
        assert 0.25 * tau_max / kp == pytest.approx(paper_alpha, abs=0.0006)


def test_scene_solver_and_contact_settings(model):
    opt = model.opt
    assert opt.timestep == 0.005
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert opt.iterations == 10 and opt.ls_iterations == 20
    assert opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert opt.tolerance == 1e-8
    floor = model.geom("floor").id
    assert model.geom_bodyid[floor] == 0
    for g in range(model.ngeom):
        name = model.geom(g).name
        if g == floor or model.geom_contype[g] == model.geom_conaffinity[g] == 0:
            continue  # the floor, or a visual geom
        assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 1, name  # robot-vs-floor only
        if "foot" in name:
            assert model.geom_condim[g] == 3 and model.geom_priority[g] == 1, name
            assert model.geom_friction[g, 0] == pytest.approx(0.6), name
        else:
            assert model.geom_condim[g] == 1, name


def test_no_self_collision_and_feet_touch_floor(model):
    """Standing in the default pose, the only contacts are robot geoms against the floor."""
    data = mujoco.MjData(model)
    q_nom = np.zeros(29)
    for i, j in enumerate(JOINTS):
        q_nom[i] = {"hip_pitch": -0.312, "knee": 0.669, "ankle_pitch": -0.363, "shoulder_pitch": 0.2,
                    "elbow": 0.6}.get(j.split("_", 1)[1], 0.0)
    q_nom[JOINTS.index("left_shoulder_roll")], q_nom[JOINTS.index("right_shoulder_roll")] = 0.2, -0.2
    data.qpos[2], data.qpos[3], data.qpos[7:] = 0.8, 1.0, q_nom
    data.qpos[7 + JOINTS.index("left_elbow")] = 2.0  # arms crossing the body would self-collide if enabled
    mujoco.mj_forward(model, data)
    foot_z = min(data.xpos[model.body("left_ankle_roll_link").id, 2], data.xpos[model.body("right_ankle_roll_link").id, 2])
    data.qpos[2] -= foot_z - 0.035  # lower the robot until the soles (z = -0.035 in the ankle frame) touch
    mujoco.mj_forward(model, data)
    assert data.ncon > 0
    floor = model.geom("floor").id
    for c in data.contact[: data.ncon]:
        assert floor in (c.geom1, c.geom2)
