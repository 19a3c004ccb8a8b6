"""Tests of yahmp_eval.py (CPU, fast): metrics of a perfect tracker and of a known joint offset, failure step of a
falling robot, PD torques by hand, table/plot writers, checkpoint handling, the released ONNX policy's metadata."""
import csv
import json
import math

import mujoco
import numpy as np
import pytest
import torch

import yahmp_eval as E


# ------------------------------------------------------------------------------------------------ helpers
@pytest.fixture(scope="module")
def model():
    return E.load_model()


def make_clip(m, T=60, amp=0.2, seed=0):
    """A synthetic clip (FORMATS.md "Motion clip"): q_nom + small sinusoids, pelvis height so that the feet touch the floor; bodies by FK,
    velocities by finite differences (world-frame angular velocity from consecutive quaternions)."""
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    t = np.arange(T) * 0.02
    q = E.DEFAULT_JOINT_POS + amp * np.sin(2 * np.pi * 0.5 * t[:, None] + rng.uniform(0, 6, 29)) * (np.arange(29) >= 12)
    yaw = 0.3 * t
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0, 0, 1.0], [1, 0, 0, 0], q[0]
    mujoco.mj_forward(m, d)
    foot = [i for i in range(m.ngeom) if m.body(m.geom_bodyid[i]).name.endswith("ankle_roll_link") and m.geom_contype[i] + m.geom_conaffinity[i] > 0]
    low = min(d.geom_xpos[i, 2] - m.geom_size[i, 0] for i in foot)
    h = 1.0 - low - 0.002
    bp, bq = np.zeros((T, 30, 3)), np.zeros((T, 30, 4))
    for k in range(T):
        d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0.1 * t[k], 0, h], quat[k], q[k]
        mujoco.mj_kinematics(m, d)
        bp[k], bq[k] = d.xpos[1:], d.xquat[1:]
    av = np.zeros((T, 30, 3))
    for k in range(T):
        a, b = max(k - 1, 0), min(k + 1, T - 1)
        for j in range(30):
            dq = E.quat_mul(bq[b, j], E.quat_conj(bq[a, j]))
            dq = dq if dq[0] >= 0 else -dq
            ang = 2 * math.atan2(np.linalg.norm(dq[1:]), dq[0])
            axis = dq[1:] / (np.linalg.norm(dq[1:]) + 1e-12)
            av[k, j] = axis * ang / ((b - a) * 0.02)
    return {"joint_pos": q, "joint_vel": np.gradient(q, 0.02, axis=0), "body_pos_w": bp, "body_quat_w": bq,
            "body_lin_vel_w": np.gradient(bp, 0.02, axis=0), "body_ang_vel_w": av, "name": "synthetic"}


def save_clip(m, path, clip):
    np.savez(path, fps=np.float64(50.0), joint_names=np.array(E.JOINT_NAMES), body_names=np.array([m.body(i).name for i in range(1, 31)]),
             **{k: clip[k].astype(np.float32) for k in ("joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")},
             source=np.array("synthetic"))


def nominal_meta(**over):
    kp, kd, alpha, tau = E.mechanics_gains()
    meta = {"joint_names": E.JOINT_NAMES, "tracked_bodies": E.TRACKED_BODIES, "anchor_body": "pelvis", "physics_dt": 0.005,
            "control_dt": 0.02, "decimation": 4, "actuation": "mechanics", "kp": kp.tolist(), "kd": kd.tolist(),
            "action_scale": alpha.tolist(), "effort_limit": tau.tolist(), "default_joint_pos": E.DEFAULT_JOINT_POS.tolist(),
            "residual": True, "ref_vel": True, "history": 10, "command_dim": 64, "block_dim": 157, "obs_dim": 1727,
            "obs_layout": E.obs_layout(True, 10), "privileged_dim": 132}
    meta.update(over)
    return meta


