"""Tests of yahmp_deploy.py that need no ROS: CRC and LowCmd layout, wireless remote, observation (layout, history,
parity with yahmp_ppo.py), clip concatenation, the safety paths of the state machine, in-process --sim runs of a
random-weight yahmp-1 checkpoint and of the released ONNX policy."""
import importlib
import math
import struct

import mujoco
import numpy as np
import pytest
import torch

import yahmp_deploy as D

SCENE = str(D.ROOT / "assets" / "scene.xml")


# ------------------------------------------------------------------------------------------------------
# helpers shared with test_deploy_ros.py
# ------------------------------------------------------------------------------------------------------
def convert_minimal(src, dst, max_s=None):
    """Throwaway converter: minimal npz (fps, root_pos, root_quat wxyz, dof_pos) -> a clip at 50 Hz (linear /
    slerp resampling, forward kinematics for the 30 bodies, np.gradient velocities, world angular velocity)."""
    model = mujoco.MjModel.from_xml_path(SCENE)
    data = mujoco.MjData(model)
    d = np.load(src)
    fps = float(d["fps"])
    rp, rq, jp = (np.asarray(d[k], np.float64) for k in ("root_pos", "root_quat", "dof_pos"))
    dur = (len(rp) - 1) / fps if max_s is None else min((len(rp) - 1) / fps, max_s)
    n = int(math.floor(dur * 50 + 1e-9)) + 1
    ts = np.arange(n) / 50 * fps
    i0 = np.minimum(np.floor(ts).astype(int), len(rp) - 2)
    s = ts - i0
    rp2 = rp[i0] + s[:, None] * (rp[i0 + 1] - rp[i0])
    jp2 = jp[i0] + s[:, None] * (jp[i0 + 1] - jp[i0])
    nq = rq / np.linalg.norm(rq, axis=1, keepdims=True)
    rq2 = np.stack([D.quat_slerp(nq[i], nq[i + 1], si) for i, si in zip(i0, s)])
    bp = np.zeros((n, model.nbody - 1, 3))
    bq = np.zeros((n, model.nbody - 1, 4))
    for k in range(n):
        data.qpos[:3], data.qpos[3:7], data.qpos[7:] = rp2[k], rq2[k], jp2[k]
        mujoco.mj_kinematics(model, data)
        bp[k], bq[k] = data.xpos[1:], data.xquat[1:]
    dt = 0.02
    av = np.zeros_like(bp)
    av[1:-1] = D.quat_to_rotvec(D.quat_mul(bq[2:], D.quat_conj(bq[:-2]))) / (2 * dt)
    av[0] = D.quat_to_rotvec(D.quat_mul(bq[1], D.quat_conj(bq[0]))) / dt
    av[-1] = D.quat_to_rotvec(D.quat_mul(bq[-1], D.quat_conj(bq[-2]))) / dt
    np.savez(dst, fps=np.float32(50.0), joint_names=np.array(D.JOINT_NAMES),
             body_names=np.array([model.body(b).name for b in range(1, model.nbody)]),
             joint_pos=jp2.astype(np.float32), joint_vel=np.gradient(jp2, dt, axis=0).astype(np.float32),
             body_pos_w=bp.astype(np.float32), body_quat_w=bq.astype(np.float32),
             body_lin_vel_w=np.gradient(bp, dt, axis=0).astype(np.float32), body_ang_vel_w=av.astype(np.float32),
             source=np.array(str(src)))
    return dst


def model_gains():
    m = mujoco.MjModel.from_xml_path(SCENE)
    return m.actuator_gainprm[:, 0].copy(), -m.actuator_biasprm[:, 2].copy(), m.actuator_forcerange[:, 1].copy()


def make_checkpoint(path, seed=0, history=10, ref_vel=True):
    """A yahmp-1 checkpoint with a random-weight Actor and its meta (mechanics profile; FORMATS.md "Checkpoints")."""
    torch.manual_seed(seed)
    command = 64 if ref_vel else 35
    block = command + 93
    actor = D.Actor(block, history)
    kp, kd, eff = model_gains()
    names = ["command", "base_ang_vel", "projected_gravity", "joint_pos", "joint_vel", "actions"]
    bounds = np.cumsum([0, command, 3, 3, 29, 29, 29])
    layout = {n: [int(bounds[i]), int(bounds[i + 1])] for i, n in enumerate(names)}
    layout["history"] = [block, block * (1 + history)]
    meta = {"joint_names": D.JOINT_NAMES, "tracked_bodies": [], "anchor_body": "pelvis", "physics_dt": 0.005,
            "control_dt": 0.02, "decimation": 4, "actuation": "mechanics", "kp": kp.tolist(), "kd": kd.tolist(),
            "action_scale": (0.25 * eff / kp).tolist(), "effort_limit": eff.tolist(),
            "default_joint_pos": D.DEFAULT_JOINT_POS.tolist(), "residual": True, "ref_vel": ref_vel,
            "history": history, "command_dim": command, "block_dim": block, "obs_dim": block * (1 + history),
            "obs_layout": layout, "privileged_dim": 132}
    torch.save({"format": "yahmp-1", "iteration": 0, "env_steps": 0, "config": {}, "actor": actor.state_dict(),
                "critic": {}, "optimizer": {}, "meta": meta}, path)
    return path


