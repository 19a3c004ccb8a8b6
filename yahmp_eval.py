"""YAHMP evaluation: the paper's tracking-error table, torque table, box plots, joint trace and videos from
checkpoints (or the released ONNX policy) alone, on CPU MuJoCo (`--sim mujoco`) or batched MuJoCo Warp
(`--sim warp`). Paper Sec. "Simulation Evaluation" (tab:ablation_results, tab:actuation_torque).

Protocol: every test clip (or window of it) is played from its first frame to its end, the robot starts in the
reference state of that frame, the policy is deterministic (action mean), no observation noise, no pushes,
physics dt 0.005 s, control 50 Hz (decimation 4). A rollout fails when a torso_link geom touches the geom named
"floor"; a clip whose first reference frame already has that contact is invalid and skipped.

Usage:
  python yahmp_eval.py --ckpt A.pt --ckpt B.pt --motions TEST --names nominal,no-res --out runs/eval
  python yahmp_eval.py --onnx policies/g1_yahmp.onnx --motions TEST --wrist-ref zero
  python yahmp_eval.py --onnx P.onnx P.onnx --names zero,recorded --wrist-ref zero,recorded --motions TEST
  python yahmp_eval.py --onnx g1_yahmp.onnx --twist2 twist2_1017_25k.onnx --wrist-ref zero,recorded --sim mujoco --motions TEST
Outputs (in --out): table.md / table.tex (booktabs) / table.csv (first policy = reference, relative change in
parentheses, bold = best mean), table_categories.md (with --categories), summary.json (all numbers, conventions,
Wilcoxon signed-rank tests vs the reference, Holm-corrected; wall_seconds of the simulation and script_seconds of the
whole run; with --sim warp "warp_timing": per batch and overall worlds, control steps, setup / first-step / loop
seconds, ms per control step, world-steps and clip-seconds per wall second, live fraction, how the CUDA graphs ran,
and with --verbose the ms per control step of each phase: WARP_TIMING_FIELDS, also written there under "fields"),
per_clip.csv, box_plots.png/.pdf, trace_<clip>_<joint>.png/.pdf, video_<policy>_<clip>.mp4 (or .gif).
Videos render offscreen: MUJOCO_GL, or where it is unset and there is no display, EGL where it makes a context (a
GPU's driver, or Mesa on the CPU: Debian/Ubuntu packages `libegl1`, `libegl-mesa0`), else OSMesa (`libosmesa6`); MP4
needs the optional Python packages imageio + imageio-ffmpeg, otherwise a GIF is written.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import glob
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

# Offscreen rendering (videos) takes its GL backend from MUJOCO_GL, which mujoco reads when it is first imported:
# choose_gl() sets it just before, in the same words in every script that renders (tests/test_copies_agree.py).
def _gl_context(backend: str) -> str:
    """'' where `backend` ("egl" or "osmesa") can make an OpenGL context here as mujoco.egl / mujoco.osmesa do, else
    what failed. EGL: a display on an EGL device (EGL_EXT_platform_device, as mujoco.egl: NVIDIA's driver on a GPU,
    Mesa's llvmpipe on a CPU) initializes and has an OpenGL pbuffer config; OSMesa: libOSMesa makes a context.
    ctypes only: gl_probe runs it in a bare child Python."""
    import ctypes
    c, i, ref, ptr = ctypes.c_void_p, ctypes.c_int, ctypes.byref, ctypes.POINTER
    lib, names = None, {"egl": ["libEGL.so.1", "libEGL.so"], "osmesa": ["libOSMesa.so.8", "libOSMesa.so"]}[backend]
    for name in names:
        try:
            lib = ctypes.CDLL(name)
            break
        except OSError:
            pass
    if lib is None:
        return f"no {names[0]}"
    if backend == "osmesa":
        lib.OSMesaCreateContextExt.restype, lib.OSMesaCreateContextExt.argtypes = c, [i, i, i, i, c]
        lib.OSMesaDestroyContext.argtypes = [c]
        context = lib.OSMesaCreateContextExt(0x1908, 24, 8, 0, None)  # OSMESA_RGBA, mujoco.osmesa's depth, stencil
        if context:
            lib.OSMesaDestroyContext(context)
        return "" if context else "OSMesaCreateContextExt failed"
    lib.eglGetProcAddress.restype, lib.eglGetProcAddress.argtypes = c, [ctypes.c_char_p]
    query, display_of = lib.eglGetProcAddress(b"eglQueryDevicesEXT"), lib.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not (query and display_of):
        return f"{name} without EGL_EXT_device_enumeration"
    query, display_of = ctypes.CFUNCTYPE(i, i, ptr(c), ptr(i))(query), ctypes.CFUNCTYPE(c, i, c, c)(display_of)
    lib.eglInitialize.argtypes, lib.eglTerminate.argtypes = [c, c, c], [c]
    lib.eglChooseConfig.argtypes = [c, ptr(i), ptr(c), i, ptr(i)]
    devices, n = (c * 16)(), i(0)
    if not query(16, devices, ref(n)) or n.value == 0:
        return "no EGL device"
    want = (i * 7)(0x3033, 0x1, 0x3040, 0x8, 0x3025, 24, 0x3038)  # SURFACE_TYPE PBUFFER, RENDERABLE OPENGL, DEPTH 24
    for device in devices[:n.value]:
        display = display_of(0x313F, device, None)  # EGL_PLATFORM_DEVICE_EXT
        if display and lib.eglInitialize(display, None, None):
            config, found = c(), i(0)
            ok = lib.eglChooseConfig(display, want, ref(config), 1, ref(found)) and found.value > 0
            lib.eglTerminate(display)
            if ok:
                return ""
    return f"{n.value} EGL device(s), none initializes with an OpenGL config"


def gl_probe(backend: str) -> str:
    """_gl_context(backend) in a bare child Python (python -I -S, ~0.1 s): this process loads no GL driver, and a
    driver that hangs costs 20 s, not the run."""
    import inspect
    import subprocess
    try:
        code = f"{inspect.getsource(_gl_context)}\nprint('why:', _gl_context({backend!r}))"  # a driver may print too
    except OSError:  # no source file (the script run from a string): here, then
        return _gl_context(backend)
    try:
        r = subprocess.run([sys.executable, "-I", "-S", "-c", code], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"its probe failed ({type(e).__name__})"
    why = [line[5:] for line in r.stdout.splitlines() if line.startswith("why: ")]
    return why[-1] if r.returncode == 0 and why else f"its probe ended with status {r.returncode}"


def offscreen_backend() -> str:
    """The offscreen backend: EGL where it can make a context (a GPU, or Mesa on a CPU), else OSMesa (also where
    neither can: rendering then fails, and gl_help says why). A PYOPENGL_PLATFORM that names one is tried first
    (mujoco.egl and mujoco.osmesa refuse any other)."""
    order = sorted(("egl", "osmesa"), key=lambda b: b != os.environ.get("PYOPENGL_PLATFORM"))
    return next((b for b in order if not gl_probe(b)), "osmesa")


def choose_gl() -> None:
    """MUJOCO_GL, once, before mujoco is imported: the user's when set; with a display (DISPLAY, WAYLAND_DISPLAY) or
    off Linux, mujoco's own (GLFW, CGL); else offscreen_backend(). In os.environ, so child processes keep the choice."""
    display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if sys.platform.startswith("linux") and not (os.environ.get("MUJOCO_GL") or display):
        os.environ["MUJOCO_GL"] = offscreen_backend()


def gl_help() -> str:
    """For a rendering failure: what each offscreen backend says here, and what would help."""
    why = {b: gl_probe(b) for b in ("egl", "osmesa")}
    gl, works = os.environ.get("MUJOCO_GL", ""), [b for b in why if not why[b]]
    now = f"MUJOCO_GL={gl}" if gl else "MUJOCO_GL unset"
    if not works:
        return (f"{now}; no offscreen OpenGL here (EGL: {why['egl']}; OSMesa: {why['osmesa']}): install "
                "libegl1 and libegl-mesa0 (EGL: a GPU's driver, or Mesa on the CPU) or libosmesa6 (OSMesa)")
    if gl.lower() not in works:
        return f"{now}, but {works[0]} makes a context here: try MUJOCO_GL={works[0]}"
    return f"{now}, which makes a context here"


choose_gl()
import mujoco  # noqa: E402
import numpy as np
import torch
import torch.nn as nn
import tyro

ROOT = Path(__file__).resolve().parent


@dataclass
class Args:
    ckpt: list[str] = field(default_factory=list)
    """checkpoints (yahmp-1 format) to evaluate; the first policy given (checkpoints first, then ONNX) is the reference"""
    onnx: list[str] = field(default_factory=list)
    """ONNX policies with YAHMP metadata (e.g. the released policies/g1_yahmp.onnx: docs/motion-data.md "Released policies"), evaluated with the same protocol"""
    twist2: list[str] = field(default_factory=list)
    """TWIST2 low-level ONNX policies (e.g. the released policies/twist2_1017_25k.onnx, input [N, 1432]), run with TWIST2's own observation, default pose, PD gains, action scale and clipping under the same protocol (listed after --ckpt and --onnx policies); --sim mujoco only"""
    motions: str = "assets/motions"
    """test clips: a .npz, a directory (recursive), a .txt list or a glob (FORMATS.md "Motion clip", 50 Hz)"""
    names: str = ""
    """comma-separated display names, one per policy (default: file stems)"""
    sim: Optional[Literal["warp", "mujoco"]] = None
    """simulator: `warp` (batched MuJoCo Warp, one world per clip) or `mujoco` (C MuJoCo, clips over processes); default warp on a GPU, else mujoco"""
    device: str = ""
    """Warp/torch device for --sim warp (`cuda` or `cpu`; default cuda if available)"""
    out: str = "runs/eval"
    """output folder: tables, summary.json, per-clip CSV, figures, videos (written into a temporary folder beside
    it, then renamed: an interrupted evaluation leaves no partial folder)"""
    overwrite: bool = False
    """replace an existing, non-empty --out folder"""
    wrist_ref: str = "recorded"
    """`recorded` or `zero`: set the 6 wrist joints of the reference to 0 (command, residual base, start state and the reference bodies used by the metrics; FORMATS.md "ONNX metadata": the released policy was trained so). One value, one per policy (comma-separated), or several for a single policy: one row each (e.g. `zero,recorded`)"""
    max_seconds: float = 0.0
    """cap each clip at this many seconds (0 = no cap)"""
    windows: float = 0.0
    """cut clips into windows of this many seconds, each started from the reference state of its first frame (0 = whole clips)"""
    categories: str = ""
    """optional Markdown table (columns `file` and `category`) or CSV (file,category, e.g. docs/developer_clips.csv): adds per-category results"""
    video: list[str] = field(default_factory=list)
    """clip names (file stems or window names) to render as MP4/GIF with the reference as a translucent green ghost (first policy)"""
    video_fps: int = 25
    """video frame rate (the 50 Hz rollout is subsampled); software rendering on CPU takes ~0.5 s per frame"""
    video_size: str = "640x480"
    """video width x height in pixels"""
    trace_clip: str = ""
    """clip for the joint trace figure (default: the first valid clip)"""
    trace_joint: str = "right_ankle_pitch_joint"
    """joint of the trace figure (reference vs robot, and its torque)"""
    num_procs: int = 0
    """worker processes for --sim mujoco (0 = all cores)"""
    max_worlds: int = 1024
    """--sim warp: at most this many worlds per batch"""
    njmax: int = 300
    """--sim warp: constraint rows per world (hard limit; overflow is reported)"""
    nconmax: int = 64
    """--sim warp: contacts per world (pooled)"""
    verbose: bool = False
    """--sim warp: also split the time per control step into its phases (physics stage 1, observation, policy, targets, physics stage 2; one phase for the torch part when it is a CUDA graph, see --no-torch-graph), synchronizing the device at each phase's end; in summary.json's warp_timing"""
    torch_graph: bool = True
    """--sim warp on a GPU: replay the observation, the policy (a checkpoint's Actor, or an ONNX policy with the Actor's graph) and the joint targets as one torch CUDA graph, checked against the eager step once; falls back to eager torch with a warning where recording fails or the check differs"""
    full_length: bool = False
    """--sim warp: run every batch for its longest clip's control steps even once all its worlds have ended (ended worlds stay frozen, results unchanged): the same amount of simulation whatever the policy, for timing"""
    box_points: int = 50
    """box plots: at most this many random clips drawn as translucent points"""
    seed: int = 0
    """seed of the box-plot point subset"""
    model: str = "assets/scene.xml"
    """MuJoCo scene (relative paths are from this script's folder)"""
    no_plots: bool = False
    """skip the figures (tables and summary only)"""
    curves: str = ""
    """a training run directory: write <out>/curves.png (episode length, return, e_bodies^p, action std against env
    steps, from its tensorboard events), and <out>/clips.png for a library with per-clip scalars, then exit; no
    policy needed"""


# ----------------------------------------------------------------------------------------------------------
# Robot constants (FORMATS.md "Model")
# ----------------------------------------------------------------------------------------------------------
JOINT_NAMES = [n + "_joint" for n in (
    "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
    "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
    "waist_yaw", "waist_roll", "waist_pitch", "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw",
    "left_elbow", "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
    "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll", "right_wrist_pitch",
    "right_wrist_yaw")]
DEFAULT_JOINT_POS = np.zeros(29)
for _j, _v in {"left_hip_pitch": -0.312, "right_hip_pitch": -0.312, "left_knee": 0.669, "right_knee": 0.669,
               "left_ankle_pitch": -0.363, "right_ankle_pitch": -0.363, "left_shoulder_pitch": 0.2,
               "right_shoulder_pitch": 0.2, "left_shoulder_roll": 0.2, "right_shoulder_roll": -0.2,
               "left_elbow": 0.6, "right_elbow": 0.6}.items():
    DEFAULT_JOINT_POS[JOINT_NAMES.index(_j + "_joint")] = _v
TRACKED_BODIES = ["left_hip_roll_link", "left_knee_link", "left_ankle_roll_link", "right_hip_roll_link",
                  "right_knee_link", "right_ankle_roll_link", "torso_link", "left_shoulder_roll_link",
                  "left_elbow_link", "left_wrist_yaw_link", "right_shoulder_roll_link", "right_elbow_link",
                  "right_wrist_yaw_link"]
EVAL_BODIES = ["torso_link", "left_knee_link", "right_knee_link", "left_ankle_roll_link", "right_ankle_roll_link",
               "left_elbow_link", "right_elbow_link", "left_wrist_yaw_link", "right_wrist_yaw_link"]
WRIST_JOINTS = [i for i, n in enumerate(JOINT_NAMES) if "wrist" in n]  # 19, 20, 21, 26, 27, 28
LOWER = list(range(0, 12))  # legs
UPPER = list(range(12, 29))  # waist and arms
PHYSICS_DT, CONTROL_DT, DECIMATION = 0.005, 0.02, 4
# mechanics profile (eqs. 7-8, FORMATS.md "Motor classes"): armature I, effort limit per motor, kp = I w0^2, kd = 2 zeta I w0
MOTORS = {"7520-14": (0.0101775, 88.0), "7520-22": (0.0251019, 139.0), "2x5020": (0.0072194, 50.0),
          "5020": (0.0036097, 25.0), "4010": (0.00425, 5.0)}
_MOTOR_OF = {"hip_pitch": "7520-14", "hip_yaw": "7520-14", "waist_yaw": "7520-14", "hip_roll": "7520-22",
             "knee": "7520-22", "ankle_pitch": "2x5020", "ankle_roll": "2x5020", "waist_roll": "2x5020",
             "waist_pitch": "2x5020", "shoulder": "5020", "elbow": "5020", "wrist_roll": "5020",
             "wrist_pitch": "4010", "wrist_yaw": "4010"}


def motor_of(joint: str) -> str:
    return next(v for k, v in _MOTOR_OF.items() if k in joint)


def mechanics_gains():
    """kp = I w0^2, kd = 2 zeta I w0 (w0 = 2 pi 10, zeta = 2), alpha = 0.25 tau_max / kp (paper eqs. 7-8)."""
    w0, zeta = 2 * math.pi * 10, 2.0
    arm = np.array([MOTORS[motor_of(j)][0] for j in JOINT_NAMES]); tau = np.array([MOTORS[motor_of(j)][1] for j in JOINT_NAMES])
    kp, kd = arm * w0**2, 2 * zeta * arm * w0
    return kp, kd, 0.25 * tau / kp, tau


# ----------------------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z), numpy, batched over leading dims
# ----------------------------------------------------------------------------------------------------------
def quat_mul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0); bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate_inv(q, v):
    """R(q)^T v."""
    w, u = q[..., :1], -q[..., 1:]
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_rotate(q, v):
    w, u = q[..., :1], q[..., 1:]
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def yaw_quat(q):
    """Pure-yaw part of q: yaw = atan2(2(w z + x y), 1 - 2(y^2 + z^2))."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], -1)


def quat_angle(a, b):
    """Rotation angle of a^-1 b in [0, pi]."""
    r = quat_mul(quat_conj(a), b)
    return 2 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))


# ----------------------------------------------------------------------------------------------------------
# Model and motion clips (FORMATS.md "Motion clip")
# ----------------------------------------------------------------------------------------------------------
class EvalError(Exception):
    """A user-facing error: printed as `error: <message>` without a traceback."""


def load_model(path: str = "assets/scene.xml") -> mujoco.MjModel:
    p = Path(path)
    p = p if p.is_absolute() or p.exists() else ROOT / p
    m = mujoco.MjModel.from_xml_path(str(p))
    names = [m.joint(i + 1).name for i in range(29)]
    if m.nq != 36 or m.nu != 29 or names != JOINT_NAMES:
        raise EvalError(f"{p}: not the 29-DoF G1 of FORMATS.md 'Model' (nq {m.nq}, nu {m.nu})")
    if abs(m.opt.timestep - PHYSICS_DT) > 1e-12:
        raise EvalError(f"{p}: timestep {m.opt.timestep} != {PHYSICS_DT}")
    return m


def apply_gains(m: mujoco.MjModel, kp, kd, effort) -> None:
    """Position actuators with the policy's gains: tau = clip(kp (q_target - q) - kd qd, +-effort)."""
    m.actuator_gainprm[:, 0] = kp
    m.actuator_biasprm[:, 0] = 0.0
    m.actuator_biasprm[:, 1] = -np.asarray(kp)
    m.actuator_biasprm[:, 2] = -np.asarray(kd)
    m.actuator_forcelimited[:] = 1
    m.actuator_forcerange[:, 0] = -np.asarray(effort)
    m.actuator_forcerange[:, 1] = np.asarray(effort)