def save_ckpt(path, meta, zero_output=False, seed=0):
    torch.manual_seed(seed)
    actor = E.Actor(meta["block_dim"], meta["history"])
    if zero_output:  # a = 0: pure PD on the reference (residual) / the default pose
        torch.nn.init.zeros_(actor.mlp[-1].weight); torch.nn.init.zeros_(actor.mlp[-1].bias)
    torch.save({"format": "yahmp-1", "iteration": 0, "env_steps": 0, "config": {}, "actor": actor.state_dict(),
                "critic": {}, "optimizer": {}, "meta": meta}, path)
    return path


# ------------------------------------------------------------------------------------------------ metrics
def test_perfect_tracker_zero_errors_full_success(model):
    clip = make_clip(model)
    assert E.start_is_valid(model, clip)
    rec = E.replay_reference(model, clip)
    r = E.clip_metrics(rec, clip, E.eval_body_ids(model))
    for k in E.ERROR_METRICS:
        assert abs(r[k]) < 1e-6, (k, r[k])
    assert r["success"] and r["completion"] == 1.0 and r["fail_step"] == -1
    s = E.summarize([dict(r, valid=True, clip="a")])
    assert s["success_rate"] == 1.0


def test_constant_joint_offset_gives_expected_e_q(model):
    clip = make_clip(model)
    rec = E.replay_reference(model, clip)
    offset = np.linspace(-0.05, 0.05, 29)
    rec["qpos"][:, 7:] += offset
    r = E.clip_metrics(rec, clip, E.eval_body_ids(model))
    assert r["e_q"] == pytest.approx(np.linalg.norm(offset), rel=1e-9, abs=1e-12)
    assert r["e_base_p"] < 1e-9 and r["e_qd"] < 1e-9


def test_body_error_conventions(model):
    """A robot displaced in the plane and rotated in yaw by a constant has zero e_bodies (reference moved to the
    robot) but the expected world-frame e_base."""
    clip = make_clip(model)
    rec = E.replay_reference(model, clip)
    yaw = 0.4; qz = np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]); shift = np.array([0.3, -0.2, 0.0])
    p0 = rec["qpos"][:, None, :3]
    rec["xpos"] = E.quat_rotate(np.broadcast_to(qz, rec["xpos"].shape[:-1] + (4,)), rec["xpos"] - p0) + p0 + shift
    rec["xquat"] = E.quat_mul(np.broadcast_to(qz, rec["xquat"].shape), rec["xquat"])
    rec["qpos"][:, :3] += shift
    rec["qpos"][:, 3:7] = rec["xquat"][:, 0]
    r = E.clip_metrics(rec, clip, E.eval_body_ids(model))
    assert r["e_bodies_p"] < 1e-9 and r["e_bodies_R"] < 1e-6
    assert r["e_base_p"] == pytest.approx(np.linalg.norm(shift), rel=1e-9)
    assert r["e_base_R"] == pytest.approx(yaw, rel=1e-6)


def test_falling_robot_fails_at_first_torso_contact(model, tmp_path):
    clip = make_clip(model, T=150)
    meta = nominal_meta(kp=[0.0] * 29, kd=[0.0] * 29)  # no actuation: the robot collapses
    pol = E.TorchPolicy(save_ckpt(tmp_path / "limp.pt", meta))
    rec = E.rollout_mujoco(model, clip, pol, pol.meta)
    k = rec["fail_step"]
    assert 0 < k < 150
    con, d = E.Contacts(model), mujoco.MjData(model)
    hits = []
    for i in range(k + 1):
        d.qpos[:], d.qvel[:] = rec["qpos"][i], rec["qvel"][i]
        mujoco.mj_forward(model, d)
        hits.append(con.torso_floor(d))
    assert hits[-1] and not any(hits[:-1])
    r = E.clip_metrics(rec, clip, E.eval_body_ids(model))
    assert not r["success"] and r["completion"] == pytest.approx(k / 149)
    assert len(E.step_errors(rec, clip, E.eval_body_ids(model))["e_q"]) == k + 1


