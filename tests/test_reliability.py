"""Bad input and lost output, across the five scripts: every case gets a one-line `error: <file>: <problem>` (a
SystemExit, EvalError or ClipError, never a deep traceback), nothing is overwritten without --overwrite, outputs are
written atomically, and a clip, checkpoint or ONNX file that would give a silently wrong result is refused or
repaired with a warning. Plus the LowState CRC check of yahmp_deploy.py against the Unitree SDK's struct layout."""
import dataclasses
import json
import struct
import threading
import types
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

import yahmp_deploy as D
import yahmp_eval as E
import yahmp_motions as ym
import yahmp_ppo as P
import yahmp_teacher_student as TS
from measure_watchdog import FakeRosRobot
from test_deploy import _controller, _state, make_checkpoint, synthetic_clip

ROOT = Path(__file__).resolve().parents[1]
UNWRITABLE = "/sys/yahmp_unwritable_test"  # not writable even for root (sysfs), on any Linux machine
BODY_NAMES = [mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml")).body(b).name for b in range(1, 31)]
AXES = {"nominal": {}, "no-ref-vel": {"ref_vel": False}, "history-0": {"history": 0}, "history-20": {"history": 20},
        "no-residual": {"residual": False}, "stiff": {"actuation": "stiff"}, "hand-force": {"hand_force": True}}


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("clips")
    synthetic_clip(d / "a.npz", n=40)
    return d


SMALL = dict(num_envs=2, num_steps=4, num_minibatches=2, update_epochs=1, device="cpu", iterations=1)


def small(cls, motions, **kw):
    return cls(**{**SMALL, "motions": str(motions), **kw})


def fake_checkpoint(path: Path, mod=P, fmt="yahmp-1", **config) -> Path:
    """A checkpoint with the format, config (small()'s, as a resume with the same flags) and meta a resume reads first
    (no weights: every refusal tested here must come before they are loaded)."""
    args = mod.Args(**{**SMALL, **config})
    meta = mod.checkpoint_meta(args) if fmt == "yahmp-1" else TS.teacher_meta(args)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": fmt, "iteration": 1, "env_steps": 8, "config": dataclasses.asdict(args), "meta": meta}, path)
    return path


def policy_checkpoint(path: Path, axis: dict, seed=0) -> Path:
    """A yahmp_ppo.py checkpoint of one design axis (random actor weights, the script's own meta)."""
    torch.manual_seed(seed)
    args = P.Args(**axis)
    meta = P.checkpoint_meta(args)
    actor = P.Actor(meta["block_dim"], meta["history"])
    torch.save({"format": "yahmp-1", "iteration": 0, "env_steps": 0, "config": dataclasses.asdict(args),
                "actor": actor.state_dict(), "critic": {}, "optimizer": {}, "meta": meta}, path)
    return path


def edited_clip(src: Path, dst: Path, **arrays) -> Path:
    z = dict(np.load(src))
    z.update(arrays)
    np.savez(dst, **z)
    return dst


# ================================================================================================ data loss
@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_resume_into_another_run_dir_is_refused(mod, clip_dir, tmp_path):
    """--resume A --run-dir B wrote into B (args.overwrite forced on): B keeps its files unless --overwrite."""
    if mod is P:
        ck, other = fake_checkpoint(tmp_path / "A" / "checkpoint.pt", P, motions=str(clip_dir)), tmp_path / "B"
    else:  # <run-dir>/teacher/checkpoint.pt
        ck = fake_checkpoint(tmp_path / "A" / "teacher" / "checkpoint.pt", TS, "yahmp-teacher-1",
                             motions=str(clip_dir), stage="teacher")
        other = tmp_path / "B" / "teacher"
    other.mkdir(parents=True)
    (other / "checkpoint.pt").write_bytes(b"run B's checkpoint")
    with pytest.raises(SystemExit, match=r"error: .*B.* exists; pass --overwrite"):
        mod.main(small(mod.Args, clip_dir, resume=str(ck), run_dir=str(tmp_path / "B")))
    assert (other / "checkpoint.pt").read_bytes() == b"run B's checkpoint"


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_failed_start_leaves_no_run_dir(mod, tmp_path):
    """Bad motions: the error, and no run folder (config.json was written first, then the retry was refused)."""
    bad = tmp_path / "bad"
    bad.mkdir()
    np.savez(bad / "x.npz", fps=np.float32(50.0))
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match=r"error: .*x\.npz: missing keys"):
        mod.main(small(mod.Args, bad, run_dir=str(run), **({"stage": "teacher"} if mod is TS else {})))
    assert not run.exists()


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_unwritable_run_dir_and_negative_iterations(mod, clip_dir, tmp_path):
    with pytest.raises(SystemExit, match=f"error: --run-dir {UNWRITABLE}/run: cannot write the run directory"):
        mod.main(small(mod.Args, clip_dir, run_dir=f"{UNWRITABLE}/run"))
    with pytest.raises(SystemExit, match=r"error: --iterations -1: must be >= 1"):
        mod.main(small(mod.Args, clip_dir, run_dir=str(tmp_path / "r"), iterations=-1))
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_resume_refuses_a_design_flag_that_differs(mod, clip_dir, tmp_path):
    """--history 20 --actuation stiff on a --history 0 run was silently ignored."""
    fmt = "yahmp-1" if mod is P else "yahmp-teacher-1"
    extra = {} if mod is P else {"stage": "teacher"}
    ck = fake_checkpoint(tmp_path / "A" / "teacher" / "checkpoint.pt", mod, fmt, motions=str(clip_dir), history=0,
                         **extra)
    with pytest.raises(SystemExit, match=r"--history 20 differs from the checkpoint's 0"):
        mod.main(small(mod.Args, clip_dir, resume=str(ck), history=20))
    with pytest.raises(SystemExit, match=r"--actuation stiff differs from the checkpoint's mechanics"):
        mod.main(small(mod.Args, clip_dir, resume=str(ck), actuation="stiff"))


