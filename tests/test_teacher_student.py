"""Tests of yahmp_teacher_student.py (CPU, a few Warp worlds, minutes): the student sees exactly yahmp_ppo.py's
observations (bit for bit), the teacher's input layout and future commands, the closed-form KL, the lambda schedule,
teacher checkpoints (round trip, refusal of a mismatched teacher), the KL term of the PPO update, and a short run of
both stages whose student checkpoint yahmp_eval.py reads."""
import dataclasses
import difflib
import inspect
import math

import mujoco
import numpy as np
import pytest
import torch

import yahmp_ppo as P
import yahmp_teacher_student as TS


# ------------------------------------------------------------------------------------------------ helpers
def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def make_clip(path, T=120, amp=0.2, seed=0):
    """A synthetic clip (FORMATS.md "Motion clip", 50 Hz): default pose + small arm/waist sinusoids, slow walk-in-place drift and yaw,
    feet on the floor; bodies by forward kinematics, velocities by finite differences (world frame)."""
    m = mujoco.MjModel.from_xml_path(str(TS.SCENE_XML))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.02
    upper = np.arange(29) >= 12  # waist and arms move, legs keep the default pose
    q = TS.DEFAULT_JOINT_POS + amp * np.sin(2 * np.pi * 0.5 * t[:, None] + rng.uniform(0, 6, 29)) * upper
    yaw = 0.3 * t
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0, 0, 1.0], [1, 0, 0, 0], q[0]
    mujoco.mj_forward(m, d)
    foot = [i for i in range(m.ngeom) if m.body(m.geom_bodyid[i]).name.endswith("ankle_roll_link")
            and m.geom_contype[i] + m.geom_conaffinity[i] > 0]
    h = 1.0 - min(d.geom_xpos[i, 2] - m.geom_size[i, 0] for i in foot) - 0.002
    bp, bq = np.zeros((T, 30, 3)), np.zeros((T, 30, 4))
    for k in range(T):
        d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0.1 * t[k], 0, h], quat[k], q[k]
        mujoco.mj_kinematics(m, d)
        bp[k], bq[k] = d.xpos[1:], d.xquat[1:]
    av = np.zeros((T, 30, 3))
    for k in range(T):
        a, b = max(k - 1, 0), min(k + 1, T - 1)
        for j in range(30):
            dq = _qmul(bq[b, j], bq[a, j] * np.array([1, -1, -1, -1]))
            dq = dq if dq[0] >= 0 else -dq
            ang = 2 * math.atan2(np.linalg.norm(dq[1:]), dq[0])
            av[k, j] = dq[1:] / (np.linalg.norm(dq[1:]) + 1e-12) * ang / ((b - a) * 0.02)
    arrays = {"joint_pos": q, "joint_vel": np.gradient(q, 0.02, axis=0), "body_pos_w": bp, "body_quat_w": bq,
              "body_lin_vel_w": np.gradient(bp, 0.02, axis=0), "body_ang_vel_w": av}
    np.savez(path, fps=np.float64(50.0), joint_names=np.array(TS.JOINT_NAMES),
             body_names=np.array([m.body(i).name for i in range(1, 31)]), source=np.array("synthetic"),
             **{k: v.astype(np.float32) for k, v in arrays.items()})
    return path


@pytest.fixture(scope="module")
def motions(tmp_path_factory):
    d = tmp_path_factory.mktemp("clips")
    make_clip(d / "sway_a.npz", T=120, seed=0)
    make_clip(d / "sway_b.npz", T=80, amp=0.3, seed=1)
    return str(d)


def small(cls, motions, **over):
    """Args of either script for a tiny CPU run."""
    base = dict(num_envs=4, device="cpu", motions=motions, num_steps=8, iterations=2, save_every=100)
    base.update(over)
    return cls(**base)


FLAG_SETS = [
    {},  # nominal
    {"ref_vel": False, "history": 20, "residual": False, "actuation": "stiff", "hand_force": True},
    {"history": 0},
    {"future": 3, "hand_force": True, "hand_force_stages": "0:0.0,0.5"},  # YAHMP-Future
]