def resolve_library(path: str) -> list[Path]:
    """A .npz, a directory (recursive *.npz, sorted), a .txt list (relative to its folder, '#' comments) or a glob."""
    p = Path(path)
    if not p.is_absolute() and not p.exists() and (ROOT / p).exists():
        p = ROOT / p
    if p.is_dir():
        files = sorted(p.rglob("*.npz"))
    elif p.suffix == ".txt" and p.is_file():
        files = []
        for line in p.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                files.append((p.parent / line).resolve())
    elif p.suffix == ".npz" and p.is_file():
        files = [p]
    else:
        files = sorted(Path(f) for f in glob.glob(path, recursive=True) if f.endswith(".npz"))
    if not files:
        raise EvalError(f"--motions {path}: no motion clips found")
    return files


def load_clip(path, body_names: list[str]) -> dict:
    """Read and check one clip (FORMATS.md "Motion clip": joint/body names, fps 50, finite values)."""
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001
        raise EvalError(f"{path}: cannot read ({e})")
    keys = ["fps", "joint_names", "body_names", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w",
            "body_lin_vel_w", "body_ang_vel_w"]
    missing = [k for k in keys if k not in z.files]
    if missing:
        raise EvalError(f"{path}: missing keys {missing}")
    if [str(s) for s in z["joint_names"]] != JOINT_NAMES:
        raise EvalError(f"{path}: joint_names differ from the model")
    if [str(s) for s in z["body_names"]] != body_names:
        raise EvalError(f"{path}: body_names differ from the model")
    if abs(float(z["fps"]) - 50.0) > 1e-6:
        raise EvalError(f"{path}: fps {float(z['fps'])} != 50")
    clip = {k: np.asarray(z[k], dtype=np.float64) for k in keys[3:]}
    T = len(clip["joint_pos"]) if clip["joint_pos"].ndim else 0
    if T < 2:
        raise EvalError(f"{path}: {T} frame(s): a clip needs at least 2 (one control step)")
    B = len(body_names)
    for k, v in clip.items():
        want = (T, 29) if k.startswith("joint") else (T, B, 4 if k == "body_quat_w" else 3)
        if v.shape != want:
            raise EvalError(f"{path}: {k} has shape {v.shape}, expected {want} (29 joint_names, {B} body_names)")
        if not np.all(np.isfinite(v)):
            raise EvalError(f"{path}: {k} has non-finite values")
    # quaternions (w, x, y, z): a zero norm has no rotation; others are normalised (float32 storage is within 1e-5)
    norm = np.linalg.norm(clip["body_quat_w"], axis=-1)  # (T, B)
    if (norm < 1e-6).any():
        t, b = np.argwhere(norm < 1e-6)[0]
        raise EvalError(f"{path}: body_quat_w is zero at frame {t} ({body_names[b]})")
    if np.abs(norm - 1.0).max() > 1e-4:
        t, b = np.unravel_index(np.argmax(np.abs(norm - 1.0)), norm.shape)
        print(f"warning: {path}: body_quat_w is not unit (norm {norm[t, b]:.4g} at frame {t}, {body_names[b]}); "
              "normalised", file=sys.stderr)
        clip["body_quat_w"] = clip["body_quat_w"] / norm[..., None]
    clip["name"] = Path(path).stem
    return clip


def slice_clip(clip: dict, lo: int, hi: int, name: str) -> dict:
    out = {k: (v[lo:hi] if isinstance(v, np.ndarray) else v) for k, v in clip.items()}
    out["name"], out["frame0"] = name, lo
    return out


def zero_wrists(m: mujoco.MjModel, clip: dict) -> dict:
    """--wrist-ref zero: wrist joints of the reference at 0 (and their velocities); reference bodies by FK."""
    c = dict(clip)
    c["joint_pos"] = clip["joint_pos"].copy(); c["joint_vel"] = clip["joint_vel"].copy()
    c["joint_pos"][:, WRIST_JOINTS] = 0.0; c["joint_vel"][:, WRIST_JOINTS] = 0.0
    d = mujoco.MjData(m)
    bp, bq = clip["body_pos_w"].copy(), clip["body_quat_w"].copy()
    for t in range(len(bp)):
        d.qpos[:3], d.qpos[3:7], d.qpos[7:] = bp[t, 0], bq[t, 0], c["joint_pos"][t]
        mujoco.mj_kinematics(m, d)
        bp[t], bq[t] = d.xpos[1:], d.xquat[1:]
    c["body_pos_w"], c["body_quat_w"] = bp, bq
    return c


def reference_state(clip: dict, f: int):
    """qpos/qvel of reference frame f: free-joint angular velocity in the pelvis (local) frame = R^T w_world."""
    qpos = np.concatenate([clip["body_pos_w"][f, 0], clip["body_quat_w"][f, 0], clip["joint_pos"][f]])
    qpos[3:7] /= np.linalg.norm(qpos[3:7])
    w_local = quat_rotate_inv(qpos[3:7], clip["body_ang_vel_w"][f, 0])
    qvel = np.concatenate([clip["body_lin_vel_w"][f, 0], w_local, clip["joint_vel"][f]])
    return qpos, qvel


# ----------------------------------------------------------------------------------------------------------
# Observations (paper eqs. 1-3; FORMATS.md "Observations")
# ----------------------------------------------------------------------------------------------------------
def motion_command(clip: dict, ref_vel: bool = True) -> np.ndarray:
    """c_t for every frame (T, 64 | 35): [q_ref, qd_ref, v_ref_xy (ref pelvis frame), w_ref_z, h_ref, roll, pitch]."""
    q = clip["body_quat_w"][:, 0]
    v = quat_rotate_inv(q, clip["body_lin_vel_w"][:, 0])
    w = quat_rotate_inv(q, clip["body_ang_vel_w"][:, 0])
    qw, qx, qy, qz = q.T
    roll = np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx**2 + qy**2))
    pitch = np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1, 1))
    parts = [clip["joint_pos"]] + ([clip["joint_vel"]] if ref_vel else []) + [
        v[:, :2], w[:, 2:3], clip["body_pos_w"][:, 0, 2:3], roll[:, None], pitch[:, None]]
    return np.concatenate(parts, 1).astype(np.float32)


def proprioception(qpos, qvel, last_action, q_nom) -> np.ndarray:
    """p_t (N, 93): [base ang vel = qvel[3:6] (pelvis frame), projected gravity R^T [0,0,-1], q - q_nom, qd, a_{t-1}]."""
    grav = quat_rotate_inv(qpos[:, 3:7], np.broadcast_to(np.array([0.0, 0.0, -1.0]), (len(qpos), 3)))
    return np.concatenate([qvel[:, 3:6], grav, qpos[:, 7:] - q_nom, qvel[:, 6:], last_action], 1).astype(np.float32)


def obs_layout(ref_vel: bool, history: int, future: int = 0) -> dict:
    c = 64 if ref_vel else 35
    b = c + 93
    layout = {"command": [0, c], "base_ang_vel": [c, c + 3], "projected_gravity": [c + 3, c + 6],
              "joint_pos": [c + 6, c + 35], "joint_vel": [c + 35, c + 64], "actions": [c + 64, b]}
    if history > 0:  # yahmp_ppo.py leaves the entry out at H = 0
        layout["history"] = [b, b * (1 + history)]
    if future > 0:  # --future K of yahmp_ppo.py: c_{t+s} .. c_{t+Ks} after the history
        layout["future"] = [b * (1 + history), b * (1 + history) + c * future]
    return layout


def future_block(cmd: np.ndarray, k: int, future: int, spacing: int) -> np.ndarray:
    """(..., K * c): the commands c_{k+s}, ..., c_{k+Ks} of a (..., T, c) command array (one clip, or clips padded
    with their last frame), frames clamped to the last one, nearest first: yahmp_ppo.py's future_commands."""
    idx = np.minimum(k + spacing * np.arange(1, future + 1), cmd.shape[-2] - 1)
    return cmd[..., idx, :].reshape(*cmd.shape[:-2], future * cmd.shape[-1])


class History:
    """The H previous noise-free blocks, oldest first, time-major; filled with the current block at reset."""

    def __init__(self, n: int, block_dim: int, history: int):
        self.buf = np.zeros((n, history, block_dim), np.float32)
        self.history = history

    def reset(self, block):
        self.buf[:] = block[:, None]

    def actor_input(self, block):
        obs = np.concatenate([block, self.buf.reshape(len(block), -1)], 1)
        if self.history > 0:  # push b_t for the next step
            self.buf[:, :-1] = self.buf[:, 1:]
            self.buf[:, -1] = block
        return obs


# ----------------------------------------------------------------------------------------------------------
# Policies: the Actor (FORMATS.md "Actor network", verbatim) from checkpoints, and ONNX
# ----------------------------------------------------------------------------------------------------------
class Normalizer(nn.Module):
    """Running mean/std of the inputs (updated from rollouts); y = (x - mean) / (std + 1e-2)."""
    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
    @torch.no_grad()
    def update(self, x: torch.Tensor):  # x (N, dim)
        n = x.shape[0]; batch_mean = x.mean(0); batch_var = x.var(0, unbiased=False)
        total = self.count + n; w = n / total
        delta = batch_mean - self.mean
        self.mean += w * delta
        self.var += w * (batch_var - self.var + (1 - w) * delta**2)  # exact parallel-variance merge
        self.count.copy_(total)
    def forward(self, x):
        return (x - self.mean) / (self.var.sqrt() + 1e-2)