def test_checkpoint_writes_are_atomic_and_onnx_is_not_overwritten(clip_dir, tmp_path):
    """A stale checkpoint.pt.tmp of a killed run is removed; config.json is whole JSON; no temporary file is left;
    --export-onnx refuses to replace an existing .onnx without --overwrite (and then replaces it atomically)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt.tmp").write_bytes(b"half a checkpoint")
    P.main(small(P.Args, clip_dir, run_dir=str(run), overwrite=True))
    assert not (run / "checkpoint.pt.tmp").exists() and not list(run.glob(".*.tmp"))
    assert json.loads((run / "config.json").read_text())["num_envs"] == 2
    assert P.read_checkpoint(str(run / "checkpoint.pt"))["iteration"] == 1
    onnx_path = P.export_onnx(str(run / "checkpoint.pt"))
    with pytest.raises(SystemExit, match=r"\.onnx exists; pass --overwrite"):
        P.main(P.Args(export_onnx=str(run / "checkpoint.pt")))
    onnx_path.write_bytes(b"user file")
    P.main(P.Args(export_onnx=str(run / "checkpoint.pt"), overwrite=True))
    assert onnx_path.read_bytes()[:8] != b"user fil" and not list(run.glob(".*.tmp"))


# ================================================================================================ clips
def test_clip_arrays_that_disagree_in_shape(clip_dir, tmp_path):
    """28 joint columns with 29 joint_names: a traceback (or a wrong library) before; one line now, everywhere."""
    src = clip_dir / "a.npz"
    jp = np.load(src)["joint_pos"]
    bad = edited_clip(src, tmp_path / "j28.npz", joint_pos=jp[:, :28])
    msg = r"j28\.npz: joint_pos has shape \(40, 28\), expected \(40, 29\)"
    for load in (lambda: P.load_clip(bad, BODY_NAMES), lambda: TS.load_clip(bad, BODY_NAMES),
                 lambda: D.load_clip(bad, D.mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml")))):
        with pytest.raises(SystemExit, match=msg):
            load()
    with pytest.raises(E.EvalError, match=msg):
        E.load_clip(bad, BODY_NAMES)
    bq = np.load(src)["body_quat_w"]
    bad = edited_clip(src, tmp_path / "q3.npz", body_quat_w=bq[..., :3])
    with pytest.raises(SystemExit, match=r"body_quat_w has shape \(40, 30, 3\), expected \(40, 30, 4\)"):
        P.load_clip(bad, BODY_NAMES)


def test_zero_and_non_unit_quaternions(clip_dir, tmp_path, capsys):
    """A zero quaternion is refused naming file and frame; a non-unit one is normalised with a warning (it
    changed the command's v_xy from -0.076 to -0.23 before: the command must equal the unit clip's)."""
    src = clip_dir / "a.npz"
    model = D.mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml"))
    bq = np.load(src)["body_quat_w"]
    zero = bq.copy()
    zero[3, 0] = 0.0
    bad = edited_clip(src, tmp_path / "zero.npz", body_quat_w=zero)
    msg = r"zero\.npz: body_quat_w (of the pelvis )?is zero at frame 3"
    for load in (lambda: P.load_clip(bad, BODY_NAMES), lambda: D.load_clip(bad, model)):
        with pytest.raises(SystemExit, match=msg):
            load()
    with pytest.raises(E.EvalError, match=msg):
        E.load_clip(bad, BODY_NAMES)
    ym.write_clip(tmp_path / "zero_ym.npz", {**dict(np.load(bad)), "source": np.array("t")})
    with pytest.raises(ym.ClipError, match="body_quat_w is zero at frame 3"):
        ym.load_clip(tmp_path / "zero_ym.npz")

    scaled = bq * 2.0
    two = edited_clip(src, tmp_path / "two.npz", body_quat_w=scaled)
    capsys.readouterr()
    np.testing.assert_allclose(P.load_clip(two, BODY_NAMES)["body_quat_w"], bq, atol=1e-6)
    np.testing.assert_allclose(D.load_clip(two, model)["root_quat"], bq[:, 0], atol=1e-6)
    c_unit, c_two = E.load_clip(src, BODY_NAMES), E.load_clip(two, BODY_NAMES)
    np.testing.assert_allclose(E.motion_command(c_two), E.motion_command(c_unit), atol=1e-5)
    ym.write_clip(tmp_path / "two_ym.npz", {**dict(np.load(two)), "source": np.array("t")})
    np.testing.assert_allclose(ym.load_clip(tmp_path / "two_ym.npz")["body_quat_w"], bq, atol=1e-6)
    out = capsys.readouterr()
    assert (out.out + out.err).count("is not unit (norm 2") >= 4 and "normalised" in out.out + out.err


def test_one_frame_clip(clip_dir, tmp_path):
    """convert wrote a 0 s clip (exit 0), info did not flag it, eval printed 0/0 (nan%)."""
    src = tmp_path / "one.npz"
    np.savez(src, fps=np.float64(30.0), root_pos=np.array([[0.0, 0.0, 0.79]]), root_quat=np.array([[1.0, 0, 0, 0]]),
             dof_pos=D.DEFAULT_JOINT_POS[None].astype(np.float64), source=np.array("one frame"))
    assert ym.main(["convert", str(src), "--out", str(tmp_path / "o"), "--workers", "1"]) == 2
    assert not list(tmp_path.glob("o/**/*.npz"))
    rows = ym.info([src])
    assert any("1 frame(s)" in p for p in rows[0]["problems"]), rows
    z = np.load(clip_dir / "a.npz")
    one = edited_clip(clip_dir / "a.npz", tmp_path / "e1.npz",
                      **{k: z[k][:1] for k in z.files if k.endswith(("_pos", "_vel", "_w"))})
    with pytest.raises(E.EvalError, match=r"e1\.npz: 1 frame\(s\): a clip needs at least 2"):
        E.load_clip(one, BODY_NAMES)


def test_unwritable_outputs_of_convert_and_split(clip_dir, tmp_path, capsys):
    assert ym.main(["convert", str(clip_dir / "a.npz"), "--out", f"{UNWRITABLE}/o", "--workers", "1"]) == 2
    assert "cannot write the output folder" in capsys.readouterr().err
    lib = tmp_path / "lib"
    lib.mkdir()
    for i in range(3):
        (lib / f"c{i}.npz").write_bytes((clip_dir / "a.npz").read_bytes())
    assert ym.main(["split", str(lib), "--out", f"{UNWRITABLE}/s"]) == 2
    assert "cannot write the output folder" in capsys.readouterr().err


# ================================================================================================ policies
def test_every_design_axis_evaluates_and_deploys(clip_dir, tmp_path):
    """One yahmp_ppo.py checkpoint per design axis, and its --export-onnx file: yahmp_eval.py evaluates all of
    them (it refused --history 0 and the --no-residual ONNX), yahmp_deploy.py --sim runs each."""
    ckpts, onnxs = [], []
    for i, (name, axis) in enumerate(AXES.items()):
        ck = policy_checkpoint(tmp_path / f"{name}.pt", axis, seed=i)
        ckpts.append(str(ck))
        onnxs.append(str(P.export_onnx(str(ck))))
    names = ",".join([f"{n}" for n in AXES] + [f"{n}-onnx" for n in AXES])
    s = E.main(E.Args(ckpt=ckpts, onnx=onnxs, names=names, motions=str(clip_dir), sim="mujoco", num_procs=1,
                      out=str(tmp_path / "eval"), no_plots=True))
    for n in names.split(","):
        assert s["results"][n]["valid"] == 1, n
    for n in AXES:  # the ONNX file gives the checkpoint's rollout
        assert s["results"][n]["completion_mean"] == pytest.approx(s["results"][n + "-onnx"]["completion_mean"],
                                                                   abs=0.1), n
    for path in ckpts + onnxs:
        kind = "onnx" if path.endswith(".onnx") else "ckpt"
        stats = D.main(D.Args(**{kind: path}, motion=(str(clip_dir / "a.npz"),), sim=True, autostart=True,
                              realtime=False, pre_damping_s=0.04, approach_s=0.04, duration=0.1, exit_damping_s=0.02,
                              max_tilt_deg=180, limit_margin=10))
        assert stats["policy_steps"] >= 4 and stats["exit_reason"] == "--duration reached", path


def test_bad_onnx_files(tmp_path):
    """Random bytes, a missing file and an ONNX model without YAHMP metadata: one line each, eval and deploy."""
    pytest.importorskip("onnxruntime")
    rnd = tmp_path / "random.onnx"
    rnd.write_bytes(np.random.default_rng(0).bytes(4096))
    foreign = tmp_path / "foreign.onnx"
    torch.onnx.export(torch.nn.Linear(3, 2), (torch.zeros(1, 3),), str(foreign), input_names=["x"], dynamo=False)
    model = D.mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml"))
    cases = [(rnd, "not a readable ONNX model"), (tmp_path / "missing.onnx", "not a readable ONNX model"),
             (foreign, "not a YAHMP policy")]
    for path, msg in cases:
        with pytest.raises(E.EvalError, match=f"{path.name}: {msg}"):
            E.OnnxPolicy(str(path))
        with pytest.raises(SystemExit, match=f"error: .*{path.name}: {msg}"):
            D.Policy(D.Args(onnx=str(path)), model)


def test_checkpoint_meta_that_disagrees_with_its_weights(tmp_path):
    """meta says history 10, the actor was saved with history 0: load_state_dict was unguarded in eval, deploy and
    --export-onnx."""
    ck = policy_checkpoint(tmp_path / "h0.pt", {"history": 0})
    payload = torch.load(ck, weights_only=False)
    payload["meta"] = P.checkpoint_meta(P.Args())
    torch.save(payload, ck)
    msg = r"h0\.pt: the actor weights do not match the meta \(history 10, block_dim 157\)"
    with pytest.raises(E.EvalError, match=msg):
        E.TorchPolicy(str(ck))
    model = D.mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml"))
    with pytest.raises(SystemExit, match=msg):
        D.Policy(D.Args(ckpt=str(ck)), model)
    with pytest.raises(SystemExit, match=msg):
        P.main(P.Args(export_onnx=str(ck)))
    assert not (tmp_path / "h0.onnx").exists()


# ================================================================================================ eval outputs
def test_eval_out_is_atomic_and_not_overwritten(clip_dir, tmp_path):
    ck = str(make_checkpoint(tmp_path / "r.pt"))
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = dict(ckpt=[ck], motions=str(clip_dir), sim="mujoco", num_procs=1, out=str(out), no_plots=True)
    with pytest.raises(E.EvalError, match=r"out exists; pass --overwrite"):
        E.main(E.Args(**args))
    assert (out / "notes.txt").read_text() == "mine"
    E.main(E.Args(**args, overwrite=True))
    assert (out / "summary.json").exists() and not (out / "notes.txt").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # no staging folder left
    with pytest.raises(E.EvalError, match=f"{UNWRITABLE}/out: cannot write the output folder"):
        E.main(E.Args(**dict(args, out=f"{UNWRITABLE}/out")))


# ================================================================================================ deploy
def deploy_args(ckpt, clip, **kw):
    return D.Args(**{**dict(ckpt=str(ckpt), motion=(str(clip),), autostart=True, pre_damping_s=0.1, approach_s=0.1,
                            max_tilt_deg=180, limit_margin=10, exit_damping_s=0.1, wait_timeout_s=5.0,
                            rt_priority=0), **kw})


def test_deploy_log_unwritable_fails_before_the_robot_moves(clip_dir, tmp_path):
    robot = FakeRosRobot(clip_dir / "a.npz")
    with pytest.raises(SystemExit, match=f"error: --log {UNWRITABLE}/run.npz: cannot write the log"):
        D.main(deploy_args(make_checkpoint(tmp_path / "r.pt"), clip_dir / "a.npz", log=f"{UNWRITABLE}/run.npz"),
               robot=robot)
    robot.close()
    assert robot.writes == []


def test_deploy_log_is_written_atomically(clip_dir, tmp_path):
    robot = FakeRosRobot(clip_dir / "a.npz", stop_at=0.6)
    log = tmp_path / "logs" / "run"  # a new folder; np.savez's .npz suffix
    D.main(deploy_args(make_checkpoint(tmp_path / "r.pt"), clip_dir / "a.npz", log=str(log)), robot=robot)
    d = np.load(str(log) + ".npz")
    assert "stale" in json.loads(str(d["events"]))[-1]["reason"]
    assert not list(log.parent.glob(".*.tmp"))


def test_deploy_loop_collects_garbage_without_scanning_the_startup_heap(clip_dir, tmp_path):
    """The control loop runs with the start-up objects frozen (GcPauses): a full garbage collection forced at the
    10th read scans only what was made since, well under the 100 ms stale bound (measured: 0.02 ms); without the
    freeze it scans this whole test process (torch, mujoco, pytest: 77 ms). The stats report the longest."""
    import gc

    class CollectingRobot(FakeRosRobot):
        reads = 0

        def read(self):
            self.reads += 1
            if self.reads == 10:
                gc.collect()
            return super().read()
    robot = CollectingRobot(clip_dir / "a.npz", stop_at=0.6)
    stats = D.main(deploy_args(make_checkpoint(tmp_path / "r.pt"), clip_dir / "a.npz"), robot=robot)
    robot.close()
    assert robot.reads > 10 and 0 < stats["gc_max_ms"] < 20, stats["gc_max_ms"]
    assert not gc.get_freeze_count()  # unfrozen after the loop


def _sdk_crc32(words) -> int:
    """unitree_sdk2_python's pure-Python __Crc32 (word loop, MSB first), transcribed as an independent reference."""
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for current in words:
        bit = 1 << 31
        for _ in range(32):
            crc = ((crc << 1) & 0xFFFFFFFF) ^ poly if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
            if current & bit:
                crc ^= poly
            bit >>= 1
    return crc


