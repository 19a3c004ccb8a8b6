"""yahmp_ppo.MotionLibrary (docs/performance.md "Motion library memory"): compact storage of the tracked bodies, exact fp32 command, per-clip
offsets of a library of a few hundred clips, the bytes-per-frame budget. CPU, seconds."""
import math
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

import yahmp_ppo as Y

KEEP_NAMES = ["pelvis"] + Y.TRACKED_BODIES


@pytest.fixture(scope="module")
def body_names() -> list[str]:
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    return [m.body(i).name for i in range(1, m.nbody)]


def random_quats(rng, shape) -> np.ndarray:
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def write_random_clip(path: Path, body_names: list[str], T: int, seed: int) -> dict:
    """A clip (FORMATS.md "Motion clip") with arbitrary (not kinematically consistent) content covering the stored ranges: bodies up
    to 1.9 m from the pelvis, any orientation (both quaternion signs, every dropped component), velocities from
    1e-3 to 40 in magnitude."""
    rng = np.random.default_rng(seed)
    pelvis = rng.uniform(-50, 50, size=(T, 1, 3)) + np.array([0, 0, 0.8])
    pos = pelvis + rng.uniform(-1.9, 1.9, size=(T, 30, 3))
    pos[:, 0:1] = pelvis
    scale = 10.0 ** rng.uniform(-3, math.log10(40), size=(T, 30, 1))
    clip = dict(fps=np.float32(50.0), joint_names=np.array(Y.JOINT_NAMES), body_names=np.array(body_names),
                joint_pos=rng.uniform(-2, 2, (T, 29)).astype(np.float32),
                joint_vel=rng.uniform(-20, 20, (T, 29)).astype(np.float32),
                body_pos_w=pos.astype(np.float32), body_quat_w=random_quats(rng, (T, 30)).astype(np.float32),
                body_lin_vel_w=(scale * rng.uniform(-1, 1, (T, 30, 3))).astype(np.float32),
                body_ang_vel_w=(scale * rng.uniform(-1, 1, (T, 30, 3))).astype(np.float32), source=np.array("test"))
    np.savez(path, **clip)
    return clip


def write_fk_clip(path: Path, body_names: list[str], T: int = 200) -> dict:
    """A kinematically consistent clip: joints swinging, pelvis turning a full circle in yaw (negative w),
    velocities by finite differences (as yahmp_motions.py writes them)."""
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    d = mujoco.MjData(m)
    t = np.arange(T) / 50.0
    qpos = np.zeros((T, 36))
    qpos[:, 0] = 0.8 * t
    qpos[:, 2] = 0.78 + 0.05 * np.sin(3 * t)
    yaw = 2 * np.pi * t / t[-1]
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    qpos[:, 7:] = Y.DEFAULT_JOINT_POS + 0.6 * np.sin(2 * np.pi * 0.7 * t[:, None] + np.arange(29))
    bp, bq = np.zeros((T, 30, 3)), np.zeros((T, 30, 4))
    for k in range(T):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(m, d)
        bp[k], bq[k] = d.xpos[1:], d.xquat[1:]
    dt = 0.02
    rel = np.einsum("tbi,tbi->tb", bq[1:], bq[:-1])  # hemisphere continuity for the finite differences
    bqc = bq.copy()
    bqc[1:] *= np.where(np.cumprod(np.sign(rel), 0) < 0, -1, 1)[..., None]
    dq = np.gradient(bqc, dt, axis=0)
    w = 2 * (Y.quat_mul(torch.from_numpy(dq), Y.quat_conj(torch.from_numpy(bqc)))).numpy()[..., 1:]
    clip = dict(fps=np.float32(50.0), joint_names=np.array(Y.JOINT_NAMES), body_names=np.array(body_names),
                joint_pos=qpos[:, 7:].astype(np.float32), joint_vel=np.gradient(qpos[:, 7:], dt, axis=0).astype(np.float32),
                body_pos_w=bp.astype(np.float32), body_quat_w=bq.astype(np.float32),
                body_lin_vel_w=np.gradient(bp, dt, axis=0).astype(np.float32), body_ang_vel_w=w.astype(np.float32),
                source=np.array("test"))
    np.savez(path, **clip)
    return clip