def conv1d_time_major(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """conv over time for x (N, L, C) stored time-major (each step's C channels contiguous), as a strided window view
    and one matrix product: the windows (N, L', C, k) -> (N, L', C * k) @ conv.weight (out, C * k)^T + bias. Equal to
    conv(x.transpose(1, 2)).transpose(1, 2) within float rounding (tests/test_ppo.py), with the same parameters, but
    without cuDNN's layout transforms of a transposed input (on an H100 the top cost of the PPO update:
    docs/performance.md)."""
    windows = x.unfold(1, conv.kernel_size[0], conv.stride[0])  # (N, L', C, k), a view
    return nn.functional.linear(windows.flatten(2), conv.weight.flatten(1), conv.bias)

def temporal_conv_net(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """HistoryEncoder's and FutureEncoder's net (Conv1d, ELU, Conv1d, ELU, Flatten, Linear, ELU) on time-major blocks
    x (N, L, C), each Conv1d as conv1d_time_major. nn.Flatten of the channel-major (N, channels, L2) gives the Linear
    its inputs in the order c * L2 + t; ours are t * channels + c, so the Linear's columns are read in that order.
    An ONNX export runs the net as built (nn.Conv1d on the channel-major input, the same result within float rounding):
    the exported graph keeps the Conv nodes of the released policy, which yahmp_eval.py's onnx_actor reads."""
    if torch.onnx.is_in_onnx_export():
        return net(x.transpose(1, 2))
    conv1, _, conv2, _, _, linear, _ = net
    x = nn.functional.elu(conv1d_time_major(x, conv1))
    x = nn.functional.elu(conv1d_time_major(x, conv2))  # (N, L2, channels)
    weight = linear.weight.view(linear.out_features, conv2.out_channels, -1).transpose(1, 2).flatten(1)
    return nn.functional.elu(nn.functional.linear(x.flatten(1), weight, linear.bias))

class HistoryEncoder(nn.Module):
    """1D temporal conv net over the H past blocks. The paper's text gives (48, 24) channels, kernels (6, 4),
    strides (2, 2), which cannot process 10 steps; we follow the authors' code: Conv1d(block->64, k4, s2), ELU,
    Conv1d(64->32, k2, s1), ELU, flatten, Linear->128, ELU (the released ONNX has exactly these shapes).
    Works for any H >= 4 (H < 4 is refused by Args validation)."""
    def __init__(self, block_dim: int, history: int):
        super().__init__()
        self.block_dim, self.history = block_dim, history
        length1 = (history - 4) // 2 + 1
        kernel2 = 2 if length1 >= 2 else 1  # H = 4, 5: one step left after the first conv
        self.net = nn.Sequential(nn.Conv1d(block_dim, 64, 4, 2), nn.ELU(), nn.Conv1d(64, 32, kernel2, 1), nn.ELU(),
                                 nn.Flatten(), nn.Linear(32 * (length1 - kernel2 + 1), 128), nn.ELU())
    def forward(self, hist):  # (N, H*block) -> (N, 128)
        return temporal_conv_net(self.net, hist.unflatten(1, (self.history, self.block_dim)))

class FutureEncoder(nn.Module):
    """Small 1D temporal conv net over the K future command blocks (--future's and the teacher's motion encoder):
    Conv1d(command->32, k4, s2), ELU, Conv1d(32->16, k2, s1), ELU, flatten, Linear->64, ELU for K >= 6; the
    kernels and stride shrink so that any K >= 1 works (K = 12: lengths 12 -> 5 -> 4)."""
    def __init__(self, command_dim: int, future: int):
        super().__init__()
        self.command_dim, self.future = command_dim, future
        k1, s1 = min(4, future), (2 if future >= 6 else 1)
        length1 = (future - k1) // s1 + 1
        k2 = min(2, length1)
        self.net = nn.Sequential(nn.Conv1d(command_dim, 32, k1, s1), nn.ELU(), nn.Conv1d(32, 16, k2, 1), nn.ELU(),
                                 nn.Flatten(), nn.Linear(16 * (length1 - k2 + 1), 64), nn.ELU())

    def forward(self, fut):  # (N, K*command) -> (N, 64)
        return temporal_conv_net(self.net, fut.unflatten(1, (self.future, self.command_dim)))

def mlp(inp: int, out: int) -> nn.Sequential:
    """(512, 512, 256, 128) ELU MLP, LayerNorm on the last hidden layer."""
    return nn.Sequential(nn.Linear(inp, 512), nn.ELU(), nn.Linear(512, 512), nn.ELU(), nn.Linear(512, 256), nn.ELU(),
                         nn.Linear(256, 128), nn.LayerNorm(128), nn.ELU(), nn.Linear(128, out))

class Actor(nn.Module):
    def __init__(self, block_dim: int, history: int, num_actions: int = 29, init_std: float = 1.0, future: int = 0):
        super().__init__()
        self.block_dim, self.history = block_dim, history
        self.future_dim = (block_dim - 93) * future  # --future K: K commands (block = [c_t, p_t], p_t is 93 wide)
        self.normalizer = Normalizer(block_dim * (1 + history) + self.future_dim)
        self.encoder = HistoryEncoder(block_dim, history) if history > 0 else None
        self.future_encoder = FutureEncoder(block_dim - 93, future) if future > 0 else None
        self.mlp = mlp(block_dim + (128 if history > 0 else 0) + (64 if future > 0 else 0), num_actions)
        self.log_std = nn.Parameter(torch.full((num_actions,), math.log(init_std)))
    def forward(self, obs):  # (N, obs_dim) -> action mean (N, 29)
        return self.from_normalized(self.normalizer(obs))

    def from_normalized(self, x):  # the PPO update's inputs are normalized once per update (behaviour_statistics)
        if self.future_encoder is not None:  # [b_t, history, future]: the future block is last
            x, fut = x[:, : -self.future_dim], self.future_encoder(x[:, -self.future_dim :])
        cur, hist = x[:, : self.block_dim], x[:, self.block_dim :]
        if self.encoder is not None:
            cur = torch.cat([cur, self.encoder(hist)], dim=-1)
        if self.future_encoder is not None:
            cur = torch.cat([cur, fut], dim=-1)
        return self.mlp(cur)


def check_meta(meta: dict, source: str) -> None:
    """Refuse a policy whose joints, dt or observation layout do not match this script's model and convention."""
    if list(meta["joint_names"]) != JOINT_NAMES:
        raise EvalError(f"{source}: joint_names differ from the model")
    if abs(meta["physics_dt"] - PHYSICS_DT) > 1e-9 or abs(meta["control_dt"] - CONTROL_DT) > 1e-9:
        raise EvalError(f"{source}: dt {meta['physics_dt']}/{meta['control_dt']} != {PHYSICS_DT}/{CONTROL_DT}")
    want = obs_layout(meta["ref_vel"], meta["history"], meta.get("future", 0))
    if {k: list(v) for k, v in meta["obs_layout"].items()} != want:
        raise EvalError(f"{source}: observation layout {meta['obs_layout']} != {want}")
    for k in ("kp", "kd", "action_scale", "effort_limit", "default_joint_pos"):
        if len(meta[k]) != 29:
            raise EvalError(f"{source}: meta[{k}] has {len(meta[k])} entries")


class TorchPolicy:
    """Checkpoint (FORMATS.md "Checkpoints"): Actor(meta.block_dim, meta.history), deterministic mean."""

    def __init__(self, path: str):
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001
            raise EvalError(f"{path}: cannot load checkpoint ({e})")
        if not isinstance(ck, dict) or ck.get("format") != "yahmp-1":
            raise EvalError(f"{path}: not a yahmp-1 checkpoint")
        meta = dict(ck.get("meta") or {})
        need = {"joint_names", "physics_dt", "control_dt", "ref_vel", "history", "obs_layout", "block_dim", "kp", "kd",
                "action_scale", "effort_limit", "default_joint_pos", "residual"}
        if need - set(meta):
            raise EvalError(f"{path}: the checkpoint meta lacks {sorted(need - set(meta))}")
        check_meta(meta, path)
        self.meta = meta
        self.actor = Actor(meta["block_dim"], meta["history"], future=meta.get("future", 0))
        try:
            self.actor.load_state_dict(ck["actor"])
        except (KeyError, RuntimeError, TypeError, AttributeError) as e:
            raise EvalError(f"{path}: the actor weights do not match the meta (history {meta['history']}, block_dim "
                            f"{meta['block_dim']}): {str(e).strip().splitlines()[0]}") from None
        self.actor.eval()
        self.device = "cpu"

    def to(self, device: str):
        self.device = device; self.actor.to(device)
        return self

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(obs, np.float32)).to(self.device)
        return self.actor(x).cpu().numpy().astype(np.float64)


def onnx_meta(path: str) -> dict:
    """The released policy's metadata_props (FORMATS.md "ONNX metadata") as a checkpoint meta dict (effort limits
    from the motor table)."""
    import onnx
    try:
        md = {p.key: p.value for p in onnx.load(path, load_external_data=False).metadata_props}
    except Exception as e:  # noqa: BLE001 (missing file, random bytes: protobuf's DecodeError)
        raise EvalError(f"{path}: not a readable ONNX model ({type(e).__name__}: {str(e).strip()[:200]})") from None
    need = {"observation_terms_layout", "joint_names", "body_names", "anchor_body_name", "physics_dt", "control_dt",
            "joint_stiffness", "joint_damping", "action_scale", "default_joint_pos", "observation_dim"}
    if need - set(md):
        raise EvalError(f"{path}: not a YAHMP policy: its metadata lacks {sorted(need - set(md))}")
    try:
        return _onnx_meta(path, md)
    except (ValueError, KeyError, TypeError, IndexError, ZeroDivisionError) as e:
        raise EvalError(f"{path}: unreadable YAHMP metadata ({type(e).__name__}: {e})") from None


def _onnx_meta(path: str, md: dict) -> dict:
    floats = lambda k: [float(x) for x in md[k].strip(",").split(",")]  # noqa: E731
    layout = {t["name"]: list(t["slice"]) for t in json.loads(md["observation_terms_layout"])}
    cmd = int(md.get("motion_command_dim", layout["command"][1]))
    hist = (layout["history"][1] - layout["history"][0]) // layout["history"][0] if "history" in layout else 0
    if md.get("action_semantics") not in ("residual_joint_position", "default_offset_joint_position", "joint_position"):
        raise EvalError(f"{path}: unknown action_semantics {md.get('action_semantics')}")
    if float(md.get("action_offset", 0) or 0) != 0.0:
        raise EvalError(f"{path}: action_offset != 0 is not supported")
    return {"joint_names": [s for s in md["joint_names"].split(",") if s], "tracked_bodies": md["body_names"].split(","),
            "anchor_body": md["anchor_body_name"], "physics_dt": float(md["physics_dt"]),
            "control_dt": float(md["control_dt"]), "decimation": round(float(md["control_dt"]) / float(md["physics_dt"])),
            "kp": floats("joint_stiffness"), "kd": floats("joint_damping"), "action_scale": floats("action_scale"),
            "effort_limit": floats("effort_limit") if "effort_limit" in md else list(mechanics_gains()[3]),
            "default_joint_pos": floats("default_joint_pos"),
            "residual": md["action_semantics"] == "residual_joint_position", "ref_vel": cmd == 64, "history": hist,
            "command_dim": cmd, "block_dim": layout["command"][1] + 93 if "actions" in layout else None,
            "obs_dim": int(md["observation_dim"]), "obs_layout": layout, "actuation": md.get("actuation", "mechanics"),
            "motion_command_class": md.get("motion_command_class", ""),
            **({"future": (layout["future"][1] - layout["future"][0]) // cmd,
                "future_spacing": int(md.get("future_spacing", 4))} if "future" in layout else {})}


class OnnxPolicy:
    """ONNX actor (input `obs` [N, obs_dim], output `actions` [N, 29], normalizer inside), run with onnxruntime."""

    def __init__(self, path: str):
        import onnxruntime as ort
        self.path, self.meta = path, onnx_meta(path)
        check_meta(self.meta, path)
        so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
        try:
            self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001
            raise EvalError(f"{path}: onnxruntime cannot load it ({str(e).strip()[:200]})") from None
        shape = self.sess.get_inputs()[0].shape
        if len(shape) != 2 or shape[1] != self.meta["obs_dim"]:
            raise EvalError(f"{path}: input shape {shape} does not match observation_dim {self.meta['obs_dim']}")
        self.inp = self.sess.get_inputs()[0].name
        self.batch1 = self.sess.get_inputs()[0].shape[0] == 1

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.ascontiguousarray(obs, np.float32)
        if self.batch1 and len(obs) != 1:
            return np.concatenate([self.sess.run(None, {self.inp: o[None]})[0] for o in obs]).astype(np.float64)
        return self.sess.run(None, {self.inp: obs})[0].astype(np.float64)


# ----------------------------------------------------------------------------------------------------------
# TWIST2, the paper's external baseline (Sec. "Comparison with TWIST2", TWIST2 row of the tracking-performance
# table), under the same protocol: its released low-level policy (ONNX input `input` [N, 1432], output `output`
# [N, 29], no metadata) with its own observation, default pose, PD gains, action scale and action clipping.
# Facts from TWIST2's public code (amazon-far/TWIST2, read in its public forks xiangyang-95/TWIST2 for deploy_real/
# and andyrunrunrun/TWIST2 for legged_gym/ and rot_utils; other forks carry the same values):
#   [sim] deploy_real/server_low_level_g1_sim.py        its MuJoCo sim2sim low-level controller
#   [srv] deploy_real/server_motion_lib.py              build_mimic_obs: the mimic command it streams
#   [env] legged_gym/legged_gym/envs/g1/g1_mimic_future.py       compute_observations, _get_mimic_obs
#   [cfg] legged_gym/legged_gym/envs/g1/g1_mimic_future_config.py, g1_mimic_distill_config.py
#   [rot] deploy_real/data_utils/rot_utils.py           quatToEuler (roll, pitch, yaw; w-first quaternion)
# and from the YAHMP authors' runs of this file (fabio-amadio/yahmp):
#   [yahmp] src/yahmp/scripts/deploy/run_twist2_onnx_mujoco.py,
#           src/yahmp/scripts/evaluation/evaluate_twist2_onnx_success_parallel.py
# The ONNX graph itself slices its input at 35, 127, 1397 (mimic, proprioception, history, future).
# ----------------------------------------------------------------------------------------------------------
TWIST2_MIMIC, TWIST2_PROPRIO, TWIST2_HISTORY = 35, 92, 10  # [cfg] n_mimic_obs_single 6 + 29, n_proprio 3 + 2 + 3*29, history_len
TWIST2_OBS_DIM = (TWIST2_MIMIC + TWIST2_PROPRIO) * (1 + TWIST2_HISTORY) + TWIST2_MIMIC  # 127 * 11 + 35 = 1432
# joint order = JOINT_NAMES ([yahmp] TWIST2_G1_JOINT_NAMES); [sim] default_dof_pos = [cfg] default_joint_angles
TWIST2_DEFAULT_JOINT_POS = np.array([-0.2, 0.0, 0.0, 0.4, -0.2, 0.0] * 2 + [0.0] * 3
                                    + [0.0, 0.4, 0.0, 1.2, 0.0, 0.0, 0.0] + [0.0, -0.4, 0.0, 1.2, 0.0, 0.0, 0.0])
TWIST2_KP = np.array([100, 100, 100, 150, 40, 40] * 2 + [150] * 3 + [40, 40, 40, 40, 4, 4, 4] * 2, float)  # [sim] stiffness
TWIST2_KD = np.array([2, 2, 2, 4, 2, 2] * 2 + [4] * 3 + [5, 5, 5, 5, 0.2, 0.2, 0.2] * 2)  # [sim] damping
TWIST2_TORQUE_LIMIT = TWIST2_KP.copy()  # [sim] torque_limits: the same numbers as its stiffness
TWIST2_ACTION_SCALE, TWIST2_ACTION_CLIP = 0.5, 10.0  # [sim] action_scale 0.5 on every joint; np.clip(raw_action, -10, 10)
TWIST2_ANG_VEL_SCALE, TWIST2_JOINT_VEL_SCALE = 0.25, 0.05  # [sim] ang_vel * 0.25, dof_vel * 0.05
TWIST2_ANKLES = [4, 5, 10, 11]  # [sim] ankle_idx, [env]: the ankle joint velocities are observed as 0


def twist2_roll_pitch(q):
    """Roll and pitch of w-first quaternions (..., 4), as [rot] quatToEuler."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))


def twist2_mimic_command(clip: dict) -> np.ndarray:
    """TWIST2's mimic command for every frame (T, 35): [v_xy in the reference pelvis frame, pelvis height, roll,
    pitch, yaw rate in the reference pelvis frame, q_ref (29)] ([env] _get_mimic_obs student mimic_obs_buf;
    [srv] build_mimic_obs)."""
    q = clip["body_quat_w"][:, 0]
    v = quat_rotate_inv(q, clip["body_lin_vel_w"][:, 0])
    w = quat_rotate_inv(q, clip["body_ang_vel_w"][:, 0])
    roll, pitch = twist2_roll_pitch(q)
    return np.concatenate([v[:, :2], clip["body_pos_w"][:, 0, 2:3], roll[:, None], pitch[:, None], w[:, 2:3],
                           clip["joint_pos"]], 1).astype(np.float32)


def twist2_proprioception(qpos, qvel, last_action) -> np.ndarray:
    """TWIST2's proprioception (92,) of one robot: [0.25 w_base (pelvis frame, qvel[3:6]), roll, pitch,
    q - q_default (TWIST2's), 0.05 qd with the 4 ankle joints at 0, its previous raw (unclipped) action] ([sim])."""
    roll, pitch = twist2_roll_pitch(qpos[3:7])
    qd = qvel[6:] * TWIST2_JOINT_VEL_SCALE
    qd[TWIST2_ANKLES] = 0.0
    return np.concatenate([qvel[3:6] * TWIST2_ANG_VEL_SCALE, [roll, pitch], qpos[7:] - TWIST2_DEFAULT_JOINT_POS, qd,
                           last_action]).astype(np.float32)


class Twist2Controller:
    """One TWIST2 rollout on one clip. At control step k (robot state k, reference frame k): observation
    [mimic_k, proprio_k | the 10 previous [mimic, proprio] blocks, oldest first, zeros before the start ([sim]
    proprio_history_buf; [yahmp] history init `zeros`) | future = mimic_k ([cfg] tar_motion_steps_future = [0];
    [sim] future_obs = action_mimic)] -> raw action a -> joint targets q_default + 0.5 clip(a, -10, 10) ([sim])."""

    def __init__(self, clip: dict, net):
        self.mimic = twist2_mimic_command(clip)  # (T, 35)
        self.history = np.zeros((TWIST2_HISTORY, TWIST2_MIMIC + TWIST2_PROPRIO), np.float32)
        self.last_action = np.zeros(29, np.float32)
        self.net = net  # (1, 1432) float32 -> (1, 29)

    def __call__(self, k: int, qpos, qvel):
        """Joint targets (29,) and the raw action (29,) for robot state (qpos, qvel) at control step k."""
        current = np.concatenate([self.mimic[k], twist2_proprioception(qpos, qvel, self.last_action)])
        obs = np.concatenate([current, self.history.reshape(-1), self.mimic[k]])[None]  # (1, 1432)
        self.history = np.concatenate([self.history[1:], current[None]])  # [sim]: appended after it is read
        a = np.asarray(self.net(obs), np.float64)[0]
        self.last_action = a.astype(np.float32)
        return TWIST2_DEFAULT_JOINT_POS + TWIST2_ACTION_SCALE * np.clip(a, -TWIST2_ACTION_CLIP, TWIST2_ACTION_CLIP), a


def twist2_meta() -> dict:
    """What the rollout needs of a TWIST2 policy: its PD gains and torque limits (applied to the actuators)."""
    return {"kp": TWIST2_KP.tolist(), "kd": TWIST2_KD.tolist(), "effort_limit": TWIST2_TORQUE_LIMIT.tolist(),
            "default_joint_pos": TWIST2_DEFAULT_JOINT_POS.tolist(), "action_scale": [TWIST2_ACTION_SCALE] * 29}


class Twist2Policy:
    """TWIST2's released ONNX low-level policy (--twist2); `controller(clip)` gives the per-rollout adapter."""

    def __init__(self, path: str):
        import onnxruntime as ort
        so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
        try:
            self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001
            raise EvalError(f"{path}: cannot load ONNX ({e})")
        i, o = self.sess.get_inputs()[0], self.sess.get_outputs()[0]
        if len(i.shape) != 2 or i.shape[1] != TWIST2_OBS_DIM or len(o.shape) != 2 or o.shape[1] != 29:
            raise EvalError(f"{path}: not a TWIST2 policy (input {i.shape}, output {o.shape}; want [N, {TWIST2_OBS_DIM}], [N, 29])")
        self.inp = i.name
        self.meta = twist2_meta()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.sess.run(None, {self.inp: np.ascontiguousarray(obs, np.float32)})[0]

    def controller(self, clip: dict) -> Twist2Controller:
        return Twist2Controller(clip, self)


def load_policy(kind: str, path: str):
    return TorchPolicy(path) if kind == "ckpt" else Twist2Policy(path) if kind == "twist2" else OnnxPolicy(path)


# ----------------------------------------------------------------------------------------------------------
# Rollouts. A record holds the robot state at every control step k = 0..n-1 (compared with reference frame k),
# the actuator forces of the 4 physics steps after step k, and the failure step (-1 = none).
# ----------------------------------------------------------------------------------------------------------
class Contacts:
    """Failure test: a torso_link geom in contact with the geom named "floor" (whichever body holds it)."""

    def __init__(self, m: mujoco.MjModel):
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        if self.floor < 0:
            raise EvalError("model has no geom named 'floor'")
        torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
        self.torso = np.flatnonzero(m.geom_bodyid == torso)

    def torso_floor(self, d: mujoco.MjData) -> bool:
        if d.ncon == 0:
            return False
        g = d.contact.geom[: d.ncon]
        return bool(np.any(((g[:, 0] == self.floor) & np.isin(g[:, 1], self.torso)) |
                           ((g[:, 1] == self.floor) & np.isin(g[:, 0], self.torso))))


def start_is_valid(m: mujoco.MjModel, clip: dict) -> bool:
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = reference_state(clip, 0)
    mujoco.mj_forward(m, d)
    return not Contacts(m).torso_floor(d)


MAX_QVEL = 1e3  # a state with |qvel| above this (m/s, rad/s) has diverged: flagged `unstable`, counted as a failure


def _new_record(n: int) -> dict:
    return {"qpos": np.full((n, 36), np.nan), "qvel": np.full((n, 35), np.nan), "xpos": np.full((n, 30, 3), np.nan),
            "xquat": np.full((n, 30, 4), np.nan), "tau": np.full((max(n - 1, 0), DECIMATION, 29), np.nan),
            "fail_step": -1, "n": n, "flag": ""}


def replay_reference(m: mujoco.MjModel, clip: dict) -> dict:
    """The perfect tracker: the reference replayed kinematically (no policy, no dynamics; torques are NaN)."""
    d, con = mujoco.MjData(m), Contacts(m)
    n = len(clip["joint_pos"]); rec = _new_record(n)
    for k in range(n):
        d.qpos[:], d.qvel[:] = reference_state(clip, k)
        mujoco.mj_forward(m, d)
        rec["qpos"][k], rec["qvel"][k], rec["xpos"][k], rec["xquat"][k] = d.qpos, d.qvel, d.xpos[1:], d.xquat[1:]
        if con.torso_floor(d):
            rec["fail_step"] = k
            break
    return rec


def rollout_mujoco(m: mujoco.MjModel, clip: dict, policy, meta: dict, keep_actions: bool = False) -> dict:
    """Closed-loop rollout in C MuJoCo. Per control step: mj_step1 (state k: kinematics, contacts), observe,
    compare, act (q_target = q_ref[k] or q_nom, + alpha a; eqs. 4-6), mj_step2, then 3 more mj_step.
    A policy with a `controller(clip)` (TWIST2) builds its own observation and joint targets from state k."""
    m = _copy_with_gains(m, meta)
    d, con = mujoco.MjData(m), Contacts(m)
    n = len(clip["joint_pos"]); rec = _new_record(n)
    ctrl = policy.controller(clip) if hasattr(policy, "controller") else None
    cmd = motion_command(clip, meta["ref_vel"]) if ctrl is None else None
    q_nom, alpha = np.asarray(meta["default_joint_pos"]), np.asarray(meta["action_scale"])
    hist = History(1, meta["block_dim"], meta["history"]) if ctrl is None else None
    last_action = np.zeros((1, 29))
    d.qpos[:], d.qvel[:] = reference_state(clip, 0)
    nwarn = lambda: int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)  # noqa: E731
    actions = []
    for k in range(n):
        mujoco.mj_step1(m, d)  # position/velocity stages at state k (xpos, contacts)
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.abs(d.qvel) < MAX_QVEL)) or nwarn() > 0:
            rec["flag"], rec["fail_step"] = "unstable", k
            break
        rec["qpos"][k], rec["qvel"][k], rec["xpos"][k], rec["xquat"][k] = d.qpos, d.qvel, d.xpos[1:], d.xquat[1:]
        if con.torso_floor(d):
            rec["fail_step"] = k
            break
        if k == n - 1:
            break
        if ctrl is not None:
            d.ctrl[:], a = ctrl(k, d.qpos, d.qvel)
            a = a[None]
        else:
            block = np.concatenate([cmd[k:k + 1], proprioception(d.qpos[None], d.qvel[None], last_action, q_nom)], 1)
            if k == 0:
                hist.reset(block)
            obs = hist.actor_input(block)
            if meta.get("future", 0) > 0:  # --future K: the commands ahead in the clip
                obs = np.concatenate([obs, future_block(cmd, k, meta["future"], meta["future_spacing"])[None]], 1)
            a = policy(obs)  # (1, 29)
            base = clip["joint_pos"][k] if meta["residual"] else q_nom
            d.ctrl[:] = base + alpha * a[0]
        last_action = a
        if keep_actions:
            actions.append(a[0].copy())
        mujoco.mj_step2(m, d)
        rec["tau"][k, 0] = d.actuator_force
        for s in range(1, DECIMATION):
            mujoco.mj_step(m, d)
            rec["tau"][k, s] = d.actuator_force
    if keep_actions:
        rec["actions"] = np.array(actions)
    return rec