def test_pd_torques_by_hand(model):
    """actuator_force of a static pose = clip(kp (q_target - q) - kd qd, +-effort) with the applied gains."""
    m = E.copy.copy(model)
    kp, kd, _, tau = E.mechanics_gains()
    E.apply_gains(m, kp, kd, tau)
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0, 0, 0.8], [1, 0, 0, 0], E.DEFAULT_JOINT_POS
    offset = np.linspace(-1.5, 1.5, 29); qd = np.linspace(2, -2, 29)
    d.qvel[6:] = qd
    d.ctrl[:] = E.DEFAULT_JOINT_POS + offset
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.actuator_force, np.clip(kp * offset - kd * qd, -tau, tau), rtol=1e-9, atol=1e-9)


def test_rollout_first_torque_and_action_semantics(model, tmp_path):
    """First physics step of a rollout: tau = clip(kp (q_ref[0] + alpha a_0 - q_0) - kd qd_0) with q_0 = q_ref[0]."""
    clip = make_clip(model)
    meta = nominal_meta()
    pol = E.TorchPolicy(save_ckpt(tmp_path / "rand.pt", meta))
    rec = E.rollout_mujoco(model, clip, pol, pol.meta, keep_actions=True)
    kp, kd, alpha, tau = (np.array(meta[k]) for k in ("kp", "kd", "action_scale", "effort_limit"))
    want = np.clip(kp * alpha * rec["actions"][0] - kd * clip["joint_vel"][0], -tau, tau)
    np.testing.assert_allclose(rec["tau"][0, 0], want, rtol=1e-6, atol=1e-6)


def test_observation_block_and_history_order(model):
    clip = make_clip(model)
    cmd = E.motion_command(clip)
    assert cmd.shape == (60, 64)
    yaw = 0.3 * np.arange(60) * 0.02  # world velocity (0.1, 0, 0) seen from a pelvis yawing at 0.3 rad/s
    np.testing.assert_allclose(cmd[1:-1, 58:60], 0.1 * np.stack([np.cos(yaw), -np.sin(yaw)], 1)[1:-1], atol=1e-4)
    np.testing.assert_allclose(cmd[1:-1, 60], 0.3, atol=1e-4)  # yaw rate
    np.testing.assert_allclose(cmd[:, 61], clip["body_pos_w"][:, 0, 2], atol=1e-6)
    qpos, qvel = E.reference_state(clip, 10)
    np.testing.assert_allclose(qvel[3:6], [0, 0, 0.3], atol=1e-3)  # yaw rate in the pelvis frame
    p = E.proprioception(qpos[None], qvel[None], np.zeros((1, 29)), E.DEFAULT_JOINT_POS)
    np.testing.assert_allclose(p[0, 3:6], [0, 0, -1], atol=1e-6)
    h = E.History(1, 2, 3)
    b = lambda v: np.full((1, 2), v, np.float32)  # noqa: E731
    h.reset(b(0)); o0 = h.actor_input(b(0)); o1 = h.actor_input(b(1)); o2 = h.actor_input(b(2))
    np.testing.assert_array_equal(o2[0], [2, 2, 0, 0, 0, 0, 1, 1])  # [b_t, b_{t-3}, b_{t-2}, b_{t-1}]
    assert o0.shape == (1, 8) and o1[0, -1] == 0