def hand_built_lowstate(seed=0):
    """A unitree_hg LowState with every field set (the rclpy message's attribute names)."""
    rng = np.random.default_rng(seed)
    ns = types.SimpleNamespace
    motors = [ns(mode=int(i % 2), q=float(rng.normal()), dq=float(rng.normal()), ddq=float(rng.normal()),
                 tau_est=float(rng.normal()), temperature=[int(30 + i), int(31 + i)], vol=float(24 + i / 10),
                 sensor=[int(i), int(2 * i)], motorstate=int(i * 3), reserve=[1, 2, 3, int(i)]) for i in range(35)]
    imu = ns(quaternion=[1.0, 0.01, -0.02, 0.03], gyroscope=[0.1, -0.2, 0.3], accelerometer=[0.0, 0.1, 9.8],
             rpy=[0.01, 0.02, 0.03], temperature=41)
    return ns(version=[3, 4], mode_pr=0, mode_machine=5, tick=123456, imu_state=imu, motor_state=motors,
              wireless_remote=[int(x) for x in rng.integers(0, 256, 40)], reserve=[0, 0, 0, 7], crc=0)


def test_lowstate_layout_and_crc_are_the_sdks(tmp_path):
    """The C layout of LowState_ (unitree_sdk2_python __packFmtHGLowState, 2092 bytes) and its CRC (crc32_core over
    the first 522 words, as unitree_sdk2's G1 examples check it), by hand from a hand-built message."""
    assert D.crc32_mpeg2(b"123456789") == 0x0376E6E7  # CRC-32/MPEG-2 catalogue check value
    msg = hand_built_lowstate()
    vals = list(msg.version) + [msg.mode_pr, msg.mode_machine, msg.tick]
    i = msg.imu_state
    vals += list(i.quaternion) + list(i.gyroscope) + list(i.accelerometer) + list(i.rpy) + [i.temperature]
    for m in msg.motor_state:
        vals += [m.mode, m.q, m.dq, m.ddq, m.tau_est, *m.temperature, m.vol, *m.sensor, m.motorstate, *m.reserve]
    vals += list(msg.wireless_remote) + list(msg.reserve) + [msg.crc]
    packed = struct.pack("<2I2B2xI" + "13fh2x" + "B3x4f2hf7I" * 35 + "40B5I", *vals)
    raw = D.lowstate_raw(msg)
    assert len(packed) == 2092 and raw.tobytes() == packed
    words = struct.unpack("<523I", packed)[:522]
    crc = D.lowstate_crc(raw)
    assert crc == _sdk_crc32(words) == D.crc32_core(np.array(words, np.uint32))
    for n in (1, 3, 250):  # the vectorised CRC is the word loop at other lengths too
        w = np.random.default_rng(n).integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32)
        assert D.crc32_core_fast(w) == _sdk_crc32(w.tolist())
    msg.motor_state[7].q += 1e-3  # one changed field: another CRC
    assert D.lowstate_crc(D.lowstate_raw(msg)) != crc