def _copy_with_gains(m: mujoco.MjModel, meta: dict) -> mujoco.MjModel:
    m = copy.copy(m)
    apply_gains(m, meta["kp"], meta["kd"], meta["effort_limit"])
    return m


# ----------------------------------------------------------------------------------------------------------
# Metrics (paper Sec. "Simulation Evaluation", tab:ablation_results)
# ----------------------------------------------------------------------------------------------------------
ERROR_METRICS = ["e_base_p", "e_base_R", "e_bodies_p", "e_bodies_R", "e_q", "e_qd"]
TORQUE_METRICS = [f"tau_{s}_{g}" for g in ("all", "upper", "lower") for s in ("mean", "max")]
METRICS = ERROR_METRICS + TORQUE_METRICS
UNITS = {"e_base_p": "m", "e_base_R": "rad", "e_bodies_p": "m", "e_bodies_R": "rad", "e_q": "rad", "e_qd": "rad/s"}
UNITS.update({k: "Nm" for k in TORQUE_METRICS})
CONVENTIONS = ("e_base_p, e_base_R: robot pelvis vs reference pelvis in the WORLD frame (position error in m, "
               "rotation angle of R_ref^T R in rad). e_bodies_p, e_bodies_R: mean over the 9 key bodies (torso, knees, "
               "ankle-roll links, elbows, wrist-yaw links) with the reference bodies moved to the robot as in training: "
               "p_ref' = R_yaw (p_ref - p_ref_pelvis) + [x_pelvis, y_pelvis, z_ref_pelvis], q_ref' = q_yaw q_ref, "
               "q_yaw = yaw part of q_pelvis q_ref_pelvis^-1. e_q, e_qd: L2 norm over the 29 joints. Per control step, "
               "averaged over the steps of a clip up to (and including) a failure, then mean +- std over clips. "
               "Torques: |actuator_force| of every physics step; mean over steps and joints, max over the rollout, "
               "for all joints, upper body (waist, arms) and lower body (legs). A rollout flagged `unstable` (non-finite state, "
               "|qvel| > 1e3 or MuJoCo's bad-acceleration warning) counts as a failure and is left out of the metric means.")


def step_errors(rec: dict, clip: dict, eval_ids: list[int]) -> dict:
    """Per-step errors (n_eval,) for the steps the robot lived (0..fail_step or 0..n-1)."""
    if rec["flag"] == "unstable":
        n = rec["fail_step"]  # the unstable state itself is not measured
    else:
        n = rec["fail_step"] + 1 if rec["fail_step"] >= 0 else rec["n"]
    qp, qv, xp, xq = rec["qpos"][:n], rec["qvel"][:n], rec["xpos"][:n], rec["xquat"][:n]
    rp, rq = clip["body_pos_w"][:n], clip["body_quat_w"][:n]
    e = {"e_base_p": np.linalg.norm(qp[:, :3] - rp[:, 0], axis=-1), "e_base_R": quat_angle(rq[:, 0], qp[:, 3:7]),
         "e_q": np.linalg.norm(qp[:, 7:] - clip["joint_pos"][:n], axis=-1),
         "e_qd": np.linalg.norm(qv[:, 6:] - clip["joint_vel"][:n], axis=-1)}
    q_yaw = yaw_quat(quat_mul(qp[:, 3:7], quat_conj(rq[:, 0])))[:, None]  # (n, 1, 4)
    anchor = np.concatenate([qp[:, None, :2], rp[:, None, 0, 2:3]], -1)  # (n, 1, 3)
    b_rp = quat_rotate(np.broadcast_to(q_yaw, rp[:, eval_ids].shape[:-1] + (4,)), rp[:, eval_ids] - rp[:, :1]) + anchor
    b_rq = quat_mul(np.broadcast_to(q_yaw, rq[:, eval_ids].shape), rq[:, eval_ids])
    e["e_bodies_p"] = np.linalg.norm(xp[:, eval_ids] - b_rp, axis=-1).mean(-1)
    e["e_bodies_R"] = quat_angle(b_rq, xq[:, eval_ids]).mean(-1)
    return e


def clip_metrics(rec: dict, clip: dict, eval_ids: list[int]) -> dict:
    """Time-averaged errors, torque statistics, success and completion of one rollout."""
    e = step_errors(rec, clip, eval_ids)
    out = {k: float(np.mean(v)) if len(v) else float("nan") for k, v in e.items()}
    n_act = (rec["fail_step"] if rec["fail_step"] >= 0 else rec["n"] - 1)
    tau = np.abs(rec["tau"][:n_act])  # (n_act, 4, 29)
    for g, ids in (("all", slice(None)), ("upper", UPPER), ("lower", LOWER)):
        t = tau[..., ids]
        out[f"tau_mean_{g}"] = float(np.mean(t)) if t.size and np.all(np.isfinite(t)) else float("nan")
        out[f"tau_max_{g}"] = float(np.max(t)) if t.size and np.all(np.isfinite(t)) else float("nan")
    total = max(rec["n"] - 1, 1)
    out["success"] = bool(rec["fail_step"] < 0 and rec["flag"] == "")
    out["completion"] = 1.0 if rec["fail_step"] < 0 else rec["fail_step"] / total  # a flagged full run is complete
    out["fail_step"] = int(rec["fail_step"])
    out["steps"] = int(rec["n"])
    out["seconds"] = (rec["n"] - 1) * CONTROL_DT
    out["flag"] = rec["flag"]
    return out


def eval_body_ids(m: mujoco.MjModel) -> list[int]:
    return [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) - 1 for b in EVAL_BODIES]


# ----------------------------------------------------------------------------------------------------------
# Work units (clips or windows) and the CPU process pool
# ----------------------------------------------------------------------------------------------------------
def make_units(files: list[Path], max_seconds: float, windows: float) -> list[tuple]:
    """(name, file, lo, hi) per clip or window; windows of S s, the last one kept if at least one control step."""
    units = []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            T = len(z["joint_pos"]) if "joint_pos" in z.files else 0
        if max_seconds > 0:
            T = min(T, int(round(max_seconds * 50)) + 1)
        if windows > 0:
            w = int(round(windows * 50))
            for i, lo in enumerate(range(0, max(T - 1, 1), w)):
                units.append((f"{f.stem}@{lo / 50:g}s", f, lo, min(lo + w + 1, T)))
        else:
            units.append((f.stem, f, 0, T))
    return units


_WORKER: dict = {}


def _worker_init(model_path: str):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent alone handles it
    torch.set_num_threads(1)
    _WORKER["m"] = load_model(model_path)


def _eval_unit(task):
    """One (policy, unit) rollout in a worker; returns the per-clip result."""
    (pkind, ppath), (name, f, lo, hi), wrist_zero, keep = task
    m = _WORKER["m"]
    key = (pkind, ppath)
    if key not in _WORKER:
        _WORKER[key] = load_policy(pkind, ppath)
    pol = _WORKER[key]
    body_names = [m.body(i).name for i in range(1, 31)]
    clip = slice_clip(load_clip(f, body_names), lo, hi, name)
    if wrist_zero:
        clip = zero_wrists(m, clip)
    res = {"clip": name, "file": str(f), "frame0": lo}
    if len(clip["joint_pos"]) < 2:
        return dict(res, valid=False, flag="shorter than one control step")
    if not start_is_valid(m, clip):
        return dict(res, valid=False, flag="torso on the floor at the first frame")
    t0 = time.time()
    rec = rollout_mujoco(m, clip, pol, pol.meta)
    res.update(clip_metrics(rec, clip, eval_body_ids(m)), valid=True, wall=time.time() - t0)
    if keep:
        res["trace"] = _trace(rec, clip)
    return res


def _trace(rec: dict, clip: dict) -> dict:
    """What the trace figure and the video need: robot/reference joints and qpos, torques (substep mean)."""
    return {"q": rec["qpos"][:, 7:], "q_ref": clip["joint_pos"], "tau": rec["tau"].mean(1), "qpos": rec["qpos"],
            "ref_qpos": np.array([reference_state(clip, k)[0] for k in range(len(clip["joint_pos"]))])}


def wrist_modes(spec: str, n: int) -> list[bool]:
    """--wrist-ref: one of recorded/zero, or one per policy; returns `zero` flags per policy."""
    vals = [v.strip() for v in spec.split(",")]
    if any(v not in ("recorded", "zero") for v in vals) or len(vals) not in (1, n):
        raise EvalError(f"--wrist-ref must be `recorded` or `zero`, once or once per policy ({n}); got {spec!r}")
    return [v == "zero" for v in (vals * n if len(vals) == 1 else vals)]


def spawn_pool(workers: int, initializer=None, initargs=()):
    """The worker processes. Spawn, not fork: a forked child of a process whose torch/Warp threads are running (a
    test session, a notebook) can deadlock. They are born ignoring SIGINT (an ignored signal stays so across exec, and
    Python then installs no KeyboardInterrupt handler): Ctrl-C reaches the whole process group, and a worker still
    importing printed a traceback; the parent alone handles it. The cost: a Ctrl-C in the milliseconds the pool takes
    to start (35 ms for 2 workers, 0.3 s for 16, measured under load) is ignored. A SIGTERM then waits for the pool,
    which is stopped before the SIGTERM is sent again to this process, to its restored handler."""
    spawn = lambda: multiprocessing.get_context("spawn").Pool(workers, initializer, initargs)  # noqa: E731
    if threading.current_thread() is not threading.main_thread():
        return spawn()  # signal dispositions are the main thread's to set
    pending = []
    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    old_term = signal.signal(signal.SIGTERM, lambda signum, frame: pending.append(signum))
    try:
        pool = spawn()
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    if pending and old_term != signal.SIG_IGN:
        pool.terminate()
        pool.join()
        os.kill(os.getpid(), signal.SIGTERM)  # the stop it waited for: the script's handler, or the default action
    return pool


def run_mujoco(policies, units, args, keep: set) -> list[list[dict]]:
    nproc = args.num_procs or os.cpu_count() or 1
    wz = wrist_modes(args.wrist_ref, len(policies))
    tasks = [(p, u, wz[i], u[0] in keep and i == 0) for i, p in enumerate(policies) for u in units]
    if nproc == 1:
        _worker_init(args.model)
        flat = [_eval_unit(t) for t in tasks]
    else:
        order = sorted(range(len(tasks)), key=lambda i: -(tasks[i][1][3] - tasks[i][1][2]))  # longest clips first
        with spawn_pool(nproc, _worker_init, (args.model,)) as pool:  # terminated at the end
            done = pool.map(_eval_unit, [tasks[i] for i in order], chunksize=1)
        flat = [None] * len(tasks)
        for i, r in zip(order, done):
            flat[i] = r
    return [flat[i * len(units):(i + 1) * len(units)] for i in range(len(policies))]


# ----------------------------------------------------------------------------------------------------------
# Aggregation, statistics, tables (paper's tracking-error and torque tables; ablation-table format)
# ----------------------------------------------------------------------------------------------------------
def read_categories(path: str) -> dict:
    """clip stem -> category, from a Markdown table with `file` and `category` columns or a CSV (file,category)."""
    if not path:
        return {}
    text = Path(path).read_text()
    out, header = {}, None
    if path.endswith(".csv"):
        for row in csv.DictReader(text.splitlines()):
            out[Path(row["file"]).stem] = row["category"]
        return out
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None if not line.strip() else header
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells if ("file" in cells and "category" in cells) else None
            continue
        if set("".join(cells)) <= set("-: "):
            continue
        if len(cells) == len(header):
            out[Path(cells[header.index("file")]).stem] = cells[header.index("category")]
    return out


def summarize(results: list[dict]) -> dict:
    """Success rate, completion ratio and mean/std of every metric over all valid clips and successful clips."""
    valid = [r for r in results if r.get("valid")]
    succ = [r for r in valid if r["success"]]
    out = {"clips": len(results), "valid": len(valid), "invalid": [r["clip"] for r in results if not r.get("valid")],
           "successes": len(succ), "success_rate": len(succ) / len(valid) if valid else float("nan"),
           "completion_mean": float(np.mean([r["completion"] for r in valid])) if valid else float("nan"),
           "flagged": {r["clip"]: r["flag"] for r in valid if r.get("flag")}, "seconds": float(sum(r["seconds"] for r in valid)),
           "simulated_seconds": float(sum(r["seconds"] * r["completion"] for r in valid))}
    measured = [r for r in valid if r.get("flag") != "unstable"]  # an unstable rollout counts as a failure, not a number
    for subset, rs in (("all", measured), ("success", succ)):
        out[subset] = {}
        for k in METRICS:
            v = np.array([r[k] for r in rs], float)
            v = v[np.isfinite(v)]
            out[subset][k] = {"mean": float(v.mean()) if len(v) else float("nan"),
                              "std": float(v.std()) if len(v) else float("nan"), "n": int(len(v))}
    return out