# ------------------------------------------------------------------------------------------------ student = PPO
@pytest.mark.parametrize("flags", FLAG_SETS, ids=["nominal", "variants", "no-history", "future"])
def test_student_observations_equal_ppo_bit_for_bit(motions, flags):
    """Same seed, same flags, same actions: yahmp_ppo.py's actor input (the student's) and critic input are
    identical bit for bit in both scripts, at reset and over steps with resets, noise, pushes and hand forces."""
    def seeded(seed, fn, *a):  # both envs draw their randomness (resets, noise, pushes, forces) from one seed
        torch.manual_seed(seed)
        return fn(*a)
    env_p = seeded(0, P.TrackingEnv, small(P.Args, motions, **flags))
    env_s = seeded(0, TS.TrackingEnv, small(TS.Args, motions, **flags))
    for a, b in zip(seeded(1, env_p.observations), seeded(1, env_s.observations)):
        assert torch.equal(a, b)
    gen = torch.Generator().manual_seed(1)
    n_done = 0
    for k in range(30):
        act = 0.5 * torch.randn(4, 29, generator=gen)
        out_p, out_s = seeded(100 + k, env_p.step, act), seeded(100 + k, env_s.step, act)
        for a, b in zip(out_p, out_s):
            assert torch.equal(a, b)
        n_done += int((out_p[3] | out_p[4]).sum())
    assert n_done > 0  # resets happened along the way
    lay = P.obs_layout(flags.get("ref_vel", True), flags.get("history", 10), flags.get("future", 0))
    assert env_p.obs_dim == env_s.obs_dim == lay["obs_dim"]


@pytest.mark.parametrize("flags", FLAG_SETS, ids=["nominal", "variants", "no-history", "future"])
def test_student_checkpoint_meta_and_actor_equal_ppo(flags):
    """The student's checkpoint meta and Actor are yahmp_ppo.py's (same layout, gains, state_dict, outputs)."""
    assert TS.checkpoint_meta(TS.Args(**flags)) == P.checkpoint_meta(P.Args(**flags))
    lay = P.obs_layout(flags.get("ref_vel", True), flags.get("history", 10), flags.get("future", 0))
    torch.manual_seed(0)
    a_p = P.Actor(lay["block_dim"], flags.get("history", 10), future=flags.get("future", 0))
    a_s = TS.Actor(lay["block_dim"], flags.get("history", 10), init_std=0.4, future=flags.get("future", 0))
    a_s.load_state_dict(a_p.state_dict())
    x = torch.randn(5, lay["obs_dim"])
    assert torch.equal(a_p(x), a_s(x))


# ------------------------------------------------------------------------------------------------ teacher input
def test_teacher_input_layout_and_future_commands(motions):
    """[c_t, p_t, privileged, history, future]: each slice is the term it names; future blocks are the commands
    at f + 4, ..., f + 48, clamped to the clip's last frame."""
    args = small(TS.Args, motions, domain_rand=False)
    env = TS.TrackingEnv(args)
    lay = TS.teacher_layout(True, 10, 12)
    assert lay["teacher_obs_dim"] == 157 + 132 + 1570 + 12 * 64
    assert list(lay["teacher_obs_layout"]) == ["command", "base_ang_vel", "projected_gravity", "joint_pos",
                                               "joint_vel", "actions", "privileged", "history", "future"]
    for _ in range(3):
        env.step(torch.zeros(4, 29))
    env.frame[:] = torch.tensor([0, 5, 70, 118]).clamp(max=env.lib.clip_len[env.clip] - 2)  # near the end: clamped
    env.kinematics()
    block, obs, critic = env.observations()
    fut = TS.future_commands(env, 12, 4)
    x = TS.teacher_input(obs, critic, fut, env.block_dim, 10, 10)
    L = lay["teacher_obs_layout"]
    assert x.shape == (4, lay["teacher_obs_dim"])
    assert torch.equal(x[:, :157], obs[:, :157])
    assert torch.equal(x[:, slice(*L["privileged"])], env.privileged())
    assert torch.equal(x[:, slice(*L["history"])], env.history_buf.flatten(1))
    assert torch.equal(x[:, slice(*L["future"])], fut)
    for i in range(4):
        last = int(env.lib.clip_len[env.clip[i]]) - 1
        for k in range(12):
            f = min(int(env.frame[i]) + 4 * (k + 1), last)
            ref = env.reference(env.clip[i:i + 1], torch.tensor([f]))
            assert torch.equal(fut[i, 64 * k:64 * (k + 1)], env.motion_command(ref)[0])
    # a teacher with a shorter history gets the most recent blocks
    x4 = TS.teacher_input(obs, critic, None, env.block_dim, 10, 4)
    assert torch.equal(x4[:, 289:], env.history_buf[:, -4:].flatten(1))
    # future commands are a function of (clip, frame): the student stage evaluates them after the rollout
    clip, frame = env.clip.clone(), env.frame.clone()
    for _ in range(5):
        env.step(torch.zeros(4, 29))
    assert torch.equal(TS.future_commands(env, 12, 4, clip, frame), fut)


