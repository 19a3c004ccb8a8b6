"""Watching a run (issue #28, CleanRL's --track and --capture-video) in both trainers, on the CPU (C MuJoCo, 8 envs,
8 steps): offline W&B runs whose files hold the tensorboard scalars at the same steps and the config; a resume
continues the same W&B run id and logs no step twice; the videos (world 0 with the reference ghost) have the
expected frame count and are not blank; a missing wandb is a one-line error; W&B and rendering failures (simulated:
no test sends anything over the network) are one warning each and the training goes on; the new flags are
validated; WANDB_DIR is respected; the offscreen GL backend each script chooses renders here. About 3 min on the
2-core machine (most of it software OpenGL: Mesa's llvmpipe, through EGL or OSMesa, draws the robot and its ghost,
~800,000 triangles, in 0.3 to 1 s a frame there)."""
import glob
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import yahmp_eval as E
import yahmp_ppo as P
import yahmp_teacher_student as TS
from conftest import skip_without_gl

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"yahmp_ppo.py": P, "yahmp_teacher_student.py": TS}


def tiny(mod, run_dir, **over):
    """Args of either trainer for a run of seconds: 8 C-MuJoCo worlds, 8 steps, 2 iterations."""
    base = dict(sim="mujoco", device="cpu", num_envs=8, num_steps=8, iterations=2,
                run_dir=None if run_dir is None else str(run_dir))
    if mod is TS:
        base["stage"] = "teacher"
    base.update(over)
    return mod.Args(**base)