def holm(pvals: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values."""
    p = np.asarray(pvals, float); order = np.argsort(p); adj = np.empty_like(p); run = 0.0
    for rank, i in enumerate(order):
        run = max(run, min(1.0, (len(p) - rank) * p[i]))
        adj[i] = run
    return adj.tolist()


def wilcoxon_vs_reference(per_policy: list[list[dict]], names: list[str]) -> dict:
    """Paired per-clip Wilcoxon signed-rank tests of every metric against the first policy (clips valid for both),
    Holm-corrected over all (policy, metric) tests."""
    from scipy.stats import wilcoxon
    tests = []
    ok = lambda r: r.get("valid") and r.get("flag") != "unstable"  # noqa: E731
    ref = {r["clip"]: r for r in per_policy[0] if ok(r)}
    for name, res in zip(names[1:], per_policy[1:]):
        for k in METRICS:
            pairs = [(ref[r["clip"]][k], r[k]) for r in res if ok(r) and r["clip"] in ref]
            pairs = [(a, b) for a, b in pairs if np.isfinite(a) and np.isfinite(b)]
            diff = [b - a for a, b in pairs]
            if len(pairs) < 2 or not np.any(np.abs(diff) > 0):
                p, stat = float("nan"), float("nan")
            else:
                stat, p = wilcoxon([b for _, b in pairs], [a for a, _ in pairs])
                stat, p = float(stat), float(p)
            tests.append({"policy": name, "metric": k, "n": len(pairs), "median_diff": float(np.median(diff)) if diff else float("nan"),
                          "statistic": stat, "p": p})
    finite = [i for i, t in enumerate(tests) if np.isfinite(t["p"])]
    adj = holm([tests[i]["p"] for i in finite]) if finite else []
    for i, a in zip(finite, adj):
        tests[i]["p_holm"] = a
    for t in tests:
        t.setdefault("p_holm", float("nan"))
    return {"reference": names[0], "tests": tests}


TABLE_COLS = ["success_rate", "completion_mean"] + METRICS
HEADERS = {"success_rate": "success", "completion_mean": "completion", "e_base_p": "e_base^p [m]",
           "e_base_R": "e_base^R [rad]", "e_bodies_p": "e_bodies^p [m]", "e_bodies_R": "e_bodies^R [rad]",
           "e_q": "e_q [rad]", "e_qd": "e_qd [rad/s]", "tau_mean_all": "|tau| mean all", "tau_max_all": "|tau| max all",
           "tau_mean_upper": "|tau| mean upper", "tau_max_upper": "|tau| max upper", "tau_mean_lower": "|tau| mean lower",
           "tau_max_lower": "|tau| max lower"}
LATEX = {"success_rate": "Success", "completion_mean": "Compl.", "e_base_p": r"$e^{p}_{\mathrm{base}}$ [m]",
         "e_base_R": r"$e^{R}_{\mathrm{base}}$ [rad]", "e_bodies_p": r"$e^{p}_{\mathrm{bodies}}$ [m]",
         "e_bodies_R": r"$e^{R}_{\mathrm{bodies}}$ [rad]", "e_q": r"$e_{q}$ [rad]", "e_qd": r"$e_{\dot q}$ [rad/s]",
         **{k: r"$|\tau|$ " + k.split("_")[1] + " " + k.split("_")[2] + " [Nm]" for k in TORQUE_METRICS}}


def table_rows(summaries: list[dict], names: list[str], subset: str) -> list[dict]:
    """Per policy and column: mean, std, relative change to the first policy, bold (lowest mean; highest for success)."""
    rows = [{"name": n} for n in names]
    for col in TABLE_COLS:
        if col in ("success_rate", "completion_mean"):
            vals = [(s[col], float("nan")) for s in summaries]
        else:
            vals = [(s[subset][col]["mean"], s[subset][col]["std"]) for s in summaries]
        means = np.array([v[0] for v in vals], float)
        best = (np.nanmax(means) if col in ("success_rate", "completion_mean") else np.nanmin(means)) if np.any(np.isfinite(means)) else None
        for i, (mu, sd) in enumerate(vals):
            rel = (mu - vals[0][0]) / abs(vals[0][0]) if i > 0 and vals[0][0] not in (0.0,) and np.isfinite(vals[0][0]) else None
            rows[i][col] = {"mean": mu, "std": sd, "rel": rel, "bold": bool(best is not None and len(names) > 1 and mu == best)}
    return rows


def _fmt(c: dict, col: str, latex: bool) -> str:
    if not np.isfinite(c["mean"]):
        return "-"
    if col == "success_rate":
        s = f"{100 * c['mean']:.1f}" + (r"\%" if latex else "%")
    elif col == "completion_mean":
        s = f"{c['mean']:.3f}"
    else:
        prec = 1 if col.startswith("tau") else 3
        s = f"{c['mean']:.{prec}f}" + ((r" $\pm$ " if latex else " ± ") + f"{c['std']:.{prec}f}" if np.isfinite(c["std"]) else "")
    if c["bold"]:
        s = (r"\textbf{" + s + "}") if latex else f"**{s}**"
    if c["rel"] is not None and np.isfinite(c["rel"]):
        s += f" ({100 * c['rel']:+.0f}" + (r"\%)" if latex else "%)")
    return s


def write_tables(out: Path, summaries: list[dict], names: list[str], header: str) -> None:
    """table.md, table.tex (booktabs) and table.csv: all valid clips, then successful clips only."""
    md, tex = [f"<!-- {header} -->", ""], ["% " + header, ""]
    rows_csv = []
    for subset, title in (("all", "all valid clips"), ("success", "successful clips only")):
        rows = table_rows(summaries, names, subset)
        md += [f"### Tracking errors and torques, {title}", "",
               "| policy | " + " | ".join(HEADERS[c] for c in TABLE_COLS) + " |",
               "|---|" + "---|" * len(TABLE_COLS)]
        md += ["| " + r["name"] + " | " + " | ".join(_fmt(r[c], c, False) for c in TABLE_COLS) + " |" for r in rows]
        md.append("")
        tex += [r"\begin{table}[t]", r"\centering", r"\caption{Tracking errors and torques, " + title + "}",
                r"\resizebox{\textwidth}{!}{%", r"\begin{tabular}{l" + "c" * len(TABLE_COLS) + "}", r"\toprule",
                "Policy & " + " & ".join(LATEX[c] for c in TABLE_COLS) + r" \\", r"\midrule"]
        tex += [r["name"].replace("_", r"\_") + " & " + " & ".join(_fmt(r[c], c, True) for c in TABLE_COLS) + r" \\" for r in rows]
        tex += [r"\bottomrule", r"\end{tabular}}", r"\end{table}", ""]
        for r in rows:
            row = {"subset": subset, "policy": r["name"]}
            for c in TABLE_COLS:
                row[c + "_mean"], row[c + "_std"], row[c + "_rel"] = r[c]["mean"], r[c]["std"], r[c]["rel"]
            rows_csv.append(row)
    (out / "table.md").write_text("\n".join(md))
    (out / "table.tex").write_text("\n".join(tex))
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows_csv[0]))
        w.writeheader(); w.writerows(rows_csv)


PER_CLIP_COLS = ["policy", "clip", "category", "file", "frame0", "valid", "success", "completion", "fail_step", "steps",
                 "seconds", "flag"] + METRICS


def write_per_clip(out: Path, per_policy: list[list[dict]], names: list[str], cats: dict) -> None:
    with open(out / "per_clip.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=PER_CLIP_COLS, extrasaction="ignore")
        w.writeheader()
        for name, res in zip(names, per_policy):
            for r in res:
                w.writerow({"policy": name, "category": category_of(r["clip"], cats), **r})


def category_of(clip: str, cats: dict) -> str:
    return cats.get(clip.split("@")[0], "")


def per_category(per_policy, names, cats) -> dict:
    out = {}
    for name, res in zip(names, per_policy):
        groups: dict = {}
        for r in res:
            groups.setdefault(category_of(r["clip"], cats) or "-", []).append(r)
        out[name] = {c: summarize(rs) for c, rs in sorted(groups.items())}
    return out


def write_category_table(out: Path, cat_summ: dict) -> None:
    lines = ["| policy | category | valid | success | completion | e_base^p [m] | e_bodies^p [m] | e_q [rad] |",
             "|---|---|---|---|---|---|---|---|"]
    for name, cs in cat_summ.items():
        for c, s in cs.items():
            f = lambda k: f"{s['all'][k]['mean']:.3f}"  # noqa: E731
            lines.append(f"| {name} | {c} | {s['valid']} | {s['successes']}/{s['valid']} ({100 * s['success_rate']:.0f}%) | "
                         f"{s['completion_mean']:.3f} | {f('e_base_p')} | {f('e_bodies_p')} | {f('e_q')} |")
    (out / "table_categories.md").write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------------------
# Figures: box plots (paper's tracking-error figure), joint trace (paper's ankle figure)
# ----------------------------------------------------------------------------------------------------------
def write_box_plots(out: Path, per_policy, names, max_points: int = 50, seed: int = 0) -> list[Path]:
    """One panel per metric: median, IQR, 1.5-IQR whiskers, outliers hidden, dotted line at the reference median,
    translucent points for a random subset of clips. PNG and PDF."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(2, 6, figsize=(3.0 * 6, 6.5))
    for ax, k in zip(axes.ravel(), METRICS):
        data = [np.array([r[k] for r in res if r.get("valid") and r.get("flag") != "unstable" and np.isfinite(r.get(k, np.nan))])
                for res in per_policy]
        ax.boxplot([d if len(d) else [np.nan] for d in data], showfliers=False, widths=0.6)
        for i, d in enumerate(data):
            if len(d):
                q1, q3 = np.percentile(d, [25, 75])
                d = d[(d >= q1 - 1.5 * (q3 - q1)) & (d <= q3 + 1.5 * (q3 - q1))]  # outliers hidden, points too
                sel = rng.choice(len(d), min(max_points, len(d)), replace=False)
                ax.scatter(i + 1 + rng.uniform(-0.15, 0.15, len(sel)), d[sel], s=8, alpha=0.3, color="C0", lw=0)
        if len(data[0]):
            ax.axhline(np.median(data[0]), ls=":", color="k", lw=1)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{HEADERS.get(k, k)}" + ("" if k in ERROR_METRICS else " [Nm]"), fontsize=9)
    fig.tight_layout()
    paths = [out / "box_plots.png", out / "box_plots.pdf"]
    for p in paths:
        fig.savefig(p, dpi=120)
    plt.close(fig)
    return paths


def write_trace_plot(out: Path, trace: dict, clip: str, joint: str, policy: str) -> Path:
    """Reference vs robot joint angle and the joint's torque over time for one clip."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    j = JOINT_NAMES.index(joint)
    q, q_ref, tau = trace["q"][:, j], trace["q_ref"][:, j], trace["tau"][:, j]
    t = np.arange(len(q_ref)) * CONTROL_DT
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    a1.plot(t, q_ref, "g--", label="reference"); a1.plot(t[:len(q)], q, "C0", label=f"robot ({policy})")
    a1.set_ylabel(f"{joint} [rad]"); a1.legend(fontsize=8); a1.set_title(clip, fontsize=9)
    a2.plot(t[:len(tau)], tau, "C3"); a2.set_ylabel("torque [Nm]"); a2.set_xlabel("time [s]")
    fig.tight_layout()
    p = out / f"trace_{clip.replace('@', '_')}_{joint}.png"
    fig.savefig(p, dpi=120); fig.savefig(p.with_suffix(".pdf"))
    plt.close(fig)
    return p


# ----------------------------------------------------------------------------------------------------------
# --sim warp: all clips in parallel, one world per clip, padded to the longest, finished worlds frozen. The control
# loop runs on the device (torch views of the Warp arrays, no per-step host copy): reference tensors stacked once,
# observation and history, the policy, the failure tests and the metric sums; results are read back once per batch.
# ----------------------------------------------------------------------------------------------------------
WARP_SIZE_OVERFLOW = 1 | 2 | 4 | 8 | 16 | 128  # NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, NVMAX: rows/contacts dropped
WARP_FLAGS = ["", "unstable", "warp overflow"]  # rollout_warp's per-world flag codes
# summary.json "warp_timing" (--sim warp): one entry per batch in "batches" (plus its "policy" name and "batch" index),
# the same fields summed over the batches in "overall" (rates, ms and fractions recomputed from the sums; device
# fields and statuses per batch only), these descriptions in "fields". Console: one "[eval] warp:" line per batch.
WARP_TIMING_FIELDS = {
    "device": "Warp/torch device (cuda:N or cpu)", "device_name": "GPU name (torch.cuda.get_device_name) or cpu",
    "worlds": "worlds of the batch (clips or windows, one world each)",
    "control_steps": "control steps timed: 1 .. the last one run (step 0, which loads kernels and records graphs, is "
                     "left out); every world, ended (frozen) or not, is simulated at every step",
    "longest_clip_steps": "control steps of the batch's longest clip; control_steps is smaller where every world "
                          "ended earlier (checked every 16 steps), unless full_length",
    "full_length": "--full-length: the batch ran for its longest clip whatever the policy did",
    "setup_seconds": "clips to the device, put_model/put_data, buffers (before control step 0)",
    "first_step_seconds": "control step 0: kernel loading (compilation where not cached) and CUDA graph recording",
    "loop_seconds": "wall seconds of the timed control steps (steady state; the device synchronized at both ends)",
    "total_seconds": "the whole batch: setup, step 0, loop, read-back and per-clip results",
    "ms_per_control_step": "1e3 loop_seconds / control_steps: one 50 Hz step of all worlds (4 physics substeps)",
    "world_steps_per_second": "worlds x control_steps / loop_seconds",
    "clip_seconds_per_second": "worlds x control_steps x 0.02 s / loop_seconds: simulated seconds of all worlds per wall second",
    "live_world_steps": "world-steps of the timed control steps in which the world had not ended (clip not over, not failed)",
    "live_fraction": "live_world_steps / (worlds x control_steps)",
    "live_clip_seconds_per_second": "live_world_steps x 0.02 s / loop_seconds: seconds of running (not frozen) clips per wall second",
    "warp_graphs": "how the physics stages ran: CUDA graph, eager (cpu), or eager after a failed recording/replay",
    "torch_graph": "how the observation, policy and targets ran: CUDA graph (checked against the eager step), or "
                   "eager (cpu, --no-torch-graph, not a torch policy, a failed recording or check)",
    "phases_ms_per_control_step": "--verbose only: ms per timed control step of each phase, the device synchronized "
                                  "at each phase's end (they sum to about ms_per_control_step, which is then a little "
                                  "higher than without --verbose): physics_stage1 (freeze, mj_step1, failure tests, errors, "
                                  "the every-16-steps check), observation, policy, targets (eager torch) or "
                                  "observation_policy_targets (torch CUDA graph), physics_stage2 (4 substeps, torques)",
    "batches": "overall only: number of batches", "world_steps": "overall only: sum of worlds x control_steps"}


def resolve_device(spec: str) -> torch.device:
    """The device with its index: "cuda" -> cuda:0 (torch.cuda.set_device, streams and Warp need one), "cuda:N"
    and "cpu" kept."""
    try:
        dev = torch.device(spec)
    except RuntimeError as e:
        raise SystemExit(f"error: --device {spec!r} is not a device ({e})") from None
    if dev.type not in ("cuda", "cpu"):
        raise SystemExit(f"error: --device {spec!r}: only cuda, cuda:N and cpu are supported")
    return torch.device("cuda", 0) if dev.type == "cuda" and dev.index is None else dev


def share_cuda_stream(wp, dev: torch.device):
    """One CUDA stream for torch and Warp, so torch ops and Warp kernels (and the captured physics graph) are
    ordered without host syncs: torch's current stream becomes Warp's stream of `dev` (indexed)."""
    torch.cuda.set_device(dev)
    stream = wp.get_stream(str(dev))
    torch.cuda.set_stream(torch.cuda.ExternalStream(stream.cuda_stream, device=dev))


class Graphed:
    """fn() run as it is the first time (that loads its kernels); on GPU it is then recorded once as a CUDA graph
    (GC off while recording: a destructor in a graph corrupts it) and every later call replays the graph, so the
    arrays it touches must keep their memory (write them in place). A recording or a replay that fails (a GPU
    feature the graph needs, ...) is reported once and fn() runs eagerly from then on; `status` says which ran."""

    def __init__(self, wp, fn, device: str, cuda: bool):
        self.wp, self.fn, self.device, self.cuda, self.graph = wp, fn, device, cuda, None
        self.status = "not recorded yet" if cuda else "eager (cpu)"

    def __call__(self):
        if self.graph is not None:
            try:
                self.wp.capture_launch(self.graph)
                return
            except Exception as e:  # noqa: BLE001 - a launch error happens before the graph runs: run it eagerly
                self.graph, self.status = None, give_up_graph("Warp", "replay", e)
        self.fn()
        if self.status == "not recorded yet":
            import gc
            gc.disable()
            try:
                with self.wp.ScopedCapture(device=self.device) as cap:
                    self.fn()
                self.graph, self.status = cap.graph, "CUDA graph"
            except Exception as e:  # noqa: BLE001 - nothing recorded ran; the eager call above did the step
                self.status = give_up_graph("Warp", "recording", e)
            finally:
                gc.enable()


def give_up_graph(kind: str, what: str, e: Exception) -> str:
    """The warning of a CUDA graph that could not be used (printed once, as it happens); returns the status."""
    why = f"{type(e).__name__}: {str(e).strip().splitlines()[0][:200] if str(e).strip() else ''}"
    print(f"warning: [eval] warp: {kind} CUDA graph {what} failed ({why}); running eagerly", file=sys.stderr, flush=True)
    return f"eager ({what} failed: {why})"


class TorchGraphed:
    """fn(mark) of torch ops on the device that reads its inputs from device tensors and writes its results in place
    into `state` (no host sync, no Python value that changes between calls; mark(phase) between its phases). On CPU
    every call is eager. On GPU the first call is eager, then fn is recorded as a torch CUDA graph on the current
    stream (Warp's, share_cuda_stream; GC off); the second call replays the graph and, from the same state, runs fn
    eagerly: the graph is kept if both agree (rtol, atol 1e-4), and replayed from the third call on. A recording
    that fails or a replay that differs is reported once and fn runs eagerly from then on; `status` says which.
    why_eager: a reason not to record it at all (an empty string: record it on GPU)."""

    def __init__(self, fn, state: list, cuda: bool, why_eager: str = ""):
        self.fn, self.state, self.graph, self.checked = fn, state, None, False
        self.status = "not recorded yet" if cuda and not why_eager else f"eager ({why_eager if cuda else 'cpu'})"

    def __call__(self, mark=lambda phase: None):
        if self.graph is not None and self.checked:
            self.graph.replay()
        elif self.graph is not None:
            self._check()
        else:
            self.fn(mark)
            if self.status == "not recorded yet":
                self._record()
            return
        mark("observation_policy_targets")

    def _capture(self):
        """fn recorded (not run) as a torch CUDA graph on the current stream; returns it (anything with replay())."""
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g, stream=torch.cuda.current_stream()):
            self.fn(lambda phase: None)
        return g

    def _record(self):
        import gc
        gc.disable()
        try:
            self.graph, self.status = self._capture(), "CUDA graph (recorded, not checked yet)"
        except Exception as e:  # noqa: BLE001 - nothing recorded ran; the eager call did the step
            self.graph, self.status = None, give_up_graph("torch", "recording", e)
        finally:
            gc.enable()

    def _check(self):
        before = [t.clone() for t in self.state]
        try:
            self.graph.replay()
        except Exception as e:  # noqa: BLE001 - a launch error happens before the graph runs
            self.graph, self.status = None, give_up_graph("torch", "replay", e)
        replayed = [t.clone() for t in self.state]
        for t, b in zip(self.state, before):
            t.copy_(b)
        self.fn(lambda phase: None)  # the step eagerly, from the same state: what the state holds from now on
        if self.graph is None:
            return
        bad = [i for i, (a, b) in enumerate(zip(replayed, self.state))
               if not torch.allclose(a, b, rtol=1e-4, atol=1e-4, equal_nan=True)]
        if bad:
            diff = max(float((replayed[i].double() - self.state[i].double()).abs().nan_to_num(float("inf")).max()) for i in bad)
            self.graph = None
            self.status = give_up_graph("torch", "check", RuntimeError(
                f"the replay differs from the eager step in state {bad} by up to {diff:.3g}"))
        else:
            self.checked, self.status = True, "CUDA graph (checked against the eager step)"


def quat_rotate_inv_t(q, v):
    """quat_rotate_inv in torch (the same formula): R(q)^T v."""
    w, u = q[..., :1], -q[..., 1:]
    t = 2 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def proprioception_t(qpos, qvel, last_action, q_nom, down):
    """proprioception() for all worlds on the device (float64 in, float32 out); down = [0, 0, -1] per world."""
    grav = quat_rotate_inv_t(qpos[:, 3:7], down)
    return torch.cat([qvel[:, 3:6], grav, qpos[:, 7:] - q_nom, qvel[:, 6:], last_action], 1).float()


_KERNELS: dict = {}
wp = None  # warp, imported by warp_kernels() (--sim warp only)


def warp_funcs():
    """The Warp functions of the metric kernels (called by warp_kernels once Warp is imported): quaternions
    (w, x, y, z) as quat_mul, quat_conj, quat_rotate, quat_angle and yaw_quat, and d3 (a float32 vec3 as float64).
    Returns (qmul, qconj, qrotate, qangle, qyaw, d3)."""
    @wp.func
    def qmul(a: wp.vec4d, b: wp.vec4d) -> wp.vec4d:  # (w, x, y, z), as quat_mul
        return wp.vec4d(a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3], a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                     a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1], a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])

    @wp.func
    def qconj(q: wp.vec4d) -> wp.vec4d:
        return wp.vec4d(q[0], -q[1], -q[2], -q[3])

    @wp.func
    def qrotate(q: wp.vec4d, v: wp.vec3d) -> wp.vec3d:  # as quat_rotate
        u = wp.vec3d(q[1], q[2], q[3])
        t = wp.float64(2.0) * wp.cross(u, v)
        return v + q[0] * t + wp.cross(u, t)

    @wp.func
    def qangle(a: wp.vec4d, b: wp.vec4d) -> wp.float64:  # as quat_angle: rotation angle of a^-1 b
        r = qmul(wp.vec4d(a[0], -a[1], -a[2], -a[3]), b)
        return wp.float64(2.0) * wp.atan2(wp.sqrt(r[1] * r[1] + r[2] * r[2] + r[3] * r[3]), wp.abs(r[0]))

    @wp.func
    def qyaw(q: wp.vec4d) -> wp.vec4d:  # as yaw_quat
        yaw = wp.atan2(wp.float64(2.0) * (q[0] * q[3] + q[1] * q[2]), wp.float64(1.0) - wp.float64(2.0) * (q[2] * q[2] + q[3] * q[3]))
        return wp.vec4d(wp.cos(yaw / wp.float64(2.0)), wp.float64(0.0), wp.float64(0.0), wp.sin(yaw / wp.float64(2.0)))

    @wp.func
    def d3(v: wp.vec3) -> wp.vec3d:
        return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))

    return qmul, qconj, qrotate, qangle, qyaw, d3


def warp_kernels():
    """The per-world bookkeeping of rollout_warp as Warp kernels (float64 metrics, the formulas of step_errors and
    clip_metrics), so that on GPU it is captured in the same CUDA graphs as the physics. Built once, on first use
    (Warp is imported only for --sim warp)."""
    import types
    if _KERNELS:
        return types.SimpleNamespace(**_KERNELS)
    global wp  # the kernels' annotations are strings (postponed), resolved in this module's globals
    import warp as wp
    qmul, qconj, qrotate, qangle, qyaw, d3 = warp_funcs()

    @wp.kernel
    def freeze_ended(done: wp.array(dtype=int), frozen_qpos: wp.array2d(dtype=float), frozen_qvel: wp.array2d(dtype=float),
                     qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float)):
        """Worlds that ended get back the state they ended in (before every control step)."""
        i = wp.tid()
        if done[i] != 0:
            for j in range(qpos.shape[1]):
                qpos[i, j] = frozen_qpos[i, j]
            for j in range(qvel.shape[1]):
                qvel[i, j] = frozen_qvel[i, j]

    @wp.kernel
    def torso_floor(nacon: wp.array(dtype=int), geom: wp.array(dtype=wp.vec2i), worldid: wp.array(dtype=int),
                    dist: wp.array(dtype=float), floor: int, is_torso: wp.array(dtype=int), fallen: wp.array(dtype=int)):
        """Contacts.torso_floor for every world: a torso_link geom touching the floor (dist <= 0)."""
        c = wp.tid()
        if c < nacon[0] and dist[c] <= 0.0:
            g0 = geom[c][0]
            g1 = geom[c][1]
            if (g0 == floor and is_torso[g1] != 0) or (g1 == floor and is_torso[g0] != 0):
                fallen[worldid[c]] = 1

    @wp.kernel
    def measure_step(step: wp.array(dtype=int), last_step: wp.array(dtype=int), qpos: wp.array2d(dtype=float),
                     qvel: wp.array2d(dtype=float), qacc: wp.array2d(dtype=float), xpos: wp.array2d(dtype=wp.vec3),
                     xquat: wp.array2d(dtype=wp.quat), body: wp.array(dtype=int), ref_p: wp.array3d(dtype=wp.vec3d),
                     ref_q: wp.array3d(dtype=wp.vec4d), ref_jp: wp.array3d(dtype=wp.float64), ref_jv: wp.array3d(dtype=wp.float64),
                     fallen: wp.array(dtype=int), overflow: wp.array(dtype=int), overflow_mask: int, max_qvel: float,
                     done: wp.array(dtype=int), fail_step: wp.array(dtype=int), flag: wp.array(dtype=int),
                     err_sum: wp.array2d(dtype=wp.float64), n_meas: wp.array(dtype=int), frozen_qpos: wp.array2d(dtype=float),
                     frozen_qvel: wp.array2d(dtype=float), keep_slot: wp.array(dtype=int), rec_qpos: wp.array3d(dtype=float)):
        """State k of world i (after step1): unstable?, the 6 errors of step_errors summed, torso on the floor?, ended?
        ref_p/ref_q[k, i]: the reference pelvis, then the evaluation bodies; body: their ids in xpos."""
        i = wp.tid()
        k = step[0]
        if done[i] == 0:
            ok = int(1)  # C MuJoCo's mjWARN_BADQACC: non-finite or |qacc| > mjMAXVAL (1e10); |qvel| < MAX_QVEL
            for j in range(qpos.shape[1]):
                if not wp.isfinite(qpos[i, j]):
                    ok = 0
            for j in range(qvel.shape[1]):
                if not (wp.abs(qvel[i, j]) < max_qvel and wp.abs(qacc[i, j]) < 1.0e10):
                    ok = 0
            for j in range(qpos.shape[1]):
                frozen_qpos[i, j] = qpos[i, j]
            for j in range(qvel.shape[1]):
                frozen_qvel[i, j] = qvel[i, j]
            if ok == 0:
                flag[i] = 1  # WARP_FLAGS
                fail_step[i] = k
                done[i] = 1
            else:
                pq = wp.vec4d(wp.float64(qpos[i, 3]), wp.float64(qpos[i, 4]), wp.float64(qpos[i, 5]), wp.float64(qpos[i, 6]))
                rp0 = ref_p[k, i, 0]
                rq0 = ref_q[k, i, 0]
                q_yaw = qyaw(qmul(pq, qconj(rq0)))
                anchor = wp.vec3d(wp.float64(qpos[i, 0]), wp.float64(qpos[i, 1]), rp0[2])
                e_bp = wp.float64(0.0)
                e_bR = wp.float64(0.0)
                nb = body.shape[0]
                for b in range(nb):
                    xq = xquat[i, body[b]]
                    e_bp += wp.length(d3(xpos[i, body[b]]) - (qrotate(q_yaw, ref_p[k, i, b + 1] - rp0) + anchor))
                    e_bR += qangle(qmul(q_yaw, ref_q[k, i, b + 1]), wp.vec4d(wp.float64(xq[0]), wp.float64(xq[1]), wp.float64(xq[2]), wp.float64(xq[3])))
                e_q = wp.float64(0.0)
                e_qd = wp.float64(0.0)
                for j in range(ref_jp.shape[2]):
                    dq = wp.float64(qpos[i, 7 + j]) - ref_jp[k, i, j]
                    dqd = wp.float64(qvel[i, 6 + j]) - ref_jv[k, i, j]
                    e_q += dq * dq
                    e_qd += dqd * dqd
                err_sum[i, 0] += wp.length(wp.vec3d(wp.float64(qpos[i, 0]), wp.float64(qpos[i, 1]), wp.float64(qpos[i, 2])) - rp0)
                err_sum[i, 1] += qangle(rq0, pq)
                err_sum[i, 2] += e_bp / wp.float64(nb)
                err_sum[i, 3] += e_bR / wp.float64(nb)
                err_sum[i, 4] += wp.sqrt(e_q)
                err_sum[i, 5] += wp.sqrt(e_qd)
                n_meas[i] += 1
                if keep_slot[i] >= 0:
                    for j in range(qpos.shape[1]):
                        rec_qpos[k, keep_slot[i], j] = qpos[i, j]
                if fallen[i] != 0:
                    fail_step[i] = k
                if fallen[i] != 0 or k == last_step[i]:
                    done[i] = 1
        if (overflow[i] & overflow_mask) != 0 and flag[i] == 0:
            flag[i] = 2  # WARP_FLAGS

    @wp.kernel
    def torque_stats(step: wp.array(dtype=int), tau: wp.array3d(dtype=float), done: wp.array(dtype=int), n_lower: int,
                     tau_sum: wp.array2d(dtype=wp.float64), tau_max: wp.array2d(dtype=wp.float64), tau_bad: wp.array2d(dtype=int),
                     n_act: wp.array(dtype=int), keep_slot: wp.array(dtype=int), rec_tau: wp.array4d(dtype=float)):
        """|actuator_force| of the 4 substeps after step k (tau: (4, N, 29)) of a world still running: sums, maxima and
        a non-finite flag for all joints (0), upper body (1: joints >= n_lower) and lower body (2)."""
        i = wp.tid()
        if done[i] == 0:
            n_act[i] += 1
            for s in range(tau.shape[0]):
                for j in range(tau.shape[2]):
                    t = tau[s, i, j]
                    a = wp.abs(wp.float64(t))
                    g = int(2)
                    if j >= n_lower:
                        g = 1
                    if not wp.isfinite(t):
                        tau_bad[i, 0] = 1
                        tau_bad[i, g] = 1
                    tau_sum[i, 0] += a
                    tau_sum[i, g] += a
                    tau_max[i, 0] = wp.max(tau_max[i, 0], a)
                    tau_max[i, g] = wp.max(tau_max[i, g], a)
                    if keep_slot[i] >= 0:
                        rec_tau[step[0], keep_slot[i], s, j] = t

    @wp.kernel
    def next_step(step: wp.array(dtype=int)):
        step[0] += 1

    _KERNELS.update(freeze_ended=freeze_ended, torso_floor=torso_floor, measure_step=measure_step,
                    torque_stats=torque_stats, next_step=next_step)
    return types.SimpleNamespace(**_KERNELS)


def onnx_actor(policy: "OnnxPolicy"):
    """The ONNX graph as this script's Actor with its weights (normalizer Sub/Div, encoder Conv/Conv/Gemm, MLP Gemms and
    LayerNorm, as in the released policy and yahmp_ppo.py --export-onnx), checked against onnxruntime on random
    inputs; None if the graph has another shape or the actions differ."""
    import onnx
    from onnx import numpy_helper
    meta = policy.meta
    try:
        g = onnx.load(policy.path).graph
        init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
        nodes = list(g.node)
        sub = next(n for n in nodes if n.op_type == "Sub" and n.input[0] == g.input[0].name)
        div = next(n for n in nodes if n.op_type == "Div" and n.input[0] == sub.output[0])
        mean, denom = init[sub.input[1]].reshape(-1), init[div.input[1]].reshape(-1)  # denom = std + 1e-2
        layers = [n for n in nodes if n.op_type in ("Conv", "Gemm", "LayerNormalization")]
        names = (["encoder.net.0", "encoder.net.2", "encoder.net.5"] if meta["history"] > 0 else []) + [
            "mlp.0", "mlp.2", "mlp.4", "mlp.6", "mlp.7", "mlp.9"]
        if len(layers) != len(names):
            return None
        actor = Actor(meta["block_dim"], meta["history"])
        sd = {"normalizer.mean": mean, "normalizer.var": (denom - 1e-2) ** 2, "normalizer.count": np.array(1.0),
              "log_std": np.zeros(29)}
        for n, name in zip(layers, names):
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
            w = init[n.input[1]]
            if n.op_type == "Gemm":
                if attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0 or attrs.get("transA", 0):
                    return None
                w = w if attrs.get("transB", 0) else w.T
            sd[name + ".weight"], sd[name + ".bias"] = w, init[n.input[2]]
        actor.load_state_dict({k: torch.as_tensor(np.array(v, np.float64 if k.endswith("count") else np.float32))
                               for k, v in sd.items()})
    except (StopIteration, KeyError, IndexError, RuntimeError, ValueError):
        return None
    actor.eval()
    x = (mean + denom * np.random.default_rng(0).normal(size=(4, len(mean)))).astype(np.float32)
    with torch.no_grad():
        a = actor(torch.from_numpy(x)).numpy()
    b = policy(x)
    return actor if np.allclose(a, b, rtol=1e-4, atol=1e-4 * (1 + np.abs(b).max())) else None


def device_policy(policy, dev: torch.device):
    """The policy as a function on the device, (N, obs_dim) float32 -> (N, 29) float32 actions, and whether it is
    torch ops only (a CUDA graph can record it): a checkpoint's Actor, or an ONNX policy with the Actor's graph
    (onnx_actor), moved to the device; any other ONNX runs in onnxruntime on the host (one copy each way per control
    step). Another policy kind can be passed as such a function (not recorded: it may do anything)."""
    if isinstance(policy, TorchPolicy):
        actor = policy.to(str(dev)).actor
    elif isinstance(policy, OnnxPolicy):
        actor = onnx_actor(policy)
        if actor is None:
            print(f"[eval] warp: {policy.path}: not the Actor's graph, onnxruntime on the host", flush=True)
            return lambda obs: torch.from_numpy(policy(obs.cpu().numpy())).to(dev, torch.float32), False
        actor = actor.to(dev)
    else:
        return policy, False
    return torch.no_grad()(actor), True


class StepTimer:
    """--verbose: wall seconds per phase of the control step, the device synchronized at each phase's end."""

    def __init__(self, on: bool, cuda: bool):
        self.on, self.cuda = on, cuda
        self.restart()

    def restart(self):
        self.seconds, self.last = {}, time.perf_counter()

    def __call__(self, phase: str):
        if self.on:
            if self.cuda:
                torch.cuda.synchronize()
            now = time.perf_counter()
            self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
            self.last = now


def warp_batch_timing(wdev, dev, cuda, N, steps, Tmax, full_length, t_start, t_first, t_loop, loop, n_act,
                      step1, step2, torch_step, timer=None) -> dict:
    """rollout_warp's WARP_TIMING_FIELDS of one batch (timer: --verbose's StepTimer, for the phase split), printed."""
    t = {"device": wdev, "device_name": torch.cuda.get_device_name(dev) if cuda else "cpu", "worlds": N,
         "control_steps": steps, "longest_clip_steps": Tmax - 1, "full_length": full_length,
         "setup_seconds": t_first - t_start, "first_step_seconds": t_loop - t_first, "loop_seconds": loop,
         "ms_per_control_step": 1e3 * loop / steps if steps else float("nan"),
         "world_steps_per_second": N * steps / loop if steps else float("nan"),
         "clip_seconds_per_second": N * steps * CONTROL_DT / loop if steps else float("nan"),
         # control steps 1.. that a world ran alive (n_act counts them from step 0; the last stage 1 is left out)
         "live_world_steps": int(np.clip(n_act - 1, 0, steps).sum()),
         "warp_graphs": step1.status if step1.status == step2.status else f"stage 1 {step1.status}, stage 2 {step2.status}",
         "torch_graph": torch_step.status}
    t["live_fraction"] = t["live_world_steps"] / (N * steps) if steps else float("nan")
    t["live_clip_seconds_per_second"] = t["live_world_steps"] * CONTROL_DT / loop if steps else float("nan")
    if timer is not None and steps:
        t["phases_ms_per_control_step"] = {p: 1e3 * sec / steps for p, sec in timer.seconds.items()}
    if steps > 0:
        print(f"[eval] warp: {N} worlds x {steps} control steps on {wdev} ({t['device_name']}): {t['ms_per_control_step']:.2f} "
              f"ms per control step, {t['world_steps_per_second']:.0f} world-steps/s, {t['clip_seconds_per_second']:.1f} "
              f"clip-s/s ({100 * t['live_fraction']:.0f}% of them live); setup {t['setup_seconds']:.1f} s, first step "
              f"{t['first_step_seconds']:.1f} s; physics {t['warp_graphs']}, torch {t['torch_graph']}", flush=True)
        if timer is not None:
            split = ", ".join(f"{p} {v:.2f}" for p, v in t["phases_ms_per_control_step"].items())
            print(f"[eval] warp: ms per control step, synchronized at each phase: {split}", flush=True)
    return t


def warp_clip_results(lens, err, n_meas, fail_step, flag, tsum, tmax, tbad, n_act, keep, rec_qpos, rec_tau) -> list:
    """clip_metrics()'s result per world of a rollout_warp batch, from the device sums read back once; the clips of
    `keep` also get `record` (what _trace needs)."""
    out = []
    for i in range(len(lens)):
        n, fs, fl = int(lens[i]), int(fail_step[i]), WARP_FLAGS[flag[i]]
        r = {k: float(err[i, j] / n_meas[i]) if n_meas[i] else float("nan") for j, k in enumerate(ERROR_METRICS)}
        for j, (g, nj) in enumerate((("all", 29), ("upper", len(UPPER)), ("lower", len(LOWER)))):
            ok = n_act[i] > 0 and not tbad[i, j]
            r[f"tau_mean_{g}"] = float(tsum[i, j] / (n_act[i] * DECIMATION * nj)) if ok else float("nan")
            r[f"tau_max_{g}"] = float(tmax[i, j]) if ok else float("nan")
        r["success"] = fs < 0 and fl == ""
        r["completion"] = 1.0 if fs < 0 else fs / max(n - 1, 1)
        r.update(fail_step=fs, steps=n, seconds=(n - 1) * CONTROL_DT, flag=fl)
        if i in keep:
            j = keep.index(i)
            r["record"] = {"qpos": rec_qpos[:n, j], "tau": rec_tau[:max(n - 1, 0), j], "n": n, "fail_step": fs, "flag": fl}
        out.append(r)
    return out


def rollout_warp(m: mujoco.MjModel, clips: list[dict], policy, meta: dict, device: str = "cpu",
                 njmax: int = 300, nconmax: int = 64, keep=(), verbose: bool = False, torch_graph: bool = True,
                 full_length: bool = False, timing: Optional[dict] = None) -> list[dict]:
    """The same control loop as rollout_mujoco, batched over worlds in MuJoCo Warp (float32), all on the device.
    A world that ended (clip over, torso on the floor, unstable) is frozen: it gets back the state it ended in before
    every control step and keeps its targets. Per control step: stage 1 (freeze, mj_step1, failure tests, errors
    summed: warp_kernels), observation, policy and targets (torch: observe_and_act), stage 2 (4 substeps, torque
    statistics); on GPU each stage is one CUDA graph (Graphed), and so is the torch part for a torch policy
    (TorchGraphed, unless torch_graph is off). The loop stops once every world ended (checked every 16 steps: one
    host sync), or with full_length after the longest clip. Per clip: clip_metrics()'s result from the device sums;
    the clips of `keep` (indices) also get `record` (qpos per step, the 4 substep torques per step: what _trace
    needs). policy: TorchPolicy, OnnxPolicy or a function of device tensors (see device_policy). `timing`, a dict,
    gets the batch's WARP_TIMING_FIELDS (with verbose: phases_ms_per_control_step)."""
    t_start = time.perf_counter()
    import warp as wp
    import mujoco_warp as mjw
    K = warp_kernels()
    dev = resolve_device(device)
    cuda, wdev = dev.type == "cuda", str(dev)  # "cuda:N" or "cpu": the same name for torch and Warp
    if cuda:
        share_cuda_stream(wp, dev)
    m = _copy_with_gains(m, meta)
    N = len(clips); lens = np.array([len(c["joint_pos"]) for c in clips]); Tmax = int(lens.max())
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], Tmax - len(a), 0)]) if len(a) < Tmax else a  # noqa: E731
    f32, f64 = dict(device=dev, dtype=torch.float32), dict(device=dev, dtype=torch.float64)
    i32 = dict(device=dev, dtype=torch.int32)
    stack = lambda xs, **kw: torch.as_tensor(np.stack([pad(x) for x in xs], 1), **kw)  # noqa: E731 - (Tmax, N, ...)
    bodies = [0] + eval_body_ids(m)  # the pelvis, then the 9 evaluation bodies (clip body order)
    cmd = stack([motion_command(c, meta["ref_vel"]) for c in clips], **f32)  # (Tmax, N, 64)
    ref_jp, ref_jv = stack([c["joint_pos"] for c in clips], **f64), stack([c["joint_vel"] for c in clips], **f64)
    ref_p = stack([c["body_pos_w"][:, bodies] for c in clips], **f64)  # (Tmax, N, 10, 3)
    ref_q = stack([c["body_quat_w"][:, bodies] for c in clips], **f64)  # (Tmax, N, 10, 4)
    q_nom, alpha = torch.as_tensor(meta["default_joint_pos"], **f64), torch.as_tensor(meta["action_scale"], **f64)
    down = torch.tensor([0.0, 0.0, -1.0], **f64).expand(N, 3)
    act, graphable = device_policy(policy, dev)
    con = Contacts(m)
    is_torso = torch.zeros(m.ngeom, **i32); is_torso[torch.as_tensor(con.torso, device=dev)] = 1
    keep = sorted(keep)
    keep_slot = torch.full((N,), -1, **i32); keep_slot[torch.as_tensor(keep, dtype=torch.long, device=dev)] = torch.arange(len(keep), **i32)
    # per-world results, summed on the device (read back once): done, fail_step, flag (WARP_FLAGS), errors, torques
    done, fail_step, flag = torch.zeros(N, **i32), torch.full((N,), -1, **i32), torch.zeros(N, **i32)
    err_sum, n_meas = torch.zeros(N, len(ERROR_METRICS), **f64), torch.zeros(N, **i32)
    tau_sum, tau_max, tau_bad = torch.zeros(N, 3, **f64), torch.zeros(N, 3, **f64), torch.zeros(N, 3, **i32)
    n_act, fallen, step = torch.zeros(N, **i32), torch.zeros(N, **i32), torch.zeros(1, **i32)
    rec_qpos = torch.full((Tmax, max(len(keep), 1), 36), float("nan"), **f32)
    rec_tau = torch.full((Tmax, max(len(keep), 1), DECIMATION, 29), float("nan"), **f32)
    W = wp.from_torch
    with wp.ScopedDevice(wdev), torch.no_grad():
        mw = mjw.put_model(m)
        mw.opt.warn_overflow = int(mw.opt.warn_overflow) & WARP_SIZE_OVERFLOW  # solver iteration caps are not errors
        dw = mjw.put_data(m, mujoco.MjData(m), nworld=N, nconmax=nconmax, njmax=njmax)
        qpos, qvel, ctrl = wp.to_torch(dw.qpos), wp.to_torch(dw.qvel), wp.to_torch(dw.ctrl)  # (N, 36) (N, 35) (N, 29)
        s0 = [reference_state(c, 0) for c in clips]
        qpos.copy_(torch.as_tensor(np.stack([s[0] for s in s0]), **f32))
        qvel.copy_(torch.as_tensor(np.stack([s[1] for s in s0]), **f32))
        frozen_qpos, frozen_qvel = qpos.clone(), qvel.clone()
        overflow = dw.overflow if hasattr(dw, "overflow") else wp.zeros(N, dtype=int)
        tau = torch.zeros(DECIMATION, N, 29, **f32)  # actuator forces of the 4 substeps after a control step
        tau_w = [W(tau[s]) for s in range(DECIMATION)]
        step_w, fallen_w = W(step), W(fallen)  # the control step k on the device (graphs read it there)
        stage1_args = [step_w, W(torch.as_tensor(lens - 1, **i32)), dw.qpos, dw.qvel, dw.qacc, dw.xpos, dw.xquat,
                       W(torch.as_tensor(bodies[1:], **i32) + 1), W(ref_p, dtype=wp.vec3d), W(ref_q, dtype=wp.vec4d),
                       W(ref_jp), W(ref_jv), fallen_w, overflow, WARP_SIZE_OVERFLOW, MAX_QVEL, W(done),
                       W(fail_step), W(flag), W(err_sum), W(n_meas), W(frozen_qpos), W(frozen_qvel), W(keep_slot),
                       W(rec_qpos)]
        torso_args = [dw.nacon, dw.contact.geom, dw.contact.worldid, dw.contact.dist, con.floor, W(is_torso), fallen_w]
        torque_args = [step_w, W(tau), W(done), len(LOWER), W(tau_sum), W(tau_max), W(tau_bad), W(n_act), W(keep_slot),
                       W(rec_tau)]
        freeze_args = [W(done), W(frozen_qpos), W(frozen_qvel), dw.qpos, dw.qvel]

        def stage1(d):  # state k: frozen worlds put back, kinematics and contacts, failure tests, errors
            wp.launch(K.freeze_ended, N, inputs=freeze_args)
            mjw.step1(mw, d)
            fallen_w.zero_()
            wp.launch(K.torso_floor, len(d.contact.dist), inputs=torso_args)
            wp.launch(K.measure_step, N, inputs=stage1_args)

        def stage2(d, tau_out):  # the 4 physics substeps after the targets of step k, torque statistics, k += 1
            mjw.step2(mw, d); wp.copy(tau_out[0], d.actuator_force)
            for s in range(1, DECIMATION):
                mjw.step(mw, d); wp.copy(tau_out[s], d.actuator_force)
            wp.launch(K.torque_stats, N, inputs=torque_args)
            wp.launch(K.next_step, 1, inputs=[step_w])

        step1, step2 = Graphed(wp, lambda: stage1(dw), wdev, cuda), Graphed(wp, lambda: stage2(dw, tau_w), wdev, cuda)

        target, last_action = torch.zeros(N, 29, **f64), torch.zeros(N, 29, **f64)
        H, B = meta["history"], meta["block_dim"]
        hist = torch.zeros(N, H, B, **f32)  # the H previous blocks, oldest first
        future = meta.get("future", 0)
        future_offsets = meta.get("future_spacing", 4) * torch.arange(1, future + 1, device=dev)

        def observe_and_act(mark):  # state k = step[0], read on the device: the same ops at every step (TorchGraphed)
            frozen = (done != 0)[:, None]
            block = torch.cat([cmd.index_select(0, step)[0],
                               proprioception_t(qpos.double(), qvel.double(), last_action, q_nom, down)], 1)  # eqs. 1-3
            if H > 0:
                hist.copy_(torch.where(step == 0, block[:, None], hist))  # step 0 fills the history with b_0
            obs = torch.cat([block, hist.reshape(N, H * B)], 1) if H > 0 else block  # (N, B (1 + H))
            if future > 0:  # --future K: c_{k+s} .. c_{k+Ks}, clamped (padding repeats each clip's last frame)
                ahead = torch.clamp(step + future_offsets, max=Tmax - 1)
                obs = torch.cat([obs, cmd.index_select(0, ahead).transpose(0, 1).reshape(N, -1)], 1)
            if H > 0:  # push b_t for the next step
                hist.copy_(torch.cat([hist[:, 1:], block[:, None]], 1))
            mark("observation")
            a = act(obs).double()  # (N, 29)
            mark("policy")
            base = ref_jp.index_select(0, step)[0] if meta["residual"] else q_nom  # q_target = base + alpha a (eqs. 4-6)
            target.copy_(torch.where(frozen, target, base + alpha * a))  # frozen worlds keep their last targets
            last_action.copy_(torch.where(frozen, last_action, a))
            ctrl.copy_(target)
            mark("targets")

        why_eager = "--no-torch-graph" if not torch_graph else "" if graphable else "not a torch policy"
        torch_step = TorchGraphed(observe_and_act, [hist, target, last_action, ctrl], cuda, why_eager)
        sync = torch.cuda.synchronize if cuda else (lambda: None)
        timer = StepTimer(verbose, cuda)
        t_first = t_loop = time.perf_counter()
        for k in range(Tmax):
            step1()
            if k == Tmax - 1 or (not full_length and k % 16 == 15 and bool((done != 0).all())):  # a host sync every 16
                timer("physics_stage1")
                break
            timer("physics_stage1")
            torch_step(timer)
            step2()
            timer("physics_stage2")
            if k == 0:  # time the steady state: the first step loads the kernels and records the graphs
                sync(); timer.restart(); t_loop = time.perf_counter()
        sync()
        steps, loop = k, time.perf_counter() - t_loop  # timed steps (the first one left out)
        host = lambda t: t.cpu().numpy()  # noqa: E731 - the one read-back (waits for the device)
        err, n_meas, fail_step, flag = host(err_sum), host(n_meas), host(fail_step), host(flag)
        tsum, tmax, tbad, n_act = host(tau_sum), host(tau_max), host(tau_bad), host(n_act)
        rec_qpos, rec_tau = host(rec_qpos).astype(np.float64), host(rec_tau).astype(np.float64)
    t = warp_batch_timing(wdev, dev, cuda, N, steps, Tmax, full_length, t_start, t_first, t_loop, loop, n_act,
                          step1, step2, torch_step, timer if verbose else None)
    out = warp_clip_results(lens, err, n_meas, fail_step, flag, tsum, tmax, tbad, n_act, keep, rec_qpos, rec_tau)
    if timing is not None:
        timing.update(t, total_seconds=time.perf_counter() - t_start)
    return out