@pytest.mark.parametrize("history,future", [(10, 12), (20, 12), (0, 12), (10, 0), (4, 1), (10, 5)])
def test_teacher_actor_shapes(history, future):
    lay = TS.teacher_layout(True, history, future)
    teacher = TS.TeacherActor(157, history, 64, future)
    assert teacher(torch.randn(3, lay["teacher_obs_dim"])).shape == (3, 29)


# ------------------------------------------------------------------------------------------------ KL and lambda
def test_kl_closed_form():
    """KL(p || q) of diagonal Gaussians: 0 for identical ones, equal to torch's and to a Monte-Carlo estimate."""
    g = torch.Generator().manual_seed(0)
    mu_p = torch.randn(4, 29, generator=g, dtype=torch.float64)
    mu_q = torch.randn(4, 29, generator=g, dtype=torch.float64)
    s_p = 0.3 + torch.rand(4, 29, generator=g, dtype=torch.float64)
    s_q = 0.3 + torch.rand(29, generator=g, dtype=torch.float64)  # state-independent teacher std broadcasts
    assert torch.equal(TS.diag_gaussian_kl(mu_p, s_p, mu_p, s_p), torch.zeros(4, dtype=torch.float64))
    kl = TS.diag_gaussian_kl(mu_p, s_p, mu_q, s_q)
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu_p, s_p),
                                            torch.distributions.Normal(mu_q, s_q.expand_as(mu_p))).sum(-1)
    assert torch.allclose(kl, ref, rtol=1e-10, atol=1e-12)
    p, q = torch.distributions.Normal(mu_p, s_p), torch.distributions.Normal(mu_q, s_q)
    x = p.sample((200_000,))
    mc = (p.log_prob(x) - q.log_prob(x)).sum(-1).mean(0)
    assert torch.all(kl >= 0)
    assert torch.allclose(mc, kl, rtol=0.03, atol=0.05), (mc, kl)


def test_kl_coef_schedule():
    n = 20000
    assert TS.kl_lambda(0, n) == pytest.approx(0.1)
    assert TS.kl_lambda(n - 1, n) == pytest.approx(0.07)
    assert TS.kl_lambda((n - 1) / 2, n) == pytest.approx(0.085)
    vals = [TS.kl_lambda(i, n) for i in range(0, n, 997)]
    assert all(a > b for a, b in zip(vals, vals[1:]))
    assert np.allclose(np.diff(vals), np.diff(vals)[0])  # linear
    assert TS.kl_lambda(n + 50, n) == pytest.approx(0.07)
    assert TS.kl_lambda(0, 1) == pytest.approx(0.1)
    assert TS.Args().kl_coef_start == 0.1 and TS.Args().kl_coef_end == 0.07


def test_student_hyperparameters():
    """Paper's PPO table: the student uses lr 3e-4, desired KL 0.008, initial std 0.4; the teacher the PPO column."""
    args = TS.Args()
    s, t = TS.stage_args(args, "student"), TS.stage_args(args, "teacher")
    assert (s.learning_rate, s.desired_kl, s.init_std) == (3e-4, 0.008, 0.4)
    ppo = P.Args()
    assert (t.learning_rate, t.desired_kl, t.init_std) == (ppo.learning_rate, ppo.desired_kl, ppo.init_std)
    assert args.iterations == 20000 and args.num_envs == 8192