def wandb_env(monkeypatch, tmp_path, mode: str):
    """W&B in `mode`, quiet, no API key, its user folders inside tmp_path; wandb's process-wide settings (read once
    per process, as a training process does) start afresh and end with the test."""
    wandb = pytest.importorskip("wandb")
    wandb.teardown()
    monkeypatch.setenv("WANDB_MODE", mode)
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_ERROR_REPORTING", "false")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_DIR", raising=False)  # W&B's files in the run directory (test_wandb_dir sets it)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc key
    for var in ("WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / "wandb-home"))
    return wandb


@pytest.fixture
def wandb_offline(monkeypatch, tmp_path):
    """W&B offline (no network, no account)."""
    yield wandb_env(monkeypatch, tmp_path, "offline")
    __import__("wandb").teardown()


# ------------------------------------------------------------------------------------------------ readers
def wandb_records(path: Path) -> list:
    """The records of a W&B run file (run-<id>.wandb: W&B's header, then LevelDB-log blocks of 32 KiB of chunks:
    crc32 (4), length (2), type (1: full, 2: first, 3: middle, 4: last), data), as wandb's protobuf Records."""
    from wandb.proto import wandb_internal_pb2 as pb
    data = path.read_bytes()
    assert data[:4] == b":W&B", path
    pos, part, out = 7, b"", []
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # block trailer: zero padding
            pos += left
            continue
        n, kind = struct.unpack("<HB", data[pos + 4:pos + 7])
        part += data[pos + 7:pos + 7 + n]
        pos += 7 + n
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(part)
            out.append(rec)
            part = b""
    return out


def wandb_run(run_dir: Path) -> dict:
    """Every offline W&B run file of a run directory (one per process, oldest first): id, name, group, config and
    history {step: {key: value}}."""
    runs = []
    for f in sorted(glob.glob(str(run_dir / "wandb" / "offline-run-*" / "run-*.wandb"))):
        run = {"history": {}, "config": {}}
        for rec in wandb_records(Path(f)):
            kind = rec.WhichOneof("record_type")
            if kind == "run":
                run.update(id=rec.run.run_id, name=rec.run.display_name, group=rec.run.run_group,
                           project=rec.run.project)
                run["config"].update({i.key: json.loads(i.value_json) for i in rec.run.config.update})
            elif kind == "history":
                row = {"/".join(i.nested_key) or i.key: json.loads(i.value_json) for i in rec.history.item}
                run["history"][row.pop("_step")] = row
        runs.append(run)
    return runs


def tb_scalars(run_dir: Path) -> dict:
    """{step: {tag: value}} of the run directory's tensorboard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        for ev in acc.Scalars(tag):
            out.setdefault(ev.step, {})[tag] = ev.value
    return out, acc


def video_frames(path: Path) -> list:
    import imageio.v2 as imageio
    with imageio.get_reader(path) as r:
        return [np.asarray(f) for f in r]


def assert_same_scalars(wb_history: dict, tb: dict, steps: list):
    assert sorted(k for k in wb_history) == steps
    for step in steps:
        row = {k: v for k, v in wb_history[step].items() if not k.startswith(("_", "video/"))}
        assert set(row) == set(tb[step]), step
        for k, v in row.items():  # tensorboard stores float32
            assert v == pytest.approx(tb[step][k], rel=1e-6, abs=1e-6, nan_ok=True), (step, k)


# ------------------------------------------------------------------------------------------------ --track
def test_track_offline_and_resume_ppo(tmp_path, wandb_offline, capsys):
    """yahmp_ppo.py --track --capture-video offline: the W&B run file holds every tensorboard scalar at the same
    steps, the config (every flag) and the video; --resume continues the same run id and logs only new steps;
    videos at --video-every and at the last iteration, with the expected frame counts, not blank."""
    skip_without_gl()
    run = tmp_path / "run"
    P.main(tiny(P, run, track=True, capture_video=True, video_every=2, iterations=2))
    state = json.loads((run / "wandb.json").read_text())
    assert state["step"] == 2
    (first,) = wandb_run(run)
    assert first["id"] == state["id"] and first["name"] == "run" and first["project"] == "yahmp"
    assert {k: v for k, v in first["config"].items() if k != "_wandb"} == json.loads((run / "config.json").read_text())
    tb, acc = tb_scalars(run)
    assert_same_scalars(first["history"], tb, [1, 2])
    assert first["history"][2]["video/world0/_type"] == "video-file"
    assert list(run.glob("wandb/offline-run-*/files/media/videos/video/world0_2_*.mp4"))
    assert [e.step for e in acc.Images("video/world0")] == [2]  # tensorboard: an animated GIF
    out = capsys.readouterr().out
    assert "warning" not in out and f"W&B run {state['id']} (offline: `wandb sync {run / 'wandb'}/offline-run-*`" in out

    P.main(tiny(P, None, resume=str(run), iterations=3, track=True,
                capture_video=True, video_every=2))
    first_again, second = wandb_run(run)
    assert first_again == first and second["id"] == state["id"]
    assert sorted(second["history"]) == [3]  # no step twice
    tb, _ = tb_scalars(run)
    assert_same_scalars(second["history"], tb, [3])
    assert json.loads((run / "wandb.json").read_text()) == {"id": state["id"], "step": 3}

    # iter_2: 16 steps of rollout at 25 frames/s (every 2nd step) = 8 frames; iter_3 (the last, after the resume): 4
    for n, frames in ((2, 8), (3, 4)):
        video = video_frames(run / "videos" / f"iter_{n}.mp4")
        assert len(video) == frames and video[0].shape == (480, 640, 3)
        assert video[0].std() > 10  # not blank: floor, robot, ghost
        moved = (np.abs(video[0].astype(int) - video[-1].astype(int)).max(-1) > 16).sum()
        assert moved > 100, moved  # pixels differ between frames: the robot (or its ghost) moves


def test_wandb_dir(tmp_path, wandb_offline, monkeypatch, capsys):
    """WANDB_DIR set (W&B's convention): the W&B files go to $WANDB_DIR/wandb, none into the run directory; the run
    id stays in <run dir>/wandb.json, so --resume continues the same W&B run there and logs only the new step."""
    where = tmp_path / "wandb-dir"
    monkeypatch.setenv("WANDB_DIR", str(where))
    run = tmp_path / "run"
    P.main(tiny(P, run, track=True, iterations=1))
    state = json.loads((run / "wandb.json").read_text())
    (first,) = wandb_run(where)
    assert first["id"] == state["id"] and sorted(first["history"]) == [1] and not (run / "wandb").exists()
    out = capsys.readouterr().out
    assert "warning" not in out and f"(offline: `wandb sync {where / 'wandb'}/offline-run-*-{state['id']}`" in out

    P.main(tiny(P, None, resume=str(run), iterations=2, track=True))
    first_again, second = wandb_run(where)
    assert first_again == first and second["id"] == state["id"] and sorted(second["history"]) == [2]
    assert json.loads((run / "wandb.json").read_text()) == {"id": state["id"], "step": 2}
    assert not (run / "wandb").exists()


def test_track_offline_teacher_student(tmp_path, wandb_offline):
    """yahmp_teacher_student.py --track offline: one W&B run per stage, named <run>/<stage> in group <run>, holding
    the stage's tensorboard scalars at the same steps and its config."""
    run = tmp_path / "ts"
    TS.main(tiny(TS, run, track=True, iterations=2))
    (wb,) = wandb_run(run / "teacher")
    assert wb["name"] == "ts/teacher" and wb["group"] == "ts"
    assert wb["id"] == json.loads((run / "teacher" / "wandb.json").read_text())["id"]
    assert {k: v for k, v in wb["config"].items() if k != "_wandb"} == \
        json.loads((run / "teacher" / "config.json").read_text())
    tb, _ = tb_scalars(run / "teacher")
    assert_same_scalars(wb["history"], tb, [1, 2])


def test_wandb_and_rendering_failures_are_warnings(tmp_path, monkeypatch, capsys):
    """W&B that cannot start (the network down: what wandb.init raises then, simulated, so that no test sends
    anything) and a renderer that cannot make a GL context: one warning each, then the run trains to its end with
    tensorboard and its checkpoint."""
    wandb = wandb_env(monkeypatch, tmp_path, "offline")

    def network_down(*a, **k):
        raise wandb.errors.CommError("Timed out while retrying (simulated)\nConsider increasing the init_timeout")
    monkeypatch.setattr(wandb, "init", network_down)

    def no_gl(*a, **k):
        raise RuntimeError("no OpenGL context (simulated)")
    monkeypatch.setattr(P.mujoco, "Renderer", no_gl)
    run = tmp_path / "run"
    P.main(tiny(P, run, iterations=2, track=True, capture_video=True, video_every=1))
    out = capsys.readouterr().out
    warnings = [ln for ln in out.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 2, warnings
    assert warnings[0] == ("warning: W&B (--track): CommError: Timed out while retrying (simulated); the run goes on "
                           "without W&B (tensorboard has every scalar)")
    assert warnings[1].startswith("warning: --capture-video failed at start-up (RuntimeError: no OpenGL context")
    assert "it      2/2" in out and (run / "checkpoint.pt").exists() and not (run / "videos").exists()
    assert sorted(tb_scalars(run)[0]) == [1, 2]
    wandb.teardown()


BLOCK_WANDB = """import runpy, sys
class NoWandb:  # wandb not installed: its import fails as it would then
    def find_spec(self, name, path=None, target=None):
        if name == "wandb" or name.startswith("wandb."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, NoWandb())
sys.modules.pop("wandb", None)
script = sys.argv[1]
sys.argv = sys.argv[1:]
runpy.run_path(script, run_name="__main__")
"""


@pytest.mark.parametrize("script", SCRIPTS)
def test_missing_wandb_is_a_one_line_error(script, tmp_path):
    """Without wandb, --track stops before any work with one line that says how to install it; without --track the
    script never imports it (--help runs)."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-c", BLOCK_WANDB, script, "--track", "--sim", "mujoco", "--device", "cpu", "--num-envs",
           "8", "--num-steps", "8", "--iterations", "1", "--run-dir", str(run)]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == f"error: --track needs the wandb package: pip install {P.WANDB_PIN}\n"
    assert not run.exists()
    r = subprocess.run(cmd[:4] + ["--help"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "--capture-video" in r.stdout and "--video-every" in r.stdout


# ------------------------------------------------------------------------------------------------ flags and copies
@pytest.mark.parametrize("mod", [P, TS], ids=lambda m: m.__name__)
@pytest.mark.parametrize("over, needle", [
    ({"video_every": 0}, "error: --video-every must be >= 1 (got 0)"),
    ({"video_every": -5}, "error: --video-every must be >= 1 (got -5)"),
    ({"wandb_project_name": ""}, "error: --wandb-project-name ''"),
    ({"wandb_project_name": "a/b"}, "error: --wandb-project-name 'a/b'"),
    ({"wandb_entity": "x" * 200}, "error: --wandb-entity"),
])
def test_watch_flags_validated(mod, over, needle):
    with pytest.raises(SystemExit) as e:
        mod.validate(mod.Args(**over))
    assert str(e.value).startswith(needle) and "\n" not in str(e.value)


def test_resume_command_keeps_the_watch_flags(tmp_path):
    """The printed command that continues a stopped run repeats --track and --capture-video (a resume takes them
    from its command line, as --save-every)."""
    args = P.Args(device="cpu", sim="mujoco", track=True, capture_video=True, video_every=50, wandb_entity="lab")
    cmd = P.resume_command(args, tmp_path, 1)
    assert cmd.endswith("--track --wandb-entity lab --capture-video --video-every 50")


def test_rendering_code_is_yahmp_eval_s():
    """The trainers draw the reference ghost as yahmp_eval.py does: the same source (the copies agree)."""
    import inspect
    for name in ("render_frames", "_offscreen_gl"):
        assert inspect.getsource(getattr(P, name)) == inspect.getsource(getattr(E, name)), name


@pytest.mark.parametrize("env, works, chosen", [
    ({"MUJOCO_GL": "osmesa"}, {"egl"}, "osmesa"),  # the user's, as set
    ({"DISPLAY": ":0"}, {"egl", "osmesa"}, None),  # a display: mujoco's own (GLFW)
    ({}, {"egl", "osmesa"}, "egl"),  # a GPU, or Mesa's EGL on the CPU
    ({}, {"osmesa"}, "osmesa"),
    ({}, set(), "osmesa"),  # nothing renders: rendering fails later, with gl_help's words
    ({"PYOPENGL_PLATFORM": "osmesa"}, {"egl", "osmesa"}, "osmesa"),  # mujoco.egl would refuse it
])
def test_gl_choice(monkeypatch, env, works, chosen):
    """choose_gl (every rendering script's, before mujoco is imported): the user's MUJOCO_GL; with a display none;
    else EGL where it makes a context, else OSMesa."""
    for var in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM"):
        monkeypatch.delenv(var, raising=False)
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    monkeypatch.setattr(P, "gl_probe", lambda b: "" if b in works else f"no {b} (simulated)")
    P.choose_gl()
    assert os.environ.get("MUJOCO_GL") == chosen


def test_gl_help_names_what_was_tried_and_what_helps(monkeypatch):
    why = {"egl": "no EGL device", "osmesa": "no libOSMesa.so.8"}
    monkeypatch.setattr(P, "gl_probe", lambda b: why[b])
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert P.gl_help() == ("MUJOCO_GL=osmesa; no offscreen OpenGL here (EGL: no EGL device; OSMesa: no "
                           "libOSMesa.so.8): install libegl1 and libegl-mesa0 (EGL: a GPU's driver, or Mesa on the "
                           "CPU) or libosmesa6 (OSMesa)")
    why["egl"] = ""
    assert P.gl_help() == "MUJOCO_GL=osmesa, but egl makes a context here: try MUJOCO_GL=egl"


def test_a_fresh_process_chooses_a_backend_that_renders(tmp_path):
    """With MUJOCO_GL unset and no display, a script's own choice (made when it is imported) renders the G1 here,
    wherever EGL (a GPU, or Mesa on the CPU) or OSMesa can make a context."""
    skip_without_gl()
    code = ("import os, yahmp_motions as ym, mujoco\n"
            "m = ym.g1_model(); d = mujoco.MjData(m); mujoco.mj_forward(m, d)\n"
            "with mujoco.Renderer(m, 48, 64) as r:\n"
            "    r.update_scene(d); print(os.environ['MUJOCO_GL'], r.render().std())")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY",
                                                            "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    gl, std = r.stdout.split()
    assert not E.gl_probe(gl) and float(std) > 1, r.stdout  # the backend it chose makes a context; a picture


def test_recorder_copies_world_0_of_the_rollout(tmp_path, monkeypatch):
    """The ring holds world 0's qpos and (clip, frame) after each env step; a video takes the last VIDEO_S seconds,
    oldest first, with the reference qpos of those frames (the motion library's pelvis pose and joints)."""
    import torch
    skip_without_gl()  # the recorder renders one small frame at start-up
    monkeypatch.setattr(P, "VIDEO_S", 3 * P.CONTROL_DT)  # a ring of 3 steps
    env = P.TrackingEnv(P.Args(sim="mujoco", device="cpu", num_envs=4))
    rec = P.VideoRecorder(env, tmp_path, every=1, last=5)
    seen = []
    for _ in range(5):
        env.step(0.1 * torch.randn(4, 29))
        rec.record()
        seen.append((env.qpos[0].clone(), int(env.clip[0]), int(env.frame[0])))
    drawn = {}

    def fake_render(m, qpos, ref_qpos, width=640, height=480, stride=2):
        drawn.update(qpos=qpos, ref=ref_qpos, stride=stride)
        return [np.full((48, 64, 3), 40 * k, np.uint8) for k in range(0, len(qpos), stride)]
    monkeypatch.setattr(P, "render_frames", fake_render)
    logged = []
    rec.end_of_iteration(5, type("Log", (), {"video": lambda self, *a: logged.append(a)})())
    assert rec.on and logged and logged[0][0] == "video/world0" and logged[0][4] == 5
    np.testing.assert_array_equal(drawn["qpos"], torch.stack([q for q, _, _ in seen[2:]]).double().numpy())
    lib = env.lib
    for row, (_, c, f) in zip(drawn["ref"], seen[2:]):
        cmd = lib.command[lib.clip_start[c] + f].double().numpy()
        np.testing.assert_allclose(row[:3], cmd[58:61])
        np.testing.assert_allclose(row[3:7], cmd[61:65] / np.linalg.norm(cmd[61:65]), atol=1e-6)
        np.testing.assert_allclose(row[7:], cmd[0:29])
    assert drawn["stride"] == P.VIDEO_STRIDE and len(video_frames(tmp_path / "videos" / "iter_5.mp4")) == 2


@pytest.mark.skipif(not os.environ.get("YAHMP_SLOW"), reason="slow (Warp's CPU device, ~1 min): YAHMP_SLOW=1")
def test_capture_video_on_warp(tmp_path):
    """--capture-video on the MuJoCo Warp backend (its CPU device here; the same torch views of Warp arrays on CUDA):
    videos at every iteration, 4 and 8 frames, the robot moving."""
    skip_without_gl()
    run = tmp_path / "run"
    P.main(tiny(P, run, sim="warp", num_envs=2, num_minibatches=1, capture_video=True, video_every=1))
    for n, frames in ((1, 4), (2, 8)):
        video = video_frames(run / "videos" / f"iter_{n}.mp4")
        assert len(video) == frames
        assert (np.abs(video[0].astype(int) - video[-1].astype(int)).max(-1) > 16).sum() > 100