def run_warp(policies, units, args, keep: set, names: Optional[list[str]] = None,
             timings: Optional[list] = None, loaded: Optional[dict] = None) -> list[list[dict]]:
    """Every policy over the units in batches of at most --max-worlds worlds (similar lengths together); each batch's
    WARP_TIMING_FIELDS (and its policy's name) appended to `timings`. loaded: file -> load_clip() result, where read
    already (each file is read once, however many windows it has)."""
    import warp as wp
    wp.config.quiet = True
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    m = load_model(args.model)
    body_names = [m.body(i).name for i in range(1, 31)]
    loaded = dict(loaded or {})
    for _, f, _, _ in units:
        if f not in loaded:
            loaded[f] = load_clip(f, body_names)
    clips = [slice_clip(loaded[f], lo, hi, name) for name, f, lo, hi in units]
    del loaded
    modes = wrist_modes(args.wrist_ref, len(policies))
    zeroed = [zero_wrists(m, c) for c in clips] if any(modes) else []
    per_policy = []
    for pi, (kind, path) in enumerate(policies):
        clips_p = zeroed if modes[pi] else clips
        out = []
        for (name, f, lo, hi), c in zip(units, clips_p):  # the same validity rules as _eval_unit
            res = {"clip": name, "file": str(f), "frame0": lo, "valid": True}
            if len(c["joint_pos"]) < 2:
                res.update(valid=False, flag="shorter than one control step")
            elif not start_is_valid(m, c):
                res.update(valid=False, flag="torso on the floor at the first frame")
            out.append(res)
        pol = load_policy(kind, path)
        ids = [i for i, r in enumerate(out) if r["valid"]]
        ids.sort(key=lambda i: len(clips_p[i]["joint_pos"]))  # similar lengths share a batch
        for b in range(0, len(ids), args.max_worlds):
            chunk = ids[b:b + args.max_worlds]
            kept = [j for j, i in enumerate(chunk) if pi == 0 and out[i]["clip"] in keep]
            t0 = time.time()
            timing = {"policy": names[pi] if names else str(pi), "batch": b // args.max_worlds}
            threads = torch.get_num_threads()
            if resolve_device(device).type == "cpu":  # Warp's CPU device is serial: torch's threads spinning on small
                torch.set_num_threads(1)  # batches took its core (2-core machine: policy 2.3 ms per step, 58-161 with 2)
            try:
                res = rollout_warp(m, [clips_p[i] for i in chunk], pol, pol.meta, device, args.njmax, args.nconmax,
                                   kept, args.verbose, args.torch_graph, args.full_length, timing)
            finally:
                torch.set_num_threads(threads)
            wall = time.time() - t0
            print(f"[eval] warp: policy {pi}, batch of {len(chunk)} worlds x {max(r['steps'] for r in res)} steps in {wall:.0f} s", flush=True)
            if timings is not None:
                timings.append(timing)
            for i, r in zip(chunk, res):
                rec = r.pop("record", None)
                out[i].update(r, wall=wall / len(chunk))
                if rec is not None:
                    out[i]["trace"] = _trace(rec, clips_p[i])
        per_policy.append(out)
    return per_policy


def warp_timing(batches: list[dict]) -> dict:
    """summary.json's warp_timing: the batches' WARP_TIMING_FIELDS, their totals over all batches (rates and ms per
    control step from the summed steps and seconds; phases summed likewise), and the field descriptions."""
    total = lambda k: sum(b[k] for b in batches)  # noqa: E731
    steps, loop = total("control_steps"), total("loop_seconds")
    world_steps = sum(b["worlds"] * b["control_steps"] for b in batches)
    overall = {"batches": len(batches), "worlds": total("worlds"), "control_steps": steps, "world_steps": world_steps,
               **{k: total(k) for k in ("setup_seconds", "first_step_seconds", "loop_seconds", "total_seconds",
                                        "live_world_steps")},
               "ms_per_control_step": 1e3 * loop / steps if steps else float("nan"),
               "world_steps_per_second": world_steps / loop if loop > 0 else float("nan"),
               "clip_seconds_per_second": world_steps * CONTROL_DT / loop if loop > 0 else float("nan"),
               "live_clip_seconds_per_second": total("live_world_steps") * CONTROL_DT / loop if loop > 0 else float("nan"),
               "live_fraction": total("live_world_steps") / world_steps if world_steps else float("nan")}
    phases = [b["phases_ms_per_control_step"] for b in batches if "phases_ms_per_control_step" in b]
    if phases and steps:
        names = list(dict.fromkeys(p for ph in phases for p in ph))
        overall["phases_ms_per_control_step"] = {
            p: sum(b["phases_ms_per_control_step"].get(p, 0.0) * b["control_steps"] for b in batches
                   if "phases_ms_per_control_step" in b) / steps for p in names}
    return {"batches": batches, "overall": overall, "fields": WARP_TIMING_FIELDS}


# ----------------------------------------------------------------------------------------------------------
# --video: offscreen MuJoCo rendering (choose_gl: EGL, on a GPU or Mesa on the CPU, else OSMesa), the reference
# overlaid as a translucent green ghost robot; MP4 through imageio-ffmpeg where installed, else GIF (Pillow)
# ----------------------------------------------------------------------------------------------------------
def _offscreen_gl() -> None:
    """mujoco picks its GL backend when first imported; if that happened before choose_gl() (another module imported
    mujoco first: GLFW) on a machine with no display, switch to the offscreen backend before the first context."""
    try:
        from mujoco.rendering.classic import gl_context as glc
    except ImportError:
        return
    glfw_ok = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or not sys.platform.startswith("linux")
    if not glfw_ok and getattr(glc, "GLContext", None) is not None and glc.GLContext.__module__.startswith("mujoco.glfw"):
        import importlib
        gl = os.environ.get("MUJOCO_GL", "").lower()
        backend = gl if gl in ("egl", "osmesa") else offscreen_backend()
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
        glc.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext


def render_frames(m: mujoco.MjModel, qpos: np.ndarray, ref_qpos: np.ndarray, width: int = 640, height: int = 480,
                  stride: int = 2) -> list[np.ndarray]:
    """RGB frames of the robot (qpos rows until the first NaN) with the reference drawn over it in translucent green."""
    n = int(np.argmax(~np.isfinite(qpos).all(1))) if not np.isfinite(qpos).all() else len(qpos)
    d, dr = mujoco.MjData(m), mujoco.MjData(m)
    opt, pert = mujoco.MjvOption(), mujoco.MjvPerturb()
    cam = mujoco.MjvCamera()
    cam.type, cam.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, 1
    cam.distance, cam.azimuth, cam.elevation = 3.0, 150.0, -15.0
    frames = []
    _offscreen_gl()
    with mujoco.Renderer(m, height, width) as renderer:
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            renderer.scene.flags[flag] = False  # software GL (OSMesa) is several times faster without them
        for k in range(0, n, stride):
            d.qpos[:] = qpos[k]; dr.qpos[:] = ref_qpos[min(k, len(ref_qpos) - 1)]
            mujoco.mj_kinematics(m, d); mujoco.mj_kinematics(m, dr)
            mujoco.mj_comPos(m, d)  # subtree_com: what the tracking camera follows (else it stays at the origin)
            renderer.update_scene(d, cam, opt)
            scn = renderer.scene; n0 = scn.ngeom
            mujoco.mjv_addGeoms(m, dr, opt, pert, mujoco.mjtCatBit.mjCAT_DYNAMIC, scn)
            for i in range(n0, scn.ngeom):
                scn.geoms[i].rgba[:] = (0.1, 0.9, 0.2, 0.35)
                scn.geoms[i].matid = -1
            frames.append(renderer.render().copy())
    return frames


def write_video(m: mujoco.MjModel, out: Path, r: dict, name: str, fps: int = 25, size: str = "640x480") -> Path:
    w, h = (int(x) for x in size.lower().split("x"))
    stride = max(1, round(50 / fps)); fps = 50 / stride
    frames = render_frames(m, r["trace"]["qpos"], r["trace"]["ref_qpos"], w, h, stride)
    stem = out / f"video_{name}_{r['clip'].replace('@', '_')}"
    try:
        import imageio.v2 as imageio  # optional (imageio + imageio-ffmpeg)
        path = stem.with_suffix(".mp4")
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as wr:
            for f in frames:
                wr.append_data(f)
        return path
    except Exception:  # noqa: BLE001 - no imageio/ffmpeg: GIF through Pillow (a matplotlib dependency)
        from PIL import Image
        path = stem.with_suffix(".gif")
        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
        return path


# ----------------------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------------------
def open_staging(out: Path) -> Path:
    """An empty temporary folder beside `out` (same file system, so the final rename is atomic)."""
    import atexit
    import shutil
    import tempfile
    base = out.absolute().parent
    try:
        base.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=base))
    except OSError as e:
        raise EvalError(f"{out}: cannot write the output folder ({e.strerror or e})") from None
    atexit.register(shutil.rmtree, staging, True)  # an evaluation that fails leaves no half-written folder
    return staging