def synthetic_clip(path, n=60, seed=0, yaw=0.0, x=0.0):
    """A small clip (FORMATS.md "Motion clip") built by forward kinematics from a smooth joint motion around the default pose."""
    model = mujoco.MjModel.from_xml_path(SCENE)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    amp = rng.uniform(-0.2, 0.2, 29)
    jp = D.DEFAULT_JOINT_POS[None] + amp[None] * np.sin(2 * np.pi * 0.5 * t)[:, None]
    rp = np.stack([x + 0.3 * t, 0.0 * t, 0.76 + 0.01 * np.sin(t)], 1)
    rq = np.stack([D.yaw_quat(yaw + 0.2 * ti) for ti in t])
    bp = np.zeros((n, model.nbody - 1, 3)); bq = np.zeros((n, model.nbody - 1, 4))
    for k in range(n):
        data.qpos[:3], data.qpos[3:7], data.qpos[7:] = rp[k], rq[k], jp[k]
        mujoco.mj_kinematics(model, data)
        bp[k], bq[k] = data.xpos[1:], data.xquat[1:]
    av = np.zeros_like(bp); av[..., 2] = 0.2
    np.savez(path, fps=np.float32(50.0), joint_names=np.array(D.JOINT_NAMES),
             body_names=np.array([model.body(b).name for b in range(1, model.nbody)]),
             joint_pos=jp.astype(np.float32), joint_vel=np.gradient(jp, 0.02, axis=0).astype(np.float32),
             body_pos_w=bp.astype(np.float32), body_quat_w=bq.astype(np.float32),
             body_lin_vel_w=np.gradient(bp, 0.02, axis=0).astype(np.float32), body_ang_vel_w=av.astype(np.float32),
             source=np.array("synthetic"))
    return path


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """yahmp_deploy pins torch to --threads; give the other tests of this process their threads back."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def handsup_clip(shared_dir, tmp_path_factory):
    """g1moves_B_HandsUp (minimal format, 60 Hz) converted to the clip format (FORMATS.md "Motion clip")."""
    out = tmp_path_factory.mktemp("clips") / "g1moves_B_HandsUp.npz"
    return convert_minimal(shared_dir / "motions" / "g1moves_B_HandsUp.npz", out)


@pytest.fixture(scope="session")
def random_ckpt(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt")


# ------------------------------------------------------------------------------------------------------
# CRC, LowCmd C layout, wireless remote
# ------------------------------------------------------------------------------------------------------
def unitree_crc32_core_bitwise(words):
    """Literal port of Unitree's crc32_core (motor_crc_hg.cpp / unitree_sdk2 crc.hpp)."""
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for data in words:
        data = int(data)
        xbit = 1 << 31
        for _ in range(32):
            crc = ((crc << 1) ^ poly) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
            if data & xbit:
                crc ^= poly
            xbit >>= 1
    return crc


def test_crc_check_value():
    assert D.crc32_mpeg2(b"123456789") == 0x0376E6E7  # CRC-32/MPEG-2 check value
    assert D.crc32_mpeg2(b"") == 0xFFFFFFFF


def _example_cmd(seed=0):
    rng = np.random.default_rng(seed)
    mode = np.zeros(35, np.uint8); mode[:29] = 1
    f = lambda: rng.normal(size=35).astype(np.float32)
    return {"mode_pr": 0, "mode_machine": 5, "mode": mode, "q": f(), "dq": f(), "tau": f(), "kp": np.abs(f()) * 50,
            "kd": np.abs(f())}


def test_lowcmd_layout_and_crc():
    c = _example_cmd()
    raw = D.pack_lowcmd(c["mode_pr"], c["mode_machine"], c["mode"], c["q"], c["dq"], c["tau"], c["kp"], c["kd"])
    assert len(raw) == 1004 and D.LOW_CMD_DTYPE.itemsize == 1004
    # independent packing with struct: uint8 mode_pr, uint8 mode_machine, 2 pad; 35 x (uint8 mode, 3 pad,
    # float q, dq, tau, kp, kd, uint32 reserve); uint32 reserve[4]; uint32 crc
    body = struct.pack("<BB2x", 0, 5) + b"".join(
        struct.pack("<B3x5fI", c["mode"][i], c["q"][i], c["dq"][i], c["tau"][i], c["kp"][i], c["kd"][i], 0)
        for i in range(35)) + struct.pack("<4I", 0, 0, 0, 0)
    assert len(body) == 1000 and raw[:1000] == body
    words = struct.unpack("<250I", body)
    crc = unitree_crc32_core_bitwise(words)
    assert struct.unpack("<I", raw[1000:])[0] == crc == D.crc32_core(np.array(words, np.uint32)) == D.lowcmd_crc(c)
    c2 = dict(c); c2["q"] = c["q"].copy(); c2["q"][28] += 1e-3
    assert D.lowcmd_crc(c2) != crc


