"""Tests of yahmp_ppo.py (CPU, Warp device "cpu", a few worlds). One environment per module pays the Warp
compile once (~25 s the first time, cached in ~/.cache/warp afterwards)."""
import collections
import json
import math
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
import torch.nn as nn

import test_formats
import yahmp_ppo as Y

N_ENVS = 4


# ------------------------------------------------------------------------------------------------------
# clips written by the test itself (FORMATS.md "Motion clip", FK of the model), so the tests need no library on disk
# ------------------------------------------------------------------------------------------------------
def write_clip(path: Path, qpos: np.ndarray, fps: float = 50.0):
    """A clip (FORMATS.md "Motion clip") from a (T, 36) qpos trajectory at 50 Hz: FK + finite-difference velocities."""
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    d = mujoco.MjData(m)
    T = qpos.shape[0]
    bp, bq = np.zeros((T, 30, 3)), np.zeros((T, 30, 4))
    for k in range(T):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(m, d)
        bp[k], bq[k] = d.xpos[1:], d.xquat[1:]
    dt = 1.0 / fps
    bw = np.zeros((T, 30, 3))
    for k in range(T - 1):
        for b in range(30):
            dq = np.zeros(3)
            mujoco.mju_subQuat(dq, bq[k + 1, b], bq[k, b])  # body-frame rotation vector
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, bq[k, b])
            bw[k, b] = R.reshape(3, 3) @ dq / dt
    bw[-1] = bw[-2]
    np.savez(path, fps=np.float32(fps), joint_names=np.array(Y.JOINT_NAMES),
             body_names=np.array([m.body(i).name for i in range(1, m.nbody)]),
             joint_pos=qpos[:, 7:].astype(np.float32), joint_vel=np.gradient(qpos[:, 7:], dt, axis=0).astype(np.float32),
             body_pos_w=bp.astype(np.float32), body_quat_w=bq.astype(np.float32),
             body_lin_vel_w=np.gradient(bp, dt, axis=0).astype(np.float32), body_ang_vel_w=bw.astype(np.float32),
             source=np.array("test"))


def standing_qpos(T: int) -> np.ndarray:
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    d = mujoco.MjData(m)
    d.qpos[3], d.qpos[2], d.qpos[7:] = 1.0, 1.0, Y.DEFAULT_JOINT_POS
    mujoco.mj_kinematics(m, d)
    feet = [g for g in range(m.ngeom) if "foot" in (m.geom(g).name or "")]
    zmin = min(d.geom_xpos[g][2] - m.geom_size[g][0] for g in feet)
    q = d.qpos.copy()
    q[2] = 1.0 - zmin
    return np.tile(q, (T, 1))


@pytest.fixture(scope="session")
def clip_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clips")
    write_clip(out / "a_stand.npz", standing_qpos(120))
    wave = standing_qpos(150)
    t = np.arange(150) / 50.0
    wave[:, 7 + Y.JOINT_NAMES.index("left_shoulder_pitch_joint")] += 0.5 * np.sin(2 * np.pi * 0.5 * t)
    wave[:, 7 + Y.JOINT_NAMES.index("waist_yaw_joint")] += 0.3 * np.sin(2 * np.pi * 0.3 * t)
    wave[:, 0] += 0.2 * t  # slow walk-like drift of the pelvis
    write_clip(out / "b_wave.npz", wave)
    write_clip(out / "c_stand_short.npz", standing_qpos(60))
    return out


@pytest.fixture(scope="module")
def env(clip_dir):
    args = Y.Args(num_envs=N_ENVS, device="cpu", motions=str(clip_dir), domain_rand=False, hand_force=True)
    return Y.TrackingEnv(args)


def on_reference(env, clip=0, frame=10):
    env.reset()
    env.clip[:] = clip
    env.frame[:] = frame
    env.last_action.zero_()
    env.foot_force.zero_()
    env.set_state_to_reference()