# ------------------------------------------------------------------------------------------------ writers
def _fake_results(n=6, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r = {"clip": f"c{i}", "file": f"c{i}.npz", "frame0": 0, "valid": i != 0, "success": i % 3 != 1,
             "completion": 1.0 if i % 3 != 1 else 0.5, "fail_step": -1 if i % 3 != 1 else 10, "steps": 21, "seconds": 0.4, "flag": ""}
        r.update({k: scale * float(rng.uniform(0.1, 1)) for k in E.METRICS})
        out.append(r)
    return out


def test_table_and_plot_writers(tmp_path):
    per = [_fake_results(), _fake_results(seed=1, scale=0.5)]
    names = ["ref", "other"]
    summ = [E.summarize(r) for r in per]
    assert summ[0]["valid"] == 5 and summ[0]["invalid"] == ["c0"]
    E.write_tables(tmp_path, summ, names, "header")
    E.write_per_clip(tmp_path, per, names, {"c1": "dance"})
    rows = list(csv.DictReader(open(tmp_path / "table.csv")))
    assert [(r["subset"], r["policy"]) for r in rows] == [("all", "ref"), ("all", "other"), ("success", "ref"), ("success", "other")]
    assert float(rows[1]["e_q_rel"]) == pytest.approx(summ[1]["all"]["e_q"]["mean"] / summ[0]["all"]["e_q"]["mean"] - 1)
    md = (tmp_path / "table.md").read_text()
    assert md.count("| ref |") == 2 and md.count("| other |") == 2 and "**" in md and "%)" in md
    tex = (tmp_path / "table.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex and r"\textbf{" in tex
    pc = list(csv.DictReader(open(tmp_path / "per_clip.csv")))
    assert len(pc) == 12 and pc[1]["category"] == "dance"
    w = E.wilcoxon_vs_reference(per, names)
    assert len(w["tests"]) == len(E.METRICS) and all(t["p_holm"] >= t["p"] for t in w["tests"])
    paths = E.write_box_plots(tmp_path, per, names)
    assert all(p.stat().st_size > 1000 for p in paths)
    tr = {"q": np.zeros((20, 29)), "q_ref": np.ones((21, 29)), "tau": np.zeros((20, 29))}
    assert E.write_trace_plot(tmp_path, tr, "c1", "right_ankle_pitch_joint", "ref").stat().st_size > 1000


def test_holm():
    assert E.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])


def test_categories_from_markdown(tmp_path):
    p = tmp_path / "README.md"
    p.write_text("text\n\n| file | fps | category |\n|---|---|---|\n| a.npz | 30 | dance |\n| b.npz | 50 | walk |\n")
    assert E.read_categories(str(p)) == {"a": "dance", "b": "walk"}


# ------------------------------------------------------------------------------------------------ end to end
def test_main_end_to_end_and_refusals(model, tmp_path):
    clips = tmp_path / "clips"; clips.mkdir()
    save_clip(model, clips / "a.npz", make_clip(model, T=40))
    save_clip(model, clips / "b.npz", make_clip(model, T=30, seed=1))
    ck1 = save_ckpt(tmp_path / "zero.pt", nominal_meta(), zero_output=True)
    ck2 = save_ckpt(tmp_path / "rand.pt", nominal_meta(), seed=3)
    out = tmp_path / "out"
    s = E.main(E.Args(ckpt=[str(ck1), str(ck2)], motions=str(clips), sim="mujoco", out=str(out), num_procs=1,
                      names="zero,rand"))
    assert s["results"]["zero"]["valid"] == 2 and "wilcoxon" in s
    for f in ("table.md", "table.tex", "table.csv", "per_clip.csv", "summary.json", "box_plots.png", "box_plots.pdf"):
        assert (out / f).exists(), f
    assert json.loads((out / "summary.json").read_text())["policies"][0]["name"] == "zero"
    bad = save_ckpt(tmp_path / "bad.pt", nominal_meta(joint_names=E.JOINT_NAMES[::-1]))
    with pytest.raises(E.EvalError, match="joint_names"):
        E.TorchPolicy(str(bad))
    bad = save_ckpt(tmp_path / "bad_dt.pt", nominal_meta(physics_dt=0.002))
    with pytest.raises(E.EvalError, match="dt"):
        E.TorchPolicy(str(bad))
    np.savez(clips / "c.npz", fps=np.float64(30.0))
    with pytest.raises(E.EvalError, match="missing keys"):
        E.main(E.Args(ckpt=[str(ck1)], motions=str(clips), sim="mujoco", out=str(tmp_path / "out2"), num_procs=1))


def test_one_policy_several_wrist_refs_and_parse_time_choices(model, tmp_path, capsys):
    """--wrist-ref zero,recorded with one policy: one row per value (the command of docs/results.md); the zeroed row
    equals a run with --wrist-ref zero alone. --sim is a choice tyro checks while parsing (before any clip loads)."""
    clips = tmp_path / "clips"; clips.mkdir()
    save_clip(model, clips / "a.npz", make_clip(model, T=30, amp=0.3))
    ck = save_ckpt(tmp_path / "zero.pt", nominal_meta(), zero_output=True)
    common = dict(ckpt=[str(ck)], motions=str(clips), sim="mujoco", num_procs=1, no_plots=True)
    s = E.main(E.Args(wrist_ref="zero,recorded", out=str(tmp_path / "both"), **common))
    assert list(s["results"]) == ["zero-wrists-zero", "zero-wrists-recorded"]
    z = E.main(E.Args(wrist_ref="zero", out=str(tmp_path / "zero"), **common))["results"]["zero"]
    assert s["results"]["zero-wrists-zero"]["all"]["e_q"] == z["all"]["e_q"]
    assert s["results"]["zero-wrists-recorded"]["all"]["e_q"] != z["all"]["e_q"]
    with pytest.raises(E.EvalError, match="once per policy"):
        E.main(E.Args(wrist_ref="zero,recorded,zero", ckpt=[str(ck), str(ck)], motions=str(clips), sim="mujoco"))
    with pytest.raises(E.EvalError, match="trace-joint"):
        E.main(E.Args(trace_joint="knee", out=str(tmp_path / "x"), **common))
    with pytest.raises(SystemExit):
        E.tyro.cli(E.Args, args=["--ckpt", str(ck), "--sim", "bullet"])
    assert "bullet" in capsys.readouterr().err


def test_windows_and_max_seconds(model, tmp_path):
    save_clip(model, tmp_path / "a.npz", make_clip(model, T=251))
    u = E.make_units([tmp_path / "a.npz"], 0, 2.0)
    assert [(x[2], x[3]) for x in u] == [(0, 101), (100, 201), (200, 251)]
    assert E.make_units([tmp_path / "a.npz"], 1.0, 0)[0][3] == 51


# ------------------------------------------------------------------------------------------------ released ONNX policy
def test_onnx_metadata_matches_nominal_config(shared_dir, model):
    path = shared_dir / "policies" / "g1_yahmp.onnx"
    if not path.exists():
        pytest.skip("released policy not present")
    meta = E.onnx_meta(str(path))
    kp, kd, alpha, tau = E.mechanics_gains()
    assert meta["joint_names"] == E.JOINT_NAMES and meta["tracked_bodies"] == E.TRACKED_BODIES
    assert meta["anchor_body"] == "pelvis" and meta["residual"] and meta["ref_vel"] and meta["history"] == 10
    np.testing.assert_allclose(meta["kp"], kp, rtol=1e-5)  # the motor table's armature is rounded to 6 digits (0.0101775 vs 0.01017752)
    np.testing.assert_allclose(meta["kd"], kd, rtol=1e-5)
    np.testing.assert_allclose(meta["action_scale"], alpha, rtol=1e-5)
    np.testing.assert_allclose(meta["default_joint_pos"], E.DEFAULT_JOINT_POS, atol=1e-6)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], kp, rtol=1e-5)  # scene.xml carries the same gains
    np.testing.assert_allclose(-model.actuator_biasprm[:, 2], kd, rtol=1e-5)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], tau)
    np.testing.assert_allclose(model.dof_armature[6:], [E.MOTORS[E.motor_of(j)][0] for j in E.JOINT_NAMES])
    assert meta["obs_layout"] == E.obs_layout(True, 10) and meta["obs_dim"] == 1727 and meta["block_dim"] == 157
    assert meta["physics_dt"] == 0.005 and meta["control_dt"] == 0.02