def test_ppo_update_kl_term_pulls_student_to_teacher():
    """With only the KL term (zero advantages, zero entropy), ppo_update moves the student's mean and std toward
    the teacher's and reports loss/teacher_kl; without a teacher the stat is absent."""
    torch.manual_seed(0)
    args = dataclasses.replace(TS.stage_args(TS.Args(history=0), "student"), ent_coef=0.0, update_epochs=10,
                               num_minibatches=2, desired_kl=1e9)
    actor, critic = TS.Actor(157, 0, init_std=0.4), TS.Critic(157, 0)
    learner = TS.PPOUpdate(actor, critic, dataclasses.replace(args, learning_rate=1e-3), torch.device("cpu"))
    n = 64
    obs = torch.randn(n, 157)
    with torch.no_grad():
        mu0 = actor(obs)
    batch = {"obs": obs, "critic_obs": torch.randn(n, 157 + 132), "actions": mu0.clone(),
             "logprobs": torch.distributions.Normal(mu0, 0.4).log_prob(mu0).sum(-1), "mu": mu0,
             "sigma": torch.full((n, 29), 0.4),
             "advantages": torch.zeros(n), "returns": torch.zeros(n), "values": torch.zeros(n),
             "teacher_mu": torch.full((n, 29), 0.5), "teacher_sigma": torch.full((n, 29), 0.2)}
    def kl_now():
        with torch.no_grad():
            kl = TS.diag_gaussian_kl(actor(obs), actor.log_std.exp(), batch["teacher_mu"], batch["teacher_sigma"])
            return float(kl.mean())
    before = kl_now()
    stats = learner(TS.Batch.stack(batch), kl_coef=1.0)
    assert "loss/teacher_kl" in stats and stats["loss/teacher_kl"] > 0
    assert kl_now() < 0.5 * before
    nb = {k: v for k, v in batch.items() if not k.startswith("teacher")}
    stats2 = learner(TS.Batch.stack(nb))
    assert "loss/teacher_kl" not in stats2


# ------------------------------------------------------------------------------------------------ teacher checkpoints
def _teacher_payload(args, seed=0):
    torch.manual_seed(seed)
    lay = TS.teacher_layout(args.ref_vel, args.history, args.teacher_future)
    t = TS.TeacherActor(lay["block_dim"], args.history, lay["command_dim"], args.teacher_future, init_std=0.7)
    t.normalizer.update(3.0 * torch.randn(50, lay["teacher_obs_dim"]) + 1.0)
    return t, {"format": TS.TEACHER_FORMAT, "iteration": 3, "env_steps": 96, "config": dataclasses.asdict(args),
               "actor": t.state_dict(), "critic": {}, "optimizer": {}, "meta": TS.teacher_meta(args)}


@pytest.mark.parametrize("over", [{}, {"history": 0, "teacher_future": 0}, {"ref_vel": False, "teacher_future": 5}])
def test_teacher_checkpoint_round_trip(tmp_path, over):
    args = TS.Args(**over)
    t, payload = _teacher_payload(args)
    path = tmp_path / "checkpoint.pt"
    TS.save_checkpoint(path, payload)
    assert not (tmp_path / "checkpoint.pt.tmp").exists()
    loaded, meta = TS.load_teacher(str(path), args, "cpu")
    assert meta == TS.teacher_meta(args)
    assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
    x = torch.randn(7, meta["teacher_obs_dim"])
    assert torch.equal(t(x), loaded(x))
    assert torch.equal(t.log_std, loaded.log_std)
    for k, v in t.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


@pytest.mark.parametrize("change,student_over,needle", [
    ({"joint_names": list(reversed(TS.JOINT_NAMES))}, {}, "joint_names"),
    ({"control_dt": 0.01}, {}, "control_dt"),
    ({"physics_dt": 0.002}, {}, "physics_dt"),
    ({}, {"ref_vel": False}, "command layout"),
    ({"command_dim": 35}, {}, "command layout"),
    ({}, {"residual": False}, "residual"),
    ({}, {"actuation": "stiff"}, "actuation"),
    ({}, {"history": 4}, "history"),
])
def test_mismatched_teacher_refused(tmp_path, change, student_over, needle):
    _, payload = _teacher_payload(TS.Args())
    payload["meta"] = {**payload["meta"], **change}
    path = tmp_path / "teacher.pt"
    TS.save_checkpoint(path, payload)
    with pytest.raises(SystemExit) as e:
        TS.load_teacher(str(path), TS.Args(**student_over), "cpu")
    msg = str(e.value)
    assert msg.startswith(f"error: {path}: ") and needle in msg, msg