# ------------------------------------------------------------------------------------------------------
# observation layout
# ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ref_vel", [True, False])
@pytest.mark.parametrize("history", [0, 4, 5, 10, 20])
def test_obs_layout_all_flags(ref_vel, history):
    lay = Y.obs_layout(ref_vel, history)
    c = 64 if ref_vel else 35
    b = c + 93
    assert lay["command_dim"] == c and lay["block_dim"] == b
    assert lay["obs_dim"] == b * (1 + history)
    assert lay["critic_dim"] == b * (1 + history) + 132
    names = ["command", "base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "actions"]
    names += ["history"] if history else []
    assert list(lay["obs_layout"]) == names
    lo = 0
    for name, size in zip(names, [c, 3, 3, 29, 29, 29, history * b]):
        assert lay["obs_layout"][name] == [lo, lo + size]
        lo += size
    # the networks accept this layout
    actor = Y.Actor(b, history)
    assert actor(torch.zeros(2, lay["obs_dim"])).shape == (2, 29)
    assert Y.Critic(b, history)(torch.zeros(2, lay["critic_dim"])).shape == (2,)


def test_nominal_layout_matches_formats_and_released_policy(shared_dir):
    lay = Y.obs_layout(True, 10)["obs_layout"]
    assert lay == {"command": [0, 64], "base_ang_vel": [64, 67], "projected_gravity": [67, 70],
                   "joint_pos": [70, 99], "joint_vel": [99, 128], "actions": [128, 157], "history": [157, 1727]}
    onnx = pytest.importorskip("onnx")
    meta = {p.key: p.value for p in onnx.load(str(shared_dir / "policies" / "g1_yahmp.onnx")).metadata_props}
    import json
    released = {t["name"]: t["slice"] for t in json.loads(meta["observation_terms_layout"])}
    assert released == lay
    assert meta["joint_names"].split(",") == Y.JOINT_NAMES
    assert meta["body_names"].split(",") == Y.TRACKED_BODIES
    np.testing.assert_allclose([float(x) for x in meta["default_joint_pos"].split(",")], Y.DEFAULT_JOINT_POS, atol=1e-6)
    prof = Y.actuation_profile("mechanics")
    np.testing.assert_allclose([float(x) for x in meta["joint_stiffness"].split(",")], prof["kp"], rtol=1e-3)
    np.testing.assert_allclose([float(x) for x in meta["joint_damping"].split(",")], prof["kd"], rtol=1e-3)
    np.testing.assert_allclose([float(x) for x in meta["action_scale"].split(",")], prof["action_scale"], rtol=1e-3)


def test_history_validation():
    with pytest.raises(SystemExit):
        Y.validate(Y.Args(history=3, num_envs=4))


def test_env_observation_shapes(env):
    env.reset()
    block, obs, critic = env.observations()
    assert block.shape == (N_ENVS, 157) and obs.shape == (N_ENVS, 1727) and critic.shape == (N_ENVS, 1859)
    assert env.privileged().shape == (N_ENVS, 132)
    # history filled with the current (noise-free) block at reset, oldest first
    hist = obs[:, 157:].view(N_ENVS, 10, 157)
    torch.testing.assert_close(hist, block[:, None].expand(-1, 10, -1))
    # after one step the newest history entry is the block the policy acted on (envs that reset at the clip end
    # refill their history instead: left out)
    obs2, _, _, terminated, truncated, _ = env.step(torch.zeros(N_ENVS, 29))
    kept = ~(terminated | truncated)
    torch.testing.assert_close(obs2[kept, 157 + 9 * 157:], block[kept])
    assert torch.isfinite(obs2).all()


def test_history_is_a_sliding_window_of_past_blocks(env):
    """Over many steps, for every env that did not reset, the history shifts by one block and its newest entry
    is the previous step's (noise-free) current block: eq. 3, t-H .. t-1, oldest first."""
    torch.manual_seed(0)
    env.reset()
    obs = env.observations()[1]
    for _ in range(12):
        new_obs, _, _, terminated, truncated, _ = env.step(0.1 * torch.randn(N_ENVS, 29))
        kept = ~(terminated | truncated)
        hist_old = obs[:, 157:].view(N_ENVS, 10, 157)
        hist_new = new_obs[:, 157:].view(N_ENVS, 10, 157)
        assert kept.any()
        torch.testing.assert_close(hist_new[kept, -1], obs[kept, :157], rtol=0, atol=0)
        torch.testing.assert_close(hist_new[kept, :-1], hist_old[kept, 1:], rtol=0, atol=0)
        obs = new_obs


# ------------------------------------------------------------------------------------------------------
# command block, rewards, terminations, actions
# ------------------------------------------------------------------------------------------------------
def test_reference_cache_follows_every_change_of_the_frames(env):
    """reference() of the current frames is cached per change of env.clip / env.frame: after steps, resets and
    in-place edits it must equal a fresh decode of the library at those frames."""
    def fresh():
        return env.lib.frames(env.lib.clip_start[env.clip] + env.frame)

    def same():
        a, b = env.reference(), fresh()
        return all(torch.equal(a[k], b[k]) for k in b)

    torch.manual_seed(3)
    env.reset()
    assert same()
    for _ in range(5):
        env.step(0.3 * torch.randn(env.N, 29))
        assert same()
    env.frame.zero_()
    assert same()
    env.clip[0] = env.lib.num_clips - 1
    assert same()
    env.frame[1] += 2
    assert same()
    env.reset()
    assert same()


def test_command_block_hand_built(env):
    n = N_ENVS
    roll, pitch, yaw = 0.1, -0.2, math.pi / 2
    quat = Y.quat_from_euler(torch.tensor(roll), torch.tensor(pitch), torch.tensor(yaw))
    ref = {"q": torch.arange(29.0).expand(n, 29), "qd": -torch.arange(29.0).expand(n, 29),
           "pos": torch.zeros(n, 14, 3), "quat": torch.zeros(n, 14, 4), "lin_vel": torch.zeros(n, 14, 3),
           "ang_vel": torch.zeros(n, 14, 3)}
    ref["pos"][:, 0] = torch.tensor([1.0, 2.0, 0.7])
    ref["quat"][:, 0] = quat
    ref["lin_vel"][:, 0] = torch.tensor([1.0, 0.0, 0.0])
    ref["ang_vel"][:, 0] = torch.tensor([0.0, 0.0, 2.0])
    c = env.motion_command(ref)[0]
    assert c.shape == (64,)
    torch.testing.assert_close(c[:29], torch.arange(29.0))
    torch.testing.assert_close(c[29:58], -torch.arange(29.0))
    R = Y.quat_to_mat(quat)
    torch.testing.assert_close(c[58:60], (R.T @ torch.tensor([1.0, 0, 0]))[:2])
    torch.testing.assert_close(c[60], (R.T @ torch.tensor([0, 0, 2.0]))[2])
    torch.testing.assert_close(c[61], torch.tensor(0.7))
    torch.testing.assert_close(c[62:64], torch.tensor([roll, pitch]), atol=1e-6, rtol=0)
    # yaw of 90 degrees (roll/pitch small): world x-velocity appears along -y of the reference frame
    assert c[59] < -0.9
    env.args.ref_vel = False
    try:
        c35 = env.motion_command(ref)[0]
    finally:
        env.args.ref_vel = True
    assert c35.shape == (35,)
    torch.testing.assert_close(c35[29:], c[58:])


def test_robot_on_reference_gets_maximal_tracking_reward(env):
    on_reference(env, clip=0)  # standing clip: every reference velocity is zero
    terms = env.reward_terms(torch.zeros(N_ENVS, 29))
    for k in Y.TRACKING_TERMS:
        torch.testing.assert_close(terms[k], torch.ones(N_ENVS), atol=1e-5, rtol=0)
    for k in ["excess_foot_force", "foot_slip", "action_rate", "joint_limits"]:
        torch.testing.assert_close(terms[k], torch.zeros(N_ENVS), atol=1e-6, rtol=0)
    errs = env.tracking_errors()
    assert list(errs) == ["e_base_p", "e_base_R", "e_bodies_p", "e_bodies_R", "e_q", "e_qd"]
    assert max(float(v.abs().max()) for v in errs.values()) < 1e-4
    # a moving clip: positions exact, velocities of the FK match the finite differences closely
    on_reference(env, clip=1, frame=40)
    terms = env.reward_terms(torch.zeros(N_ENVS, 29))
    for k in ["base_pos_tracking", "base_ori_tracking", "body_pos_tracking", "body_ori_tracking", "joint_pos_tracking",
              "joint_vel_tracking"]:
        torch.testing.assert_close(terms[k], torch.ones(N_ENVS), atol=1e-5, rtol=0)
    assert (terms["body_lin_vel_tracking"] > 0.99).all() and (terms["body_ang_vel_tracking"] > 0.99).all()


def test_reward_terms_hand_computed(env):
    on_reference(env, clip=0)
    dz = 0.1
    env.qpos[:, 2] += dz  # the whole robot 10 cm above its reference
    env.qpos[:, 7 + 3] += 0.2  # left knee off by 0.2 rad
    env.kinematics()
    terms = env.reward_terms(torch.zeros(N_ENVS, 29))
    torch.testing.assert_close(terms["base_pos_tracking"], torch.full((N_ENVS,), math.exp(-dz**2 / 0.3**2)))
    torch.testing.assert_close(terms["joint_pos_tracking"], torch.full((N_ENVS,), math.exp(-(0.2**2 / 29) / 0.3**2)))
    # body positions: the reference is placed at the reference height, so the bodies are dz too high, except
    # the left ankle-roll link which the knee moved: check against a direct computation
    ref = env.reference()
    rs = env.robot_state()
    mv = env.reference_moved_to_robot(ref, rs["pelvis_pos"], rs["pelvis_quat"])
    e = ((rs["body_pos"] - mv["pos"]) ** 2).sum(-1).mean(-1)
    torch.testing.assert_close(terms["body_pos_tracking"], torch.exp(-e / 0.09))
    torch.testing.assert_close((rs["body_pos"] - mv["pos"])[:, Y.TRACKED_BODIES.index("torso_link")],
                               torch.tensor([0.0, 0.0, dz]).expand(N_ENVS, 3), atol=1e-5, rtol=0)
    # the penalties on hand-made inputs
    fz = torch.tensor([[350.0, 100.0], [4.0, 301.0]])
    torch.testing.assert_close(Y.excess_foot_force(fz), torch.tensor([50.0, 1.0]))
    v = torch.tensor([[[0.09, 0.0], [0.0, 0.16]], [[1.0, 0.0], [0.0, 0.25]]])
    torch.testing.assert_close(Y.foot_slip(fz, v), torch.tensor([0.3 + 0.4, 0.5]), atol=1e-5, rtol=0)
    a, a0 = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0, 4.0]])
    torch.testing.assert_close(Y.action_rate(a, a0), torch.tensor([5.0]))
    lo, hi = torch.tensor([-0.9, -0.9]), torch.tensor([0.9, 0.9])
    torch.testing.assert_close(Y.joint_limits(torch.tensor([[1.0, -1.2]]), lo, hi), torch.tensor([0.1 + 0.3]))
    q1, q2 = Y.quat_from_euler(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.3)), torch.tensor([1.0, 0, 0, 0])
    torch.testing.assert_close(Y.base_ori_tracking(q1[None], q2[None], 0.4), torch.tensor([math.exp(-0.09 / 0.16)]))
    # weights and the control dt: the maximal per-step reward is dt x sum of tracking weights
    assert abs(sum(Y.REWARDS[k][1] for k in Y.TRACKING_TERMS) - 6.5) < 1e-9