def test_onnx_graph_equals_our_actor(shared_dir):
    """The ONNX graph unflattens history as Reshape [1, 10, -1] + Transpose: time-major blocks, as the Actor's
    view(-1, H, block).transpose(1, 2); loading its weights into the Actor (FORMATS.md "Actor network") reproduces its actions."""
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper
    path = shared_dir / "policies" / "g1_yahmp.onnx"
    if not path.exists():
        pytest.skip("released policy not present")
    g = onnx.load(str(path)).graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    shape = [numpy_helper.to_array(n.attribute[0].t) for n in g.node if n.op_type == "Constant" and "history_encoder" in n.output[0]]
    assert [list(s) for s in shape] == [[1, 10, -1]]
    assert [list(n.attribute[0].ints) for n in g.node if n.op_type == "Transpose"] == [[0, 2, 1]]
    actor = E.Actor(157, 10)
    sd = {"normalizer.mean": init["obs_normalizer._mean"][0], "normalizer.var": (init["onnx::Div_89"][0] - 1e-2) ** 2,
          "normalizer.count": np.array(1.0)}
    for a, b in (("history_encoder.conv.0", "encoder.net.0"), ("history_encoder.conv.2", "encoder.net.2"),
                 ("history_encoder.proj.0", "encoder.net.5"), *[(f"mlp.{i}", f"mlp.{i}") for i in (0, 2, 4, 6, 7, 9)]):
        sd[b + ".weight"], sd[b + ".bias"] = init[a + ".weight"], init[a + ".bias"]
    sd["log_std"] = np.zeros(29)
    actor.load_state_dict({k: torch.as_tensor(np.array(v, np.float64 if k.endswith("count") else np.float32)) for k, v in sd.items()})
    pol = E.OnnxPolicy(str(path))
    x = np.random.default_rng(0).normal(size=(3, 1727)).astype(np.float32)
    with torch.no_grad():
        np.testing.assert_allclose(actor(torch.from_numpy(x)).numpy(), pol(x), rtol=1e-4, atol=1e-4)