def publish_staging(staging: Path, out: Path) -> Path:
    """Rename the finished staging folder to `out`; an existing `out` (--overwrite) is moved aside first and
    removed after the rename."""
    import shutil
    old = None
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        old = staging.with_name(staging.name[:-4] + ".old")
        os.replace(out, old)
    elif out.is_dir():
        out.rmdir()
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes it private; the result is a normal folder
    os.replace(staging, out)
    if old is not None:
        shutil.rmtree(old) if old.is_dir() else old.unlink()
    return out


def _merge_repeated_flags(argv: list[str], flags=("--ckpt", "--onnx", "--twist2", "--video")) -> list[str]:
    """Accept `--ckpt A --ckpt B` as well as tyro's `--ckpt A B`."""
    vals = {f: [] for f in flags}; rest = []; cur = None
    for a in argv:
        if a in flags:
            cur = a; continue
        if cur and not a.startswith("--"):
            vals[cur].append(a); continue
        cur = None; rest.append(a)
    for f in flags:
        if vals[f]:
            rest += [f] + vals[f]
    return rest


CURVES = [("episode/length_s", "episode length (s)"), ("charts/episode_return", "episode return"),
          ("tracking/e_bodies_p", "e_bodies^p (m)"), ("charts/action_std", "action std")]