def test_bad_crc_is_dropped_counted_and_a_run_of_them_damps(clip_dir, tmp_path):
    """RosRobot's callback drops a LowState whose CRC is wrong (the state is not refreshed) and counts it; in the
    loop, --bad-crc-limit in a row -> damping, and the count is in the stats."""
    r = D.RosRobot.__new__(D.RosRobot)
    r._latest, r._lock, r.n_states, r.check_crc, r.n_bad_crc, r.bad_crc_run = None, threading.Lock(), 0, True, 0, 0
    good = hand_built_lowstate()
    good.crc = D.lowstate_crc(D.lowstate_raw(good))
    bad = hand_built_lowstate(seed=1)
    bad.crc = good.crc
    r._on_state(good)
    for _ in range(3):
        r._on_state(bad)
    assert r._latest[1] is good and (r.n_states, r.n_bad_crc, r.bad_crc_run) == (1, 3, 3)
    r._on_state(good)
    assert (r.n_bad_crc, r.bad_crc_run) == (3, 0)

    robot = FakeRosRobot(clip_dir / "a.npz", bad_from=0.6)
    stats = D.main(deploy_args(make_checkpoint(tmp_path / "r.pt"), clip_dir / "a.npz", bad_crc_limit=5,
                               stale_ms=1000.0), robot=robot)  # this process is not real-time: no stale stop here
    robot.close()
    assert "/lowstate messages in a row with a wrong CRC" in stats["exit_reason"], stats["exit_reason"]
    assert stats["bad_crc"] >= 5
    t_damp = next(e["t"] for e in stats["events"] if e["state"] == "damping")
    assert t_damp - (robot.t0 + 0.6) < 0.5  # 5 bad messages (10 ms) and the next tick, well before stale (1 s)