def test_video_frames_and_file(model, tmp_path):
    """Offscreen rendering (EGL or OSMesa, the script's choice: Mesa's llvmpipe on a CPU) of 2 frames with the ghost,
    and the MP4/GIF writer."""
    from conftest import skip_without_gl
    skip_without_gl()
    clip = make_clip(model, T=4)
    rec = E.replay_reference(model, clip)
    frames = E.render_frames(model, rec["qpos"], rec["qpos"], 64, 48, stride=2)
    assert len(frames) == 2 and frames[0].shape == (48, 64, 3) and frames[0].std() > 0
    p = E.write_video(model, tmp_path, {"clip": "c", "trace": E._trace(rec, clip)}, "p", 25, "64x48")
    assert p.exists() and p.stat().st_size > 0 and p.suffix in (".mp4", ".gif")


def test_wrist_ref_zero(model):
    """--wrist-ref zero: wrist joints (and velocities) of the reference at 0, reference bodies re-computed by FK
    (the perfect tracker of the modified reference is still exact), other joints untouched."""
    clip = make_clip(model)
    clip["joint_pos"][:, E.WRIST_JOINTS] = 0.3
    z = E.zero_wrists(model, clip)
    assert np.all(z["joint_pos"][:, E.WRIST_JOINTS] == 0) and np.all(z["joint_vel"][:, E.WRIST_JOINTS] == 0)
    others = [i for i in range(29) if i not in E.WRIST_JOINTS]
    np.testing.assert_array_equal(z["joint_pos"][:, others], clip["joint_pos"][:, others])
    assert E.motion_command(z)[:, E.WRIST_JOINTS].max() == 0 and E.motion_command(z)[:, [29 + j for j in E.WRIST_JOINTS]].max() == 0
    r = E.clip_metrics(E.replay_reference(model, z), z, E.eval_body_ids(model))
    assert r["e_bodies_p"] < 1e-6 and r["e_bodies_R"] < 1e-6
    assert E.wrist_modes("zero,recorded", 2) == [True, False] and E.wrist_modes("zero", 3) == [True] * 3
    with pytest.raises(E.EvalError):
        E.wrist_modes("zero,recorded", 3)


def test_exported_non_residual_onnx_is_read(tmp_path):
    """yahmp_ppo.py --export-onnx of a --no-residual checkpoint (FORMATS.md "ONNX metadata": action_semantics
    default_offset_joint_position) is evaluated as acting around the default pose."""
    pytest.importorskip("onnx")
    import yahmp_ppo as Y
    ck = save_ckpt(tmp_path / "nores.pt", nominal_meta(residual=False))
    meta = E.onnx_meta(str(Y.export_onnx(str(ck))))
    assert meta["residual"] is False and meta["history"] == 10 and meta["obs_dim"] == 1727