def quat_angle_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle of the rotation between a and b (float64, well conditioned near 0: from the chord, not acos)."""
    a = a / np.linalg.norm(a.astype(np.float64), axis=-1, keepdims=True)
    b = b / np.linalg.norm(b.astype(np.float64), axis=-1, keepdims=True)
    chord = np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return 4 * np.arcsin(np.clip(chord / 2, 0, 1))


def check_clip(lib, c: int, clip: dict, body_names: list[str]):
    keep = [body_names.index(n) for n in KEEP_NAMES]
    T = int(lib.clip_len[c])
    g = lib.clip_start[c] + torch.arange(T)
    ref = {k: v.numpy() for k, v in lib.frames(g).items()}
    # the command quantities: the fp32 clip values, bit for bit
    assert np.array_equal(ref["q"], clip["joint_pos"]) and ref["q"].dtype == np.float32
    assert np.array_equal(ref["qd"], clip["joint_vel"])
    for key, src in [("pos", "body_pos_w"), ("quat", "body_quat_w"), ("lin_vel", "body_lin_vel_w"),
                     ("ang_vel", "body_ang_vel_w")]:
        assert ref[key].dtype == np.float32 and ref[key].shape == (T, 14, src.endswith("quat_w") + 3)
        assert np.array_equal(ref[key][:, 0], clip[src][:, 0]), key
    # the tracked bodies within the stated tolerances
    exp = {k: clip[k][:, keep[1:]] for k in ["body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"]}
    assert np.abs(ref["pos"][:, 1:] - exp["body_pos_w"]).max() < 1e-3
    q = ref["quat"][:, 1:]
    assert np.abs(np.linalg.norm(q, axis=-1) - 1).max() < 1e-6
    assert quat_angle_np(q, exp["body_quat_w"]).max() < 2e-3
    qn = exp["body_quat_w"] / np.linalg.norm(exp["body_quat_w"], axis=-1, keepdims=True)
    assert np.abs(q - qn).max() < 1e-3  # the same sign: q itself comes back, not -q
    for key, src in [("lin_vel", "body_lin_vel_w"), ("ang_vel", "body_ang_vel_w")]:
        np.testing.assert_allclose(ref[key][:, 1:], exp[src], rtol=1e-3, atol=1e-2)
    return ref, exp


def test_tracked_bodies_within_tolerance_and_command_exact(tmp_path, body_names):
    clips = [write_random_clip(tmp_path / "a_random.npz", body_names, 400, seed=0),
             write_fk_clip(tmp_path / "b_fk.npz", body_names)]
    lib = Y.MotionLibrary(str(tmp_path), body_names, "cpu")
    assert lib.names == ["a_random", "b_fk"]
    for c, clip in enumerate(clips):
        ref, exp = check_clip(lib, c, clip, body_names)
        if c == 0:  # the errors are far below the tolerances (documented in the class docstring)
            assert np.abs(ref["pos"][:, 1:] - exp["body_pos_w"]).max() < 5e-5
            assert quat_angle_np(ref["quat"][:, 1:], exp["body_quat_w"]).max() < 5e-4
            np.testing.assert_allclose(ref["lin_vel"][:, 1:], exp["body_lin_vel_w"], rtol=5e-4, atol=1e-6)
    # the joint views keep their old meaning
    assert torch.equal(lib.joint_pos[: len(clips[0]["joint_pos"])], torch.from_numpy(clips[0]["joint_pos"]))


def test_quaternion_codec_every_case():
    """Smallest-three int16: every dropped index, both signs, near-180-degree and identity rotations."""
    rng = np.random.default_rng(1)
    q = random_quats(rng, (20000,))
    special = np.concatenate([np.eye(4), -np.eye(4), np.full((1, 4), 0.5), np.array([[0.7071068, 0.7071068, 0, 0]]),
                              np.array([[1e-4, 0, 0.6, 0.8]])])
    q = np.concatenate([q, special / np.linalg.norm(special, axis=-1, keepdims=True)]).astype(np.float32)
    s = Y.MotionLibrary.encode_quat(q)
    assert s.dtype == np.int16 and s.shape == (len(q), 3)
    idx = (s[:, 0] & 1) | ((s[:, 1] & 1) << 1)
    assert set(idx.tolist()) == {0, 1, 2, 3}
    back = Y.MotionLibrary.decode_quat(torch.from_numpy(s)).numpy()
    assert np.abs(back - q).max() < 1e-4
    assert quat_angle_np(back, q).max() < 2e-4


def test_bytes_per_frame_within_budget(tmp_path, body_names):
    write_random_clip(tmp_path / "x.npz", body_names, 100, seed=2)
    lib = Y.MotionLibrary(str(tmp_path / "x.npz"), body_names, "cpu")
    per_frame = [lib.command, lib.body_i16, lib.body_f16, lib.frame_clip]
    nbytes = sum(t.nbytes for t in per_frame)
    assert all(t.shape[0] == lib.num_frames for t in per_frame)
    assert nbytes == lib.nbytes and lib.bytes_per_frame == nbytes / 100
    assert lib.bytes_per_frame <= 620  # 600: 284 fp32 command + 156 int16 + 156 fp16 + 4 int32
    assert lib.bytes_per_frame * 6_000_000 < 4e9  # the 12,000 x 10 s x 50 Hz library
    # nothing else on the device grows with the frames (the clip tables are per clip)
    assert lib.clip_len.shape == lib.clip_start.shape == (1,)


def test_few_hundred_clips_offsets(tmp_path, body_names):
    rng = np.random.default_rng(3)
    lengths = rng.integers(2, 30, size=300)
    d = tmp_path / "lib"
    (d / "sub").mkdir(parents=True)
    clips = {}
    for i, T in enumerate(lengths):
        p = (d / "sub" if i % 3 == 0 else d) / f"clip_{i:04d}.npz"
        clips[p] = write_random_clip(p, body_names, int(T), seed=100 + i)
    t0 = time.perf_counter()
    lib = Y.MotionLibrary(str(d), body_names, "cpu")
    dt = time.perf_counter() - t0
    order = sorted(clips)  # a directory is read recursively, sorted
    assert lib.paths == order and lib.names == [p.stem for p in order]
    L = np.array([len(clips[p]["joint_pos"]) for p in order])
    assert lib.num_clips == 300 and lib.num_frames == L.sum()
    assert lib.clip_len.tolist() == L.tolist()
    assert lib.clip_start.tolist() == (np.cumsum(L) - L).tolist()
    assert lib.frame_clip.dtype == torch.int32
    assert torch.equal(lib.frame_clip.long(), torch.repeat_interleave(torch.arange(300), torch.from_numpy(L)))
    for c in [0, 1, 57, 150, 299]:
        check_clip(lib, c, clips[order[c]], body_names)
    # a single worker builds the same tensors
    lib1 = Y.MotionLibrary(str(d), body_names, "cpu", workers=1)
    for k in ["command", "body_i16", "body_f16", "frame_clip", "clip_start"]:
        assert torch.equal(getattr(lib, k), getattr(lib1, k)), k
    # the adaptive sampler runs on it: O(log C + log F) searchsorted per sample, frames in range
    sampler = Y.AdaptiveSampler(lib)
    clip, frame = sampler.sample(4096)
    assert (frame >= 0).all() and (frame <= lib.clip_len[clip] - 2).all()
    sampler.record_failures(clip, frame, torch.rand(4096) < 0.3)
    sampler.refresh()
    clip, frame = sampler.sample(4096)
    assert (frame <= lib.clip_len[clip] - 2).all()
    assert dt < 60  # generous: the time is reported by the helper, not asserted tightly


def test_errors_name_the_file(tmp_path, body_names):
    good = tmp_path / "ok"
    good.mkdir()
    write_random_clip(good / "a.npz", body_names, 10, seed=4)
    (good / "b.npz").write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match=r"error: .*b\.npz: cannot read"):
        Y.MotionLibrary(str(good), body_names, "cpu")
    far = write_random_clip(tmp_path / "far.npz", body_names, 10, seed=5)
    far["body_pos_w"][3, body_names.index("torso_link")] += np.float32(2.5)
    np.savez(tmp_path / "far.npz", **far)
    with pytest.raises(SystemExit, match=r"error: .*far\.npz: a tracked body is .* from the pelvis"):
        Y.MotionLibrary(str(tmp_path / "far.npz"), body_names, "cpu")
    nan = write_random_clip(tmp_path / "nan.npz", body_names, 10, seed=6)
    nan["body_ang_vel_w"][2, 5, 1] = np.nan
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(SystemExit, match=r"error: .*nan\.npz: body_ang_vel_w has non-finite values"):
        Y.MotionLibrary(str(tmp_path / "nan.npz"), body_names, "cpu")