# the paper's reward table (tab:appendix_reward): term -> (weight, sigma)
PAPER_REWARDS = {"base_pos_tracking": (0.5, 0.3), "base_ori_tracking": (0.5, 0.4), "body_pos_tracking": (1.0, 0.3),
                 "body_ori_tracking": (1.0, 0.4), "body_lin_vel_tracking": (1.0, 1.0),
                 "body_ang_vel_tracking": (1.0, 3.14), "joint_pos_tracking": (1.0, 0.3), "joint_vel_tracking": (0.5, 2.0),
                 "excess_foot_force": (-5e-4, None), "foot_slip": (-0.1, None), "action_rate": (-0.1, None),
                 "joint_limits": (-10.0, None)}


def test_reward_table_is_the_papers_and_step_uses_it(env):
    """REWARDS holds the paper's weights and sigmas, each term is the function of its name, and step()'s reward is
    sum_k weight_k x dt x term_k of the terms it computed, bit for bit (in the table's order)."""
    assert {k: (w, s) for k, (_, w, s) in Y.REWARDS.items()} == PAPER_REWARDS
    assert all(fn.__name__ == k for k, (fn, _, _) in Y.REWARDS.items())
    on_reference(env, clip=1, frame=30)
    seen = []
    original = env.reward_terms
    env.reward_terms = lambda *a, **k: seen.append(original(*a, **k)) or seen[-1]
    try:
        _, _, reward, *_ = env.step(0.3 * torch.randn(N_ENVS, 29))
    finally:
        del env.reward_terms
    (terms,) = seen
    assert list(terms) == list(PAPER_REWARDS)
    expect = torch.stack([PAPER_REWARDS[k][0] * 0.02 * v for k, v in terms.items()], -1).sum(-1)
    assert torch.equal(reward, expect)
    assert (terms["action_rate"] > 0).all()  # the action differs from the previous (zero) one


def test_read_stats_names_every_tensorboard_tag(env):
    """The statistics are accumulated by name; read_stats gives exactly these tags (the tensorboard curves) and the
    per-step tracking errors of a robot on its reference are ~0."""
    env.reset()
    env.read_stats()
    for _ in range(3):
        env.step(torch.zeros(N_ENVS, 29))
    s = env.read_stats()
    tags = ["episode/length_s", "episode/count", "env/nan_resets", "env/overflow_resets", "env/solver_iter_limit_frac",
            "env/contacts_per_world"]
    tags += [f"termination/{k}" for k in ["fail_pelvis_height", "fail_gravity", "fail_ee_height", "timeout_clip_end",
                                          "timeout_max_len"]]
    tags += [f"tracking/{k}" for k in ["e_base_p", "e_base_R", "e_bodies_p", "e_bodies_R", "e_q", "e_qd"]]
    tags += [f"reward/{k}" for k in PAPER_REWARDS]
    per_clip = [f"clip/{n}/{k}" for n in env.lib.names
                for k in ["episode_length_s", "e_bodies_p", "step_share", "sampling_prob"]]  # a small library
    assert sorted(s) == sorted(tags + per_clip)
    assert 10 < s["env/contacts_per_world"] < 40 and s["env/nan_resets"] == 0
    assert all(0 <= s[f"tracking/{k}"] < 5 for k in ["e_base_p", "e_bodies_p", "e_q"])
    # the per-clip figures add up to the library's: step shares to 1, their weighted errors to the mean error
    share = {n: s[f"clip/{n}/step_share"] for n in env.lib.names}
    assert sum(share.values()) == pytest.approx(1.0)
    assert sum(share[n] * s[f"clip/{n}/e_bodies_p"] for n in share if share[n] > 0) == \
        pytest.approx(s["tracking/e_bodies_p"], rel=1e-6)  # float32 vs float64 sums
    assert sum(s[f"clip/{n}/sampling_prob"] for n in share) == pytest.approx(1.0, abs=1e-6)
    assert env.read_stats()["episode/count"] == 0  # cleared by the read