def write_curves(run_dir: str, out: Path) -> Path:
    """Learning curves of a yahmp_ppo.py run: the CURVES scalars of its tensorboard events (logged per iteration)
    against env steps (iteration x num_steps x num_envs of its config.json), one panel each, as <out>/curves.png."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    run = Path(run_dir)
    try:
        cfg = json.loads((run / "config.json").read_text())
        per_iteration = int(cfg["num_steps"]) * int(cfg["num_envs"])
    except (OSError, ValueError, KeyError) as e:
        raise EvalError(f"{run}: not a training run directory (config.json: {e})") from None
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    missing = [tag for tag, _ in CURVES if tag not in acc.Tags().get("scalars", [])]
    if missing:
        raise EvalError(f"{run}: no tensorboard scalars {missing}")
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3.2))
    for ax, (tag, label) in zip(axes, CURVES):
        ev = acc.Scalars(tag)
        ax.plot([e.step * per_iteration for e in ev], [e.value for e in ev], lw=1.2)
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{run.name}: {cfg['num_envs']} envs, motions {cfg.get('motions')}", fontsize=10)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path, tmp = out / "curves.png", out / "curves.tmp.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)
    write_clip_curves(acc, run, cfg, per_iteration, out, plt)
    return path


CLIP_CURVES = [("episode_length_s", "episode length (s)"), ("e_bodies_p", "e_bodies^p (m)"),
               ("step_share", "share of env steps"), ("sampling_prob", "reset sampling probability")]


def write_clip_curves(acc, run: Path, cfg: dict, per_iteration: int, out: Path, plt) -> Optional[Path]:
    """The adaptive sampler at work: the clip/<name>/* scalars (logged for small libraries) as <out>/clips.png, one
    line per clip and one panel per CLIP_CURVES quantity, a moving mean over 20 iterations. None without them."""
    tags = acc.Tags().get("scalars", [])
    names = sorted({t.split("/")[1] for t in tags if t.startswith("clip/") and t.endswith("/sampling_prob")})
    if not names:
        return None
    fig, axes = plt.subplots(1, len(CLIP_CURVES), figsize=(4 * len(CLIP_CURVES), 3.4))
    for ax, (key, label) in zip(axes, CLIP_CURVES):
        for name in names:
            ev = acc.Scalars(f"clip/{name}/{key}")
            x = np.array([e.step * per_iteration for e in ev], float)
            y = np.array([e.value for e in ev], float)
            ok = np.isfinite(y)
            k = np.ones(min(20, max(int(ok.sum()), 1)))
            smooth = np.convolve(np.where(ok, y, 0.0), k, "same") / np.maximum(np.convolve(ok, k, "same"), 1)
            ax.plot(x, np.where(np.convolve(ok, k, "same") > 0, smooth, np.nan), lw=1.1, label=name)
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{run.name}: per clip, {cfg['num_envs']} envs", fontsize=10)
    fig.tight_layout()
    path, tmp = out / "clips.png", out / "clips.tmp.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def check_range(args, name: str, lo: float, hi: float = math.inf, why: str = ""):
    """EvalError naming --name unless lo <= its value <= hi (NaN and infinity never pass)."""
    v = getattr(args, name)
    if (isinstance(v, float) and not math.isfinite(v)) or not lo <= v <= hi:
        bound = f">= {lo}" + (f" and <= {hi}" if hi < math.inf else "")
        raise EvalError(f"--{name.replace('_', '-')} {v}: must be {bound}" + (f" ({why})" if why else ""))


def check_writable(path: Path, flag: str):
    """EvalError unless a file can be created in the folder `path` (existing or to be made): a probe file in its
    nearest existing ancestor, before any work."""
    import tempfile
    base = Path(path).absolute()
    while not base.exists():
        base = base.parent
    try:
        if not base.is_dir():
            raise NotADirectoryError(f"{base} is not a folder")
        fd, probe = tempfile.mkstemp(prefix=".yahmp-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise EvalError(f"{flag} {path}: cannot write the output folder ({e.strerror or e})") from None


def check_numbers(args: Args):
    """Every numeric flag in its range, and --video-size (EvalError naming the flag)."""
    for name in ("max_seconds", "windows", "box_points", "seed"):
        check_range(args, name, 0)
    check_range(args, "video_fps", 1, 50, "the rollout is 50 Hz")
    check_range(args, "num_procs", 0, os.cpu_count() or 1, "0 = all cores; more only slow it down")
    check_range(args, "max_worlds", 1)
    for name in ("njmax", "nconmax"):
        check_range(args, name, 1, 4096, "a G1 world needs about 30 contacts and 150 rows")
    size = args.video_size.lower().split("x")
    if len(size) != 2 or not all(x.isdigit() for x in size) or not (16 <= int(size[0]) <= 1280 and
                                                                     16 <= int(size[1]) <= 720):
        raise EvalError(f"--video-size {args.video_size!r}: must be WIDTHxHEIGHT, from 16x16 to 1280x720 (the "
                        "scene's offscreen buffer)")


def validate(args: Args) -> tuple[list, list[str], str]:
    """The command line checked before any policy or clip is read: numbers in range (check_numbers), the policies,
    names and --wrist-ref agree, input files exist, --out is free (or --overwrite) and writable; an EvalError naming
    the flag otherwise (tests/test_flags.py tries 0, a negative value, NaN, a huge value and bad paths on every
    flag). Returns (policies as (kind, path), their names, the simulator)."""
    check_numbers(args)
    out = Path(args.out)
    if args.curves:
        if not Path(args.curves).is_dir():
            raise EvalError(f"--curves {args.curves}: not a folder (a training run directory)")
        if out.exists() and not out.is_dir():
            raise EvalError(f"--out {out}: is a file; --curves writes into a folder")
        check_writable(out, "--out")
        return [], [], ""
    policies = [("ckpt", p) for p in args.ckpt] + [("onnx", p) for p in args.onnx] + [("twist2", p) for p in args.twist2]
    wrist = [v.strip() for v in args.wrist_ref.split(",")]
    if len(policies) == 1 and len(wrist) > 1:  # one policy under several --wrist-ref values: one row each
        policies = policies * len(wrist)
    wrist_modes(args.wrist_ref, len(policies))
    if not policies:
        raise EvalError("give at least one --ckpt, --onnx or --twist2")
    if args.trace_joint not in JOINT_NAMES:
        raise EvalError(f"--trace-joint {args.trace_joint!r} is not a joint of the G1 (FORMATS.md \"Model\")")
    for k, p in policies:
        if not Path(p).is_file():
            raise EvalError(f"--{k} {p}: {'is a folder, not a file' if Path(p).is_dir() else 'no such file'}")
    names = [s.strip() for s in args.names.split(",")] if args.names else [Path(p).stem for _, p in policies]
    if not args.names and len(set(policies)) == 1 < len(policies):
        names = [f"{names[0]}-wrists-{w}" for w in wrist]
    if len(names) != len(policies) or len(set(names)) != len(names):
        raise EvalError(f"--names needs {len(policies)} distinct names, got {names}")
    sim = args.sim or ("warp" if torch.cuda.is_available() else "mujoco")
    if args.twist2 and sim != "mujoco":
        raise EvalError(f"--twist2 runs with --sim mujoco only (got --sim {sim}{'' if args.sim else ', the default on a GPU'})")
    model = Path(args.model)
    if not (model.is_file() or (not model.is_absolute() and (ROOT / model).is_file())):
        raise EvalError(f"--model {args.model}: no such file (relative paths are from {ROOT})")
    if args.categories and not Path(args.categories).is_file():
        raise EvalError(f"--categories {args.categories}: no such file")
    resolve_library(args.motions)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.overwrite:
        raise EvalError(f"{out} exists; pass --overwrite to replace it")
    check_writable(out.absolute().parent if out.exists() else out, "--out")  # (the results are staged beside it)
    return policies, names, sim


def main(args: Args) -> dict:
    t_start = time.time()
    policies, names, sim = validate(args)
    if args.curves:
        print(f"[eval] wrote {write_curves(args.curves, Path(args.out))}")
        return {}
    m = load_model(args.model)
    for k, p in policies:  # fail early on a bad checkpoint / ONNX file
        load_policy(k, p)
    files = resolve_library(args.motions)
    body_names = [m.body(i).name for i in range(1, 31)]
    loaded = {}  # --sim warp: the checked clips, read once (LZMA-compressed .npz files take ~25-40 ms each to read)
    for f in files:  # check every clip before simulating anything
        clip = load_clip(f, body_names)
        if sim == "warp":
            loaded[f] = clip
    units = make_units(files, args.max_seconds, args.windows)
    cats = read_categories(args.categories)
    out = Path(args.out)
    final, out = out, open_staging(out)  # everything is written into `out`, renamed to `final` at the end
    keep = set(args.video) | {args.trace_clip or units[0][0]}
    print(f"[eval] {len(policies)} policies x {len(units)} clips, sim={sim}, wrist_ref={args.wrist_ref}")
    print("[eval] policies (checkpoints, then ONNX, then TWIST2): " + ", ".join(f"{n} = {k} {p}" for n, (k, p) in zip(names, policies)))
    t0 = time.time()
    if sim == "mujoco":
        per_policy = run_mujoco(policies, units, args, keep)
    elif sim == "warp":
        timings = []
        per_policy = run_warp(policies, units, args, keep, names, timings, loaded)
        del loaded
    else:
        raise EvalError("--sim must be warp or mujoco")
    wall = time.time() - t0
    summaries = [summarize(r) for r in per_policy]
    sim_seconds = sum(s["simulated_seconds"] for s in summaries)  # the steps actually simulated (failures stop early)
    header = (f"YAHMP eval: sim={sim}, wrist_ref={args.wrist_ref}, motions={args.motions}, clips={len(units)}. "
              + CONVENTIONS)
    write_tables(out, summaries, names, header)
    write_per_clip(out, per_policy, names, cats)
    summary = {"header": header, "sim": sim, "wrist_ref": args.wrist_ref, "args": dataclasses.asdict(args),
               "policies": [{"name": n, "kind": k, "path": str(p)} for n, (k, p) in zip(names, policies)],
               "conventions": CONVENTIONS, "units": UNITS, "results": dict(zip(names, summaries)),
               "wall_seconds": wall, "clip_seconds_per_wall_second": sim_seconds / max(wall, 1e-9)}
    if sim == "warp":
        summary["warp_timing"] = warp_timing(timings)
        o = summary["warp_timing"]["overall"]
        print(f"[eval] warp overall: {o['worlds']} worlds in {o['batches']} batches, {o['control_steps']} control steps: "
              f"{o['ms_per_control_step']:.2f} ms per control step, {o['clip_seconds_per_second']:.1f} clip-s/s "
              f"({100 * o['live_fraction']:.0f}% live); setup {o['setup_seconds']:.1f} s, first steps "
              f"{o['first_step_seconds']:.1f} s, loops {o['loop_seconds']:.1f} s, batches {o['total_seconds']:.1f} s", flush=True)
    if len(policies) > 1:
        summary["wilcoxon"] = wilcoxon_vs_reference(per_policy, names)
    if cats:
        summary["per_category"] = per_category(per_policy, names, cats)
        write_category_table(out, summary["per_category"])
    if not args.no_plots:
        write_box_plots(out, per_policy, names, args.box_points, args.seed)
        tr = next((r for r in per_policy[0] if "trace" in r and r["clip"] == (args.trace_clip or units[0][0])), None)
        if tr is not None:
            write_trace_plot(out, tr["trace"], tr["clip"], args.trace_joint, names[0])
    for clip in args.video:
        r = next((r for r in per_policy[0] if r["clip"] == clip and "trace" in r), None)
        if r is None:
            print(f"[eval] video: clip {clip} not found or invalid", file=sys.stderr)
            continue
        try:
            print(f"[eval] video: {final / write_video(m, out, r, names[0], args.video_fps, args.video_size).name}")
        except Exception as e:  # noqa: BLE001 - no OpenGL, no ffmpeg: the tables and figures are written all the same
            print(f"[eval] video: rendering failed ({type(e).__name__}: {str(e).strip()[:200]}); no videos "
                  f"({gl_help()})", file=sys.stderr)
            break
    summary["script_seconds"] = time.time() - t_start  # everything up to here: checks, simulation, tables, figures, videos
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    out = publish_staging(out, final)
    print((out / "table.md").read_text())
    for n, s in zip(names, summaries):
        print(f"[eval] {n}: success {s['successes']}/{s['valid']} ({100 * s['success_rate']:.1f}%), completion "
              f"{s['completion_mean']:.3f}, invalid {s['invalid']}, flagged {s['flagged']}")
    print(f"[eval] {sim_seconds:.0f} simulated clip-seconds in {wall:.1f} s wall: {sim_seconds / max(wall, 1e-9):.1f} clip-s/s; "
          f"outputs in {out} ({time.time() - t_start:.0f} s total)")
    return summary


_STOPPED_BY = [signal.SIGINT]


def _raise_stop(signum, frame):
    _STOPPED_BY[0] = signum
    raise KeyboardInterrupt  # SIGTERM (a cluster's stop) ends the script as Ctrl-C does


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _raise_stop)
    try:
        main(tyro.cli(Args, args=_merge_repeated_flags(sys.argv[1:])))
    except EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:  # the staging folder is removed at exit; a previous --out stays as it was
        name = signal.Signals(_STOPPED_BY[0]).name
        print(f"[eval] stopped by {name} before the end: nothing written, an existing output folder is unchanged",
              file=sys.stderr)
        sys.exit(128 + _STOPPED_BY[0])