def test_curves_from_tensorboard_events(tmp_path):
    """--curves RUN_DIR: a PNG of the four learning curves from a run's tensorboard events, against env steps; a
    directory that is not a run gives a one-line error."""
    from torch.utils.tensorboard import SummaryWriter
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"num_envs": 8, "num_steps": 24, "motions": "x.npz"}))
    w = SummaryWriter(str(run))
    for it in range(1, 6):
        for tag, _ in E.CURVES:
            w.add_scalar(tag, 0.1 * it, it)
    w.close()
    E.main(E.Args(curves=str(run), out=str(tmp_path / "out")))
    png = tmp_path / "out" / "curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not (tmp_path / "out" / "curves.tmp.png").exists()
    assert not (tmp_path / "out" / "clips.png").exists()  # no per-clip scalars in this run
    w = SummaryWriter(str(run))  # a small library's run also logs clip/<name>/* (NaN: no episode ended)
    for it in range(1, 6):
        for name in ["squat", "walk"]:
            for key, _ in E.CLIP_CURVES:
                w.add_scalar(f"clip/{name}/{key}", float("nan") if it == 2 else 0.1 * it, it)
    w.close()
    E.main(E.Args(curves=str(run), out=str(tmp_path / "out")))
    assert (tmp_path / "out" / "clips.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(E.EvalError, match="not a training run directory"):
        E.write_curves(str(tmp_path), tmp_path / "out2")


@pytest.mark.parametrize("when", ["starting", "simulating"])
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_stopped_evaluation_writes_nothing_and_ends_in_one_line(model, tmp_path, sig, when):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM (to the script alone, as a
    cluster's stop) while 2 worker processes start (import) or simulate the built-in clips: exit 128 + the signal with
    one line and no traceback; the existing --out folder (--overwrite given) is unchanged and no staging folder is left
    beside it. (Before the workers were born ignoring SIGINT, one still importing printed a KeyboardInterrupt
    traceback: 3 of 3 runs under load.)"""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    from conftest import spawned_children
    root = Path(__file__).resolve().parent.parent
    ck = save_ckpt(tmp_path / "zero.pt", nominal_meta(), zero_output=True)
    out = tmp_path / "out"; out.mkdir(); (out / "mine.txt").write_text("a previous result")
    p = subprocess.Popen([sys.executable, "-u", str(root / "yahmp_eval.py"), "--ckpt", str(ck), "--motions",
                          str(root / "assets/motions"), "--sim", "mujoco", "--num-procs", "2", "--out", str(out),
                          "--overwrite", "--no-plots"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,  # SIGINT as a terminal leaves it: a shell's `cmd &`
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # (which CI may be) ignores it
    line = ""
    while "policies x" not in line:
        line = p.stdout.readline()
        assert line or p.poll() is None, p.stderr.read()
    t_end = time.time() + 60
    while len(spawned_children(p.pid)) < 2 and time.time() < t_end:  # the pool's workers exist: they import torch
        time.sleep(0.01)
    assert len(spawned_children(p.pid)) >= 2, p.stderr.read() if p.poll() is not None else "no workers in 60 s"
    time.sleep(3.0 if when == "simulating" else 0.3)  # and then simulate (idle); the pool has started (35 ms)
    assert p.poll() is None, "the evaluation ended before the signal: give it longer clips"
    if sig == "SIGINT":
        os.killpg(p.pid, signal.SIGINT)
    else:
        p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    num = getattr(signal, sig)
    assert p.returncode == 128 + num, err
    assert "Traceback" not in err and f"stopped by {sig} before the end" in err, err
    assert sorted(x.name for x in out.iterdir()) == ["mine.txt"] and (out / "mine.txt").read_text() == "a previous result"
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith(".out.")] == []