def test_per_clip_episode_lengths_are_the_ended_episodes_of_that_clip(env):
    """clip/<name>/episode_length_s: the mean length of the episodes of that clip that ended since the last read
    (NaN for a clip with none); a large library logs no per-clip scalars (clip_stats.csv has them)."""
    env.reset()
    env.read_stats()
    env.clip[:] = 0
    env.clip[: N_ENVS // 2] = 1
    env.episode_step[:] = 7
    env.qpos[: N_ENVS // 2, 2] += 1.0  # clip 1's robots 1 m above their pelvis reference: they fail this step
    env.kinematics()
    env.step(torch.zeros(N_ENVS, 29))
    s = env.read_stats()
    names = env.lib.names
    assert s[f"clip/{names[1]}/episode_length_s"] == pytest.approx(8 * 0.02)
    assert np.isnan(s[f"clip/{names[2]}/episode_length_s"]) and np.isnan(s[f"clip/{names[2]}/e_bodies_p"])
    assert s[f"clip/{names[1]}/step_share"] == pytest.approx(0.5)
    old = Y.PER_CLIP_SCALARS
    try:
        Y.PER_CLIP_SCALARS = 2
        big = Y.TrackingEnv(env.args, lib=env.lib)  # built for a library over the limit: nothing accumulated per step
        assert big.clip_sums is None
        big.step(torch.zeros(N_ENVS, 29))
        s = big.read_stats()
        assert "episode/count" in s and not any(k.startswith("clip/") for k in s)
    finally:
        Y.PER_CLIP_SCALARS = old


def test_terminations_trigger_at_thresholds(env):
    for dz, expect in [(0.24, False), (0.26, True)]:
        on_reference(env, clip=0)
        env.qpos[:, 2] += dz
        env.kinematics()
        t = env.terminations()
        assert bool(t["fail_pelvis_height"].all()) == expect
        assert bool(t["fail_ee_height"].all()) == expect  # feet and wrists move with the pelvis
        assert not t["fail_gravity"].any()
    for angle, expect in [(math.acos(0.2) - 0.05, False), (math.acos(0.2) + 0.05, True)]:  # 1 - cos = 0.8
        on_reference(env, clip=0)
        env.qpos[:, 3:7] = Y.quat_from_euler(torch.tensor(angle), torch.tensor(0.0), torch.tensor(0.0))
        env.kinematics()
        assert bool(env.terminations()["fail_gravity"].all()) == expect
    # an ankle lifted alone: only the end-effector condition
    on_reference(env, clip=0)
    env.qpos[:, 7 + Y.JOINT_NAMES.index("left_hip_pitch_joint")] = -1.6
    env.qpos[:, 7 + Y.JOINT_NAMES.index("left_knee_joint")] = 0.0
    env.kinematics()
    t = env.terminations()
    assert t["fail_ee_height"].all() and not t["fail_pelvis_height"].any()


def test_residual_vs_nonresidual_targets(env):
    on_reference(env, clip=1, frame=20)
    a = torch.randn(N_ENVS, 29)
    alpha = torch.tensor(Y.actuation_profile("mechanics")["action_scale"], dtype=torch.float32)
    torch.testing.assert_close(env.joint_targets(a), env.reference()["q"] + alpha * a)
    env.args.residual = False
    try:
        torch.testing.assert_close(env.joint_targets(a), torch.tensor(Y.DEFAULT_JOINT_POS) + alpha * a)
    finally:
        env.args.residual = True


def test_actuation_profiles_land_in_the_model(env):
    # paper's table (mechanics kp/kd/alpha and stiff kp/kd) per joint group
    table = {"left_hip_pitch_joint": (40.18, 2.56, 0.548, 100, 2.0), "left_hip_roll_joint": (99.10, 6.31, 0.351, 100, 2.0),
             "left_knee_joint": (99.10, 6.31, 0.351, 150, 4.0), "left_ankle_pitch_joint": (28.50, 1.81, 0.439, 40, 2.0),
             "waist_yaw_joint": (40.18, 2.56, 0.548, 150, 4.0), "waist_roll_joint": (28.50, 1.81, 0.439, 150, 4.0),
             "right_elbow_joint": (14.25, 0.91, 0.439, 40, 5.0), "left_wrist_roll_joint": (14.25, 0.91, 0.439, 4, 0.2),
             "right_wrist_yaw_joint": (16.78, 1.07, 0.075, 4, 0.2)}
    effort = {"7520-14": 88, "7520-22": 139, "2x5020": 50, "5020": 25, "4010": 5}
    for profile in ["mechanics", "stiff"]:
        mjm = Y.load_model(profile)
        prof = Y.actuation_profile(profile)
        np.testing.assert_allclose(mjm.actuator_gainprm[:, 0], prof["kp"])
        np.testing.assert_allclose(mjm.actuator_biasprm[:, 1], -prof["kp"])
        np.testing.assert_allclose(mjm.actuator_biasprm[:, 2], -prof["kd"])
        np.testing.assert_allclose(mjm.actuator_forcerange[:, 1], prof["effort_limit"])
        for name, (kp, kd, alpha, skp, skd) in table.items():
            j = Y.JOINT_NAMES.index(name)
            assert mjm.actuator_forcerange[j, 1] == effort[Y.joint_motor(name)]
            if profile == "mechanics":
                assert abs(prof["kp"][j] - kp) < 0.01 and abs(prof["kd"][j] - kd) < 0.01
                assert abs(prof["action_scale"][j] - alpha) < 0.001
            else:
                assert prof["kp"][j] == skp and prof["kd"][j] == skd and prof["action_scale"][j] == 0.5
    # mechanics gains equal the XML's defaults, and the model the env steps (either backend is built from it) has them
    xml = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    np.testing.assert_allclose(Y.actuation_profile("mechanics")["kp"], xml.actuator_gainprm[:, 0], rtol=1e-4)
    np.testing.assert_allclose(env.mjm.actuator_gainprm[:, 0], Y.actuation_profile("mechanics")["kp"], rtol=1e-6)
    if env.sim == "warp":  # MuJoCo Warp's device copy of it
        np.testing.assert_allclose(env.m.actuator_gainprm.numpy().reshape(-1, 29, 10)[0, :, 0],
                                   Y.actuation_profile("mechanics")["kp"], rtol=1e-6)


def test_contact_forces_carry_the_weight(env):
    on_reference(env, clip=0)
    for _ in range(10):
        env.step(torch.zeros(N_ENVS, 29))
    fz = env.foot_force[:, :, 2].sum(-1)
    mg = env.mjm.body_subtreemass[1] * 9.81
    assert ((fz > 0.7 * mg) & (fz < 1.3 * mg)).all(), (fz, mg)
    assert (env.privileged()[:, 129:131] == 1).all()  # both feet in contact
    # per-world friction (DR table) lands in the contacts of that world (foot capsules have priority)
    env.friction.copy_(torch.linspace(0.3, 1.2, N_ENVS))
    env.geom_friction[:, env.foot_geoms, 0] = env.friction[:, None]
    env.step(torch.zeros(N_ENVS, 29))
    n = int(env.nacon[0])
    world = env.con_world[:n].long()
    torch.testing.assert_close(env.con_friction[:n, 0], env.friction[world])


def test_nan_world_is_reset_and_counted(env):
    env.reset()
    env.read_stats()
    env.qvel[1, 10] = float("nan")
    env.step(torch.zeros(N_ENVS, 29))
    assert torch.isfinite(env.qpos).all() and torch.isfinite(env.qvel).all()
    assert env.read_stats()["env/nan_resets"] == 1.0


# ------------------------------------------------------------------------------------------------------
# adaptive sampling, hand forces
# ------------------------------------------------------------------------------------------------------
def test_sampling_probabilities_follow_failures(env):
    lib = env.lib
    s = Y.AdaptiveSampler(lib)
    uniform = s.clip_prob.clone()
    torch.testing.assert_close(uniform, torch.full((3,), 1 / 3))
    clip, frame = torch.full((50,), 1), torch.full((50,), 30)
    for _ in range(20):
        s.record_failures(clip, frame, torch.ones(50, dtype=torch.bool))
    s.refresh()
    assert s.clip_prob[1] > s.clip_prob[0] and s.clip_prob[1] > s.clip_prob[2]
    assert abs(float(s.clip_prob.sum()) - 1.0) < 1e-6
    assert s.clip_prob.min() >= 0.8 / 3 - 1e-6  # the uniform share keeps coverage
    pp = s.phase_prob(1)
    assert int(pp.argmax()) == 30
    base = float(pp[0])
    # forward kernel (1, 0.8, 0.64): frames 29 and 28 get 0.8 and 0.64 of frame 30's failure share
    torch.testing.assert_close((pp[29] - base) / (pp[30] - base), torch.tensor(0.8), atol=1e-4, rtol=0)
    torch.testing.assert_close((pp[28] - base) / (pp[30] - base), torch.tensor(0.64), atol=1e-4, rtol=0)
    assert float(pp[31]) == pytest.approx(base)
    # samples follow the probabilities
    torch.manual_seed(0)
    c, f = s.sample(40000)
    freq = torch.bincount(c, minlength=3).float() / 40000
    torch.testing.assert_close(freq, s.clip_prob, atol=0.01, rtol=0)
    f1 = f[c == 1]
    assert (f1 >= 0).all() and (f1 <= lib.clip_len[1] - 2).all()
    assert abs(float((f1 == 30).float().mean()) - float(pp[30])) < 0.01
    # the cap (200/N clips) holds
    s2 = Y.AdaptiveSampler(lib, cap=1.2)  # 0.4 of the mass at most for 3 clips
    for _ in range(200):
        s2.record_failures(clip, frame, torch.ones(50, dtype=torch.bool))
    s2.refresh()
    assert float(s2.clip_prob.max()) <= 0.4 + 1e-6
    assert 0.0 < float(s.entropy()) < 1.0


def test_hand_forces_capped_and_torque_feasible(env):
    env.reset()
    env.set_state_to_reference()
    env.step(torch.zeros(N_ENVS, 29))  # fresh bias torques
    for _ in range(25):
        xaxis, xanchor, bias = env.xaxis.clone(), env.xanchor.clone(), env.qfrc_bias.clone()
        stale = ~torch.isfinite(bias).all(-1)  # a world reset by the last step: no force this step
        bias = torch.nan_to_num(bias, nan=0.0)
        env._hand_force()
        F = env.hf_force
        assert (F.norm(dim=-1) <= 20.0 + 1e-4).all()
        assert (F[stale] == 0).all()
        # resisting torques J^T F of the waist + arm joints, with the bias torques, within the effort limits
        p = env.hand_force_point()
        ar = torch.arange(N_ENVS)
        joints = env.arm_joints[env.hf_side]
        jac = torch.cross(xaxis[ar[:, None], joints + 1], p[:, None] - xanchor[ar[:, None], joints + 1], dim=-1)
        tau = (jac * F[:, None]).sum(-1).abs() + bias[ar[:, None], joints + 6].abs()
        assert (tau <= env.effort[joints] + 1e-3).all()
        # applied through xfrc_applied on the chosen wrist-yaw link only
        body = env.hand_ids[env.hf_side]
        torch.testing.assert_close(env.xfrc[ar, body, :3], F)
        assert float(env.xfrc.abs().sum()) == pytest.approx(float(env.xfrc[ar, body].abs().sum()))
        env.step(torch.zeros(N_ENVS, 29))
    assert float(env.hf_force.norm(dim=-1).max()) > 0.0


# ------------------------------------------------------------------------------------------------------
# PPO and the run
# ------------------------------------------------------------------------------------------------------
def _fixed_batch(n=256, history=4, seed=0, cleanrl_init=False):
    torch.manual_seed(seed)
    lay = Y.obs_layout(True, history)
    actor, critic = Y.Actor(lay["block_dim"], history), Y.Critic(lay["block_dim"], history)
    if cleanrl_init:  # as make_agent does: the KL of an update is then that of a real run (layer_init)
        Y.layer_init(actor, 0.01), Y.layer_init(critic, 1.0)
    obs, cobs = torch.randn(n, lay["obs_dim"]), torch.randn(n, lay["critic_dim"])
    with torch.no_grad():
        mu = actor(obs)
        sigma = actor.log_std.exp().expand_as(mu)
        actions = mu + sigma * torch.randn_like(mu)
        logp = torch.distributions.Normal(mu, sigma).log_prob(actions).sum(-1)
        values = critic(cobs)
    fields = {"obs": obs, "critic_obs": cobs, "actions": actions, "logprobs": logp, "mu": mu, "sigma": sigma,
              "advantages": torch.randn(n), "returns": torch.randn(n), "values": values}
    return actor, critic, fields


@pytest.mark.parametrize("kind,length", [("history", 4), ("history", 5), ("history", 10), ("history", 20),
                                         ("future", 1), ("future", 3), ("future", 6), ("future", 12)])
def test_encoders_equal_nn_conv1d(kind, length):
    """The encoders' Conv1d run as a strided window view and one matrix product (temporal_conv_net) give
    nn.Sequential's own forward on the channel-major input (the form before the rewrite), its gradients for every
    parameter, and the same state_dict keys and shapes (checkpoints and the released ONNX's shapes)."""
    torch.manual_seed(0)
    enc = Y.HistoryEncoder(157, length) if kind == "history" else Y.FutureEncoder(64, length)
    for p in enc.parameters():
        nn.init.normal_(p, std=0.3)
    width = enc.block_dim if kind == "history" else enc.command_dim
    x = torch.randn(64, length * width, dtype=torch.float64)
    enc = enc.double()
    ours = enc(x)
    reference = enc.net(x.view(-1, length, width).transpose(1, 2))  # nn.Conv1d, nn.Flatten, nn.Linear as built
    torch.testing.assert_close(ours, reference, rtol=1e-12, atol=1e-12)
    g_ours = torch.autograd.grad(ours.square().sum(), list(enc.parameters()))
    g_ref = torch.autograd.grad(reference.square().sum(), list(enc.parameters()))
    for a, b in zip(g_ours, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    # float32, as trained: within float rounding
    enc32, x32 = enc.float(), x.float()
    ref32 = enc32.net(x32.view(-1, length, width).transpose(1, 2))
    torch.testing.assert_close(enc32(x32), ref32, rtol=1e-4, atol=1e-5 * float(ref32.abs().max()))
    assert [k for k in enc.state_dict()] == [f"net.{i}.{w}" for i in (0, 2, 5) for w in ("weight", "bias")]


class ReplayedFn:
    """A CPU stand-in for a CUDA graph (yahmp_ppo.capture_graph): replay() runs fn again on the captured input tensors
    and writes its outputs into the tensors the capture returned, as a graph rewrites its own. stale=True is a broken
    capture: the inputs as they were at capture time (a graph that replays stale inputs)."""

    def __init__(self, fn, inputs, stale: bool):
        self.fn, self.inputs = fn, [x.clone() for x in inputs] if stale else list(inputs)
        self.out = fn(*self.inputs)

    @staticmethod
    def tensors(out):
        return [] if out is None else [out] if isinstance(out, torch.Tensor) else list(out)

    def replay(self):
        for static, new in zip(self.tensors(self.out), self.tensors(self.fn(*self.inputs))):
            static.copy_(new)


def replayed_capture(stale: bool):
    def capture(fn, *inputs):
        graph = ReplayedFn(fn, inputs, stale)
        return graph, graph.out
    return capture


@pytest.mark.parametrize("stale", [False, True], ids=["faithful", "stale_inputs"])
def test_graph_check_passes_a_faithful_capture_and_fails_a_stale_one(clip_dir, monkeypatch, stale):
    """check_cuda_graphs' procedure (graphs_against_eager: one env step, the rollout policy, one PPO mini-batch step,
    each from one saved state, graphed vs eager with the eager runs' spread as the tolerance) on the CPU, every capture
    replaced by ReplayedFn: a faithful replay passes every part; a capture that replays stale inputs fails every part."""
    monkeypatch.setattr(Y, "capture_graph", replayed_capture(stale))
    args = Y.Args(num_envs=4, num_steps=4, num_minibatches=2, device="cpu", motions=str(clip_dir), domain_rand=False)
    torch.manual_seed(0)
    env = Y.TrackingEnv(args)
    env.graphs = True  # as on CUDA with --cuda-graphs
    actor = Y.layer_init(Y.Actor(env.block_dim, args.history), head_gain=0.01)
    critic = Y.layer_init(Y.Critic(env.block_dim, args.history), head_gain=1.0)
    learner = Y.PPOUpdate(actor, critic, args, torch.device("cpu"))
    learner.use_graph = True
    r = Y.graphs_against_eager(env, actor, critic, learner, args)
    assert r["env_step_graphs_captured"] and r["policy_graphs_captured"] and r["ppo_update_graph_captured"], r
    parts = ["env_step", "rollout_policy", "ppo_update_step"]
    if stale:
        assert not r["passed"] and not any(r[p]["passed"] for p in parts), r
    else:
        assert r["passed"] and all(r[p]["max_abs_diff"] == 0 for p in parts), r


def test_ppo_update_lowers_loss_on_fixed_batch():
    actor, critic, fields = _fixed_batch()
    batch = Y.Batch.stack(fields)
    args = Y.Args(num_envs=4)
    before = float(Y.ppo_loss(actor, critic, batch, args)[0])
    learner = Y.PPOUpdate(actor, critic, args, torch.device("cpu"))
    stats = learner(batch)
    after = float(Y.ppo_loss(actor, critic, batch, args)[0])
    assert after < before
    assert set(stats) >= {"loss/policy", "loss/value", "loss/entropy", "loss/kl", "loss/skipped_minibatches"}
    assert stats["loss/skipped_minibatches"] == 0 and float(learner.lr) > 0


def _host_rule_update(actor, critic, optimizer, batch: dict, args, lr: float) -> tuple[list, float]:
    """The update as it was before the device-side rule (rsl_rl's adaptive learning rate read on the host, float(kl)
    per mini-batch): the reference the device-side PPOUpdate must reproduce. Returns (the lr of each mini-batch, lr)."""
    n = batch["obs"].shape[0]
    mb = n // args.num_minibatches
    params = list(actor.parameters()) + list(critic.parameters())
    lrs = []
    for _ in range(args.update_epochs):
        perm = torch.randperm(n)
        for j in range(args.num_minibatches):
            idx = perm[j * mb:(j + 1) * mb]
            mbatch = {k: v[idx] for k, v in batch.items()}
            loss, _, mu, sigma, _ = Y.ppo_loss(actor, critic, mbatch, args)
            with torch.no_grad():
                mu0, s0 = mbatch["mu"], mbatch["sigma"]
                kl_v = float((torch.log(sigma / s0) + (s0**2 + (mu0 - mu) ** 2) / (2 * sigma**2) - 0.5).sum(-1).mean())
                if kl_v > 2.0 * args.desired_kl:
                    lr = max(args.lr_min, lr / 1.5)
                elif 0.0 < kl_v < 0.5 * args.desired_kl:
                    lr = min(args.lr_max, lr * 1.5)
                for g in optimizer.param_groups:
                    g["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, args.max_grad_norm)
            optimizer.step()
            lrs.append(lr)
    return lrs, lr


def test_device_side_lr_rule_gives_the_host_rules_learning_rates_and_parameters():
    """PPOUpdate applies rsl_rl's per-mini-batch rule on the device (the lr a tensor that fused Adam reads): over
    2 updates of 2 x 4 mini-batches its learning rates and parameters equal those of the host rule (float(kl) per
    mini-batch, Adam with a float lr) within float tolerance. On this batch the rule first raises the lr, then
    lowers it (checked)."""
    args = Y.Args(num_envs=4, update_epochs=2, num_minibatches=4)
    a1, c1, fields = _fixed_batch(n=128, cleanrl_init=True)
    a2, c2, _ = _fixed_batch(n=128, cleanrl_init=True)
    opt = torch.optim.Adam(list(a1.parameters()) + list(c1.parameters()), lr=args.learning_rate)
    learner = Y.PPOUpdate(a2, c2, args, torch.device("cpu"))
    batch = Y.Batch.stack(fields)
    lr, host_lrs, device_lrs = args.learning_rate, [], []
    for it in range(2):
        torch.manual_seed(100 + it)
        lrs, lr = _host_rule_update(a1, c1, opt, fields, args, lr)
        host_lrs += lrs
        torch.manual_seed(100 + it)
        stats = learner(batch)
        device_lrs.append(float(learner.lr))
        assert stats["charts/lr_mean"] == pytest.approx(np.mean(lrs), rel=1e-4)
        assert float(learner.lr) == pytest.approx(lr, rel=1e-5)
    assert min(host_lrs) < args.learning_rate < max(host_lrs), host_lrs  # the rule went both ways
    for p, q in zip(list(a1.parameters()) + list(c1.parameters()), learner.params):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)


def test_an_older_checkpoints_adam_state_loads_into_the_fused_optimizer():
    """Checkpoints written before the device-side learning rate hold a plain Adam's state (a float lr, host step
    counts): PPOUpdate.load_state_dict takes it, keeps its own settings (the lr tensor, fused) and goes on from it."""
    actor, critic, fields = _fixed_batch(n=64)
    args = Y.Args(num_envs=4, update_epochs=1, num_minibatches=1)
    old = torch.optim.Adam(list(actor.parameters()) + list(critic.parameters()), lr=3e-4)
    Y.ppo_loss(actor, critic, fields, args)[0].backward()
    old.step()
    learner = Y.PPOUpdate(actor, critic, args, torch.device("cpu"))
    learner.load_state_dict(old.state_dict(), 3e-4)
    group = learner.optimizer.param_groups[0]
    assert group["lr"] is learner.lr and group["fused"] and float(learner.lr) == pytest.approx(3e-4)
    learner(Y.Batch.stack(fields))
    assert all(float(st["step"]) == 2 for st in learner.optimizer.state.values())


def test_non_finite_minibatch_is_skipped_and_counted():
    """A mini-batch whose loss is not finite (NaN advantages in half the batch's rows) leaves the parameters and
    Adam's state unchanged and is counted; the finite ones train as usual; the statistics average the finite ones."""
    actor, critic, fields = _fixed_batch(n=256)
    args = Y.Args(num_envs=4, update_epochs=1, num_minibatches=1)
    learner = Y.PPOUpdate(actor, critic, args, torch.device("cpu"))
    params0 = [p.detach().clone() for p in learner.params]
    bad = dict(fields, advantages=torch.full((256,), float("nan")))
    stats = learner(Y.Batch.stack(bad))
    assert stats["loss/skipped_minibatches"] == 1
    assert all(torch.equal(p, q) for p, q in zip(params0, learner.params))
    assert all(float(st["step"]) == 0 for st in learner.optimizer.state.values())
    assert all(math.isfinite(v) for v in stats.values())
    stats = learner(Y.Batch.stack(fields))
    assert stats["loss/skipped_minibatches"] == 0
    assert not all(torch.equal(p, q) for p, q in zip(params0, learner.params))


def test_gae_bootstraps_and_stops_at_episode_ends():
    r = torch.tensor([[1.0], [1.0], [1.0]])
    v = torch.zeros(3, 1)
    done = torch.tensor([[False], [True], [False]])
    adv, ret = Y.compute_gae(r, v, done, torch.tensor([10.0]), 0.5, 1.0)
    torch.testing.assert_close(ret[:, 0], torch.tensor([1.5, 1.0, 1.0 + 0.5 * 10.0]))


def test_short_run_writes_events_and_checkpoint_that_resumes(clip_dir, tmp_path):
    run = tmp_path / "run"
    base = dict(motions=str(clip_dir), num_envs=2, num_steps=4, num_minibatches=2, update_epochs=1, device="cpu",
                run_dir=str(run), save_every=1)
    Y.main(Y.Args(iterations=2, **base))
    assert list(run.glob("events.out.tfevents.*"))
    assert (run / "clip_stats.csv").read_text().startswith("clip,frames,failure_ema")
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["format"] == "yahmp-1" and ck["iteration"] == 2 and ck["env_steps"] == 2 * 4 * 2
    assert set(ck) == test_formats.checkpoint_keys()  # FORMATS.md "Checkpoints"
    meta = ck["meta"]
    assert set(meta) >= {"joint_names", "tracked_bodies", "anchor_body", "physics_dt", "control_dt", "decimation",
                         "actuation", "kp", "kd", "action_scale", "effort_limit", "default_joint_pos", "residual",
                         "ref_vel", "history", "command_dim", "block_dim", "obs_dim", "obs_layout", "privileged_dim"}
    assert meta["obs_dim"] == 1727 and meta["block_dim"] == 157 and meta["privileged_dim"] == 132
    actor = Y.Actor(meta["block_dim"], meta["history"])
    actor.load_state_dict(ck["actor"])
    assert float(actor.normalizer.count) == 2 * 4 * 2
    # refuses an existing run directory without --overwrite
    with pytest.raises(SystemExit):
        Y.main(Y.Args(iterations=1, **base))
    # resume continues: iteration counter, env steps, normalizer statistics, optimizer state
    Y.main(Y.Args(iterations=3, resume=str(run / "checkpoint.pt"), **{k: v for k, v in base.items() if k != "run_dir"}))
    ck2 = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck2["iteration"] == 3 and ck2["env_steps"] == 3 * 4 * 2
    assert float(ck2["actor"]["normalizer.count"]) == 3 * 4 * 2
    assert ck2["optimizer"]["state"][0]["step"] > ck["optimizer"]["state"][0]["step"]
    # ONNX export of the actor reproduces the torch mean
    ort = pytest.importorskip("onnxruntime")
    onnx_path = Y.export_onnx(str(run / "checkpoint.pt"))
    actor.load_state_dict(ck2["actor"])
    x = torch.randn(3, 1727)
    sess = ort.InferenceSession(str(onnx_path))
    out = sess.run(["actions"], {"obs": x.numpy()})[0]
    np.testing.assert_allclose(out, actor(x).detach().numpy(), atol=1e-4)
    import onnx
    props = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    assert props["observation_dim"] == "1727" and props["action_semantics"] == "residual_joint_position"
    assert set(props) == test_formats.onnx_keys()  # FORMATS.md "ONNX metadata"


def test_torchrun_two_ranks_gloo_identical_parameters(clip_dir, tmp_path):
    """2 processes (gloo on CPU): envs split, gradients all-reduced; both ranks end with identical parameters."""
    import os
    import subprocess
    import sys
    wrapper = tmp_path / "wrap.py"
    wrapper.write_text(
        "import os, sys, torch, tyro\n"
        f"sys.path.insert(0, {str(Y.ROOT)!r})\n"
        "import yahmp_ppo as Y\n"
        "actor, critic = Y.main(tyro.cli(Y.Args))\n"
        "torch.save({'actor': actor.state_dict(), 'critic': critic.state_dict()},\n"
        f"           os.path.join({str(tmp_path)!r}, 'rank' + os.environ['RANK'] + '.pt'))\n")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(wrapper),
           "--motions", str(clip_dir), "--num-envs", "4", "--num-steps", "4", "--num-minibatches", "2",
           "--update-epochs", "1", "--iterations", "2", "--device", "cpu", "--run-dir", str(tmp_path / "run")]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    for part in ("actor", "critic"):
        for k in r0[part]:
            torch.testing.assert_close(r0[part][k], r1[part][k], rtol=0, atol=0)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ck["env_steps"] == 2 * 4 * 4  # 2 iterations x 4 steps x 4 envs in total (2 per rank)


@pytest.mark.parametrize("target", ["group", "rank1"])
def test_torchrun_sigterm_stops_every_rank_at_the_same_iteration(clip_dir, tmp_path, target):
    """SIGTERM during the third iteration, to torchrun's process group (a cluster's preemption; torchrun forwards it
    to its workers) or to rank 1 alone: both ranks finish that iteration and stop there (an all_reduce of the stop
    flags), exit 143, rank 0 writes the checkpoint of that iteration, and both ranks' parameters are its."""
    import os
    import signal
    from test_stop_and_go import Run
    wrapper = tmp_path / "wrap.py"
    wrapper.write_text(
        "import os, sys, torch, tyro\n"
        f"sys.path.insert(0, {str(Y.ROOT)!r})\n"
        "import yahmp_ppo as Y\n"
        "real, rank = Y.RunGuard.end_of_iteration, os.environ['RANK']\n"
        f"open(os.path.join({str(tmp_path)!r}, 'rank' + rank + '.pid'), 'w').write(str(os.getpid()))\n"
        "def spy(self, it_done, stats, nets):  # each rank's parameters where it stops\n"
        "    reason = real(self, it_done, stats, nets)\n"
        "    if self.stop:\n"
        "        torch.save({'iteration': it_done, 'actor': nets[0].state_dict()},\n"
        f"                   os.path.join({str(tmp_path)!r}, 'rank' + rank + '.pt'))\n"
        "    return reason\n"
        "Y.RunGuard.end_of_iteration = spy\n"
        "cli = tyro.cli(Y.Args)\n"
        "with Y.StopSignals() as signals:\n"
        "    try:\n"
        "        Y.main(cli, signals)\n"
        "    except SystemExit as e:\n"
        f"        open(os.path.join({str(tmp_path)!r}, 'rank' + rank + '.rc'), 'w').write(str(e.code))\n"
        "        raise\n")
    run = tmp_path / "run"
    r = Run(["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", wrapper, "--motions", clip_dir,
             "--num-envs", "4", "--num-steps", "4", "--num-minibatches", "2", "--update-epochs", "1", "--history", "0",
             "--iterations", "50", "--device", "cpu", "--run-dir", run], tmp_path,
            env=dict(os.environ, OMP_NUM_THREADS="1"), start_new_session=True)
    t1, t2 = r.wait_for(r"it +1/"), r.wait_for(r"it +2/")
    time.sleep(max(0.0, t2 + 0.5 * (t2 - t1) - time.monotonic()))
    if target == "group":
        os.killpg(r.proc.pid, signal.SIGTERM)
    else:
        os.kill(int((tmp_path / "rank1.pid").read_text()), signal.SIGTERM)
    rc, out = r.finish()
    ck = Y.read_checkpoint(str(run / "checkpoint.pt"))
    assert ck["reason"] == "signal" and ck["env_steps"] == ck["iteration"] * 4 * 4, out[-3000:]
    assert f"stopped by SIGTERM after iteration {ck['iteration']} of 50" in out
    assert "torchrun --nproc_per_node 2 yahmp_ppo.py --resume" in out
    for rank in (0, 1):
        assert (tmp_path / f"rank{rank}.rc").read_text() == "143"
        mine = torch.load(tmp_path / f"rank{rank}.pt", weights_only=False)
        assert mine["iteration"] == ck["iteration"]
        for k, v in ck["actor"].items():
            assert torch.equal(mine["actor"][k], v), (rank, k)


SMOKE_ITERATIONS = 600


def time_to_fall(policy, clips: Path, steps: int = 500, num_envs: int = 32) -> tuple[float, float]:
    """Mean time to fall of a policy in the nominal training env (randomization, pushes, noise, reset
    perturbations): simulated env-seconds per fall over num_envs x steps control steps (ends at the clip's end are
    resets, not falls), and the mean e_bodies^p. Not the mean length of the episodes that ended in the window: that
    is censored (a policy that stands for the whole window ends few episodes, all early ones) and cannot exceed
    about half the window. Same seed for every policy."""
    torch.manual_seed(5)
    env = Y.TrackingEnv(Y.Args(num_envs=num_envs, device="cpu", sim="mujoco", motions=str(clips)))
    obs = env.observations()[1]
    with torch.no_grad():
        for _ in range(steps):
            obs = env.step(policy(obs))[0]
    s = env.read_stats()
    falls = s["episode/count"] * (1.0 - s["termination/timeout_clip_end"] - s["termination/timeout_max_len"])
    return num_envs * steps * Y.CONTROL_DT / max(falls, 1.0), s["tracking/e_bodies_p"]


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").environ.get("YAHMP_SLOW"),
                    reason="slow (17-30 min on 2 CPU cores; CI runs it): YAHMP_SLOW=1")
def test_learning_smoke_standing_clip(tmp_path):
    """The whole learning loop works and learns: PPO on the C MuJoCo backend (`--sim mujoco`, 128 envs, both cores)
    on one 10 s standing clip, with the nominal env (mechanics gains, residual actions, reset perturbations, pushes,
    noise), gives a policy whose mean action falls at least 2x less often than zero actions and tracks the bodies
    at least 15 % better.

    Why this is hard at CPU scale: zero actions sag under the soft mechanics-based gains (knees buckle, the wrists
    drop: the wrist-height termination ends ~75 % of episodes) and fall every ~0.9 s; the policy must learn
    gravity-compensating residuals. With the paper's initial std 1.0 the action-rate penalty outweighs the tracking
    reward for the first hundred iterations, so we use std 0.5. PPO is KL-bound at this batch size (the adaptive
    learning rate sits at its KL limit), so the per-iteration progress is set by --desired-kl, not by the epochs:
    the test uses --desired-kl 0.02 with 2 epochs of 2 minibatches (per iteration it learns as the nominal 5 x 4
    with 0.01 does; measured) at 1.4x the env steps/s; 0.05 learned no faster.

    Measured (this test, 2-core machine): zero actions fall every 0.88 s (e_bodies^p 0.119 m). The trained mean action
    after 600 iterations (1.84 M env steps): seed 2, 2.41 s (2.7x, e_bodies^p 0.082 m); seed 3, 2.24 s (2.5x, 0.088 m).
    The run is chaotic: float-level changes move it far. The same seed before the fused Adam and the one-gather
    mini-batch (the same update within float tolerance: test_device_side_lr_rule_gives_...) gave 3.90 s (4.4x, 0.072 m),
    and its iterations 1-6 print the same figures as today's. So the bars sit below every measured run (2x, 15 %
    lower error), well above a policy that learned nothing (1x). A CPU run is deterministic on one machine; 600
    iterations take 17 min on the idle Xeon machine, 30 min on the AMD EPYC one (850-1,000 env steps/s)."""
    import subprocess
    import sys
    clips = tmp_path / "clips"
    clips.mkdir()
    write_clip(clips / "stand.npz", standing_qpos(500))
    run = tmp_path / "run"
    cmd = [sys.executable, str(Y.ROOT / "yahmp_ppo.py"), "--sim", "mujoco", "--motions", str(clips), "--num-envs",
           "128", "--iterations", str(SMOKE_ITERATIONS), "--init-std", "0.5", "--desired-kl", "0.02",
           "--update-epochs", "2", "--num-minibatches", "2", "--seed", "2", "--device", "cpu", "--save-every",
           "10000", "--log-every", "50", "--run-dir", str(run)]
    # 45 min: 1.5x the slowest run at the machine's usual speed (1,000-1,800 s), so that this test alone cannot take
    # CI's 75-minute budget (.ci/run, docs/tests.md "What CI costs"); on a machine at half speed (465 env steps/s on
    # 2026-12-22) it runs out of time and says so, rather than the whole CI run
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=2700)
    except subprocess.TimeoutExpired as e:
        tail = (e.stdout or b"")[-1500:].decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")[-1500:]
        pytest.fail(f"the {SMOKE_ITERATIONS}-iteration run took over 2,700 s (a machine far slower than usual?):\n{tail}")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    ck = Y.read_checkpoint(str(run / "checkpoint.pt"))
    assert ck["iteration"] == SMOKE_ITERATIONS
    actor = Y.Actor(ck["meta"]["block_dim"], ck["meta"]["history"])
    actor.load_state_dict(ck["actor"])
    zero_fall, zero_err = time_to_fall(lambda obs: torch.zeros(obs.shape[0], 29), clips)
    fall, err = time_to_fall(actor, clips)
    print(f"mean time to fall: zero actions {zero_fall:.2f} s, trained mean action {fall:.2f} s "
          f"({fall / zero_fall:.1f}x); e_bodies^p {zero_err:.4f} -> {err:.4f} m")
    assert fall >= 2.0 * zero_fall, (zero_fall, fall, res.stdout[-2000:])
    assert err <= 0.85 * zero_err, (zero_err, err)