def test_remote_buttons():
    r = np.zeros(40, np.uint8)
    assert D.remote_buttons(r) == set()
    keys = (1 << D.REMOTE_BUTTONS.index("A")) | (1 << D.REMOTE_BUTTONS.index("select")) | (1 << 5)
    r[2], r[3] = keys & 0xFF, keys >> 8
    assert D.remote_buttons(r) == {"A", "select", "L2"}
    assert D.parse_combo("L2+A") <= D.remote_buttons(r)
    with pytest.raises(SystemExit):
        D.parse_combo("Z")


# ------------------------------------------------------------------------------------------------------
# observation
# ------------------------------------------------------------------------------------------------------
def _random_state_and_ref(rng):
    q = rng.normal(size=4); q /= np.linalg.norm(q)
    qr = rng.normal(size=4); qr /= np.linalg.norm(qr)
    st = {"quat": q.astype(np.float32), "gyro": rng.normal(size=3).astype(np.float32),
          "q": rng.normal(size=29).astype(np.float32), "dq": rng.normal(size=29).astype(np.float32)}
    ref = {"joint_pos": rng.normal(size=29), "joint_vel": rng.normal(size=29), "root_pos": rng.normal(size=3),
           "root_quat": qr, "root_lin_vel_w": rng.normal(size=3), "root_ang_vel_w": rng.normal(size=3)}
    return st, ref


