"""Tests of the TWIST2 adapter of yahmp_eval.py (--twist2): its 1432-dim observation block by block against a
hand-built state, its joint targets, gains and torque limits on the first physics step, the released ONNX's own
input slicing, and one short end-to-end run of the released policy through the CLI."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

import yahmp_eval as E

# TWIST2's default pose, stiffness, damping and torque limits, typed from amazon-far/TWIST2
# deploy_real/server_low_level_g1_sim.py (legs 6 + 6, waist 3, arms 7 + 7)
D = np.array([-0.2, 0.0, 0.0, 0.4, -0.2, 0.0, -0.2, 0.0, 0.0, 0.4, -0.2, 0.0, 0.0, 0.0, 0.0,
              0.0, 0.4, 0.0, 1.2, 0.0, 0.0, 0.0, 0.0, -0.4, 0.0, 1.2, 0.0, 0.0, 0.0])
KP = np.array([100, 100, 100, 150, 40, 40, 100, 100, 100, 150, 40, 40, 150, 150, 150,
               40, 40, 40, 40, 4.0, 4.0, 4.0, 40, 40, 40, 40, 4.0, 4.0, 4.0])
KD = np.array([2, 2, 2, 4, 2, 2, 2, 2, 2, 4, 2, 2, 4, 4, 4, 5, 5, 5, 5, 0.2, 0.2, 0.2, 5, 5, 5, 5, 0.2, 0.2, 0.2])
J = np.arange(29.0)


@pytest.fixture(scope="module")
def model():
    return E.load_model()


def two_frame_clip():
    """Frame 0: pelvis rolled by 0.3 rad, world velocity (0, 1, 0.5), yaw rate 0.7, height 0.75; frame 1: pelvis
    pitched by 0.2 rad, world velocity (1, 0.2, 0), yaw rate 0.7, height 0.7. Only the pelvis (body 0) matters."""
    bp, bq = np.zeros((2, 30, 3)), np.tile([1.0, 0, 0, 0], (2, 30, 1))
    bq[0, 0] = [math.cos(0.15), math.sin(0.15), 0, 0]
    bq[1, 0] = [math.cos(0.1), 0, math.sin(0.1), 0]
    bp[0, 0, 2], bp[1, 0, 2] = 0.75, 0.7
    lv, av = np.zeros((2, 30, 3)), np.zeros((2, 30, 3))
    lv[0, 0], lv[1, 0] = [0, 1, 0.5], [1, 0.2, 0]
    av[:, 0] = [0, 0, 0.7]
    jp = np.stack([0.1 * np.sin(J), 0.1 * np.cos(J)])
    return {"joint_pos": jp, "joint_vel": np.zeros((2, 29)), "body_pos_w": bp, "body_quat_w": bq,
            "body_lin_vel_w": lv, "body_ang_vel_w": av, "name": "hand"}


class FakeNet:
    """Records the observations it is given and answers fixed raw actions."""

    def __init__(self, actions):
        self.actions, self.seen = list(actions), []

    def __call__(self, obs):
        self.seen.append(np.array(obs, copy=True))
        return self.actions[len(self.seen) - 1][None]


def test_observation_blocks_and_targets_by_hand():
    clip = two_frame_clip()
    a0 = np.full(29, 0.1); a0[3] = 25.0  # beyond the +-10 clip
    a1 = np.full(29, -0.2); a1[0] = -30.0
    net = FakeNet([a0, a1])
    ctrl = E.Twist2Controller(clip, net)
    # robot state 0: pelvis rolled by 0.05, body angular velocity (0.4, -0.8, 1.2), q = D + 0.01 j, qd = j
    qpos0 = np.concatenate([[0, 0, 0.7, math.cos(0.025), math.sin(0.025), 0, 0], D + 0.01 * J])
    qvel0 = np.concatenate([[0, 0, 0, 0.4, -0.8, 1.2], J])
    t0, raw0 = ctrl(0, qpos0, qvel0)
    # robot state 1: pelvis pitched by -0.1, body angular velocity (0, 0, 0.4), q = D - 0.02 j, qd = -j
    qpos1 = np.concatenate([[0, 0, 0.7, math.cos(-0.05), 0, math.sin(-0.05), 0], D - 0.02 * J])
    qvel1 = np.concatenate([[0, 0, 0, 0, 0, 0.4], -J])
    t1, _ = ctrl(1, qpos1, qvel1)
    o0, o1 = net.seen[0][0], net.seen[1][0]
    assert net.seen[0].shape == (1, 1432) and net.seen[0].dtype == np.float32
    c, s = math.cos(0.3), math.sin(0.3)
    mimic0 = np.concatenate([[0.0, c * 1 + s * 0.5, 0.75, 0.3, 0.0, 0.7 * c], 0.1 * np.sin(J)])  # R_x(0.3)^T v, R_x^T w
    c2, s2 = math.cos(0.2), math.sin(0.2)
    mimic1 = np.concatenate([[c2, 0.2, 0.7, 0.0, 0.2, 0.7 * c2], 0.1 * np.cos(J)])  # R_y(0.2)^T v, R_y^T w
    ankles0 = 0.05 * J; ankles0[[4, 5, 10, 11]] = 0
    ankles1 = -0.05 * J; ankles1[[4, 5, 10, 11]] = 0
    cur0 = np.concatenate([mimic0, [0.1, -0.2, 0.3], [0.05, 0.0], 0.01 * J, ankles0, np.zeros(29)])
    cur1 = np.concatenate([mimic1, [0.0, 0.0, 0.1], [0.0, -0.1], -0.02 * J, ankles1, a0])  # last action raw (25 kept)
    tol = dict(atol=2e-6, rtol=1e-6)
    # step 0: [mimic 0:35 | proprio 35:127 | history 127:1397 (zeros) | future 1397:1432 = mimic]
    np.testing.assert_allclose(o0[0:35], mimic0, **tol)
    np.testing.assert_allclose(o0[35:38], [0.1, -0.2, 0.3], **tol)  # 0.25 w_base
    np.testing.assert_allclose(o0[38:40], [0.05, 0.0], **tol)  # roll, pitch
    np.testing.assert_allclose(o0[40:69], 0.01 * J, **tol)  # q - TWIST2 default
    np.testing.assert_allclose(o0[69:98], ankles0, **tol)  # 0.05 qd, ankles 0
    np.testing.assert_allclose(o0[98:127], 0, **tol)
    np.testing.assert_allclose(o0[127:1397], 0, **tol)
    np.testing.assert_allclose(o0[1397:1432], mimic0, **tol)
    np.testing.assert_allclose(o0[:127], cur0, **tol)
    # step 1: the history's newest (last) block is step 0's [mimic, proprio]; the older nine are still zeros
    np.testing.assert_allclose(o1[:127], cur1, **tol)
    np.testing.assert_allclose(o1[127:127 + 9 * 127], 0, **tol)
    np.testing.assert_allclose(o1[1270:1397], cur0, **tol)
    np.testing.assert_allclose(o1[1397:], mimic1, **tol)
    # joint targets: D + 0.5 clip(a, -10, 10)
    want0 = D + 0.05; want0[3] = D[3] + 5.0
    want1 = D - 0.1; want1[0] = D[0] - 5.0
    np.testing.assert_allclose(t0, want0, atol=1e-12)
    np.testing.assert_allclose(t1, want1, atol=1e-12)
    np.testing.assert_array_equal(raw0, a0)


def test_first_torque_uses_twist2_gains_and_limits(model):
    """First physics step of a TWIST2 rollout: tau = clip(KP (D + 0.5 clip(a_0) - q_0) - KD qd_0, +-KP) with the
    robot at the reference state of frame 0 (TWIST2's gains, not the mechanics-based profile of the scene)."""
    from test_eval import make_clip
    clip = make_clip(model, T=10)
    a = np.linspace(-12, 12, 29)  # the ends are clipped to +-10; several torques hit their limits
    nets = []

    class Pol:
        meta = E.twist2_meta()

        def controller(self, clip):
            nets.append(FakeNet([a] * 10))
            return E.Twist2Controller(clip, nets[-1])

    rec = E.rollout_mujoco(model, clip, Pol(), Pol.meta, keep_actions=True)
    want = np.clip(KP * (D + 0.5 * np.clip(a, -10, 10) - clip["joint_pos"][0]) - KD * clip["joint_vel"][0], -KP, KP)
    assert np.any(np.abs(want) == KP)
    np.testing.assert_allclose(rec["tau"][0, 0], want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(rec["actions"][0], a)
    assert len(nets) == 1 and len(nets[0].seen) == 9


def test_released_onnx_slices_its_input_as_the_adapter(shared_dir):
    """The released graph cuts its (normalized) input at 35, 127, 1397, 1432: mimic, proprioception, 10 x 127
    history, future mimic; a YAHMP ONNX is refused as a TWIST2 policy with a one-line error."""
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper
    path = shared_dir / "policies" / "twist2_1017_25k.onnx"
    if not path.exists():
        pytest.skip("released TWIST2 policy not present")
    g = onnx.load(str(path)).graph
    const = {n.output[0]: numpy_helper.to_array(n.attribute[0].t) for n in g.node if n.op_type == "Constant"}
    cuts = sorted({(int(const[n.input[1]][0]), int(const[n.input[2]][0])) for n in g.node
                   if n.op_type == "Slice" and n.input[0] == "/Cast_output_0"})
    assert cuts == [(0, 35), (35, 127), (127, 1397), (1397, 1432)]
    assert E.TWIST2_OBS_DIM == 1432 == 127 * 11 + 35
    pol = E.Twist2Policy(str(path))
    assert pol(np.zeros((3, 1432), np.float32)).shape == (3, 29)
    with pytest.raises(E.EvalError, match="not a TWIST2 policy"):
        E.Twist2Policy(str(shared_dir / "policies" / "g1_yahmp.onnx"))


def test_cli_twist2_on_a_real_clip(shared_dir, tmp_path):
    """The released TWIST2 policy walks 2 s of one of TWIST2's own clips (converted with yahmp_motions.py) next to
    the released YAHMP policy, through the CLI; --sim warp is refused with a one-line error."""
    t2, yh = shared_dir / "policies" / "twist2_1017_25k.onnx", shared_dir / "policies" / "g1_yahmp.onnx"
    if not (t2.exists() and yh.exists()):
        pytest.skip("released policies not present")
    root = E.ROOT
    src = shared_dir / "motions" / "twist2_0807_yanjie_walk_001.npz"
    subprocess.run([sys.executable, str(root / "yahmp_motions.py"), "convert", str(src), "--out", str(tmp_path / "clips"),
                    "--workers", "1"], check=True, capture_output=True)
    out = tmp_path / "out"
    cmd = [sys.executable, str(root / "yahmp_eval.py"), "--onnx", str(yh), "--twist2", str(t2), "--names", "yahmp,twist2",
           "--wrist-ref", "zero,recorded", "--motions", str(tmp_path / "clips"), "--max-seconds", "2", "--num-procs", "1",
           "--no-plots", "--out", str(out)]
    r = subprocess.run(cmd + ["--sim", "mujoco"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert [p["kind"] for p in s["policies"]] == ["onnx", "twist2"]
    t = s["results"]["twist2"]
    assert t["valid"] == 1 and t["successes"] == 1 and t["all"]["e_q"]["mean"] < 1.0 and t["all"]["e_bodies_p"]["mean"] < 0.1
    assert "| twist2 |" in (out / "table.md").read_text()
    r = subprocess.run(cmd + ["--sim", "warp"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == ["error: --twist2 runs with --sim mujoco only (got --sim warp)"]