def test_a_gap_in_damp_init_keeps_the_50_hz_grid(clip_dir, tmp_path):
    """A /lowstate gap in damp_init (stale, but under 1 s: the pre-damping restarts) is met at the regular 50 Hz ticks,
    not by ticking at once again and again: that spun the loop (at SCHED_FIFO on the robot, starving the DDS thread
    that brings the next state) and pushed its time grid seconds ahead, so that it then sent nothing for seconds (a
    2-core CI run: one 7.8 s hole, damp_init never left, 14 LowCmd received in 5 s)."""
    robot = FakeRosRobot(clip_dir / "a.npz", gap=(0.2, 0.45), stop_at=1.5)
    args, out = deploy_args(make_checkpoint(tmp_path / "r.pt"), clip_dir / "a.npz", pre_damping_s=0.5), {}
    loop = threading.Thread(target=lambda: out.setdefault("stats", D.main(args, robot=robot)), daemon=True)
    loop.start()
    loop.join(30.0)  # about 1.7 s; a grid run ahead sleeps until it (minutes, hours)
    robot.close()
    assert not loop.is_alive(), f"the loop did not end within 30 s; {len(robot.writes)} commands written"
    stats = out["stats"]
    t = np.array([w[0] for w in robot.writes]) - robot.t0
    in_gap = int(((t >= 0.2) & (t < 0.45)).sum())
    assert in_gap <= 20, (in_gap, stats)  # 12.5 ticks at 50 Hz (the spinning loop: thousands)
    assert np.diff(t).max() < 0.25 and stats["period_ms_max_dev"] < 250, (np.diff(t).max(), stats)
    assert [e["state"] for e in stats["events"]][:3] == ["damp_init", "approach", "hold"], stats["events"]
    assert "stale" in stats["exit_reason"], stats["exit_reason"]


def test_a_gap_in_the_first_states_restarts_pre_damping(tmp_path):
    """damp_init already sends damping: a stale /lowstate there (a DDS start-up gap, seen in the two-process test)
    restarts the pre-damping time instead of ending the run; the approach starts only after --pre-damping-s of fresh
    states; a stream lost for 1 s still ends it."""
    ctl = _controller(tmp_path)  # pre-damping 0.1 s
    ctl.tick(_state(0.0), 0.0)
    assert ctl.mode == "damp_init"
    cmd = ctl.tick(_state(0.0), 0.15)  # 150 ms old
    assert ctl.mode == "damp_init" and np.all(cmd["kp"] == 0)
    ctl.tick(_state(0.2), 0.2)
    assert ctl.mode == "damp_init"  # 0.05 s of fresh states since the restart
    ctl.tick(_state(0.26), 0.26)
    assert ctl.mode == "approach"
    ctl = _controller(tmp_path)
    ctl.tick(_state(0.0), 0.0)
    cmd = ctl.tick(_state(0.0), 1.01)
    assert ctl.mode == "damping" and "stale" in ctl.reason and np.all(cmd["kp"] == 0)