def test_benchmark_sweep_runs_on_cpu(clip_dir, capsys, tmp_path):
    """--benchmark at tiny sizes (no timing asserted): two sizes in one process, the graphs check of
    --benchmark-compare and the profiled iteration; one table per size, then benchmark.json, benchmark.md and the
    profiler tables."""
    out = tmp_path / "bench"
    rows = Y.main(Y.Args(benchmark=True, benchmark_iterations=1, benchmark_envs=(2, 4), benchmark_compare=True,
                         benchmark_profile=True, motions=str(clip_dir), num_steps=2, num_minibatches=1,
                         update_epochs=1, device="cpu", run_dir=str(out)))
    text = capsys.readouterr().out
    for key in ["end-to-end env steps/s", "physics-only env steps/s", "physics", "observation", "obs_reward_reset",
                "sampling", "policy", "ppo_update", "flags: ref_vel=True history=10", "torch.profiler, one iteration"]:
        assert key in text
    data = json.loads((out / "benchmark.json").read_text())
    assert [r["envs"] for r in data["rows"]] == [2, 4] == [r["envs"] for r in rows]
    for r in data["rows"]:
        assert r["e2e_sps"] > 0 and r["physics_sps"] > 0 and set(r["split_ms"]) == set(Y.Benchmark.SPLIT)
        assert "graph_check" not in r  # no CUDA graphs on the CPU: check_cuda_graphs runs on CUDA only
    assert (out / "benchmark.md").read_text().count("\n| ") == 3  # header + 2 rows
    assert (out / "profile_2_eager.txt").exists() and (out / "profile_4_eager.txt").exists()
    with pytest.raises(SystemExit, match="exists; pass --overwrite"):
        Y.main(Y.Args(benchmark=True, run_dir=str(out), device="cpu", motions=str(clip_dir)))