def test_non_teacher_checkpoint_refused(tmp_path):
    path = tmp_path / "student.pt"
    torch.save({"format": "yahmp-1", "meta": TS.checkpoint_meta(TS.Args()), "actor": {}}, path)
    with pytest.raises(SystemExit, match=f"error: {path}: not a teacher checkpoint"):
        TS.load_teacher(str(path), TS.Args(), "cpu")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(SystemExit, match="error: .*junk.pt: cannot load"):
        TS.load_teacher(str(tmp_path / "junk.pt"), TS.Args(), "cpu")
    with pytest.raises(SystemExit, match="--stage student needs --teacher"):
        TS.validate(TS.Args(stage="student"))


# ------------------------------------------------------------------------------------------------ end to end
PPO_CHECKPOINT_KEYS = {"format", "iteration", "env_steps", "reason", "wall_time_s", "config", "actor", "critic",
                       "optimizer", "meta", "lr", "sampler", "rng"}


def test_short_run_both_stages(motions, tmp_path, capsys):
    """--stage both on CPU: a teacher checkpoint, then a student checkpoint in yahmp_ppo.py's format that
    yahmp_eval.py loads; tensorboard events per stage; the student's console line shows the KL term and lambda;
    --resume continues the student; a mismatched teacher is refused by --stage student."""
    run = tmp_path / "run"
    TS.main(small(TS.Args, motions, stage="both", run_dir=str(run), iterations=2))
    out = capsys.readouterr().out
    t_ck = torch.load(run / "teacher" / "checkpoint.pt", map_location="cpu", weights_only=False)
    s_ck = torch.load(run / "student" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert t_ck["format"] == TS.TEACHER_FORMAT and t_ck["iteration"] == 2
    assert t_ck["meta"]["teacher_obs_dim"] == 157 + 132 + 1570 + 768
    assert set(s_ck) == PPO_CHECKPOINT_KEYS and s_ck["format"] == "yahmp-1" and s_ck["iteration"] == 2
    assert t_ck["reason"] == s_ck["reason"] == "end" and t_ck["wall_time_s"] > 0 and s_ck["wall_time_s"] > 0
    assert s_ck["meta"] == P.checkpoint_meta(P.Args())
    assert s_ck["config"]["learning_rate"] == 3e-4 and s_ck["config"]["init_std"] == 0.4
    assert s_ck["config"]["teacher"] == str(run / "teacher" / "checkpoint.pt")
    assert set(P.Args.__dataclass_fields__) - PPO_ONLY_FLAGS <= set(s_ck["config"])  # yahmp_ppo.py --resume finds every field
    assert torch.allclose(s_ck["actor"]["log_std"].exp(), torch.full((29,), 0.4), atol=0.05)
    for st in ("teacher", "student"):
        assert list((run / st).glob("events.out.tfevents.*")) and (run / st / "clip_stats.csv").exists()
    assert "[student]" in out and "tkl " in out and "lam 0.100" in out and "lam 0.070" in out
    try:
        import yahmp_eval as E
    except Exception:  # noqa: BLE001
        E = None
    if E is not None and hasattr(E, "TorchPolicy"):
        pol = E.TorchPolicy(str(run / "student" / "checkpoint.pt"))
        a = pol(np.zeros((2, pol.meta["obs_dim"]), np.float32))
        assert a.shape == (2, 29) and np.isfinite(a).all()
    try:
        import yahmp_deploy as D
    except Exception:  # noqa: BLE001
        D = None
    if D is not None and hasattr(D, "Policy"):
        model = mujoco.MjModel.from_xml_path(str(TS.SCENE_XML))
        pol = D.Policy(D.Args(ckpt=str(run / "student" / "checkpoint.pt")), model)
        assert pol(np.zeros(pol.meta["obs_dim"], np.float32)).shape == (29,)
    # the teacher-student file's --export-onnx takes the student checkpoint as yahmp_ppo.py's does
    onnx_path = TS.export_onnx(str(run / "student" / "checkpoint.pt"))
    assert onnx_path.exists()
    # the student continues from its checkpoint (teacher named in its config)
    TS.main(small(TS.Args, motions, resume=str(run / "student" / "checkpoint.pt"), iterations=3))
    s2 = torch.load(run / "student" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert s2["iteration"] == 3 and s2["format"] == "yahmp-1"
    # a student whose command layout differs from the teacher's is refused with a clear message
    with pytest.raises(SystemExit, match=r"error: .*teacher.*command layout"):
        TS.main(small(TS.Args, motions, stage="student", ref_vel=False, teacher=str(run / "teacher" / "checkpoint.pt"),
                      run_dir=str(tmp_path / "run2")))


# ------------------------------------------------------------------------------------------------ the copy
SHARED = ["TrackingEnv", "MujocoWorlds", "MotionLibrary", "AdaptiveSampler", "load_clip", "resolve_motion_paths",
          "Normalizer", "HistoryEncoder", "mlp", "Actor", "Critic", "compute_gae", "checkpoint_meta", "save_checkpoint",
          "replace_atomic", "write_atomic", "prepare_run_dir",
          "export_onnx", "load_model", "actuation_profile", "obs_layout", "seed_everything", "rng_state",
          "set_rng_state", "ppo_loss", "physics_backend", "FutureEncoder", "future_commands", "parse_hand_force_stages",
          "hand_force_range", "StopSignals", "RunGuard", "resume_command", "resume_target",
          "check_rank_split", "Batch", "capture_graph", "GraphedCall", "rollout_policy",
          "conv1d_time_major", "temporal_conv_net", "console_line", "check_range", "resume_flags",
          "check_writable",
          "import_wandb", "validate_watch", "RunLog", "render_frames", "_offscreen_gl", "VideoRecorder"]


PPO_ONLY_FLAGS = {"benchmark_envs", "benchmark_compare"}  # the benchmark sweep is yahmp_ppo.py's (one process)


def test_copied_code_is_yahmp_ppo_verbatim():
    """Environment, reward, sampling, randomization, networks, GAE and checkpoint code are yahmp_ppo.py's, verbatim
    (a change to yahmp_ppo.py must be copied here: regenerate the copy), and every yahmp_ppo.py flag exists here
    with the same default."""
    import inspect
    for name in SHARED + [k for k in P.REWARDS]:
        if not hasattr(P, name):
            continue
        assert inspect.getsource(getattr(P, name)) == inspect.getsource(getattr(TS, name)), name
    for k in ["JOINT_NAMES", "TRACKED_BODIES", "EVAL_BODIES", "PHYSICS_DT", "DECIMATION", "PRIVILEGED_DIM",
              "FUTURE_SPACING", "PER_CLIP_SCALARS", "NONFINITE_STOP", "WANDB_PIN", "VIDEO_S", "VIDEO_STRIDE",
              "WATCH_FLAGS"]:
        assert getattr(P, k) == getattr(TS, k), k
    table = lambda mod: {k: (fn.__name__, w, s) for k, (fn, w, s) in mod.REWARDS.items()}  # noqa: E731
    assert table(P) == table(TS)
    assert np.array_equal(P.DEFAULT_JOINT_POS, TS.DEFAULT_JOINT_POS)
    p_fields = {f.name: f.default for f in dataclasses.fields(P.Args)}
    t_fields = {f.name: f.default for f in dataclasses.fields(TS.Args)}
    for k, v in p_fields.items():
        if k in PPO_ONLY_FLAGS:
            assert k not in t_fields, k
            continue
        assert k in t_fields and t_fields[k] == v, k


def test_student_with_zero_lambda_is_yahmp_ppo(motions, tmp_path):
    """With lambda = 0 the student stage IS yahmp_ppo.py with the teacher-student hyper-parameters: same seed, same
    flags -> bit-identical actor, critic, optimizer and sampler after a short CPU run."""
    args = TS.Args()
    _, payload = _teacher_payload(args)
    tpath = tmp_path / "teacher.pt"
    TS.save_checkpoint(tpath, payload)
    common = dict(seed=3, iterations=2)
    P.main(small(P.Args, motions, run_dir=str(tmp_path / "ppo"), learning_rate=3e-4, desired_kl=0.008, init_std=0.4,
                 **common))
    TS.main(small(TS.Args, motions, stage="student", teacher=str(tpath), kl_coef_start=0.0, kl_coef_end=0.0,
                  run_dir=str(tmp_path / "ts"), **common))
    a = torch.load(tmp_path / "ppo" / "checkpoint.pt", map_location="cpu", weights_only=False)
    b = torch.load(tmp_path / "ts" / "student" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert set(a) == set(b) and a["meta"] == b["meta"] and a["lr"] == b["lr"]
    assert (a["iteration"], a["env_steps"]) == (b["iteration"], b["env_steps"])
    for part in ("actor", "critic"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    for k, v in a["sampler"].items():
        assert torch.equal(v, b["sampler"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert torch.equal(sa["exp_avg"], sb["exp_avg"]) and torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])


def _marked_lines(lines: list[str], what: str) -> set[int]:
    """Indices of the lines inside `# TEACHER-STUDENT` ... `# end TEACHER-STUDENT` blocks (markers included)."""
    marked, inside = set(), False
    for i, ln in enumerate(lines):
        if ln.strip().startswith("# TEACHER-STUDENT"):
            assert not inside, f"{what}: nested TEACHER-STUDENT block at line {i}"
            inside = True
        if inside:
            marked.add(i)
        if ln.strip().startswith("# end TEACHER-STUDENT"):
            assert inside, f"{what}: `# end TEACHER-STUDENT` without a block at line {i}"
            inside = False
    assert not inside, f"{what}: unclosed TEACHER-STUDENT block"
    return marked


def assert_differs_only_in_marked_blocks(ppo: list[str], ts: list[str], what: str):
    """Every line where the teacher-student copy differs from yahmp_ppo.py lies in a marked block; a yahmp_ppo.py
    line missing from the copy must be replaced by a marked block right there. So a change to yahmp_ppo.py that
    is not copied fails, and `grep -n TEACHER-STUDENT` lists the whole difference."""
    marked = _marked_lines(ts, what)
    sm = difflib.SequenceMatcher(a=ppo, b=ts, autojunk=False)
    for tag, i1, i2, j1, j2 in sm.get_opcodes():
        if tag == "equal":
            continue
        unmarked = [ts[j] for j in range(j1, j2) if j not in marked]
        assert not unmarked, f"{what}: lines of the copy that differ from yahmp_ppo.py outside a marked block: {unmarked}"
        if j1 == j2:
            assert {j1 - 1, j1} & marked, f"{what}: yahmp_ppo.py lines missing from the copy: {ppo[i1:i2]}"


def _region(src: str, start: str, end: str) -> list[str]:
    a = src.index(start)
    return src[a:src.index(end, a)].splitlines()


def _body(fn) -> list[str]:
    """A function's source after its signature and docstring."""
    lines = inspect.getsource(fn).splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.rstrip().endswith('"""') and i > 0 and '"""' in "".join(lines[:i]))
    return lines[k + 1:]


def test_training_loop_and_ppo_update_are_yahmp_ppo_outside_marked_blocks():
    """The teacher-student trainer's storage, rollout, learning and logging loop (train_stage), its make_agent and
    its ppo_update are yahmp_ppo.py's main loop, make_agent and ppo_update, except inside `# TEACHER-STUDENT` ...
    `# end TEACHER-STUDENT`."""
    p_src, t_src = inspect.getsource(P.train), inspect.getsource(TS.train_stage)
    start, end = "    # ---- rollout policy (a CUDA graph each on GPU) and storage", "    if writer is not None:"
    assert_differs_only_in_marked_blocks(_region(p_src, start, end), _region(t_src, start, end), "training loop")
    assert_differs_only_in_marked_blocks(_body(P.make_agent), _body(TS.make_agent), "make_agent")
    assert_differs_only_in_marked_blocks(_body(P.PPOUpdate), _body(TS.PPOUpdate), "PPOUpdate")
    for name in ["Timer", "Benchmark", "behaviour_statistics", "ppo_loss", "compute_gae", "Batch", "GraphedCall",
                 "rollout_policy", "console_line"]:
        assert inspect.getsource(getattr(P, name)) == inspect.getsource(getattr(TS, name)), name


def test_marked_block_check_catches_an_uncopied_change():
    """The check itself: a line changed in yahmp_ppo.py but not in the copy fails, as does a missing line."""
    ppo = ["a", "b", "c"]
    assert_differs_only_in_marked_blocks(ppo, ["a", "# TEACHER-STUDENT", "x", "# end TEACHER-STUDENT", "c"], "ok")
    with pytest.raises(AssertionError, match="outside a marked block"):
        assert_differs_only_in_marked_blocks(ppo, ["a", "B", "c"], "changed")
    with pytest.raises(AssertionError, match="missing from the copy"):
        assert_differs_only_in_marked_blocks(ppo, ["a", "c"], "missing")