def test_observation_layout_and_history():
    rng = np.random.default_rng(0)
    st, ref = _random_state_and_ref(rng)
    act = rng.normal(size=29).astype(np.float32)
    copies = [{k: np.copy(v) for k, v in st.items()}, {k: np.copy(v) for k, v in ref.items()}, act.copy()]
    obs, hist = D.build_observation(st, ref, act, None)
    assert obs.shape == (1727,) and obs.dtype == np.float32
    for a, b in zip([st, ref], copies[:2]):  # pure: the inputs are left as they were
        assert all(np.array_equal(a[k], b[k]) for k in a)
    assert np.array_equal(act, copies[2])
    h0 = hist.copy()
    D.build_observation(st, ref, act, hist)
    assert np.array_equal(hist, h0)
    R = D.quat_to_mat(ref["root_quat"])
    w, x, y, z = ref["root_quat"]
    np.testing.assert_allclose(obs[0:29], ref["joint_pos"], rtol=1e-6)
    np.testing.assert_allclose(obs[29:58], ref["joint_vel"], rtol=1e-6)
    np.testing.assert_allclose(obs[58:60], (R.T @ ref["root_lin_vel_w"])[:2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs[60], (R.T @ ref["root_ang_vel_w"])[2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(obs[61], ref["root_pos"][2], rtol=1e-6)
    np.testing.assert_allclose(obs[62], math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), atol=1e-5)
    np.testing.assert_allclose(obs[63], math.asin(max(-1, min(1, 2 * (w * y - z * x)))), atol=1e-5)
    Rp = D.quat_to_mat(st["quat"].astype(np.float64))
    np.testing.assert_allclose(obs[64:67], st["gyro"])
    np.testing.assert_allclose(obs[67:70], Rp.T @ np.array([0, 0, -1.0]), atol=1e-6)
    np.testing.assert_allclose(obs[70:99], st["q"] - D.DEFAULT_JOINT_POS, atol=1e-6)
    np.testing.assert_allclose(obs[99:128], st["dq"])
    np.testing.assert_allclose(obs[128:157], act)
    # history at reset = the current block 10 times; then oldest first, time-major
    np.testing.assert_array_equal(obs[157:].reshape(10, 157), np.repeat(obs[None, :157], 10, 0))
    blocks = [obs[:157]]
    for _ in range(3):
        st, ref = _random_state_and_ref(rng)
        obs, hist = D.build_observation(st, ref, act, hist)
        blocks.append(obs[:157])
    h = obs[157:].reshape(10, 157)
    np.testing.assert_array_equal(h[-1], blocks[-2]); np.testing.assert_array_equal(h[-2], blocks[-3])
    np.testing.assert_array_equal(h[-3], blocks[0]); np.testing.assert_array_equal(h[0], blocks[0])
    # --no-ref-vel: command 35
    obs35, _ = D.build_observation(st, ref, act, None, ref_vel=False, history_len=4)
    assert obs35.shape == (128 * 5,)


def _ppo_module():
    try:
        ppo = importlib.import_module("yahmp_ppo")
    except Exception as e:  # not written yet / not importable here
        pytest.skip(f"yahmp_ppo not importable: {e}")
    env_cls = getattr(ppo, "TrackingEnv", None)
    if env_cls is None or not all(hasattr(env_cls, m) for m in ("observations", "reference", "step")):
        pytest.skip("yahmp_ppo has no TrackingEnv with observations()/reference()/step() to compare with")
    return ppo


def _env_frame(env, i):
    """(state, reference frame, last action) of env i, as the deploy script receives them (float32 numpy)."""
    ref = env.reference()
    n = lambda t: t[i].detach().cpu().numpy().copy()  # noqa: E731
    state = {"quat": n(env.qpos[:, 3:7]), "gyro": n(env.qvel[:, 3:6]), "q": n(env.qpos[:, 7:]),
             "dq": n(env.qvel[:, 6:])}
    frame = {"joint_pos": n(ref["q"]), "joint_vel": n(ref["qd"]), "root_pos": n(ref["pos"][:, 0]),
             "root_quat": n(ref["quat"][:, 0]), "root_lin_vel_w": n(ref["lin_vel"][:, 0]),
             "root_ang_vel_w": n(ref["ang_vel"][:, 0])}
    return state, frame, n(env.last_action)


@pytest.fixture(scope="module")
def ppo_recording(tmp_path_factory):
    """Recorded states of yahmp_ppo.py's own simulation (4 envs, CPU, no noise): the reset state, then steps of
    random actions (40 steps); per step its actor inputs, done flags and our (state, frame, last action) inputs."""
    Y = _ppo_module()
    clips = tmp_path_factory.mktemp("ppo_clips")
    synthetic_clip(clips / "a.npz", n=150, seed=3)
    synthetic_clip(clips / "b.npz", n=150, seed=4, yaw=2.0, x=1.0)
    n_env = 4
    env = Y.TrackingEnv(Y.Args(num_envs=n_env, device="cpu", motions=str(clips), domain_rand=False,
                               hand_force=False))
    env.reset()
    _, theirs, _ = env.observations()
    gen = torch.Generator().manual_seed(0)
    rec = []
    for step in range(41):
        done = np.ones(n_env, bool)
        if step > 0:
            theirs, _, _, terminated, truncated, _ = env.step(0.5 * torch.randn(n_env, 29, generator=gen))
            done = (terminated | truncated).cpu().numpy()
        rec.append((theirs.detach().cpu().numpy().copy(), done, [_env_frame(env, i) for i in range(n_env)]))
    return np.asarray(Y.DEFAULT_JOINT_POS, np.float32), rec


def _assert_bitwise_or_ulp(ours, theirs, where):
    """Equal bit for bit, except float32 rounding in the rotated vectors (torch's CPU cross product may fuse a
    multiply-add that numpy rounds twice: 1 ulp, seen in ~1 entry in 10^4): |diff| <= 1e-6 and >= 99.9 % exact."""
    diff = np.abs(ours.astype(np.float64) - theirs.astype(np.float64))
    bad = np.flatnonzero(diff > 1e-6)
    assert bad.size == 0, (f"{where}: {bad.size} entries differ, first at {bad[0]} "
                           f"({'history block %d' % ((bad[0] - 157) // 157) if bad[0] >= 157 else 'current block'}): "
                           f"ours {ours[bad[0]]}, yahmp_ppo {theirs[bad[0]]}")
    return int((diff == 0).sum())


def test_observation_block_parity_with_ppo(ppo_recording):
    """The current block b_t = [c_t, p_t] equals yahmp_ppo.py's (float32) on its recorded states."""
    q_nom, rec = ppo_recording
    np.testing.assert_array_equal(q_nom, D.DEFAULT_JOINT_POS)
    exact = total = 0
    for step, (theirs, _, frames) in enumerate(rec):
        for i, (st, fr, act) in enumerate(frames):
            ours, _ = D.build_observation(st, fr, act, None, q_nom=q_nom)
            exact += _assert_bitwise_or_ulp(ours[:157], theirs[i][:157], f"step {step} env {i}")
            total += 157
    assert exact >= 0.999 * total, (exact, total)


def test_observation_history_parity_with_ppo(ppo_recording):
    """The whole actor input (history b_{t-10} .. b_{t-1}, oldest first, chained step by step, refilled at a
    reset) equals yahmp_ppo.py's (float32) on its recorded states."""
    q_nom, rec = ppo_recording
    hist = [None] * len(rec[0][2])
    exact = total = 0
    for step, (theirs, done, frames) in enumerate(rec):
        for i, (st, fr, act) in enumerate(frames):
            ours, hist[i] = D.build_observation(st, fr, act, None if done[i] else hist[i], q_nom=q_nom)
            exact += _assert_bitwise_or_ulp(ours, theirs[i], f"step {step} env {i}")
            total += ours.size
    assert exact >= 0.999 * total, (exact, total)


# ------------------------------------------------------------------------------------------------------
# clips: loading, concatenation with blends, loop, end
# ------------------------------------------------------------------------------------------------------
def test_clip_concatenation_loop_and_end(tmp_path):
    model = mujoco.MjModel.from_xml_path(SCENE)
    a = D.load_clip(synthetic_clip(tmp_path / "a.npz", n=40, seed=1), model)
    b = D.load_clip(synthetic_clip(tmp_path / "b.npz", n=30, seed=2, yaw=1.5, x=4.0), model)
    p = D.ReferencePlayer([a, b], loop=False, blend_s=1.0, end="default", wrist_zero=False)
    frames, names = [], []
    for _ in range(40 + 50 + 30 + 50 + 5):
        frames.append(p.frame()); names.append(p.clip_name); p.advance()
    jp = np.array([f["joint_pos"] for f in frames])
    np.testing.assert_allclose(jp[:40], a["joint_pos"], atol=1e-6)  # clip a untouched
    np.testing.assert_allclose(jp[90:120], b["joint_pos"], atol=1e-6)  # then 50 blend frames, then clip b
    assert max(np.abs(np.diff(jp[:121], axis=0)).max(axis=1)) < 0.1  # continuous through the blend
    # clip b is re-anchored at the end of a (heading and xy) so the world pose is continuous
    rp = np.array([f["root_pos"] for f in frames])
    assert np.abs(np.diff(rp[:120, :2], axis=0)).max() < 0.05
    yaw_end_a = D.quat_yaw(frames[39]["root_quat"])
    assert abs(D.quat_yaw(frames[90]["root_quat"]) - yaw_end_a) < 1e-6
    # command is heading invariant: b's own velocities in its pelvis frame are unchanged by the alignment
    c_b = D.motion_command({k: b[k][5] for k in D.FRAME_KEYS})
    c_p = D.motion_command(frames[95])
    np.testing.assert_allclose(c_p, c_b, atol=1e-4)
    # end 'default': a blend to q_nom, then held still
    assert p.finished and names[-1] == "end:default"
    np.testing.assert_allclose(frames[-1]["joint_pos"], D.DEFAULT_JOINT_POS, atol=1e-6)
    assert np.all(frames[-1]["joint_vel"] == 0) and np.all(frames[-1]["root_lin_vel_w"] == 0)
    # loop: a, blend, b, blend, a, ...
    p = D.ReferencePlayer([a, b], loop=True, blend_s=0.5, end="hold", wrist_zero=True)
    seen = []
    for _ in range(40 + 25 + 30 + 25 + 40 + 10):
        seen.append(p.clip_name); f = p.frame(); p.advance()
        assert np.all(f["joint_pos"][D.WRIST_IDS] == 0)
    assert not p.finished and seen[0] == "a.npz" and seen[50] == "b.npz" and seen[130] == "a.npz"
    # end 'hold'
    p = D.ReferencePlayer([a], loop=False, blend_s=1.0, end="hold", wrist_zero=False)
    for _ in range(45):
        p.advance()
    np.testing.assert_allclose(p.frame()["joint_pos"], a["joint_pos"][-1]); assert np.all(p.frame()["joint_vel"] == 0)


def test_clip_from_yahmp_motions_convert(tmp_path, shared_dir, handsup_clip):
    """yahmp_motions.py convert writes what this script reads (and what the test converter above writes)."""
    import subprocess
    import sys
    src = shared_dir / "motions" / "g1moves_B_HandsUp.npz"
    r = subprocess.run([sys.executable, str(D.ROOT / "yahmp_motions.py"), "convert", str(src), "--out",
                        str(tmp_path), "--workers", "1"], capture_output=True, text=True, timeout=300)
    if r.returncode != 0 or not (tmp_path / src.name).is_file():
        pytest.skip(f"yahmp_motions.py convert unavailable: {r.stderr[-300:]}")
    model = mujoco.MjModel.from_xml_path(SCENE)
    theirs, ours = D.load_clip(tmp_path / src.name, model), D.load_clip(handsup_clip, model)
    for k in D.FRAME_KEYS:
        np.testing.assert_allclose(theirs[k], ours[k], atol=1e-5, err_msg=k)


def test_clip_errors(tmp_path):
    model = mujoco.MjModel.from_xml_path(SCENE)
    path = synthetic_clip(tmp_path / "c.npz", n=10)
    d = dict(np.load(path))
    d["fps"] = np.float32(60)
    np.savez(tmp_path / "bad_fps.npz", **d)
    with pytest.raises(SystemExit, match="error: .*bad_fps.npz: fps"):
        D.load_clip(tmp_path / "bad_fps.npz", model)
    (tmp_path / "list.txt").write_text("# two clips\nc.npz\nc.npz  # again\n")
    assert [p.name for p in D.expand_library([str(tmp_path / "list.txt")])] == ["c.npz", "c.npz"]


# ------------------------------------------------------------------------------------------------------
# state machine and safety paths (pure Controller, fake states)
# ------------------------------------------------------------------------------------------------------
class StubPolicy:
    def __init__(self, value=0.0):
        kp, kd, eff = model_gains()
        self.value = value
        self.meta = {"kp": kp.astype(np.float32), "kd": kd.astype(np.float32),
                     "action_scale": (0.25 * eff / kp).astype(np.float32), "default_joint_pos": D.DEFAULT_JOINT_POS,
                     "residual": True, "ref_vel": True, "history": 10, "block_dim": 157, "obs_dim": 1727}

    def __call__(self, obs):
        return np.full(29, self.value, np.float32)


def _controller(tmp_path, policy=None, **kw):
    model = mujoco.MjModel.from_xml_path(SCENE)
    clip = D.load_clip(synthetic_clip(tmp_path / "s.npz", n=100), model)
    kw = {"autostart": True, "pre_damping_s": 0.1, "approach_s": 0.2, **kw}
    args = D.Args(motion=("x",), **kw)
    player = D.ReferencePlayer([clip], loop=False, blend_s=1.0, end="hold", wrist_zero=False)
    return D.Controller(args, policy or StubPolicy(), player, model.jnt_range[1:].copy())


def _state(t, q=None, quat=(1, 0, 0, 0), remote=None):
    return {"t": t, "quat": np.array(quat, np.float32), "gyro": np.zeros(3, np.float32),
            "q": np.array(D.DEFAULT_JOINT_POS if q is None else q, np.float32), "dq": np.zeros(29, np.float32),
            "tau_est": np.zeros(29, np.float32), "mode_machine": 7, "remote": remote if remote is not None
            else np.zeros(40, np.uint8)}


def _run_to_policy(ctl):
    t = 0.0
    assert ctl.tick(None, t) is None  # nothing sent before a state arrives
    while ctl.mode != "policy":
        cmd = ctl.tick(_state(t), t); t += 0.02
        assert cmd["mode_machine"] == 7 and cmd["mode_pr"] == 0
    return t


def _is_damping(cmd, ctl):
    return np.all(cmd["kp"] == 0) and np.allclose(cmd["kd"], ctl.kd) and ctl.mode == "damping"


@pytest.mark.parametrize("fault", ["estop", "stale", "tilt", "nan_state", "nan_action", "limit", "ctrl_c"])
def test_safety_paths(tmp_path, fault):
    ctl = _controller(tmp_path, policy=StubPolicy(np.nan if fault == "nan_action" else
                                                  (100.0 if fault == "limit" else 0.0)))
    if fault in ("nan_action", "limit"):
        t = 0.0
        while ctl.mode not in ("policy", "damping"):
            ctl.tick(_state(t), t); t += 0.02
        cmd = ctl.tick(_state(t), t)
        assert _is_damping(cmd, ctl), ctl.events
        assert ("non-finite action" if fault == "nan_action" else "joint target outside") in ctl.reason
        return
    t = _run_to_policy(ctl)
    cmd = ctl.tick(_state(t), t)
    assert ctl.mode == "policy" and np.all(cmd["kp"] > 0)
    t += 0.02
    if fault == "estop":
        r = np.zeros(40, np.uint8); r[2] = 1 << D.REMOTE_BUTTONS.index("select")
        cmd = ctl.tick(_state(t, remote=r), t)
    elif fault == "stale":
        cmd = ctl.tick(_state(t - 0.101), t)
    elif fault == "tilt":
        cmd = ctl.tick(_state(t, quat=(math.cos(0.6), math.sin(0.6), 0, 0)), t)  # 69 deg
    elif fault == "nan_state":
        q = D.DEFAULT_JOINT_POS.copy(); q[3] = np.nan
        cmd = ctl.tick(_state(t, q=q), t)
    else:
        ctl.stop_request = "Ctrl-C"
        cmd = ctl.tick(_state(t), t)
    assert _is_damping(cmd, ctl), ctl.events
    # latched: stays in damping even when everything is fine again
    cmd = ctl.tick(_state(t + 0.02), t + 0.02)
    assert _is_damping(cmd, ctl)


def test_state_sequence_and_approach(tmp_path):
    ctl = _controller(tmp_path, autostart=False)
    q_start = D.DEFAULT_JOINT_POS + 0.3 * np.sin(np.arange(29))
    q_start = np.clip(q_start, ctl.lo, ctl.hi)
    t, targets, modes = 0.0, [], []
    for k in range(40):
        cmd = ctl.tick(_state(t, q=q_start), t)
        modes.append(ctl.mode); targets.append(cmd["q"] if ctl.mode == "approach" else None); t += 0.02
    assert modes[0] == "damp_init" and "approach" in modes and modes[-1] == "hold"  # waits for the trigger
    appr = np.array([x for x in targets if x is not None])
    np.testing.assert_allclose(appr[0], q_start, atol=1e-6)
    assert np.all(np.abs(np.diff(appr, axis=0)) <= np.abs(ctl.q1 - q_start) * 0.2 + 1e-6)
    cmd = ctl.tick(_state(t, q=q_start), t)
    np.testing.assert_allclose(cmd["q"], ctl.q1)  # hold at the first frame
    r = np.zeros(40, np.uint8); r[3] = 1 << (D.REMOTE_BUTTONS.index("A") - 8)
    ctl.tick(_state(t + 0.02, q=q_start, remote=r), t + 0.02)
    assert ctl.mode == "policy"


# ------------------------------------------------------------------------------------------------------
# in-process --sim runs
# ------------------------------------------------------------------------------------------------------
def test_sim_viewer_draws_the_reference_ghost_and_closing_it_stops_safely(tmp_path, random_ckpt, handsup_clip,
                                                                          monkeypatch):
    """--sim --viewer with a stand-in for mujoco.viewer.launch_passive (no display here): every sync draws the
    reference as translucent ghost geoms into the user scene at the reference pose, and closing the window ends
    the run through damping, like Ctrl-C."""
    import mujoco.viewer
    model = mujoco.MjModel.from_xml_path(SCENE)

    class FakeHandle:
        def __init__(self):
            self.user_scn = mujoco.MjvScene(model, maxgeom=2000)
            self.syncs, self.ghost_geoms, self.pelvis_z = 0, [], []

        def is_running(self):
            return self.syncs < 80  # the user closes the window after 80 frames

        def lock(self):
            import contextlib
            return contextlib.nullcontext()

        def sync(self):
            self.syncs += 1
            g = [self.user_scn.geoms[i] for i in range(self.user_scn.ngeom)]
            self.ghost_geoms.append(len(g))
            assert all(abs(x.rgba[3] - 0.3) < 1e-6 for x in g)
            if g:
                self.pelvis_z.append(max(x.pos[2] for x in g))

    handle = FakeHandle()
    monkeypatch.setattr(mujoco.viewer, "launch_passive", lambda m, d: handle)
    monkeypatch.setenv("DISPLAY", ":99")
    args = D.Args(ckpt=str(random_ckpt), motion=(str(handsup_clip),), sim=True, autostart=True, realtime=False,
                  viewer=True, pre_damping_s=0.2, approach_s=0.5, duration=10.0, max_tilt_deg=180.0,
                  limit_margin=10.0)
    stats = D.main(args)
    assert stats["exit_reason"] == "viewer closed"
    assert [e["state"] for e in stats["events"]][-1] == "damping"
    assert handle.syncs == 80 and max(handle.ghost_geoms) > 10  # the ghost's geoms were drawn
    assert 0.5 < np.median(handle.pelvis_z) < 2.0  # at the reference's height, not at the origin


def test_viewer_needs_sim_and_a_display(random_ckpt, handsup_clip, monkeypatch):
    with pytest.raises(SystemExit, match="needs --sim"):
        D.main(D.Args(ckpt=str(random_ckpt), motion=(str(handsup_clip),), viewer=True))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if __import__("sys").platform.startswith("linux"):
        with pytest.raises(SystemExit, match="needs a display"):
            D.main(D.Args(ckpt=str(random_ckpt), motion=(str(handsup_clip),), sim=True, viewer=True,
                          realtime=False))


@pytest.mark.parametrize("sim_pd", ["explicit", "implicit"])
def test_sim_run_checkpoint(tmp_path, random_ckpt, handsup_clip, sim_pd):
    """In-process --sim run of a yahmp-1 checkpoint (random weights): states, 50 policy steps, gains, smooth approach,
    damping at the end; no ROS import."""
    log = tmp_path / "log.npz"
    args = D.Args(ckpt=str(random_ckpt), motion=(str(handsup_clip),), sim=True, autostart=True, realtime=False,
                  sim_pd=sim_pd,
                  pre_damping_s=0.2, approach_s=1.0, duration=1.0, max_tilt_deg=180.0, limit_margin=10.0,
                  log=str(log))
    stats = D.main(args)
    assert stats["exit_reason"] == "--duration reached"
    assert [e["state"] for e in stats["events"]] == ["damp_init", "approach", "hold", "policy", "damping"]
    assert stats["policy_steps"] == 50 and stats["compute_ms_mean"] < 20
    d = np.load(log)
    kp, kd, _ = model_gains()
    pol = d["state"] == D.STATES.index("policy")
    assert pol.sum() == 50
    np.testing.assert_allclose(d["kp"][pol], np.broadcast_to(kp, (50, 29)), rtol=1e-5)
    np.testing.assert_allclose(d["kd"][pol], np.broadcast_to(kd, (50, 29)), rtol=1e-5)
    in_appr = d["state"] == D.STATES.index("approach")
    appr = d["target"][in_appr]
    first = np.load(handsup_clip)["joint_pos"][0]
    lo, hi = mujoco.MjModel.from_xml_path(SCENE).jnt_range[1:].T
    np.testing.assert_allclose(appr[0], np.clip(d["q"][in_appr][0], lo, hi), atol=1e-5)  # from the measured pose
    assert np.abs(appr[-1] - first).max() < 0.02 and len(appr) == 50
    assert np.abs(np.diff(appr, axis=0)).max() < 0.05  # smooth (smoothstep over 1 s)
    damp = d["state"] == D.STATES.index("damping")
    assert np.all(d["kp"][damp] == 0)
    for k in ("q", "qd", "tau_est", "target", "ref_joint_pos"):
        assert d[k].shape[1] == 29
    assert np.isfinite(d["tau_est"]).all() and "rclpy" not in __import__("sys").modules


@pytest.mark.parametrize("ref_vel,history", [(True, 10), (False, 4)])
def test_onnx_export_of_ppo_matches_checkpoint(tmp_path, ref_vel, history):
    """--onnx on yahmp_ppo.py's --export-onnx file reads the same meta and gives the same actions as --ckpt."""
    pytest.importorskip("onnxruntime")
    Y = _ppo_module()
    if not hasattr(Y, "export_onnx"):
        pytest.skip("yahmp_ppo has no export_onnx")
    ckpt = make_checkpoint(tmp_path / "c.pt", seed=5, history=history, ref_vel=ref_vel)
    onnx_path = Y.export_onnx(str(ckpt))
    model = mujoco.MjModel.from_xml_path(SCENE)
    a, b = D.Policy(D.Args(ckpt=str(ckpt)), model), D.Policy(D.Args(onnx=str(onnx_path)), model)
    for k in ("kp", "kd", "action_scale", "default_joint_pos"):
        np.testing.assert_allclose(b.meta[k], a.meta[k], rtol=1e-6, err_msg=k)
    for k in ("residual", "ref_vel", "history", "block_dim", "obs_dim"):
        assert b.meta[k] == a.meta[k], k
    obs = np.random.default_rng(0).normal(size=a.meta["obs_dim"]).astype(np.float32)
    np.testing.assert_allclose(b(obs), a(obs), atol=1e-5)


def test_onnx_released_policy_sim(tmp_path, shared_dir, handsup_clip):
    onnx = shared_dir / "policies" / "g1_yahmp.onnx"
    if not onnx.is_file():
        pytest.skip("g1_yahmp.onnx not present")
    pytest.importorskip("onnxruntime")
    model = mujoco.MjModel.from_xml_path(SCENE)
    pol = D.Policy(D.Args(onnx=str(onnx)), model)
    kp, kd, eff = model_gains()
    np.testing.assert_allclose(pol.meta["kp"], kp, rtol=1e-4)
    np.testing.assert_allclose(pol.meta["kd"], kd, rtol=1e-4)
    np.testing.assert_allclose(pol.meta["action_scale"], 0.25 * eff / kp, rtol=1e-4)
    np.testing.assert_allclose(pol.meta["default_joint_pos"], D.DEFAULT_JOINT_POS, atol=1e-6)
    assert pol.meta["residual"] and pol.meta["ref_vel"] and pol.meta["history"] == 10 and pol.meta["obs_dim"] == 1727
    log = tmp_path / "onnx.npz"
    stats = D.main(D.Args(onnx=str(onnx), wrist_ref="zero", motion=(str(handsup_clip),), sim=True, autostart=True,
                          realtime=False, pre_damping_s=0.2, approach_s=1.0, end_hold_s=1.0, log=str(log)))
    assert stats["exit_reason"] == "end hold done", stats["events"]
    d = np.load(log)
    pol_ticks = d["state"] == D.STATES.index("policy")
    n_frames = len(np.load(handsup_clip)["joint_pos"])
    assert pol_ticks.sum() == n_frames
    upz = 1 - 2 * (d["quat"][pol_ticks, 1] ** 2 + d["quat"][pol_ticks, 2] ** 2)
    assert upz.min() > 0.9  # stayed upright through the clip
    err = np.abs(d["q"][pol_ticks] - d["ref_joint_pos"][pol_ticks]).mean()
    assert err < 0.15, err
    print(f"released policy, HandsUp in --sim: mean |q - q_ref| {err:.3f} rad, compute "
          f"{stats['compute_ms_mean']:.3f} ms (p99 {stats['compute_ms_p99']:.3f})")