def calls_of(args) -> collections.Counter:
    """How often each function of yahmp_ppo.py is called by main(args)."""
    calls = collections.Counter()

    def count(frame, event, _):
        if event == "call" and frame.f_code.co_filename == Y.__file__:
            calls[frame.f_code.co_qualname] += 1
    sys.setprofile(count)
    try:
        Y.main(args)
    finally:
        sys.setprofile(None)
    return calls


def test_benchmark_times_the_training_iteration(clip_dir, tmp_path):
    """--benchmark's end-to-end figure is the training loop's own iterations: per iteration (the calls of a longer run
    less those of a shorter one) a benchmark calls every function of yahmp_ppo.py as often as training does, except
    training's logging (console line, TensorBoard/W&B scalars, read after the iteration's time is taken) and the
    benchmark's phase bookkeeping and synchronized split (Timer's sync)."""
    base = dict(motions=str(clip_dir), num_envs=2, num_steps=2, num_minibatches=1, update_epochs=1, device="cpu")
    train = calls_of(Y.Args(iterations=3, run_dir=str(tmp_path / "t3"), **base)) - \
        calls_of(Y.Args(iterations=2, run_dir=str(tmp_path / "t2"), **base))
    bench = calls_of(Y.Args(benchmark=True, benchmark_iterations=2, run_dir=str(tmp_path / "b2"), **base)) - \
        calls_of(Y.Args(benchmark=True, benchmark_iterations=1, run_dir=str(tmp_path / "b1"), **base))
    bench = collections.Counter({k: v / 2 for k, v in bench.items()})  # 2 more iterations: one timed, one split
    assert train["TrackingEnv.step"] == 2 and train["PPOUpdate.minibatch_step"] == 1, train
    differ = {k for k in set(train) | set(bench) if train[k] != bench[k]}
    logging = {"console_line", "RunLog.scalars", "RunLog._to_wandb", "TrackingEnv.read_stats", "AdaptiveSampler.entropy"}
    bookkeeping = {"Benchmark.begin_iteration", "Timer.__init__.<locals>.<lambda>"}
    assert differ <= logging | bookkeeping, {k: (train[k], bench[k]) for k in differ - logging - bookkeeping}
    assert all(bench[k] == 0 for k in logging) and all(train[k] == 0 for k in bookkeeping - {"Timer.__init__.<locals>.<lambda>"})


def test_released_policy_tracks_in_the_training_env(shared_dir, repo_root):
    """The strongest check of the environment: the authors' released policy (a policy we did not train) acting
    on OUR observations, actions, actuation and physics never fails on the built-in motions, with the training
    randomization on (friction, COM, noise, pushes); its episodes end at the clip end."""
    ort = pytest.importorskip("onnxruntime")
    sess = ort.InferenceSession(str(shared_dir / "policies" / "g1_yahmp.onnx"))
    n = 4
    torch.manual_seed(0)
    env = Y.TrackingEnv(Y.Args(num_envs=n, device="cpu", motions=str(repo_root / "assets" / "motions")))
    obs = env.observations()[1]
    for _ in range(200):
        act = np.concatenate([sess.run(None, {"obs": obs[i:i + 1].numpy()})[0] for i in range(n)])
        obs = env.step(torch.from_numpy(act))[0]
    stats = env.read_stats()
    fails = sum(stats[k] for k in stats if k.startswith("termination/fail"))
    assert stats["termination/timeout_clip_end"] > 0, stats  # episodes did end (not a vacuous pass) ...
    assert fails == 0, stats  # ... and none by a failure
    assert stats["tracking/e_bodies_p"] < 0.06
