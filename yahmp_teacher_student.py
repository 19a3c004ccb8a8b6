"""yahmp_teacher_student.py: YAHMP teacher-student training in one file (the study's sixth design axis).

Paper, "Teacher-student": first a teacher actor is trained with PPO on privileged simulation-only information;
then it is frozen and a student that sees only deployable observations is trained with PPO plus a penalty toward
the teacher's action distribution,  L_student = L_PPO + lambda KL(pi_student || pi_teacher),  lambda linearly
annealed from 0.1 to 0.07 over student training. Both stages run 20,000 iterations with 8,192 envs by default.
--distill action is the authors' other student: L_PPO + beta |mu_student - mu_teacher|^2 (or Huber), beta linear
1.0 -> 0.0 over 10,000 iterations.

    python yahmp_teacher_student.py                                  # both stages (GPU): teacher, then student
    python yahmp_teacher_student.py --stage teacher                  # -> runs/X/teacher/checkpoint.pt
    python yahmp_teacher_student.py --stage student --teacher runs/X/teacher/checkpoint.pt   # -> runs/Y/student/
    python yahmp_teacher_student.py --stage both --num-envs 8 --iterations 5 --device cpu --motions DIR  # CPU smoke
    python yahmp_teacher_student.py --stage student --teacher T.pt --no-residual --history 20  # any design axis
    python yahmp_teacher_student.py --track --capture-video  # W&B (one run per stage) and videos (docs/watching.md)

Ctrl-C or SIGTERM stop either stage after its current iteration, with a checkpoint; --resume RUN_DIR continues
the run where it stopped (README "Stopping and resuming").

The environment, reward, sampling, randomization, networks and PPO below are a COPY of yahmp_ppo.py (scripts are
self-contained by design; tests/test_teacher_student.py proves the student's observations equal yahmp_ppo.py's
bit for bit). What is new is the section "TEACHER-STUDENT" (teacher actor, future reference encoder, KL, lambda
schedule, teacher checkpoints), the KL term in ppo_update, and main(), which runs the stages. The student
checkpoint has exactly yahmp_ppo.py's format, so yahmp_eval.py, yahmp_deploy.py and --export-onnx take it as is.
Conventions (model, clip format, observation layout, checkpoint, ONNX metadata) are written down in FORMATS.md.
"""

import contextlib
import csv
import dataclasses
import gc
import glob
import json
import math
import os
import random
import secrets
import shlex
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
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
SCENE_XML = ROOT / "assets" / "scene.xml"


# ======================================================================================================
# ARGUMENTS
# ======================================================================================================
@dataclass
class Args:
    # ---- design axes of the study (nominal first) ----
    ref_vel: bool = True
    """motion command includes the reference joint velocities (nominal); --no-ref-vel is the Pos-ref-only variant"""
    history: int = 10
    """number of past [command, proprioception] blocks fed to the 1D conv encoder (0 = No history; else >= 4)"""
    residual: bool = True
    """residual actions around the reference joints (eq. 4); --no-residual acts around the default pose (eq. 5)"""
    actuation: Literal["mechanics", "stiff"] = "mechanics"
    """actuation profile: mechanics-based gains (eqs. 7-8, nominal) or the stiffer fixed-scale profile"""
    hand_force: bool = False
    """hand-force randomization (FALCON-style torque-feasible forces at a hand, capped at 20 N)"""
    future: int = 0
    """YAHMP-Future (the authors' newest variant): actor and critic also see the motion commands (eq. 1) of K
    future frames at 4-step spacing (t+4, ..., t+4K, clamped to the clip's last frame; the authors use K = 12,
    about 1 s ahead) through a small conv encoder; 0 = nominal (no future block). Deployable: the clip is known"""
    hand_force_stages: Optional[str] = None
    """with --hand-force: curriculum of the feasible-force fraction range, 'S:LO,HI ...' (e.g. '0:0.0,0.3
    4000:0.0,0.6 8000:0.0,1.0'): from PPO iteration S on (S counts PPO iterations, not env steps; the first stage
    is at 0) new events draw the fraction from U(LO, HI); default off: U(0.05, 0.25) throughout"""

    # ---- teacher-student (paper "Teacher-student"): the stages and what the teacher sees ----
    stage: Literal["teacher", "student", "both"] = "both"
    """teacher: PPO on privileged inputs -> <run-dir>/teacher/checkpoint.pt; student: PPO + lambda
    KL(student || teacher) on deployable observations (needs --teacher) -> <run-dir>/student/checkpoint.pt in
    yahmp_ppo.py's format; both: teacher, then student from the teacher checkpoint just written"""
    teacher: Optional[str] = None
    """teacher checkpoint for --stage student; refused unless its joints, dt, command layout and action
    semantics match the student's environment"""
    teacher_future: int = 12
    """teacher only: number of future reference command blocks (encoded by a small 1D conv net); 0 disables them"""
    teacher_future_spacing: int = 4
    """teacher only: control steps between future command blocks (t+4, t+8, ...; frames past the clip end
    repeat its last frame)"""

    # ---- run settings ----
    motions: str = "assets/motions"
    """motion library: a .npz clip, a directory (recursive), a .txt list file or a glob (FORMATS.md "Motion clip")"""
    num_envs: int = 8192
    """number of parallel simulated robots (in total: split evenly over torchrun ranks)"""
    iterations: int = 20000
    """total number of PPO iterations (each collects num_steps x num_envs env steps); a resumed run goes on to it"""
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    """torch / Warp device: cuda (or cuda:N) or cpu"""
    sim: Optional[Literal["warp", "mujoco"]] = None
    """physics backend: MuJoCo Warp (GPU, or Warp's serial CPU device) or C MuJoCo on all CPU cores (--device cpu);
    default: mujoco with --device cpu (20x faster than Warp's CPU device), warp on CUDA"""
    cuda_graphs: bool = True
    """CUDA: replay the env step's torch parts, the rollout's policy and the PPO update's mini-batch steps as CUDA
    graphs (--no-cuda-graphs: eager; check_cuda_graphs, which --benchmark-compare and tools/gpu_check.sh run, compares
    them with the eager code); no effect on the CPU"""
    seed: int = 1
    """random seed (torch, numpy, python); each torchrun rank adds its rank"""
    run_dir: Optional[str] = None
    """output directory; each stage writes <run-dir>/teacher or <run-dir>/student (tensorboard events,
    checkpoint.pt, clip statistics); default runs/<timestamp>"""
    overwrite: bool = False
    """allow writing into an existing stage directory (a resume into another folder than the checkpoint's) and
    replacing an existing .onnx with --export-onnx"""
    save_every: int = 500
    """write checkpoint.pt (and clip_stats.csv) every this many iterations, at the end, and when a run is stopped
    (Ctrl-C, SIGTERM: README "Stopping and resuming")"""
    resume: Optional[str] = None
    """teacher or student checkpoint to continue from exactly (iteration, optimizer, normalizers, sampler,
    RNG): that stage continues (a teacher of --stage both is followed by the student); same run dir by default.
    Or a run directory: its student/checkpoint.pt, else its teacher/checkpoint.pt (of the stages --stage runs);
    one with neither yet, or not made yet, is a fresh run there (a cluster's requeue re-runs one command line)"""
    export_onnx: Optional[str] = None
    """export the actor of this student checkpoint to <checkpoint>.onnx (normalizer + encoder + MLP mean)
    and exit"""
    benchmark: bool = False
    """measure speed instead of training: 2 warm-up iterations, benchmark_iterations timed end to end, as many
    again with a synchronizing time split, then physics alone; prints one table"""
    benchmark_iterations: int = 10
    """iterations per --benchmark phase (end-to-end, then time split)"""
    benchmark_profile: bool = False
    """--benchmark: one more iteration under torch.profiler, its table on the console (per stage)"""
    domain_rand: bool = True
    """domain randomization (friction, torso COM, observation noise, pushes); --no-domain-rand for debugging"""
    max_episode_s: float = 10.0
    """episode time-out in seconds (also at the end of the clip); time-outs bootstrap the value"""
    nconmax: int = 48
    """contacts per world (pooled over worlds); a G1 on flat ground has 28 foot contacts (14 capsules x 2)"""
    njmax: int = 256
    """constraint rows per world (hard limit): 28 contacts x 4 pyramid rows + joint limits, with margin"""
    log_every: int = 1
    """print the console line and write tensorboard scalars every this many iterations"""
    track: bool = False
    """CleanRL's --track: also log the tensorboard scalars (the same names, at the same steps: PPO iterations) and
    the --capture-video videos to a Weights & Biases run named after the run directory, config = every flag (needs
    wandb, in requirements.txt); its files go to <run dir>/wandb, or $WANDB_DIR/wandb where WANDB_DIR is set
    (WANDB_MODE=offline: for a later `wandb sync`); a resumed run continues the same W&B run (its id:
    <run dir>/wandb.json); a W&B failure is a warning"""
    wandb_project_name: str = "yahmp"
    """--track: the W&B project"""
    wandb_entity: Optional[str] = None
    """--track: the W&B entity (user or team); default the account's own"""
    capture_video: bool = False
    """CleanRL's --capture-video: every --video-every iterations and at the last, a video of world 0 over the last
    4 s of rollouts (the reference as a green ghost), to <run dir>/videos/iter_<n>.mp4, tensorboard and W&B;
    offscreen rendering (MUJOCO_GL; unset and no display: EGL where it makes a context, a GPU or Mesa on the CPU,
    else OSMesa); a rendering failure is one warning that says what would help, then no video"""
    video_every: int = 1000
    """--capture-video: a video every this many iterations (>= 1), and at the last"""

    # ---- PPO (paper's PPO table) ----
    num_steps: int = 24
    """rollout steps per env per iteration"""
    update_epochs: int = 5
    """learning epochs per iteration"""
    num_minibatches: int = 4
    """mini-batches per epoch"""
    learning_rate: float = 1e-3
    """initial learning rate (adapted on the KL divergence)"""
    desired_kl: float = 0.01
    """target KL for the adaptive learning rate (lr /1.5 above 2x, x1.5 below 0.5x)"""
    lr_min: float = 1e-5
    """floor of the adaptive learning rate (rsl_rl's)"""
    lr_max: float = 1e-2
    """ceiling of the adaptive learning rate"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_coef: float = 0.2
    """PPO clip parameter (policy ratio and value clipping)"""
    vf_coef: float = 1.0
    """value loss coefficient (clipped value loss)"""
    ent_coef: float = 0.005
    """entropy coefficient"""
    max_grad_norm: float = 1.0
    """gradient norm clip"""
    init_std: float = 1.0
    """initial policy standard deviation"""

    # ---- student PPO (paper's PPO table, teacher-student column); the teacher stage uses the values above ----
    student_learning_rate: float = 3e-4
    """student: initial learning rate (adapted on the KL divergence)"""
    student_desired_kl: float = 0.008
    """student: target KL for the adaptive learning rate"""
    student_init_std: float = 0.4
    """student: initial policy standard deviation"""
    distill: Literal["kl", "action"] = "kl"
    """student: the term toward the teacher added to PPO: kl = lambda KL(pi_student || pi_teacher) (the paper's);
    action = beta x action matching between the student's and the teacher's mean actions (behaviour cloning,
    the authors' second student)"""
    kl_coef_start: float = 0.1
    """student, --distill kl: coefficient lambda of KL(student || teacher) at the first iteration"""
    kl_coef_end: float = 0.07
    """student, --distill kl: lambda at the end of the anneal (linear in between; the authors' code: 0.0)"""
    kl_coef_iterations: Optional[int] = None
    """student, --distill kl: length of the linear lambda anneal in student PPO iterations, then held; unset = the
    whole student run, as the paper (the authors' code: 10000)"""
    distill_loss: Literal["mse", "huber"] = "mse"
    """student, --distill action: action matching loss, mean over batch and joints of (mu_s - mu_t)^2 or the Huber
    loss (delta 1)"""
    action_coef_start: float = 1.0
    """student, --distill action: coefficient beta of the action matching loss at the first iteration"""
    action_coef_end: float = 0.0
    """student, --distill action: beta at the end of the anneal (linear in between), then held"""
    action_coef_iterations: int = 10000
    """student, --distill action: length of the linear beta anneal in student PPO iterations"""


# ======================================================================================================
# ROBOT CONSTANTS (FORMATS.md "Model"; paper's table "PD gains and action scales", tab:appendix_actuation)
# ======================================================================================================
JOINT_NAMES = [n + "_joint" for n in [
    "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
    "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
    "waist_yaw", "waist_roll", "waist_pitch", "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw",
    "left_elbow", "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
    "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll", "right_wrist_pitch",
    "right_wrist_yaw"]]
TRACKED_BODIES = ["left_hip_roll_link", "left_knee_link", "left_ankle_roll_link", "right_hip_roll_link",
                  "right_knee_link", "right_ankle_roll_link", "torso_link", "left_shoulder_roll_link",
                  "left_elbow_link", "left_wrist_yaw_link", "right_shoulder_roll_link", "right_elbow_link",
                  "right_wrist_yaw_link"]
EVAL_BODIES = ["torso_link", "left_knee_link", "right_knee_link", "left_ankle_roll_link", "right_ankle_roll_link",
               "left_elbow_link", "right_elbow_link", "left_wrist_yaw_link", "right_wrist_yaw_link"]
FEET = ["left_ankle_roll_link", "right_ankle_roll_link"]
EE_BODIES = ["left_ankle_roll_link", "right_ankle_roll_link", "left_wrist_yaw_link", "right_wrist_yaw_link"]
PHYSICS_DT, DECIMATION = 0.005, 4
CONTROL_DT = PHYSICS_DT * DECIMATION
PRIVILEGED_DIM = 132

_DEFAULT = {"hip_pitch": -0.312, "knee": 0.669, "ankle_pitch": -0.363, "shoulder_pitch": 0.2, "elbow": 0.6}
DEFAULT_JOINT_POS = np.array([
    (0.2 if n.startswith("left") else -0.2) if "shoulder_roll" in n else
    next((v for k, v in _DEFAULT.items() if k in n), 0.0) for n in JOINT_NAMES], dtype=np.float32)

# motor -> (reflected armature I [kg m^2], effort limit tau_max [N m]); joint groups: FORMATS.md "Motor classes"
MOTORS = {"7520-14": (0.0101775, 88.0), "7520-22": (0.0251019, 139.0), "2x5020": (0.0072194, 50.0),
          "5020": (0.0036097, 25.0), "4010": (0.00425, 5.0)}


def joint_motor(name: str) -> str:
    if any(k in name for k in ("hip_pitch", "hip_yaw", "waist_yaw")):
        return "7520-14"
    if any(k in name for k in ("hip_roll", "knee")):
        return "7520-22"
    if any(k in name for k in ("ankle", "waist_roll", "waist_pitch")):
        return "2x5020"
    if any(k in name for k in ("wrist_pitch", "wrist_yaw")):
        return "4010"
    return "5020"  # shoulders, elbow, wrist roll


def stiff_gains(name: str) -> tuple[float, float]:
    if "hip" in name:
        return 100.0, 2.0
    if "knee" in name or "waist" in name:
        return 150.0, 4.0
    if "ankle" in name:
        return 40.0, 2.0
    if "shoulder" in name or "elbow" in name:
        return 40.0, 5.0
    return 4.0, 0.2  # wrists


def actuation_profile(profile: str) -> dict[str, np.ndarray]:
    """kp, kd, action scale alpha, effort limit per joint (29, joint order).
    mechanics (eqs. 7-8): kp = I w0^2, kd = 2 zeta I w0 (w0 = 2 pi 10, zeta = 2), alpha = 0.25 tau_max / kp.
    stiff: the manual gains of the paper's table, alpha = 0.5 for all joints."""
    armature = np.array([MOTORS[joint_motor(n)][0] for n in JOINT_NAMES])
    effort = np.array([MOTORS[joint_motor(n)][1] for n in JOINT_NAMES])
    if profile == "mechanics":
        w0, zeta = 2 * math.pi * 10.0, 2.0
        kp, kd = armature * w0**2, 2 * zeta * armature * w0
        alpha = 0.25 * effort / kp
    elif profile == "stiff":
        kp, kd = (np.array(v) for v in zip(*[stiff_gains(n) for n in JOINT_NAMES]))
        alpha = np.full(29, 0.5)
    else:
        raise ValueError(f"unknown actuation profile {profile!r}")
    return {"kp": kp, "kd": kd, "action_scale": alpha, "effort_limit": effort}


def load_model(profile: str) -> mujoco.MjModel:
    """The G1 scene with the selected profile's PD gains written on its position actuators."""
    mjm = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    prof = actuation_profile(profile)
    mjm.actuator_gainprm[:, :] = 0.0
    mjm.actuator_biasprm[:, :] = 0.0
    mjm.actuator_gainprm[:, 0] = prof["kp"]
    mjm.actuator_biasprm[:, 1] = -prof["kp"]
    mjm.actuator_biasprm[:, 2] = -prof["kd"]
    mjm.actuator_forcelimited[:] = 1
    mjm.actuator_forcerange[:, 0], mjm.actuator_forcerange[:, 1] = -prof["effort_limit"], prof["effort_limit"]
    mjm.actuator_ctrllimited[:] = 0
    return mjm


# ======================================================================================================
# OBSERVATION LAYOUT (paper eqs. 1-3; FORMATS.md "Observations": the released policy's layout)
# ======================================================================================================
FUTURE_SPACING = 4  # --future: control steps between the future commands (t+4, t+8, ...)


def obs_layout(ref_vel: bool = True, history: int = 10, future: int = 0) -> dict:
    """Actor input layout [c_t, p_t, history, future]; returns dims and {name: [lo, hi]} (the checkpoint's
    obs_layout). The critic input is [actor input, privileged]; future (--future K) holds c_{t+4} .. c_{t+4K}."""
    command_dim = 64 if ref_vel else 35
    block_dim = command_dim + 93
    names = [("command", command_dim), ("base_ang_vel", 3), ("projected_gravity", 3), ("joint_pos", 29),
             ("joint_vel", 29), ("actions", 29)]
    if history > 0:
        names.append(("history", history * block_dim))
    if future > 0:
        names.append(("future", future * command_dim))
    layout, lo = {}, 0
    for name, n in names:
        layout[name] = [lo, lo + n]
        lo += n
    return {"command_dim": command_dim, "block_dim": block_dim, "obs_dim": lo, "obs_layout": layout,
            "privileged_dim": PRIVILEGED_DIM, "critic_dim": lo + PRIVILEGED_DIM}


# ======================================================================================================
# ROTATION HELPERS (torch, quaternions w, x, y, z)
# ======================================================================================================
def quat_mul(a, b):
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conj(q):
    return torch.cat([q[..., :1], -q[..., 1:]], -1)


def quat_apply(q, v):
    """Rotate v by q: v + 2w (u x v) + 2 u x (u x v)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_apply_inv(q, v):
    return quat_apply(quat_conj(q), v)


def quat_to_mat(q):
    """(..., 4) w, x, y, z -> (..., 3, 3) rotation matrix."""
    w, x, y, z = q.unbind(-1)
    R = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return R.reshape(*q.shape[:-1], 3, 3)


def yaw_quat(q):
    """Heading-only quaternion of q."""
    w, x, y, z = q.unbind(-1)
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    zero = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zero, zero, torch.sin(yaw / 2)], -1)


def quat_from_euler(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (torch.cos(roll / 2), torch.sin(roll / 2), torch.cos(pitch / 2), torch.sin(pitch / 2),
                              torch.cos(yaw / 2), torch.sin(yaw / 2))
    return torch.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                        cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def quat_angle(q):
    """Rotation angle of q in [0, pi]."""
    return 2.0 * torch.atan2(q[..., 1:].norm(dim=-1), q[..., 0].abs())


def roll_pitch(q):
    """roll = atan2(2(wx + yz), 1 - 2(x^2 + y^2)), pitch = asin(clamp(2(wy - zx), -1, 1))."""
    w, x, y, z = q.unbind(-1)
    return (torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            torch.asin(torch.clamp(2 * (w * y - z * x), -1.0, 1.0)))


def rot6d(R):
    """First two columns of R, column-major flattened [c0, c1] (..., 6)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)


# ======================================================================================================
# MOTION LIBRARY (FORMATS.md "Motion clip"): all clips in flat device tensors
# ======================================================================================================
def resolve_motion_paths(spec: str) -> list[Path]:
    """A .npz file, a directory (recursive *.npz, sorted), a .txt list file (relative to its folder, '#'
    comments) or a glob."""
    p = Path(spec)
    if p.is_dir():
        paths = sorted(p.rglob("*.npz"))
    elif p.suffix == ".txt" and p.is_file():
        paths = []
        for line in p.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                paths.append((p.parent / line) if not os.path.isabs(line) else Path(line))
    elif p.suffix == ".npz" and p.is_file():
        paths = [p]
    else:
        paths = [Path(x) for x in sorted(glob.glob(spec, recursive=True)) if x.endswith(".npz")]
    if not paths:
        raise SystemExit(f"error: --motions {spec}: no motion clips found (a .npz, a directory, a .txt list or a glob)")
    return paths


def load_clip(path: Path, body_names: list[str]) -> dict[str, np.ndarray]:
    """Read and check one clip; stops with `error: <file>: <problem>`."""
    def fail(msg):
        raise SystemExit(f"error: {path}: {msg}")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001
        fail(f"cannot read ({e})")
    with z:
        keys = ["fps", "joint_names", "body_names", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w",
                "body_lin_vel_w", "body_ang_vel_w"]
        missing = [k for k in keys if k not in z.files]
        if missing:
            fail(f"missing keys {missing}")
        if abs(float(z["fps"]) - 50.0) > 1e-6:
            fail(f"fps is {float(z['fps'])}, expected 50")
        if list(z["joint_names"]) != JOINT_NAMES:
            fail("joint_names differ from the model's")
        if list(z["body_names"]) != body_names:
            fail("body_names differ from the model's")
        out = {k: np.asarray(z[k], dtype=np.float32) for k in keys[3:]}
    T = out["joint_pos"].shape[0] if out["joint_pos"].ndim else 0
    if T < 2:
        fail("fewer than 2 frames")
    B = len(body_names)
    for k, v in out.items():
        if v.ndim == 0 or v.shape[0] != T:
            fail(f"{k} has {v.shape[0] if v.ndim else 0} frames, joint_pos has {T}")
        want = (T, 29) if k.startswith("joint") else (T, B, 4 if k == "body_quat_w" else 3)
        if v.shape != want:
            fail(f"{k} has shape {v.shape}, expected {want} ({len(JOINT_NAMES)} joint_names, {B} body_names)")
        if not np.isfinite(v).all():
            fail(f"{k} has non-finite values")
    # quaternions (w, x, y, z): a zero norm has no rotation; others are normalised (float32 storage is within 1e-5)
    norm = np.linalg.norm(out["body_quat_w"].astype(np.float64), axis=-1)  # (T, B)
    if (norm < 1e-6).any():
        t, b = np.argwhere(norm < 1e-6)[0]
        fail(f"body_quat_w is zero at frame {t} ({body_names[b]})")
    if np.abs(norm - 1.0).max() > 1e-4:
        t, b = np.unravel_index(np.argmax(np.abs(norm - 1.0)), norm.shape)
        print(f"warning: {path}: body_quat_w is not unit (norm {norm[t, b]:.4g} at frame {t}, {body_names[b]}); "
              "normalised", flush=True)
        out["body_quat_w"] = (out["body_quat_w"] / norm[..., None]).astype(np.float32)
    return out


class MotionLibrary:
    """All clips concatenated: frame g of clip c is row clip_start[c] + g of the flat tensors. Keeps only what
    the environment reads: joints and the pelvis + 13 tracked bodies (index 0 = pelvis, 1..13 = TRACKED_BODIES).

    Storage per frame (README "Performance": 12,000 clips x 10 s x 50 Hz = 6 M frames in < 4 GB):
      command  (F, 71) float32  284 B  the fp32 clip values, bit for bit: joint_pos 29 | joint_vel 29 | pelvis
                                       pos 3 | quat 4 | lin vel 3 | ang vel 3 (the actor's command c_t, eq. 2,
                                       and the pelvis terms of rewards/terminations read exactly these)
      body_i16 (F, 13, 6) int16 156 B  tracked bodies (rewards, terminations, metrics only): position offset
                                       from the ref pelvis in WORLD axes, fixed point 2^-14 m (|offset| < 2 m,
                                       error <= 3.1e-5 m; pos_w = pelvis_pos_w + offset) | orientation as
                                       "smallest three" int16 (the largest |component| dropped and rebuilt from
                                       the unit norm; 15-bit values, step 2^-14; the low bits of the three
                                       carry the dropped index (2 bits) and the sign of the quaternion, so
                                       q, not just +-q, comes back; angle error ~1e-4 rad)
      body_f16 (F, 13, 6) float16 156 B tracked bodies' world linear | angular velocity (relative error
                                       <= 2^-11 = 4.9e-4)
      frame_clip (F,) int32       4 B  clip of every frame (sampler)
    = 600 B/frame (was 968: 240 fp32 + an int64 frame_clip) -> 3.6 GB (3.35 GiB) for 6 M frames (was 5.8 GB).
    Loading: one header pass (the frame count of each file, ~0.1 ms) to preallocate the host arrays, then a
    thread pool reads, checks and encodes the clips straight into their rows (file reads, CRCs and numpy
    kernels release the GIL; the zip/npy parsing does not), and one host->device copy per tensor. Measured
    on 2 shared CPU cores: ~3 ms per 500-frame clip (~1.5 of it np.load + checks), i.e. ~36 s for 12,000
    clips from the page cache. Sampling (AdaptiveSampler) is O(log C + log F) per sample (searchsorted on
    cumulative sums) and reads O(1) rows here per environment; its own per-frame state (failure EMA, counts,
    smoothed fp32 + fp64 cdf) adds 20 B/frame = 0.12 GB for 6 M frames."""

    POS_SCALE = 2.0 ** -14  # m per int16 step of a tracked body's offset from the pelvis (range +-2 m)
    QUAT_SCALE = 2.0 ** -14  # per step of a smallest-three component (|c| <= 1/sqrt(2) < 2^15 steps / 2)

    def __init__(self, spec: str, model_body_names: list[str], device: str, workers: Optional[int] = None):
        from concurrent.futures import ThreadPoolExecutor
        self.paths = resolve_motion_paths(spec)
        keep = [model_body_names.index(n) for n in ["pelvis"] + TRACKED_BODIES]
        if workers is None:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            workers = min(8, cores)  # the zip/npy parsing holds the GIL: more threads than cores only contend
        pool = ThreadPoolExecutor(max(1, workers))
        try:
            lengths = list(pool.map(lambda p: self._clip_frames(p, model_body_names), self.paths))
            F = int(sum(lengths))
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
            host = {"command": np.empty((F, 71), np.float32), "body_i16": np.empty((F, 13, 6), np.int16),
                    "body_f16": np.empty((F, 13, 6), np.float16)}
            for _ in pool.map(lambda i: self._fill(host, int(starts[i]), lengths[i], self.paths[i],
                                                   model_body_names, keep), range(len(self.paths))):
                pass
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        self.command = torch.from_numpy(host["command"]).to(device)  # (F, 71) fp32
        self.body_i16 = torch.from_numpy(host["body_i16"]).to(device)  # (F, 13, 6) int16
        self.body_f16 = torch.from_numpy(host["body_f16"]).to(device)  # (F, 13, 6) fp16
        del host
        self.joint_pos, self.joint_vel = self.command[:, 0:29], self.command[:, 29:58]  # (F, 29) views
        self.clip_len = torch.tensor(lengths, device=device, dtype=torch.long)  # (C,)
        self.clip_start = torch.cumsum(self.clip_len, 0) - self.clip_len  # (C,)
        self.num_clips, self.num_frames = len(lengths), F
        self.names = [p.stem for p in self.paths]
        # clip index of every flat frame (for the per-frame failure statistics)
        self.frame_clip = torch.repeat_interleave(torch.arange(self.num_clips, device=device, dtype=torch.int32),
                                                  self.clip_len)
        per_frame = [self.command, self.body_i16, self.body_f16, self.frame_clip]
        self.nbytes = sum(t.numel() * t.element_size() for t in per_frame)
        self.bytes_per_frame = self.nbytes / max(F, 1)

    # ------------------------------------------------------------------ loading (host side, worker threads)
    @staticmethod
    def _clip_frames(path: Path, body_names: list[str]) -> int:
        """Frame count from the joint_pos.npy header (no data read); a file this cannot parse goes through
        load_clip, which stops with its error."""
        import zipfile
        try:
            with zipfile.ZipFile(path) as zf, zf.open("joint_pos.npy") as f:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape = read(f)[0]
            if len(shape) == 2 and shape[0] >= 2:
                return int(shape[0])
        except Exception:  # noqa: BLE001
            pass
        return int(load_clip(path, body_names)["joint_pos"].shape[0])

    @classmethod
    def _fill(cls, host: dict, start: int, T: int, path: Path, body_names: list[str], keep: list[int]):
        """Read, check and encode one clip into rows start .. start+T of the preallocated host arrays."""
        clip = load_clip(path, body_names)
        if clip["joint_pos"].shape[0] != T:
            raise SystemExit(f"error: {path}: changed while loading ({clip['joint_pos'].shape[0]} frames, "
                             f"header said {T})")
        rows = slice(start, start + T)
        bp, bq = clip["body_pos_w"][:, keep], clip["body_quat_w"][:, keep]  # (T, 14, .)
        bv, bw = clip["body_lin_vel_w"][:, keep], clip["body_ang_vel_w"][:, keep]
        cmd = host["command"][rows]
        cmd[:, 0:29], cmd[:, 29:58] = clip["joint_pos"], clip["joint_vel"]
        cmd[:, 58:61], cmd[:, 61:65], cmd[:, 65:68], cmd[:, 68:71] = bp[:, 0], bq[:, 0], bv[:, 0], bw[:, 0]
        offset = bp[:, 1:] - bp[:, :1]  # (T, 13, 3) world axes, fp32 as the decoder adds it back
        far = float(np.abs(offset).max())
        if far >= 32767 * cls.POS_SCALE:
            raise SystemExit(f"error: {path}: a tracked body is {far:.2f} m from the pelvis along an axis "
                             f"(the library stores offsets under 2 m)")
        host["body_i16"][rows, :, 0:3] = np.rint(offset / cls.POS_SCALE).astype(np.int16)
        host["body_i16"][rows, :, 3:6] = cls.encode_quat(bq[:, 1:])
        vel = np.concatenate([bv[:, 1:], bw[:, 1:]], -1)
        if float(np.abs(vel).max()) >= 65504.0:
            raise SystemExit(f"error: {path}: a tracked body velocity exceeds the float16 range")
        host["body_f16"][rows] = vel.astype(np.float16)

    @classmethod
    def encode_quat(cls, q: np.ndarray) -> np.ndarray:
        """(..., 4) w,x,y,z -> (..., 3) int16 smallest three: bit 0 of the first two = the dropped index, bit 0
        of the third = the sign flip that made the dropped component positive; value = (stored >> 1) * 2^-14.
        Component-major (4, n) arithmetic: numpy is slow along a last axis of 4."""
        shape = q.shape[:-1]
        c = np.ascontiguousarray(q.reshape(-1, 4).T, dtype=np.float32)  # (4, n)
        c /= np.sqrt((c * c).sum(0))  # fp32: 1e-7 << the 6e-5 step
        a = np.abs(c)
        idx = np.where(a[1] > a[0], 1, 0)  # argmax (first on ties) by pairwise comparisons
        idx = np.where(np.maximum(a[2], a[3]) > np.maximum(a[0], a[1]), np.where(a[3] > a[2], 3, 2), idx)
        flip = np.choose(idx, c) < 0
        rest = np.stack([np.where(idx > j, c[j], c[j + 1]) for j in range(3)])  # the other three, in order
        k = np.rint(rest * np.float32(1.0 / cls.QUAT_SCALE)).astype(np.int16)  # |k| <= 11586
        s = np.where(flip, -k, k) << 1
        s[0] |= (idx & 1).astype(np.int16)
        s[1] |= (idx >> 1).astype(np.int16)
        s[2] |= flip.astype(np.int16)
        return s.T.reshape(shape + (3,))

    @staticmethod
    def decode_quat(s: torch.Tensor) -> torch.Tensor:
        """Inverse of encode_quat: (..., 3) int16 -> (..., 4) unit float32 quaternions (elementwise ops only)."""
        s = s.int()
        idx = (s[..., 0] & 1) | ((s[..., 1] & 1) << 1)
        sign = 1.0 - 2.0 * (s[..., 2] & 1).float()
        r0, r1, r2 = ((s >> 1).float() * MotionLibrary.QUAT_SCALE).unbind(-1)
        big = (1.0 - r0 * r0 - r1 * r1 - r2 * r2).clamp(min=0.0).sqrt()
        q = torch.stack([torch.where(idx == 0, big, r0), torch.where(idx == 1, big, torch.where(idx > 1, r1, r0)),
                         torch.where(idx == 2, big, torch.where(idx > 2, r2, r1)), torch.where(idx == 3, big, r2)], -1)
        return q * (sign / q.norm(dim=-1)).unsqueeze(-1)

    # ------------------------------------------------------------------ lookup (device side)
    def frames(self, g: torch.Tensor) -> dict:
        """Reference quantities at flat frames g (N,): q, qd (N, 29) and pos, quat, lin_vel, ang_vel (N, 14, .)
        of the pelvis (index 0, the exact fp32 values) and the 13 tracked bodies (decoded)."""
        c, bi, bf = self.command[g], self.body_i16[g], self.body_f16[g].float()
        pelvis = c[:, None, 58:61]
        return {"q": c[:, 0:29], "qd": c[:, 29:58],
                "pos": torch.cat([pelvis, pelvis + bi[..., 0:3].float() * self.POS_SCALE], 1),
                "quat": torch.cat([c[:, None, 61:65], self.decode_quat(bi[..., 3:6])], 1),
                "lin_vel": torch.cat([c[:, None, 65:68], bf[..., 0:3]], 1),
                "ang_vel": torch.cat([c[:, None, 68:71], bf[..., 3:6]], 1)}


# ======================================================================================================
# ADAPTIVE SAMPLING OF CLIPS AND PHASES: failure EMAs, O(log N) sampling by cumulative sums
# (paper Sec. "Reward, Reset, and Motion References")
# ======================================================================================================
class AdaptiveSampler:
    """Failures (not time-outs) kept as an EMA per clip and per phase bin (one bin per control step of each
    clip, i.e. per library frame). Clip p = 0.2 normalized(fail + 1/N) + 0.8 uniform, capped at 200/N;
    phase p = 0.2 normalized(forward-smoothed fail, kernel 1, 0.8, 0.64) + 0.8 uniform. Counts are
    accumulated each step (O(envs)) and folded into the EMAs and the cumulative sums once per iteration."""

    def __init__(self, lib: MotionLibrary, alpha: float = 1e-3, adaptive_frac: float = 0.2, cap: float = 200.0,
                 kernel=(1.0, 0.8, 0.64)):
        self.lib, self.alpha, self.frac, self.kernel = lib, alpha, adaptive_frac, kernel
        C, F, dev = lib.num_clips, lib.num_frames, lib.clip_len.device
        self.cap = min(1.0, cap / C)
        self.clip_fail = torch.zeros(C, device=dev)  # EMA of failures per clip
        self.frame_fail = torch.zeros(F, device=dev)  # EMA of failures per (clip, phase bin)
        self.clip_fail_count = torch.zeros(C, device=dev)  # counts since the last refresh
        self.frame_fail_count = torch.zeros(F, device=dev)
        self.steps_since_refresh = 0
        # lifetime statistics (the CSV): attempts, completions (reached the clip end), failures
        self.attempts = torch.zeros(C, device=dev)
        self.completions = torch.zeros(C, device=dev)
        self.failures = torch.zeros(C, device=dev)
        self.refresh()

    def record_failures(self, clip: torch.Tensor, frame: torch.Tensor, failed: torch.Tensor):
        """Accumulate this step's failures (bool mask (N,)) at their (clip, frame); no host sync. (The env counts
        the steps in steps_since_refresh outside this call: on a GPU it runs inside a replayed CUDA graph.)"""
        w = failed.float()
        self.clip_fail_count.index_add_(0, clip, w)
        self.frame_fail_count.index_add_(0, self.lib.clip_start[clip] + frame, w)
        self.failures.index_add_(0, clip, w)

    def refresh(self):
        """Fold the step counts into the EMAs (alpha per step) and rebuild the cumulative sums."""
        k = self.steps_since_refresh
        decay = (1.0 - self.alpha) ** k
        self.clip_fail.mul_(decay).add_(self.alpha * self.clip_fail_count)
        self.frame_fail.mul_(decay).add_(self.alpha * self.frame_fail_count)
        self.clip_fail_count.zero_()
        self.frame_fail_count.zero_()
        self.steps_since_refresh = 0
        C = self.lib.num_clips
        adaptive = self.clip_fail + 1.0 / C
        p = self.frac * adaptive / adaptive.sum() + (1.0 - self.frac) / C
        for _ in range(10):  # cap at 200/N: capped clips get the cap, the others share the rest proportionally
            over = p >= self.cap
            rest = torch.where(over, torch.zeros_like(p), p)
            scale = (1.0 - self.cap * over.sum()) / rest.sum().clamp(min=1e-12)
            p = torch.where(over, torch.full_like(p, self.cap), rest * scale)
        self._keep("clip_prob", p)
        self._keep("clip_cdf", torch.cumsum(p, 0))
        # forward-looking smoothing inside each clip: s[f] = fail[f] + 0.8 fail[f+1] + 0.64 fail[f+2]
        s = self.frame_fail.clone()
        for j, kw in enumerate(self.kernel[1:], start=1):
            shifted = torch.zeros_like(s)
            shifted[:-j] = self.frame_fail[j:]
            same = torch.zeros_like(s, dtype=torch.bool)
            same[:-j] = self.lib.frame_clip[j:] == self.lib.frame_clip[:-j]
            s += kw * torch.where(same, shifted, torch.zeros_like(s))
        self._keep("frame_smooth", s)
        self._keep("frame_cdf", torch.cumsum(s.double(), 0))  # float64: many frames

    def _keep(self, name: str, value: torch.Tensor):
        """Set a sampling table; after the first time in place (the env step's CUDA graphs hold its address)."""
        if hasattr(self, name):
            getattr(self, name).copy_(value)
        else:
            setattr(self, name, value)

    def phase_prob(self, c: int) -> torch.Tensor:
        """Phase distribution over the start frames of clip c (all but the last frame); for tests and stats."""
        L, start = int(self.lib.clip_len[c]), int(self.lib.clip_start[c])
        s = self.frame_smooth[start:start + L - 1]
        uni = torch.full_like(s, 1.0 / (L - 1))
        return uni if float(s.sum()) <= 0 else self.frac * s / s.sum() + (1 - self.frac) * uni

    def sample(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """n (clip, start frame) pairs; O(log C + log F) each (torch.searchsorted); no host sync."""
        dev = self.clip_cdf.device
        u = torch.rand(n, device=dev) * self.clip_cdf[-1]
        clip = torch.searchsorted(self.clip_cdf, u.unsqueeze(-1)).squeeze(-1).clamp(max=self.lib.num_clips - 1)
        L, start = self.lib.clip_len[clip], self.lib.clip_start[clip]
        span = (L - 1).float()  # start frames 0 .. L-2 (at least one step to track)
        uniform = torch.clamp((torch.rand(n, device=dev) * span).long(), max=L - 2)
        # failure-driven phase: invert the clip's slice of the flat cumulative sum
        zero = torch.zeros_like(start, dtype=torch.float64)
        base = torch.where(start > 0, self.frame_cdf[(start - 1).clamp(min=0)], zero)  # cdf before the clip
        mass = self.frame_cdf[start + L - 2] - base  # mass over frames 0..L-2
        v = base + torch.rand(n, device=dev, dtype=torch.float64) * mass
        adaptive = torch.searchsorted(self.frame_cdf, v.unsqueeze(-1)).squeeze(-1) - start
        adaptive = torch.clamp(adaptive, min=0)
        adaptive = torch.minimum(adaptive, L - 2)
        use_adaptive = (torch.rand(n, device=dev) < self.frac) & (mass > 0)
        frame = torch.where(use_adaptive, adaptive, uniform)
        return clip, frame

    def entropy(self) -> torch.Tensor:
        """Normalized entropy of the clip distribution (1 = uniform)."""
        p = self.clip_prob
        return -(p * torch.log(p.clamp(min=1e-12))).sum() / max(math.log(self.lib.num_clips), 1e-12)

    def state_dict(self) -> dict:
        self.refresh()
        return {k: getattr(self, k).cpu() for k in ["clip_fail", "frame_fail", "attempts", "completions", "failures"]}

    def load_state_dict(self, sd: dict):
        for k, v in sd.items():
            if getattr(self, k).shape != v.shape:
                raise SystemExit("error: resume: the motion library differs from the checkpoint's (sampler state)")
            getattr(self, k).copy_(v)
        self.refresh()

    def write_csv(self, path: Path):
        """Per-clip statistics for users: failure EMA, completion rate, attempts, sampling probability."""
        self.refresh()
        rows = zip(self.lib.names, self.lib.clip_len.tolist(), self.clip_fail.tolist(), self.attempts.tolist(),
                   self.completions.tolist(), self.failures.tolist(), self.clip_prob.tolist())
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["clip", "frames", "failure_ema", "attempts", "completions", "failures", "completion_rate",
                        "sampling_prob"])
            for name, L, fe, a, c, fl, p in rows:
                w.writerow([name, L, f"{fe:.6g}", int(a), int(c), int(fl), f"{c / a if a else 0.0:.4f}", f"{p:.6g}"])
        os.replace(tmp, path)


# ======================================================================================================
# REWARD TERMS (paper's reward table; every term is multiplied by its weight and the control dt 0.02)
# ======================================================================================================
def base_pos_tracking(pelvis_pos, ref_pelvis_pos, sigma):
    """exp(-||p_b - p^_b||^2 / sigma^2), world frame."""
    return torch.exp(-((pelvis_pos - ref_pelvis_pos) ** 2).sum(-1) / sigma**2)


def base_ori_tracking(pelvis_quat, ref_pelvis_quat, sigma):
    """exp(-angle(R^_b^T R_b)^2 / sigma^2)."""
    return torch.exp(-quat_angle(quat_mul(quat_conj(ref_pelvis_quat), pelvis_quat)) ** 2 / sigma**2)


def body_pos_tracking(body_pos, ref_body_pos, sigma):
    """exp(-mean_k ||p_k - p^_k||^2 / sigma^2) over the 13 tracked bodies (reference moved to the robot)."""
    return torch.exp(-((body_pos - ref_body_pos) ** 2).sum(-1).mean(-1) / sigma**2)


def body_ori_tracking(body_quat, ref_body_quat, sigma):
    """exp(-mean_k angle(R^_k^T R_k)^2 / sigma^2)."""
    return torch.exp(-(quat_angle(quat_mul(quat_conj(ref_body_quat), body_quat)) ** 2).mean(-1) / sigma**2)


def body_lin_vel_tracking(body_lin_vel, ref_body_lin_vel, sigma):
    """exp(-mean_k ||v_k - v^_k||^2 / sigma^2)."""
    return torch.exp(-((body_lin_vel - ref_body_lin_vel) ** 2).sum(-1).mean(-1) / sigma**2)


def body_ang_vel_tracking(body_ang_vel, ref_body_ang_vel, sigma):
    """exp(-mean_k ||w_k - w^_k||^2 / sigma^2)."""
    return torch.exp(-((body_ang_vel - ref_body_ang_vel) ** 2).sum(-1).mean(-1) / sigma**2)


def joint_pos_tracking(q, ref_q, sigma):
    """exp(-mean_j (q_j - q^_j)^2 / sigma^2)."""
    return torch.exp(-((q - ref_q) ** 2).mean(-1) / sigma**2)


def joint_vel_tracking(qd, ref_qd, sigma):
    """exp(-mean_j (qd_j - qd^_j)^2 / sigma^2)."""
    return torch.exp(-((qd - ref_qd) ** 2).mean(-1) / sigma**2)


def excess_foot_force(foot_force_z, limit=300.0):
    """sum_f max(0, |F_z,f| - 300 N)."""
    return torch.clamp(foot_force_z.abs() - limit, min=0.0).sum(-1)


def foot_slip(foot_force_z, foot_vel_xy, threshold=5.0):
    """sum over feet with |F_z,f| > 5 N of sqrt(||v_f,xy||)."""
    contact = (foot_force_z.abs() > threshold).float()
    return (contact * torch.sqrt(foot_vel_xy.norm(dim=-1) + 1e-12)).sum(-1)


def action_rate(action, last_action):
    """||a_t - a_{t-1}||^2."""
    return ((action - last_action) ** 2).sum(-1)


def joint_limits(q, soft_lo, soft_hi):
    """sum_j of the violation of the soft limits (90 % of the joint range, centred)."""
    return (torch.clamp(soft_lo - q, min=0.0) + torch.clamp(q - soft_hi, min=0.0)).sum(-1)


# name -> (term function, weight, sigma): the paper's reward table (tab:appendix_reward), read by reward_terms()
# and by the logging (reward/<name>); sigma None for the penalties. Changing a reward is one line here.
REWARDS = {
    "base_pos_tracking": (base_pos_tracking, 0.5, 0.3),
    "base_ori_tracking": (base_ori_tracking, 0.5, 0.4),
    "body_pos_tracking": (body_pos_tracking, 1.0, 0.3),
    "body_ori_tracking": (body_ori_tracking, 1.0, 0.4),
    "body_lin_vel_tracking": (body_lin_vel_tracking, 1.0, 1.0),
    "body_ang_vel_tracking": (body_ang_vel_tracking, 1.0, 3.14),
    "joint_pos_tracking": (joint_pos_tracking, 1.0, 0.3),
    "joint_vel_tracking": (joint_vel_tracking, 0.5, 2.0),
    "excess_foot_force": (excess_foot_force, -5e-4, None),
    "foot_slip": (foot_slip, -0.1, None),
    "action_rate": (action_rate, -0.1, None),
    "joint_limits": (joint_limits, -10.0, None),
}
TRACKING_TERMS = [k for k, (_, w, _) in REWARDS.items() if w > 0]

# Warp overflow bits that mean dropped contacts / constraint rows (the world is reset and counted) vs the
# solver's iteration limits (counted only: the step is still valid, merely less converged)
BUFFER_OVERFLOW = 0b110111111  # NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, HFIELD, NVMAX, EPA_HORIZON
SOLVER_LIMIT = 0b11 << 9  # ITERATIONS, LS_ITERATIONS

# terminations (paper Sec. "Reward, Reset, and Motion References"): thresholds
PELVIS_HEIGHT_ERR, GRAVITY_Z_ERR, EE_HEIGHT_ERR = 0.25, 0.8, 0.25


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


def physics_backend(args) -> str:
    """--sim, or by default from the device: C MuJoCo on all CPU cores for --device cpu, MuJoCo Warp on CUDA."""
    if args.sim is not None:
        return args.sim
    return "warp" if str(args.device).startswith("cuda") else "mujoco"


def share_cuda_stream(wp, dev: torch.device):
    """One CUDA stream for torch and Warp, so torch ops and Warp kernels (and the captured physics graph) are
    ordered without host syncs: torch's current stream becomes Warp's stream of `dev` (indexed)."""
    torch.cuda.set_device(dev)
    stream = wp.get_stream(str(dev))
    torch.cuda.set_stream(torch.cuda.ExternalStream(stream.cuda_stream, device=dev))


# ======================================================================================================
# C MUJOCO BACKEND (--sim mujoco): the arrays TrackingEnv reads, for all worlds, stepped by a thread pool
# ======================================================================================================
class MujocoWorlds:
    """N C-MuJoCo worlds (one MjData each) behind the batched arrays TrackingEnv reads from MuJoCo Warp, with Warp's
    names and layouts: float32 numpy arrays (N, ...) in `d` (qpos, qvel, ctrl, xpos, xquat, cvel, subtree_com,
    xipos, xaxis, xanchor, qfrc_bias, xfrc_applied, qacc_warmstart, efc.force (N, njmax), the contacts pooled in
    world order with `nacon` of them, the overflow bitmask) and `m` (geom_friction, body_ipos per world). A persistent
    pool of one thread per core steps contiguous slices of worlds; for each world a thread copies in the inputs (state,
    ctrl, applied forces, warm start; the world's foot friction and torso COM into the thread's own MjModel), runs the
    substeps (mj_step releases the GIL), recomputes kinematics, COM frames and velocities of the final state (as Warp's
    _kinematics: contacts, efc forces and qfrc_bias stay those of the last substep, as on Warp) and copies every
    output back in the same pass. float64 inside a step, float32 between steps (the Warp state's precision)."""

    NEFC_OVERFLOW, SOLVER_ITERATIONS = 1, 1 << 9  # Warp's bits: dropped rows (here: more than the buffers hold), iterations

    def __init__(self, mjm: mujoco.MjModel, N: int, nconmax: int, njmax: int):
        import copy
        from concurrent.futures import ThreadPoolExecutor
        from types import SimpleNamespace
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.N, self.K, self.J = N, nconmax, njmax
        nthread = max(1, min(cores, N))
        self.models = [copy.copy(mjm) for _ in range(nthread)]  # per thread; per-world parameters written per step
        self.datas = [mujoco.MjData(mjm) for _ in range(N)]
        self.pool = ThreadPoolExecutor(nthread)
        f32 = lambda *s: np.zeros((N, *s), np.float32)  # noqa: E731
        nb, K = mjm.nbody, nconmax
        self.d = SimpleNamespace(
            qpos=np.tile(mjm.qpos0.astype(np.float32), (N, 1)), qvel=f32(mjm.nv), ctrl=f32(mjm.nu),
            xpos=f32(nb, 3), xquat=f32(nb, 4), cvel=f32(nb, 6), subtree_com=f32(nb, 3), xipos=f32(nb, 3),
            xaxis=f32(mjm.njnt, 3), xanchor=f32(mjm.njnt, 3), qfrc_bias=f32(mjm.nv), xfrc_applied=f32(nb, 6),
            qacc_warmstart=f32(mjm.nv), overflow=np.zeros(N, np.int32), nacon=np.zeros(1, np.int32),
            efc=SimpleNamespace(force=f32(njmax)),
            contact=SimpleNamespace(geom=np.zeros((N * K, 2), np.int32), worldid=np.zeros(N * K, np.int32),
                                    efc_address=np.full((N * K, 1), -1, np.int32),
                                    frame=np.zeros((N * K, 3, 3), np.float32),
                                    friction=np.zeros((N * K, 5), np.float32)))
        self.m = SimpleNamespace(geom_friction=np.tile(mjm.geom_friction.astype(np.float32), (N, 1, 1)),
                                 body_ipos=np.tile(mjm.body_ipos.astype(np.float32), (N, 1, 1)))
        # each world's contacts land in its own K slots; step() packs them in world order (Warp's pooled layout)
        self.ncon = np.zeros(N, np.int32)
        self.slot = {"geom": np.zeros((N, K, 2), np.int32), "efc_address": np.zeros((N, K), np.int32),
                     "frame": np.zeros((N, K, 3, 3), np.float32), "friction": np.zeros((N, K, 5), np.float32)}
        self.slot_world = np.repeat(np.arange(N, dtype=np.int32), K).reshape(N, K)
        self._run(0, np.arange(N))

    DIVERGED = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)

    def _world(self, m: mujoco.MjModel, i: int, nstep: int):
        """One world: inputs in, nstep mj_step (0: kinematics only), outputs out."""
        d, D = self.datas[i], self.d
        m.geom_friction[:] = self.m.geom_friction[i]
        m.body_ipos[:] = self.m.body_ipos[i]
        d.qpos[:], d.qvel[:] = D.qpos[i], D.qvel[i]
        if nstep:
            d.ctrl[:], d.xfrc_applied[:], d.qacc_warmstart[:] = D.ctrl[i], D.xfrc_applied[i], D.qacc_warmstart[i]
            for w in self.DIVERGED:  # mj_step resets a diverged world to qpos0 and counts it here
                d.warning[w].number = 0
            flags = 0
            for _ in range(nstep):
                mujoco.mj_step(m, d)
                if d.solver_niter[0] >= m.opt.iterations:
                    flags |= self.SOLVER_ITERATIONS
            n, nefc, c = d.ncon, d.nefc, d.contact
            k = min(n, self.K)
            s = self.slot
            s["geom"][i, :k], s["efc_address"][i, :k] = c.geom[:k], c.efc_address[:k]
            s["frame"][i, :k], s["friction"][i, :k] = c.frame[:k].reshape(k, 3, 3), c.friction[:k]
            self.ncon[i] = k
            D.efc.force[i, :min(nefc, self.J)] = d.efc_force[:self.J]
            D.qacc_warmstart[i] = d.qacc_warmstart
            D.qfrc_bias[i] = d.qfrc_bias
            if n > self.K or nefc > self.J:
                flags |= self.NEFC_OVERFLOW
            D.overflow[i] = flags
            if any(d.warning[w].number for w in self.DIVERGED):  # report the diverged world as NaN (a reset)
                d.qpos[:] = np.nan
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        D.qpos[i], D.qvel[i], D.xpos[i], D.xquat[i], D.cvel[i] = d.qpos, d.qvel, d.xpos, d.xquat, d.cvel
        D.subtree_com[i], D.xipos[i], D.xaxis[i], D.xanchor[i] = d.subtree_com, d.xipos, d.xaxis, d.xanchor

    def _run(self, nstep: int, worlds: np.ndarray):
        def part(k):
            for i in chunks[k].tolist():
                self._world(self.models[k], i, nstep)
        chunks = np.array_split(worlds, len(self.models))
        for _ in self.pool.map(part, range(len(self.models))):
            pass
        D = self.d  # the state the kinematics are of (kinematics() skips worlds whose state did not change)
        self._seen = (D.qpos.copy(), D.qvel.copy(), self.m.body_ipos.copy())

    def step(self, nstep: int):
        """nstep physics steps of every world, then the kinematics of the final state; contacts packed."""
        self._run(nstep, np.arange(self.N))
        valid = np.arange(self.K)[None] < self.ncon[:, None]  # (N, K)
        n = int(self.ncon.sum())
        c = self.d.contact
        c.geom[:n], c.efc_address[:n, 0] = self.slot["geom"][valid], self.slot["efc_address"][valid]
        c.frame[:n], c.friction[:n], c.worldid[:n] = self.slot["frame"][valid], self.slot["friction"][valid], \
            self.slot_world[valid]
        self.d.nacon[0] = n

    def kinematics(self):
        """Kinematics, COM frames and velocities of the current qpos/qvel of the worlds whose state (or torso COM)
        changed since the last pass (after resets: only the reset worlds)."""
        D, (q, v, ipos) = self.d, self._seen
        changed = ~((D.qpos == q).all(1) & (D.qvel == v).all(1) & (self.m.body_ipos == ipos).all((1, 2)))
        self._run(0, np.flatnonzero(changed))


# ======================================================================================================
# ENVIRONMENT: batched G1 tracking on MuJoCo Warp, torch views of the Warp arrays
# ======================================================================================================
PER_CLIP_SCALARS = 16  # libraries of up to this many clips log clip/<name>/* curves (all sizes: clip_stats.csv)


class TrackingEnv:
    """num_envs G1 robots tracking clips of the motion library. One control step (50 Hz) = 4 physics
    substeps (CUDA graph on GPU). All state lives on the device; no Python loop over environments."""

    def __init__(self, args: Args, lib: Optional[MotionLibrary] = None, sampler: Optional[AdaptiveSampler] = None):
        self.args = args
        self.N = N = args.num_envs
        self.device = dev = resolve_device(args.device)
        self.cuda = dev.type == "cuda"
        self.graphs = self.cuda and args.cuda_graphs  # the step's torch parts as CUDA graphs (step())
        self.cpu_worlds = None  # MujocoWorlds with --sim mujoco
        self.sim = physics_backend(args)
        if self.sim == "warp":
            import warp as wp
            wp.config.quiet = True  # no banner
            if hasattr(wp, "LOG_WARNING"):
                wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
            import mujoco_warp as mjw
            self.wp, self.mjw = wp, mjw
            self.wp_device = str(dev)  # "cuda:N" or "cpu": the same name for torch and Warp
            wp.set_device(self.wp_device)
            if self.cuda:
                share_cuda_stream(wp, dev)
        elif self.cuda:
            raise SystemExit("error: --sim mujoco runs on the CPU: pass --device cpu")

        # ---- model with the selected actuation profile (eqs. 7-8) ----
        self.mjm = mjm = load_model(args.actuation)
        self.profile = actuation_profile(args.actuation)
        body_names = [mjm.body(i).name for i in range(mjm.nbody)]
        self.lib = lib if lib is not None else MotionLibrary(args.motions, body_names[1:], str(dev))
        self.sampler = sampler if sampler is not None else AdaptiveSampler(self.lib)
        self.tracked_ids = torch.tensor([body_names.index(n) for n in TRACKED_BODIES], device=dev)
        self.feet_ids = [body_names.index(n) for n in FEET]
        self.ee_idx = torch.tensor([TRACKED_BODIES.index(n) for n in EE_BODIES], device=dev)  # into the 13
        self.eval_idx = torch.tensor([TRACKED_BODIES.index(n) for n in EVAL_BODIES], device=dev)
        self.feet_idx = torch.tensor([TRACKED_BODIES.index(n) for n in FEET], device=dev)

        # per-world parameters (DR table): foot-ground friction, torso COM offset
        if self.sim == "warp":
            self.m = m = mjw.put_model(mjm, batch_sizes={"geom_friction": N, "body_ipos": N})
            m.opt.warn_overflow = 0  # overflows are counted per world and logged, not printed by the kernels
            self.d = d = mjw.make_data(mjm, nworld=N, nconmax=args.nconmax, njmax=args.njmax)
            T = wp.to_torch
        else:  # the same names over numpy arrays of all worlds (MujocoWorlds)
            self.cpu_worlds = MujocoWorlds(mjm, N, args.nconmax, args.njmax)
            m, d, T = self.cpu_worlds.m, self.cpu_worlds.d, torch.from_numpy
        foot_geoms = [g for g in range(mjm.ngeom)  # the 14 collision capsules of the two ankle-roll links
                      if mjm.geom_bodyid[g] in self.feet_ids and mjm.geom_contype[g] + mjm.geom_conaffinity[g] > 0]
        geom_foot = torch.full((mjm.ngeom,), -1, dtype=torch.long)
        for g in foot_geoms:
            geom_foot[g] = self.feet_ids.index(int(mjm.geom_bodyid[g]))
        self.geom_foot = geom_foot.to(dev)
        self.foot_geoms = torch.tensor(foot_geoms, device=dev)
        self.torso_id = body_names.index("torso_link")

        # ---- torch zero-copy views of the Warp (or MujocoWorlds) arrays ----
        self.qpos, self.qvel, self.ctrl = T(d.qpos), T(d.qvel), T(d.ctrl)  # (N, 36) (N, 35) (N, 29)
        self.xpos, self.xquat, self.cvel = T(d.xpos), T(d.xquat), T(d.cvel)  # (N, 31, 3) (N, 31, 4) (N, 31, 6)
        self.subtree_com, self.xfrc = T(d.subtree_com), T(d.xfrc_applied)  # (N, 31, 3) (N, 31, 6)
        self.xaxis, self.xanchor, self.qfrc_bias = T(d.xaxis), T(d.xanchor), T(d.qfrc_bias)
        self.con_geom, self.con_world = T(d.contact.geom), T(d.contact.worldid)  # (Cmax, 2) (Cmax,)
        self.con_efc, self.con_frame = T(d.contact.efc_address), T(d.contact.frame)  # (Cmax, k) (Cmax, 3, 3)
        self.con_friction = T(d.contact.friction)  # (Cmax, 5)
        self.efc_force, self.nacon, self.overflow = T(d.efc.force), T(d.nacon), T(d.overflow)
        self.geom_friction, self.body_ipos = T(m.geom_friction), T(m.body_ipos)  # (N, ngeom, 3) (N, nbody, 3)
        self.qacc_warmstart = T(d.qacc_warmstart)  # (N, 35) solver warm start, cleared at reset
        self.xipos = T(d.xipos)  # (N, 31, 3) body COM positions

        # ---- constants on the device ----
        f32 = dict(device=dev, dtype=torch.float32)
        self.q_nom = torch.tensor(DEFAULT_JOINT_POS, **f32)
        self.action_scale = torch.tensor(self.profile["action_scale"], **f32)
        self.effort = torch.tensor(self.profile["effort_limit"], **f32)
        rng = torch.tensor(mjm.jnt_range[1:], **f32)  # (29, 2)
        mid, half = rng.mean(-1), 0.5 * (rng[:, 1] - rng[:, 0])
        self.q_lo, self.q_hi = rng[:, 0], rng[:, 1]
        self.soft_lo, self.soft_hi = mid - 0.9 * half, mid + 0.9 * half
        lay = obs_layout(args.ref_vel, args.history, args.future)
        self.command_dim, self.block_dim, self.obs_dim = lay["command_dim"], lay["block_dim"], lay["obs_dim"]
        self.critic_dim, self.layout = lay["critic_dim"], lay["obs_layout"]
        self.H, self.K = args.history, args.future
        self.max_episode_steps = int(round(args.max_episode_s / CONTROL_DT))
        self.gravity_w = torch.tensor([0.0, 0.0, -1.0], **f32)
        # noise ranges of the current block (DR table), in block order
        noise = torch.zeros(self.block_dim, **f32)
        c = self.command_dim
        noise[c:c + 3], noise[c + 3:c + 6], noise[c + 6:c + 35], noise[c + 35:c + 64] = 0.2, 0.05, 0.01, 1.5
        self.noise_scale = noise if args.domain_rand else torch.zeros_like(noise)

        # ---- per-env state ----
        self.clip = torch.zeros(N, dtype=torch.long, device=dev)
        self.frame = torch.zeros(N, dtype=torch.long, device=dev)  # frame inside the clip
        self._ref_key, self._ref = None, None  # reference() cache of the current frames
        self.episode_step = torch.zeros(N, dtype=torch.long, device=dev)
        self.last_action = torch.zeros(N, 29, **f32)
        self.history_buf = torch.zeros(N, max(self.H, 1), self.block_dim, **f32)  # b_{t-H} .. b_{t-1}
        self.cur_block = torch.zeros(N, self.block_dim, **f32)  # b_t of the latest observation
        self.push_timer = torch.zeros(N, **f32)
        self.friction = torch.full((N,), 0.6, **f32)
        self.foot_force = torch.zeros(N, 2, 3, **f32)  # world-frame contact force on each foot
        # hand-force state (FALCON-style events)
        self.hf_time = torch.full((N,), 1e9, **f32)
        self.hf_dur = torch.ones(N, **f32)
        self.hf_cool = torch.zeros(N, **f32)
        self.hf_side = torch.zeros(N, dtype=torch.long, device=dev)
        self.hf_dir = torch.zeros(N, 3, **f32)
        self.hf_offset = torch.zeros(N, 3, **f32)
        self.hf_frac = torch.zeros(N, **f32)
        self._hf_frac_range = torch.zeros(2, **f32)  # (lo, span) on the device (the step graphs read it)
        self.set_hand_force_range(0.05, 0.25)  # fraction U(0.05, 0.25); --hand-force-stages changes it
        self.hf_force = torch.zeros(N, 3, **f32)  # the force applied this step (world)
        self.hand_ids = torch.tensor([body_names.index(f"{s}_wrist_yaw_link") for s in ("left", "right")], device=dev)
        palm = [mjm.site_pos[mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_SITE, s)] for s in ("left_palm", "right_palm")]
        self.palm_local = torch.tensor(np.array(palm), **f32)  # (2, 3) in the wrist-yaw link frame
        chain = ["waist_yaw", "waist_roll", "waist_pitch", "shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow",
                 "wrist_roll", "wrist_pitch", "wrist_yaw"]
        self.arm_joints = torch.tensor([[JOINT_NAMES.index((n if n.startswith("waist") else f"{s}_{n}") + "_joint")
                                         for n in chain] for s in ("left", "right")], device=dev)  # (2, 10)

        # ---- statistics accumulated on the device, read at logging time (read_stats) ----
        self.stats: dict[str, torch.Tensor] = {}  # name -> float64 sum since the last read; filled by step()
        self._stats_sum = None  # (len(stats),) the same sums stacked in the dict's key order (one add per step)
        self.max_contacts = torch.zeros((), dtype=torch.float64, device=dev)  # max over steps of contacts/world
        self.ep_terms = torch.zeros(N, len(REWARDS), **f32)  # weighted reward terms of the running episodes
        # per clip: ended episodes, their steps, env steps, e_bodies^p sum (clip/<name>/* scalars); small libraries only
        self.clip_sums = (torch.zeros(self.lib.num_clips, 4, dtype=torch.float64, device=dev)
                          if self.lib.num_clips <= PER_CLIP_SCALARS else None)
        self.timing = None  # dict name -> seconds, only in --benchmark mode
        self._num_envs_t = torch.tensor(float(N), device=dev)
        # reset and push ranges (DR table, tab:appendix_dr) as device constants: no host-to-device copy inside the step
        self._range = {"reset_pos": torch.tensor([0.05, 0.05, 0.01], **f32),
                       "reset_rpy": torch.tensor([0.1, 0.1, 0.2], **f32),
                       "push": torch.tensor([0.5, 0.5, 0.2, 0.52, 0.52, 0.78], **f32)}
        self._contact_ids = torch.arange(self.con_geom.shape[0], device=dev)
        self._env_ids = torch.arange(N, device=dev)
        self._rows4 = torch.arange(4, device=dev)

        # ---- domain randomization at start-up: friction, torso COM (DR table) ----
        self._randomize_model()
        # ---- physics: warm up (loads the kernels), then capture CUDA graphs ----
        self.graph_physics = self.graph_kin = None
        self.step_graphs, self._eager_steps = None, 0  # the step's torch parts as CUDA graphs (step())
        self._physics()
        if self.cuda:
            gc.disable()
            try:
                with wp.ScopedCapture(device=self.wp_device) as cap:
                    self._physics()
                self.graph_physics = cap.graph
                with wp.ScopedCapture(device=self.wp_device) as cap:
                    self._kinematics()
                self.graph_kin = cap.graph
            finally:
                gc.enable()
        self.reset()

    # ------------------------------------------------------------------ physics
    def _kinematics(self):
        """Positions, COM frames and velocities of the current qpos/qvel (observations and rewards read them)."""
        if self.cpu_worlds is not None:
            return self.cpu_worlds.kinematics()
        self.mjw.kinematics(self.m, self.d)
        self.mjw.com_pos(self.m, self.d)
        self.mjw.com_vel(self.m, self.d)

    def _physics(self):
        if self.cpu_worlds is not None:
            return self.cpu_worlds.step(DECIMATION)
        for _ in range(DECIMATION):
            self.mjw.step(self.m, self.d)
        self._kinematics()  # make xpos/cvel consistent with the final qpos/qvel

    def physics(self):
        """4 substeps (one control step); a graph launch on GPU."""
        if self.graph_physics is not None:
            self.wp.capture_launch(self.graph_physics)
        else:
            self._physics()

    def kinematics(self):
        if self.graph_kin is not None:
            self.wp.capture_launch(self.graph_kin)
        else:
            self._kinematics()

    def _randomize_model(self):
        N, dev = self.N, self.device
        if self.args.domain_rand:
            self.friction = 0.3 + 0.9 * torch.rand(N, device=dev)
            com = (torch.rand(N, 3, device=dev) * 2 - 1) * torch.tensor([0.025, 0.05, 0.05], device=dev)
        else:
            self.friction = torch.full((N,), 0.6, device=dev)
            com = torch.zeros(N, 3, device=dev)
        # foot capsules have priority 1, so their friction is the contact's
        self.geom_friction[:, self.foot_geoms, 0] = self.friction[:, None]
        ipos0 = torch.tensor(self.mjm.body_ipos[self.torso_id], device=dev, dtype=torch.float32)
        self.body_ipos[:, self.torso_id] = ipos0 + com
        # (set_const is not re-run: derived constants such as invweight only tune the solver). The COM offset is
        # drawn once per env at start-up; the friction again at every reset (_reset_mask).

    def _tick(self, name):
        """Benchmark-only timing split (synchronizes; never in training)."""
        if self.timing is not None:
            if self.cuda:
                torch.cuda.synchronize()
            now = time.perf_counter()
            self.timing[name] = self.timing.get(name, 0.0) + now - self._t_last
            self._t_last = now

    # ------------------------------------------------------------------ reference at the current frames
    def reference(self, clip=None, frame=None) -> dict:
        """Reference state at (clip, frame) (default: every env's current frame): q, qd (N, 29); bodies
        (N, 14, .), 0 = pelvis (exact fp32), 1.. = tracked. The default is decoded once per change of the current
        frames (one step reads it ~6 times): cached on the tensors' in-place version counters, which every
        write to self.clip / self.frame (+=, copy_, masked_fill_) bumps. Read-only: callers never write into it."""
        if clip is not None or frame is not None:
            clip = self.clip if clip is None else clip
            frame = self.frame if frame is None else frame
            return self.lib.frames(self.lib.clip_start[clip] + frame)
        key = (id(self.clip), self.clip._version, id(self.frame), self.frame._version)
        if key != self._ref_key:
            self._ref = self.lib.frames(self.lib.clip_start[self.clip] + self.frame)
            self._ref_key = key
        return self._ref

    def robot_state(self) -> dict:
        """Robot pelvis, tracked bodies (positions, orientations, origin velocities), joints."""
        ids = self.tracked_ids
        w = self.cvel[:, ids, 0:3]  # (N, 13, 3) world angular velocity
        v_com = self.cvel[:, ids, 3:6]  # linear velocity at the subtree COM of the root (pelvis)
        v = v_com + torch.cross(w, self.xpos[:, ids] - self.subtree_com[:, 1:2], dim=-1)  # at the body origins
        return {"pelvis_pos": self.qpos[:, 0:3], "pelvis_quat": self.qpos[:, 3:7], "lin_vel_w": self.qvel[:, 0:3],
                "ang_vel_b": self.qvel[:, 3:6], "q": self.qpos[:, 7:], "qd": self.qvel[:, 6:],
                "body_pos": self.xpos[:, ids], "body_quat": self.xquat[:, ids], "body_lin_vel": v, "body_ang_vel": w}

    @staticmethod
    def reference_moved_to_robot(ref: dict, pelvis_pos, pelvis_quat) -> dict:
        """BeyondMimic's convention: the reference bodies relative to the ref pelvis, placed at the robot pelvis'
        planar position and the reference height, rotated by the pelvis yaw difference."""
        dyaw = yaw_quat(quat_mul(pelvis_quat, quat_conj(ref["quat"][:, 0])))  # (N, 4)
        anchor = torch.cat([pelvis_pos[:, :2], ref["pos"][:, 0, 2:3]], -1)  # (N, 3)
        dy = dyaw[:, None].expand(-1, 13, -1)
        return {"pos": anchor[:, None] + quat_apply(dy, ref["pos"][:, 1:] - ref["pos"][:, :1]),
                "quat": quat_mul(dy, ref["quat"][:, 1:]), "lin_vel": quat_apply(dy, ref["lin_vel"][:, 1:]),
                "ang_vel": quat_apply(dy, ref["ang_vel"][:, 1:])}

    # ------------------------------------------------------------------ observations (eqs. 1-3)
    def motion_command(self, ref: Optional[dict] = None) -> torch.Tensor:
        """c_t (N, 64 | 35): q^, [q^dot], ref pelvis v_xy and w_z in the ref pelvis frame, height, roll, pitch."""
        ref = self.reference() if ref is None else ref
        qr = ref["quat"][:, 0]
        v = quat_apply_inv(qr, ref["lin_vel"][:, 0])
        w = quat_apply_inv(qr, ref["ang_vel"][:, 0])
        roll, pitch = roll_pitch(qr)
        parts = [ref["q"]] + ([ref["qd"]] if self.args.ref_vel else []) + [
            v[:, :2], w[:, 2:3], ref["pos"][:, 0, 2:3], roll[:, None], pitch[:, None]]
        return torch.cat(parts, -1)

    def proprioception(self) -> torch.Tensor:
        """p_t (N, 93): base angular velocity (pelvis frame), projected gravity, q - q_nom, qd, last action."""
        grav = quat_apply_inv(self.qpos[:, 3:7], self.gravity_w.expand(self.N, 3))
        q, qd = self.qpos[:, 7:], self.qvel[:, 6:]
        return torch.cat([self.qvel[:, 3:6], grav, q - self.q_nom, qd, self.last_action], -1)

    def foot_contact_forces(self) -> torch.Tensor:
        """(N, 2, 3) world-frame contact force on each foot, decoded from the pyramidal efc forces of the
        contacts with the ankle-roll geoms (condim 3: 4 rows, f_n = sum, f_t_i = (f_2i - f_2i+1) mu_i)."""
        valid = self._contact_ids < self.nacon[0]
        foot = torch.maximum(self.geom_foot[self.con_geom[:, 0].long()], self.geom_foot[self.con_geom[:, 1].long()])
        adr = self.con_efc[:, 0].long()
        valid = valid & (foot >= 0) & (adr >= 0)
        world = self.con_world.long().clamp(0, self.N - 1)
        rows = (adr.clamp(min=0)[:, None] + self._rows4).clamp(max=self.efc_force.shape[1] - 1)
        f = self.efc_force[world[:, None], rows]  # (Cmax, 4)
        fn = f.sum(-1)
        t1 = (f[:, 0] - f[:, 1]) * self.con_friction[:, 0]
        t2 = (f[:, 2] - f[:, 3]) * self.con_friction[:, 1]
        fr = self.con_frame  # rows: normal, tangent1, tangent2
        F = fn[:, None] * fr[:, 0] + t1[:, None] * fr[:, 1] + t2[:, None] * fr[:, 2]
        F = F * valid[:, None].float()
        out = torch.zeros(self.N * 2, 3, device=self.device)
        out.index_add_(0, world * 2 + foot.clamp(min=0), F)
        return out.view(self.N, 2, 3)

    def privileged(self) -> torch.Tensor:
        """(N, 132): base lin vel (pelvis frame) 3, ref pelvis pos 3 and rot6d 6 in the robot pelvis frame, 13
        tracked body positions 39 and rot6d 78 in the robot pelvis frame, foot contacts 2, foot friction 1."""
        ref = self.reference()
        pq, pp = self.qpos[:, 3:7], self.qpos[:, 0:3]
        Rp = quat_to_mat(pq)  # (N, 3, 3)
        RpT = Rp.transpose(-1, -2)
        v_b = quat_apply_inv(pq, self.qvel[:, 0:3])
        ref_p = quat_apply_inv(pq, ref["pos"][:, 0] - pp)
        ref_R = rot6d(RpT @ quat_to_mat(ref["quat"][:, 0]))
        bp = (RpT[:, None] @ (self.xpos[:, self.tracked_ids] - pp[:, None])[..., None]).squeeze(-1)  # (N, 13, 3)
        bR = rot6d(RpT[:, None] @ quat_to_mat(self.xquat[:, self.tracked_ids]))  # (N, 13, 6)
        contact = (self.foot_force[:, :, 2].abs() > 1.0).float()
        return torch.cat([v_b, ref_p, ref_R, bp.flatten(1), bR.flatten(1), contact, self.friction[:, None]], -1)

    def current_block(self) -> torch.Tensor:
        """Noise-free block b_t = [c_t, p_t] (N, block_dim)."""
        return torch.cat([self.motion_command(), self.proprioception()], -1)

    def assemble(self, block: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor input [noisy b_t, history, future] (N, obs_dim) and critic input [b_t, history, future,
        privileged] (N, critic_dim); history_buf holds b_{t-H} .. b_{t-1}, oldest first; future (--future K) the
        noise-free commands c_{t+4} .. c_{t+4K} (future_commands)."""
        noisy = block + self.noise_scale * (2 * torch.rand_like(block) - 1)
        hist = [self.history_buf.flatten(1)] if self.H > 0 else []
        fut = [future_commands(self, self.K, FUTURE_SPACING)] if self.K > 0 else []
        return torch.cat([noisy] + hist + fut, -1), torch.cat([block] + hist + fut + [self.privileged()], -1)

    def observations(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Current noise-free block b_t, actor input, critic input (no side effects)."""
        block = self.current_block()
        return (block, *self.assemble(block))

    # ------------------------------------------------------------------ reward (reward table)
    def tracking_context(self) -> tuple[dict, dict, dict]:
        """(reference, robot state, reference moved to the robot) at the current frames: shared by the reward,
        the tracking errors and the terminations of one step."""
        ref, rs = self.reference(), self.robot_state()
        return ref, rs, self.reference_moved_to_robot(ref, rs["pelvis_pos"], rs["pelvis_quat"])

    def reward_terms(self, action: Optional[torch.Tensor] = None, ctx=None) -> dict[str, torch.Tensor]:
        """Unweighted reward terms (N,) of the current state against the reference at the current frames: each
        REWARDS entry's function on its inputs below, with the table's sigma (in the table's order)."""
        ref, rs, mv = self.tracking_context() if ctx is None else ctx
        action = self.last_action if action is None else action
        fz = self.foot_force[:, :, 2]
        foot_v = rs["body_lin_vel"][:, self.feet_idx, :2]
        inputs = {
            "base_pos_tracking": (rs["pelvis_pos"], ref["pos"][:, 0]),
            "base_ori_tracking": (rs["pelvis_quat"], ref["quat"][:, 0]),
            "body_pos_tracking": (rs["body_pos"], mv["pos"]),
            "body_ori_tracking": (rs["body_quat"], mv["quat"]),
            "body_lin_vel_tracking": (rs["body_lin_vel"], mv["lin_vel"]),
            "body_ang_vel_tracking": (rs["body_ang_vel"], mv["ang_vel"]),
            "joint_pos_tracking": (rs["q"], ref["q"]),
            "joint_vel_tracking": (rs["qd"], ref["qd"]),
            "excess_foot_force": (fz,),
            "foot_slip": (fz, foot_v),
            "action_rate": (action, self.last_action),
            "joint_limits": (rs["q"], self.soft_lo, self.soft_hi),
        }
        return {k: fn(*inputs[k]) if sigma is None else fn(*inputs[k], sigma) for k, (fn, _, sigma) in REWARDS.items()}

    def tracking_errors(self, ctx=None) -> dict[str, torch.Tensor]:
        """The six evaluation metrics per env, name -> (N,): e_base_p, e_base_R (pelvis, world frame), e_bodies_p,
        e_bodies_R (9 eval bodies, reference moved to the robot), e_q, e_qd (mean absolute joint errors)."""
        ref, rs, mv = self.tracking_context() if ctx is None else ctx
        e = self.eval_idx
        return {"e_base_p": (rs["pelvis_pos"] - ref["pos"][:, 0]).norm(dim=-1),
                "e_base_R": quat_angle(quat_mul(quat_conj(ref["quat"][:, 0]), rs["pelvis_quat"])),
                "e_bodies_p": (rs["body_pos"][:, e] - mv["pos"][:, e]).norm(dim=-1).mean(-1),
                "e_bodies_R": quat_angle(quat_mul(quat_conj(mv["quat"][:, e]), rs["body_quat"][:, e])).mean(-1),
                "e_q": (rs["q"] - ref["q"]).abs().mean(-1), "e_qd": (rs["qd"] - ref["qd"]).abs().mean(-1)}

    # ------------------------------------------------------------------ terminations
    def terminations(self, ctx=None) -> dict[str, torch.Tensor]:
        """Failure conditions (N,) bool: pelvis height error > 0.25 m, projected-gravity z difference > 0.8,
        height error of an ankle-roll or wrist-yaw link > 0.25 m."""
        ref = self.reference() if ctx is None else ctx[0]
        pq = self.qpos[:, 3:7]
        g_robot = quat_apply_inv(pq, self.gravity_w.expand(self.N, 3))[:, 2]
        g_ref = quat_apply_inv(ref["quat"][:, 0], self.gravity_w.expand(self.N, 3))[:, 2]
        ee_z = self.xpos[:, self.tracked_ids[self.ee_idx], 2]
        ee_ref_z = ref["pos"][:, 1:][:, self.ee_idx, 2]
        return {"fail_pelvis_height": (self.qpos[:, 2] - ref["pos"][:, 0, 2]).abs() > PELVIS_HEIGHT_ERR,
                "fail_gravity": (g_robot - g_ref).abs() > GRAVITY_Z_ERR,
                "fail_ee_height": ((ee_z - ee_ref_z).abs() > EE_HEIGHT_ERR).any(-1)}

    # ------------------------------------------------------------------ actions (eqs. 4-6)
    def joint_targets(self, action: torch.Tensor) -> torch.Tensor:
        """residual: q_target = q^_t + alpha a (eq. 4); otherwise q_nom + alpha a (eq. 5)."""
        origin = self.reference()["q"] if self.args.residual else self.q_nom
        return origin + self.action_scale * action

    # ------------------------------------------------------------------ reset (reference state + perturbation)
    def reset(self, ids: Optional[torch.Tensor] = None):
        """Reset the envs of a bool mask (N,) or an index tensor (default all) to the reference state at a
        sampled (clip, phase), perturbed: root xy +-0.05, z +-0.01, roll/pitch +-0.1, yaw +-0.2, root velocities
        (push ranges), joints +-0.1 clipped to the limits."""
        N, dev = self.N, self.device
        if ids is None:
            mask = torch.ones(N, dtype=torch.bool, device=dev)
        elif ids.dtype == torch.bool:
            mask = ids
        else:
            mask = torch.zeros(N, dtype=torch.bool, device=dev)
            mask[ids] = True
        self._reset_mask(mask)
        self.kinematics()
        self._fill_history(mask)

    def _fill_history(self, mask: torch.Tensor) -> torch.Tensor:
        """The current (noise-free) block b_t becomes cur_block for every env (it joins the history at the next
        step); reset envs get their whole history filled with it. Returns the current block."""
        block = self.current_block()
        self.history_buf.copy_(torch.where(mask[:, None, None], block[:, None], self.history_buf))
        self.cur_block.copy_(block)
        return block

    def _reset_mask(self, mask: torch.Tensor):
        """Branch-free reset of the masked worlds (no host sync): everything is sampled for all envs and
        selected with torch.where."""
        N, dev = self.N, self.device
        m1, m2 = mask[:, None], mask[:, None, None]
        clip, frame = self.sampler.sample(N)
        self.clip.copy_(torch.where(mask, clip, self.clip))
        self.frame.copy_(torch.where(mask, frame, self.frame))
        self.sampler.attempts.index_add_(0, self.clip, mask.float())
        self.episode_step.masked_fill_(mask, 0)
        self.last_action.masked_fill_(m1, 0.0)
        # (mjw.reset_data would do this too, but it rebuilds its kernels on the host at every call: ~10 ms)
        self.qacc_warmstart.masked_fill_(m1, 0.0)
        self.xfrc.masked_fill_(m2, 0.0)
        ref = self.reference()
        u = lambda *s: 2 * torch.rand(*s, device=dev) - 1  # noqa: E731
        pos = ref["pos"][:, 0] + u(N, 3) * self._range["reset_pos"]
        rpy = u(N, 3) * self._range["reset_rpy"]
        quat = quat_mul(quat_from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2]), ref["quat"][:, 0])
        lin = ref["lin_vel"][:, 0] + u(N, 3) * self._range["push"][:3]
        ang = quat_apply_inv(quat, ref["ang_vel"][:, 0]) + u(N, 3) * self._range["push"][3:]
        q = torch.clamp(ref["q"] + 0.1 * u(N, 29), self.q_lo, self.q_hi)
        qpos = torch.cat([pos, quat, q], -1)
        qvel = torch.cat([lin, ang, ref["qd"]], -1)
        self.qpos.copy_(torch.where(m1, qpos, self.qpos))
        self.qvel.copy_(torch.where(m1, qvel, self.qvel))
        self.push_timer.copy_(torch.where(mask, 1.0 + 2.0 * torch.rand(N, device=dev), self.push_timer))
        if self.args.domain_rand:  # foot-ground friction U(0.3, 1.2) redrawn per episode (written in place)
            self.friction.copy_(torch.where(mask, 0.3 + 0.9 * torch.rand(N, device=dev), self.friction))
            self.geom_friction[:, self.foot_geoms, 0] = self.friction[:, None]
        self.hf_time.masked_fill_(mask, 1e9)  # a new hand-force event starts at the next step
        self.hf_force.masked_fill_(m1, 0.0)
        self.foot_force.masked_fill_(m2, 0.0)
        self.ep_terms.masked_fill_(m1, 0.0)

    def set_state_to_reference(self, mask: Optional[torch.Tensor] = None):
        """Place the masked robots (default all) exactly on the reference of their current frame (no
        perturbation), velocities included, and update the kinematics (tests, evaluation)."""
        mask = torch.ones(self.N, dtype=torch.bool, device=self.device) if mask is None else mask
        ref = self.reference()
        qpos = torch.cat([ref["pos"][:, 0], ref["quat"][:, 0], ref["q"]], -1)
        qvel = torch.cat([ref["lin_vel"][:, 0], quat_apply_inv(ref["quat"][:, 0], ref["ang_vel"][:, 0]), ref["qd"]], -1)
        self.qpos.copy_(torch.where(mask[:, None], qpos, self.qpos))
        self.qvel.copy_(torch.where(mask[:, None], qvel, self.qvel))
        self.kinematics()

    # ------------------------------------------------------------------ domain randomization (DR table)
    def _push(self):
        """Every U(1, 3) s add a root velocity: x, y +-0.5, z +-0.2 m/s; roll, pitch +-0.52, yaw +-0.78 rad/s."""
        N, dev = self.N, self.device
        self.push_timer -= CONTROL_DT
        due = (self.push_timer <= 0)[:, None]
        kick = (2 * torch.rand(N, 6, device=dev) - 1) * self._range["push"]
        self.qvel[:, 0:6] += torch.where(due, kick, torch.zeros_like(kick))
        self.push_timer.copy_(torch.where(due[:, 0], 1.0 + 2.0 * torch.rand(N, device=dev), self.push_timer))

    def hand_force_point(self) -> torch.Tensor:
        """(N, 3) world point of the current event: the palm point of the chosen wrist-yaw link + jitter."""
        body = self.hand_ids[self.hf_side]
        ar = self._env_ids
        local = self.palm_local[self.hf_side] + self.hf_offset
        return self.xpos[ar, body] + quat_apply(self.xquat[ar, body], local)

    def feasible_force(self, point: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        """FALCON-style: the largest force f along `direction` at `point` whose resisting joint torques J^T F fit,
        with the current gravity/bias torques, in the effort limits of the waist and that arm's joints:
        f_max = min_j (tau_max_j - |bias_j|)_+ / |(a_j x (p - x_j)) . d|."""
        ar = self._env_ids
        joints = self.arm_joints[self.hf_side]  # (N, 10)
        axis = self.xaxis[ar[:, None], joints + 1]  # (N, 10, 3) (joint 0 is the free joint)
        anchor = self.xanchor[ar[:, None], joints + 1]
        jt = (torch.cross(axis, point[:, None] - anchor, dim=-1) * direction[:, None]).sum(-1).abs()  # (N, 10)
        bias = torch.nan_to_num(self.qfrc_bias[ar[:, None], joints + 6], nan=1e9)  # stale NaN after a reset: no force
        margin = torch.clamp(self.effort[joints] - bias.abs(), min=0.0)
        return (margin / (jt + 1e-6)).min(-1).values

    def set_hand_force_range(self, lo: float, hi: float):
        """Feasible-force fraction U(lo, hi) of the hand-force events that start from now on (--hand-force-stages):
        hf_frac_lo / hf_frac_span for logging, the same two values on the device for the step."""
        self.hf_frac_lo, self.hf_frac_span = lo, hi - lo
        self._hf_frac_range.copy_(torch.tensor([lo, hi - lo]))

    def _hand_force(self):
        """Events on one hand: duration U(0.5, 2) s, cooldown U(0, 0.5) s, trapezoid ramps (a quarter of the
        duration each), a fraction U(0.05, 0.25) (or the --hand-force-stages range) of the feasible force, capped
        at 20 N; through xfrc_applied as the force at the point (force and moment about the body COM)."""
        N, dev = self.N, self.device
        self.hf_time += CONTROL_DT
        new = self.hf_time >= self.hf_dur + self.hf_cool
        d = torch.randn(N, 3, device=dev)
        d = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        self.hf_time.copy_(torch.where(new, torch.zeros_like(self.hf_time), self.hf_time))
        self.hf_dur.copy_(torch.where(new, 0.5 + 1.5 * torch.rand(N, device=dev), self.hf_dur))
        self.hf_cool.copy_(torch.where(new, 0.5 * torch.rand(N, device=dev), self.hf_cool))
        self.hf_side.copy_(torch.where(new, torch.randint(0, 2, (N,), device=dev), self.hf_side))
        self.hf_dir.copy_(torch.where(new[:, None], d, self.hf_dir))
        self.hf_offset.copy_(torch.where(new[:, None], 0.02 * (2 * torch.rand(N, 3, device=dev) - 1), self.hf_offset))
        lo, span = self._hf_frac_range
        self.hf_frac.copy_(torch.where(new, lo + span * torch.rand(N, device=dev),
                                       self.hf_frac))
        t, dur = self.hf_time, self.hf_dur
        ramp = torch.clamp(torch.minimum(t, dur - t) / (0.25 * dur), 0.0, 1.0)
        point = self.hand_force_point()
        mag = ramp * torch.clamp(self.hf_frac * self.feasible_force(point, self.hf_dir), max=20.0)
        F = mag[:, None] * self.hf_dir
        self.hf_force.copy_(F)
        ar = self._env_ids
        body = self.hand_ids[self.hf_side]
        xipos = self.xipos[ar, body]
        wrench = torch.cat([F, torch.cross(point - xipos, F, dim=-1)], -1)
        self.xfrc.zero_()
        self.xfrc[ar, body] = wrench

    # ------------------------------------------------------------------ one control step
    def step(self, action: torch.Tensor):
        """Apply a (N, 29), advance 4 substeps, compute reward / terminations, reset done envs.
        Returns obs (N, obs_dim), critic_obs (N, critic_dim), reward (N,), terminated (N,), truncated (N,),
        terminal_critic_obs (N, critic_dim) (the critic input of the state before reset, for time-out bootstraps).
        With --cuda-graphs on a GPU the torch parts between the physics graphs are CUDA graphs from the third step on
        (captured from the same methods: _before_physics, _after_physics, _observe); the returned tensors are the
        caller's own."""
        if self.timing is not None:
            self._t_last = time.perf_counter()
        if self.graphs and self.step_graphs is None and self._eager_steps >= 2:
            try:
                self.step_graphs = self._capture_step_graphs()
            except RuntimeError as e:  # e.g. an op a fork added that cannot be captured: the eager step still works
                print(f"warning: the env step's CUDA graphs could not be captured, stepping eagerly: {e}", flush=True)
                self.step_graphs = ()
        self.sampler.steps_since_refresh += 1
        if self.step_graphs:
            before, after, observe = self.step_graphs
            self._graph_action.copy_(action.detach())
            before.replay()
            self._tick("obs_reward_reset")
            self.physics()
            self._tick("physics")
            after.replay()
            self._tick("obs_reward_reset")
            self.kinematics()
            self._tick("physics")
            observe.replay()
            self._tick("observation")
            self._ref_key = None  # clip/frame changed inside the graphs: their version counters did not move
            return tuple(t.clone() for t in self._graph_out)
        self._eager_steps += 1
        action = action.detach()
        self._before_physics(action)
        self._tick("obs_reward_reset")
        self.physics()
        self._tick("physics")
        reward, terminated, truncated, terminal_critic, done = self._after_physics(action)
        self.kinematics()
        self._tick("physics")
        obs, critic = self._observe(done)
        self._tick("observation")
        return obs, critic, reward, terminated, truncated, terminal_critic

    def _before_physics(self, action: torch.Tensor):
        """History shift, joint targets, pushes and hand forces of this control step."""
        if self.H > 0:  # the block the policy acted on joins the history (b_{t-H+1} .. b_t for the next step)
            self.history_buf.copy_(torch.cat([self.history_buf[:, 1:], self.cur_block[:, None]], 1))
        self.ctrl.copy_(self.joint_targets(action))
        if self.args.domain_rand:
            self._push()
        if self.args.hand_force:
            self._hand_force()
        self.overflow.zero_()  # Warp's bitmask is sticky: per control step here

    def _after_physics(self, action: torch.Tensor):
        """Reward, terminations, statistics, the terminal critic input, then the reset of the done envs.
        Returns (reward, terminated, truncated, terminal_critic, done)."""
        self.frame += 1
        self.episode_step += 1

        # reward (each term x weight x control dt), on the new state vs the reference of the new frame
        self.foot_force = self.foot_contact_forces()
        ctx = self.tracking_context()
        terms = self.reward_terms(action, ctx)
        weighted = torch.stack([REWARDS[k][1] * CONTROL_DT * v for k, v in terms.items()], -1)  # (N, 12)
        reward = weighted.sum(-1)
        self.ep_terms += weighted
        self.last_action.copy_(action)

        # terminations and time-outs
        fails = self.terminations(ctx)
        failed = fails["fail_pelvis_height"] | fails["fail_gravity"] | fails["fail_ee_height"]
        nan = ~(torch.isfinite(self.qpos).all(-1) & torch.isfinite(self.qvel).all(-1)) | (self.qvel.abs() > 1e3).any(-1)
        overflow = (self.overflow & BUFFER_OVERFLOW) != 0  # dropped contacts / constraint rows: wrong physics
        bad = nan | overflow  # reset that world, no bootstrap, counted in the logs
        clip_end = self.frame >= self.lib.clip_len[self.clip] - 1
        max_len = self.episode_step >= self.max_episode_steps
        failed = failed & ~bad
        terminated = failed | bad
        truncated = (clip_end | max_len) & ~terminated
        done = terminated | truncated
        reward = torch.where(bad, torch.zeros_like(reward), reward)
        self.sampler.record_failures(self.clip, self.frame, failed)
        self.sampler.completions.index_add_(0, self.clip, (clip_end & ~terminated).float())
        errs = self.tracking_errors(ctx)
        err_sums = torch.where(bad[:, None], 0.0, torch.stack(list(errs.values()), -1)).sum(0)  # (6,) errs' order
        donef = done.float()
        step_stats = {  # name -> 0-d tensor summed over this step's envs; the tag groups are read_stats' scalars
            "episodes": donef.sum(), "episode_len": (donef * self.episode_step).sum(), "steps": self._num_envs_t,
            "nan_resets": nan.float().sum(), "overflow_resets": overflow.float().sum(),
            "solver_iter_limit": ((self.overflow & SOLVER_LIMIT) != 0).float().sum(),
            **{f"termination/{k}": (v & ~bad).float().sum() for k, v in fails.items()},
            "termination/timeout_clip_end": (clip_end & truncated).float().sum(),
            "termination/timeout_max_len": (max_len & ~clip_end & truncated).float().sum(),
            **{f"tracking/{k}": v for k, v in zip(errs, err_sums)},
            **{f"reward/{k}": v for k, v in zip(terms, (donef[:, None] * self.ep_terms).sum(0))},  # ended episodes
        }
        if not self.stats:  # first step: one float64 accumulator; the dict holds a named view of each entry
            self._stats_sum = torch.zeros(len(step_stats), dtype=torch.float64, device=self.device)
            self.stats = dict(zip(step_stats, self._stats_sum.unbind()))
        self._stats_sum += torch.stack(list(step_stats.values())).double()
        if self.clip_sums is not None:
            per_clip = torch.stack([donef, donef * self.episode_step, (~bad).float(),
                                    torch.where(bad, 0.0, errs["e_bodies_p"])], -1)
            self.clip_sums.index_add_(0, self.clip, per_clip.double())
        self.max_contacts.copy_(torch.maximum(self.max_contacts, self.nacon[0].double() / self.N))
        self._tick("obs_reward_reset")

        # critic input of the pre-reset state (bootstrap of time-outs), then reset (the caller runs the kinematics)
        terminal_critic = self.assemble(self.current_block())[1]
        self._tick("observation")
        self._reset_mask(done)
        self._tick("obs_reward_reset")
        return reward, terminated, truncated, terminal_critic, done

    def _observe(self, done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The new observation after the reset's kinematics: (actor input, critic input)."""
        block = self._fill_history(done)
        return self.assemble(block)

    def _capture_step_graphs(self) -> tuple:
        """Capture _before_physics, _after_physics and _observe as three CUDA graphs on the stream torch shares with
        Warp (their inputs and outputs keep fixed addresses; random draws advance per replay). Run eagerly twice
        first (allocator, cuBLAS/cuDNN state, the statistics' layout). Returns (before, after, observe)."""
        self._graph_action = torch.zeros(self.N, 29, device=self.device)
        timing, self.timing = self.timing, None  # no timing ticks (host syncs) inside a capture
        try:
            self._ref_key = None  # each graph decodes the reference it reads (no tensor of an eager step)
            before, _ = capture_graph(self._before_physics, self._graph_action)
            self._ref_key = None
            after, (reward, terminated, truncated, terminal_critic, done) = capture_graph(self._after_physics,
                                                                                          self._graph_action)
            self._ref_key = None
            observe, (obs, critic) = capture_graph(self._observe, done)
        finally:
            self.timing = timing
        self._ref_key = None
        self._graph_out = (obs, critic, reward, terminated, truncated, terminal_critic)
        return before, after, observe

    def read_stats(self) -> dict[str, float]:
        """Tensorboard scalars of the statistics since the last call (one host sync; logging only), then cleared:
        termination/* per episode, tracking/* per env step, reward/<term> weighted sum per episode; for a library
        of at most PER_CLIP_SCALARS clips also clip/<name>/{episode_length_s, e_bodies_p, step_share,
        sampling_prob} (the adaptive sampler at work; NaN where no episode of the clip ended)."""
        if not self.stats:
            return {}
        per_clip = [] if self.clip_sums is None else [self.clip_sums.flatten(), self.sampler.clip_prob.double()]
        values = torch.cat([self._stats_sum, self.max_contacts[None], *per_clip]).tolist()
        s = dict(zip([*self.stats, "max_contacts"], values))
        self._stats_sum.zero_()
        self.max_contacts.zero_()
        if self.clip_sums is not None:
            self.clip_sums.zero_()
        n_ep, steps = max(s["episodes"], 1.0), max(s["steps"], 1.0)
        out = {"episode/length_s": s["episode_len"] / n_ep * CONTROL_DT, "episode/count": s["episodes"],
               "env/nan_resets": s["nan_resets"], "env/overflow_resets": s["overflow_resets"],
               "env/solver_iter_limit_frac": s["solver_iter_limit"] / steps,
               "env/contacts_per_world": s["max_contacts"]}
        for k, v in s.items():
            if k.startswith(("termination/", "reward/")):
                out[k] = v / n_ep
            elif k.startswith("tracking/"):
                out[k] = v / steps
        C = self.lib.num_clips
        if self.clip_sums is not None:  # allocated for libraries of at most PER_CLIP_SCALARS clips
            per_clip = np.array(values[len(s):len(s) + 4 * C]).reshape(C, 4)
            for name, (n_ep, ep_steps, clip_steps, e_sum), p in zip(self.lib.names, per_clip, values[len(s) + 4 * C:]):
                out[f"clip/{name}/episode_length_s"] = ep_steps / n_ep * CONTROL_DT if n_ep else float("nan")
                out[f"clip/{name}/e_bodies_p"] = e_sum / clip_steps if clip_steps else float("nan")
                out[f"clip/{name}/step_share"] = clip_steps / steps
                out[f"clip/{name}/sampling_prob"] = p
        return out


# ======================================================================================================
# NETWORKS (FORMATS.md "Actor network": Normalizer, HistoryEncoder, mlp, Actor copied verbatim)
# ======================================================================================================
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


class Critic(nn.Module):
    """Value function on [noise-free actor input, privileged]: own normalizer, own history (and --future)
    encoder, MLP on [current block, privileged, history embedding, future embedding] -> 1."""
    def __init__(self, block_dim: int, history: int, privileged_dim: int = PRIVILEGED_DIM, future: int = 0):
        super().__init__()
        self.block_dim, self.history = block_dim, history
        self.hist_dim, self.future_dim = block_dim * history, (block_dim - 93) * future
        self.normalizer = Normalizer(block_dim * (1 + history) + self.future_dim + privileged_dim)
        self.encoder = HistoryEncoder(block_dim, history) if history > 0 else None
        self.future_encoder = FutureEncoder(block_dim - 93, future) if future > 0 else None
        self.mlp = mlp(block_dim + privileged_dim + (128 if history > 0 else 0) + (64 if future > 0 else 0), 1)

    def forward(self, obs):  # (N, critic_dim) -> (N,)
        return self.from_normalized(self.normalizer(obs))

    def from_normalized(self, x):  # as Actor.from_normalized
        b, h, f = self.block_dim, self.hist_dim, self.future_dim
        parts = [x[:, :b], x[:, b + h + f:]]
        if self.encoder is not None:
            parts.append(self.encoder(x[:, b:b + h]))
        if self.future_encoder is not None:
            parts.append(self.future_encoder(x[:, b + h:b + h + f]))
        return self.mlp(torch.cat(parts, -1)).squeeze(-1)


def layer_init(net: nn.Module, head_gain: float) -> nn.Module:
    """CleanRL's initialization: orthogonal weights (gain sqrt 2) and zero biases for every hidden Linear/Conv1d,
    gain `head_gain` for the output layer (0.01 for the policy mean: the residual policy starts by playing the
    reference; 1.0 for the value). It keeps the hidden activations at unit scale: with PyTorch's default init
    the features entering the LayerNorm shrink to ~0.08 std, the LayerNorm amplifies every Adam step ~13x, and
    20 mini-batch steps at lr 1e-5 already move the policy by KL ~0.05 (measured), so the adaptive learning rate
    collapses to its floor and the std never moves. With this init the same steps give KL ~3e-4."""
    layers = [m for m in net.modules() if isinstance(m, (nn.Linear, nn.Conv1d))]
    for m in layers:
        nn.init.orthogonal_(m.weight, math.sqrt(2))
        nn.init.zeros_(m.bias)
    nn.init.orthogonal_(net.mlp[-1].weight, head_gain)
    return net


# ======================================================================================================
# TEACHER-STUDENT (paper "Teacher-student": L_student = L_PPO + lambda KL(pi_student || pi_teacher))
# ======================================================================================================
TEACHER_FORMAT = "yahmp-teacher-1"


def teacher_layout(ref_vel: bool = True, history: int = 10, future: int = 12) -> dict:
    """Teacher input layout [c_t, p_t, privileged, history, future] (FORMATS.md "Teacher input"; the authors' code
    has an ordering slip here that we do not copy): the actor's current block (with the actor's observation noise, as
    the authors' teacher), the critic's 132 noise-free privileged terms, the same H past blocks as the actor,
    then K noise-free future command blocks c_{t+s}, ..., c_{t+Ks} (nearest first)."""
    lay = obs_layout(ref_vel, history)
    c, b = lay["command_dim"], lay["block_dim"]
    names = [(k, v[1] - v[0]) for k, v in lay["obs_layout"].items() if k != "history"]
    names.append(("privileged", PRIVILEGED_DIM))
    if history > 0:
        names.append(("history", history * b))
    if future > 0:
        names.append(("future", future * c))
    layout, lo = {}, 0
    for name, n in names:
        layout[name] = [lo, lo + n]
        lo += n
    return {"command_dim": c, "block_dim": b, "teacher_obs_dim": lo, "teacher_obs_layout": layout}


def future_commands(env: "TrackingEnv", future: int, spacing: int, clip: Optional[torch.Tensor] = None,
                    frame: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(n, K * command_dim): the motion commands (eq. 1) at frames f + s, f + 2s, ..., f + Ks of each (clip, f)
    (default: every env's current clip and frame), clamped to the clip's last frame; nearest first. Noise-free;
    a function of the motion library alone, so it can be evaluated after the rollout too. The one definition of
    the future block: --future K (s = FUTURE_SPACING) and the teacher's --teacher-future of the teacher-student."""
    clip = env.clip if clip is None else clip
    frame = env.frame if frame is None else frame
    offsets = spacing * torch.arange(1, future + 1, device=clip.device)  # (K,)
    frames = torch.minimum(frame[:, None] + offsets, env.lib.clip_len[clip][:, None] - 1)  # (n, K)
    ref = env.reference(clip[:, None].expand(-1, future).reshape(-1), frames.reshape(-1))
    return env.motion_command(ref).view(clip.shape[0], future * env.command_dim)


def teacher_input(obs: torch.Tensor, critic_obs: torch.Tensor, future: Optional[torch.Tensor], block_dim: int,
                  history: int, teacher_history: int) -> torch.Tensor:
    """[c_t, p_t, privileged, history, future] from the env's actor input [noisy b_t, history (H blocks), the
    student's --future block if any], its critic input [b_t, history, ..., privileged] and future_commands(). A
    teacher with fewer history steps than the env gets the most recent teacher_history blocks."""
    hist = obs[:, block_dim + (history - teacher_history) * block_dim:block_dim * (1 + history)]  # (N, tH * block)
    parts = [obs[:, :block_dim], critic_obs[:, -PRIVILEGED_DIM:], hist] + ([future] if future is not None else [])
    return torch.cat(parts, -1)


@dataclass(frozen=True)
class TeacherInput:
    """A teacher's input settings: its future commands (count, spacing in frames) and history length. Called on an
    env's actor and critic inputs, it returns the teacher's input (teacher_input) with the future commands of
    (clip, frame) (default: the env's current state)."""
    future: int
    spacing: int
    history: int

    def __call__(self, env: "TrackingEnv", obs: torch.Tensor, critic_obs: torch.Tensor,
                 clip: Optional[torch.Tensor] = None, frame: Optional[torch.Tensor] = None) -> torch.Tensor:
        fut = future_commands(env, self.future, self.spacing, clip, frame) if self.future > 0 else None
        return teacher_input(obs, critic_obs, fut, env.block_dim, env.H, self.history)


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


class TeacherActor(nn.Module):
    """Privileged teacher on teacher_layout(): own running normalizer, the Actor's history encoder, a
    FutureEncoder, and the Actor's MLP on [c_t, p_t, privileged, history embedding (128), future embedding (64)];
    state-independent log-std like the Actor (the KL target is a diagonal Gaussian)."""
    def __init__(self, block_dim: int, history: int, command_dim: int, future: int,
                 privileged_dim: int = PRIVILEGED_DIM, num_actions: int = 29, init_std: float = 1.0):
        super().__init__()
        self.block_dim, self.history, self.command_dim, self.future = block_dim, history, command_dim, future
        self.dims = (block_dim + privileged_dim, block_dim * history, command_dim * future)
        self.normalizer = Normalizer(sum(self.dims))
        self.encoder = HistoryEncoder(block_dim, history) if history > 0 else None
        self.future_encoder = FutureEncoder(command_dim, future) if future > 0 else None
        self.mlp = mlp(block_dim + privileged_dim + (128 if history > 0 else 0) + (64 if future > 0 else 0),
                       num_actions)
        self.log_std = nn.Parameter(torch.full((num_actions,), math.log(init_std)))

    def forward(self, obs):  # (N, teacher_obs_dim) -> action mean (N, 29)
        return self.from_normalized(self.normalizer(obs))

    def from_normalized(self, x):  # as Actor.from_normalized
        cur, h, _ = self.dims
        parts = [x[:, :cur]]
        if self.encoder is not None:
            parts.append(self.encoder(x[:, cur:cur + h]))
        if self.future_encoder is not None:
            parts.append(self.future_encoder(x[:, cur + h:]))
        return self.mlp(torch.cat(parts, -1))


def diag_gaussian_kl(mu_p, std_p, mu_q, std_q) -> torch.Tensor:
    """Closed-form KL(p || q) of two diagonal Gaussians, summed over the last (action) dim:
    sum_i log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2. The student loss uses p = student."""
    return (torch.log(std_q / std_p) + (std_p**2 + (mu_p - mu_q) ** 2) / (2 * std_q**2) - 0.5).sum(-1)


def kl_lambda(iteration: int, iterations: int, start: float = 0.1, end: float = 0.07) -> float:
    """lambda at student iteration `iteration` (0-based) of `iterations`: linear from start (first) to end (last),
    held at end afterwards (paper: 0.1 -> 0.07 over student training). --distill action anneals its beta with it."""
    frac = min(max(iteration / max(iterations - 1, 1), 0.0), 1.0)
    return start + (end - start) * frac


def action_matching(mu_student: torch.Tensor, mu_teacher: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """Behaviour cloning term of --distill action between the mean actions (n, 29): mean over batch and joints of
    (mu_s - mu_t)^2 (mse) or of the Huber loss with delta 1 (0.5 d^2 for |d| <= 1, |d| - 0.5 beyond)."""
    if kind == "huber":
        return nn.functional.huber_loss(mu_student, mu_teacher, delta=1.0)
    return nn.functional.mse_loss(mu_student, mu_teacher)


def teacher_meta(args: Args) -> dict:
    """The PPO checkpoint meta of the teacher's environment plus the teacher's own input layout."""
    return {**checkpoint_meta(args), "teacher_future": args.teacher_future,
            "teacher_future_spacing": args.teacher_future_spacing,
            **teacher_layout(args.ref_vel, args.history, args.teacher_future)}


def check_teacher(meta: dict, args: Args, source: str):
    """Refuse (SystemExit `error: <file>: ...`) a teacher whose environment does not match the student's: joint
    names, dt, command layout (ref_vel, command/block dims), action semantics (residual, actuation, action scale),
    tracked bodies and privileged terms, and history (the teacher may not need more past blocks than the env keeps)."""
    want = checkpoint_meta(args)

    def refuse(what, t, s):
        if isinstance(t, (list, tuple)) and isinstance(s, (list, tuple)):  # name the first difference only
            i = next((i for i, (x, y) in enumerate(zip(t, s)) if x != y), min(len(t), len(s)))
            t, s = (t[i] if i < len(t) else f"<{len(t)} entries>"), (s[i] if i < len(s) else f"<{len(s)} entries>")
            what = f"{what}[{i}]"
        raise SystemExit(f"error: {source}: teacher {what} {t!r} does not match the student's {s!r}")
    if list(meta.get("joint_names", [])) != want["joint_names"]:
        refuse("joint_names", list(meta.get("joint_names", [])), want["joint_names"])
    for k in ("physics_dt", "control_dt", "decimation"):
        if k not in meta or abs(float(meta[k]) - float(want[k])) > 1e-9:
            refuse(k, meta.get(k), want[k])
    for k in ("ref_vel", "command_dim", "block_dim", "residual", "actuation", "privileged_dim", "tracked_bodies"):
        if (list(meta[k]) if isinstance(meta.get(k), (list, tuple)) else meta.get(k)) != want[k]:
            what = f"command layout ({k})" if k in ("ref_vel", "command_dim", "block_dim") else k
            refuse(what, meta.get(k), want[k])
    if not np.allclose(meta.get("action_scale", []), want["action_scale"]):
        refuse("action_scale", meta.get("action_scale"), want["action_scale"])
    if not 0 <= int(meta.get("history", -1)) <= args.history:
        refuse("history (must be <= the student's --history)", meta.get("history"), args.history)


def load_teacher(source, args: Args, device) -> tuple[TeacherActor, dict]:
    """A frozen TeacherActor (eval mode, no gradients) from a teacher checkpoint path or an in-memory payload
    (--stage both --benchmark), after check_teacher()."""
    name = str(source) if not isinstance(source, dict) else "<teacher stage>"
    if isinstance(source, dict):
        ck = source
    else:
        try:
            ck = torch.load(source, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001
            raise SystemExit(f"error: {name}: cannot load the teacher checkpoint ({e})")
    if not isinstance(ck, dict) or ck.get("format") != TEACHER_FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise SystemExit(f"error: {name}: not a teacher checkpoint (format {fmt!r}, expected {TEACHER_FORMAT!r}; "
                         f"--teacher takes the teacher/checkpoint.pt written by --stage teacher)")
    meta = ck["meta"]
    check_teacher(meta, args, name)
    teacher = TeacherActor(meta["block_dim"], meta["history"], meta["command_dim"], meta["teacher_future"])
    teacher.load_state_dict(ck["actor"])
    teacher.to(device).eval()
    teacher.requires_grad_(False)
    return teacher, meta


def capture_graph(fn, *inputs: torch.Tensor):
    """fn(*inputs) captured as one CUDA graph on the current stream (the one torch shares with Warp). Returns (graph,
    fn's outputs): the outputs are the graph's own tensors, rewritten by each graph.replay(), which reads the inputs
    (and every tensor fn reads) at their addresses then. Every capture of the step, the rollout policy and the PPO
    update goes through here (tests stand a CPU replayer in for it: tests/test_ppo.py). A RuntimeError where the
    capture fails."""
    graph = torch.cuda.CUDAGraph()
    torch.cuda.synchronize()
    with torch.cuda.graph(graph, stream=torch.cuda.current_stream()):  # Warp's stream, as the warm-up's
        out = fn(*inputs)
    return graph, out


class GraphedCall:
    """fn(*tensors) -> tensor, on CUDA with --cuda-graphs replayed as a CUDA graph from its third call on (two eager
    calls first: cuBLAS state): the inputs are copied into static tensors and the output is the graph's own,
    valid until the next call (the rollout copies it into its storage at once). Eager on the CPU, and, with a
    warning, where the capture fails. The graph reads the networks' parameters and normalizers in place."""

    def __init__(self, fn, enabled: bool):
        self.fn, self.enabled, self.calls, self.graph = fn, enabled, 0, None

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        if self.graph is None and self.enabled and self.calls > 2:
            self._capture(inputs)
        if self.graph is None:
            return self.fn(*inputs)
        for static, x in zip(self.inputs, inputs):
            static.copy_(x)
        self.graph.replay()
        return self.output

    def _capture(self, inputs):
        self.inputs = [x.clone() for x in inputs]
        try:
            self.graph, self.output = capture_graph(self.fn, *self.inputs)
        except RuntimeError as e:
            print(f"warning: {self.fn.__name__} could not be captured as a CUDA graph, running eagerly: {e}", flush=True)
            self.enabled = False


def rollout_policy(actor, critic, args: Args, graphs: bool) -> tuple[GraphedCall, GraphedCall]:
    """The rollout's two network calls, each a CUDA graph with `graphs` (on CUDA with --cuda-graphs: GraphedCall): the
    action sample a ~ N(mu(obs), sigma) and the time-out bootstrap r + gamma V(the state at the time-out)."""
    def sample_action(obs):
        mu = actor(obs)
        return mu + actor.log_std.exp() * torch.randn_like(mu)

    def bootstrap(reward, terminal_critic, truncated):
        return reward + args.gamma * critic(terminal_critic) * truncated.float()

    return GraphedCall(sample_action, graphs), GraphedCall(bootstrap, graphs)


def console_line(it_done: int, total: int, env_steps: int, sps: float, mean_ret: float, es: dict, stats: dict,
                 action_std: float, eta_s: float, extra: str = "") -> str:
    """The iteration's console line (the tensorboard scalars hold more): progress, speed, return, episode length,
    body error, losses, learning rate, std, resets, skipped mini-batches, ETA; `extra` goes before the lr."""
    return (f"it {it_done:6d}/{total} | steps {env_steps:.3g} | {sps:8.0f} sps | ret {mean_ret:7.3f} | "
            f"ep {es['episode/length_s']:5.2f} s | e_body {es['tracking/e_bodies_p']:.3f} m | "
            f"vloss {stats['loss/value']:.4f} | kl {stats['loss/kl']:.4f} | {extra}lr {stats['charts/lr_mean']:.1e} | "
            f"std {action_std:.2f} | nan {int(es['env/nan_resets'])} ovf {int(es['env/overflow_resets'])} "
            f"skip {int(stats['loss/skipped_minibatches'])} | ETA {eta_s / 60:6.1f} min")


# ======================================================================================================
# PPO UPDATE (paper's PPO table; rsl_rl's adaptive learning rate on the KL)
# ======================================================================================================
def ppo_loss(actor, critic, mb: dict, args: Args):
    """Clipped PPO loss of a mini-batch: policy surrogate + vf_coef x clipped value loss - ent_coef x entropy.
    Returns (loss, (policy loss, value loss, entropy), mu, sigma, ratio)."""
    mu = actor.from_normalized(mb["obs"])  # the batch's inputs are normalized (behaviour_statistics)
    sigma = actor.log_std.exp().expand_as(mu)
    dist = torch.distributions.Normal(mu, sigma, validate_args=False)  # no host sync per mini-batch
    logp = dist.log_prob(mb["actions"]).sum(-1)
    entropy = dist.entropy().sum(-1).mean()
    adv = mb["advantages"]
    ratio = torch.exp(logp - mb["logprobs"])
    pg = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
    v = critic.from_normalized(mb["critic_obs"])
    v0, ret = mb["values"], mb["returns"]
    v_clip = v0 + torch.clamp(v - v0, -args.clip_coef, args.clip_coef)
    v_loss = torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
    loss = pg + args.vf_coef * v_loss - args.ent_coef * entropy
    return loss, (pg, v_loss, entropy), mu, sigma, ratio


class Batch:
    """Named float fields as column views of one tensor (..., width): the rollout storage (T, N, width), its flat
    batch (T * N, width) and a mini-batch of it, which is one gather for every field (`rows`). batch["obs"] is a view
    ((...) for a field of width 1, else (..., w)); writes into it land in the storage."""

    def __init__(self, widths: dict[str, int], data: torch.Tensor):
        self.widths, self.data, self.fields, lo = widths, data, {}, 0
        for k, w in widths.items():
            self.fields[k] = data[..., lo] if w == 1 else data[..., lo:lo + w]
            lo += w

    @classmethod
    def zeros(cls, widths: dict[str, int], *shape: int, device) -> "Batch":
        return cls(widths, torch.zeros(*shape, sum(widths.values()), device=device))

    @classmethod
    def stack(cls, fields: dict[str, torch.Tensor]) -> "Batch":
        """A flat batch from separate (n,) or (n, w) tensors (a copy; tests and small batches)."""
        widths = {k: 1 if v.dim() == 1 else v.shape[1] for k, v in fields.items()}
        return cls(widths, torch.cat([v.reshape(v.shape[0], -1).float() for v in fields.values()], 1))

    def flat(self) -> "Batch":
        return Batch(self.widths, self.data.flatten(0, -2))

    def rows(self, idx: torch.Tensor) -> "Batch":
        return Batch(self.widths, self.data[idx])

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.fields[name]

    def __contains__(self, name: str) -> bool:
        return name in self.fields


class PPOUpdate:
    """The learning phase of an iteration: update_epochs x num_minibatches of clipped PPO (ppo_loss) with rsl_rl's
    adaptive learning rate, without a host sync. The learning rate is a 0-d tensor that the KL rule of every
    mini-batch rewrites on the device and fused Adam reads there; a mini-batch whose loss or gradient norm is not
    finite leaves the parameters and Adam's state as they were (fused Adam's found_inf: the step is skipped) and is
    counted. Statistics are summed on the device and read once per update. On CUDA (one process, --cuda-graphs)
    each mini-batch step (gather, loss, KL rule, backward, gradient clip, Adam) is captured once, after the first
    update has run eagerly (optimizer state, cuBLAS state), and replayed as one CUDA graph.
    Student stage: the batch also holds the frozen teacher's distribution at the same states (teacher_mu,
    teacher_sigma), and the loss adds, on each mini-batch, kl_coef * KL(pi_student || pi_teacher) (--distill kl) or
    action_coef * action_matching(mu_student, mu_teacher) (--distill action); both terms are logged
    (loss/teacher_kl, loss/action_matching) whichever is trained."""

    # TEACHER-STUDENT: the distillation terms' statistics (student stage)
    STATS = ["loss/policy", "loss/value", "loss/entropy", "loss/kl", "loss/clipfrac", "charts/lr_mean",
             "loss/teacher_kl", "loss/action_matching"]
    # end TEACHER-STUDENT

    def __init__(self, actor, critic, args: Args, device: torch.device, world_size: int = 1):
        self.actor, self.critic, self.args, self.world_size = actor, critic, args, world_size
        self.params = list(actor.parameters()) + list(critic.parameters())
        cuda = device.type == "cuda"
        self.lr = torch.tensor(float(args.learning_rate), device=device)  # rewritten by the KL rule, read by Adam
        self.optimizer = torch.optim.Adam(self.params, lr=self.lr, fused=True, capturable=cuda)
        self.optimizer._warned_capturable_if_run_uncaptured = True  # (fused Adam is as fast eagerly: no warning)
        self.skip = torch.zeros((), device=device)  # 1.0: this mini-batch's step is skipped (not finite)
        self.optimizer.found_inf = self.skip  # read by fused Adam's step (the attribute torch's GradScaler sets)
        self.sums = torch.zeros(len(self.STATS) + 2, device=device)  # STATS, finite mini-batches, skipped ones
        self.use_graph = cuda and args.cuda_graphs and world_size == 1
        self.graph, self.graph_idx, self.updates = None, None, 0
        # TEACHER-STUDENT: this update's coefficients on the device (the graph reads them)
        self.kl_coef, self.action_coef = torch.zeros((), device=device), torch.zeros((), device=device)
        # end TEACHER-STUDENT

    # TEACHER-STUDENT
    def __call__(self, batch: Batch, kl_coef: float = 0.0, action_coef: float = 0.0) -> dict[str, float]:
    # end TEACHER-STUDENT
        """One update on the flat batch {obs, critic_obs, actions, logprobs, mu, sigma, advantages, returns, values}.
        Returns the mean statistics of its finite mini-batches and loss/skipped_minibatches (a count)."""
        # TEACHER-STUDENT
        self.kl_coef.fill_(kl_coef)
        self.action_coef.fill_(action_coef)
        # end TEACHER-STUDENT
        n = batch.data.shape[0]
        mb = n // self.args.num_minibatches
        if self.graph is not None and batch.data.data_ptr() != self.graph_data:  # another storage: capture again
            self.graph = None
        if self.use_graph and self.graph is None and self.updates >= 1:
            self.graph = self._capture(batch, mb)
        self.sums.zero_()
        for _ in range(self.args.update_epochs):
            perm = torch.randperm(n, device=batch.data.device)
            for j in range(self.args.num_minibatches):
                if self.graph:
                    self.graph_idx.copy_(perm[j * mb:(j + 1) * mb])
                    self.graph.replay()
                else:
                    self.minibatch_step(batch.rows(perm[j * mb:(j + 1) * mb]))
        self.updates += 1
        sums = self.sums.tolist()  # the one host read of the update
        n_ok = max(sums[-2], 1.0)
        # TEACHER-STUDENT: the distillation statistics only where there is a teacher
        keep = self.STATS if "teacher_mu" in batch else self.STATS[:-2]
        return {**{k: v / n_ok for k, v in zip(keep, sums)}, "loss/skipped_minibatches": sums[-1]}
        # end TEACHER-STUDENT

    def minibatch_step(self, mb: Batch):
        """Loss, KL(old || new) -> learning rate, backward, gradient all-reduce (torchrun) and clip, Adam; the same code
        runs eagerly and inside the CUDA graph (no host sync, no allocation that outlives it)."""
        args = self.args
        loss, (pg, v_loss, entropy), mu, sigma, ratio = ppo_loss(self.actor, self.critic, mb, args)
        # TEACHER-STUDENT
        teacher_kl = bc = torch.zeros((), device=mu.device)
        if "teacher_mu" in mb:  # L_student = L_PPO + lambda KL(pi_student || pi_teacher) (closed form, summed over actions)
            teacher_kl = diag_gaussian_kl(mu, sigma, mb["teacher_mu"], mb["teacher_sigma"]).mean()
            bc = action_matching(mu, mb["teacher_mu"], args.distill_loss)
            if args.distill == "kl":
                loss = loss + self.kl_coef * teacher_kl
            else:  # L_student = L_PPO + beta action_matching(mu_student, mu_teacher)
                loss = loss + self.action_coef * bc
        # end TEACHER-STUDENT
        with torch.no_grad():  # KL(old || new) of the diagonal Gaussians -> adaptive learning rate (rsl_rl's rule)
            mu0, s0 = mb["mu"], mb["sigma"]
            kl = (torch.log(sigma / s0) + (s0**2 + (mu0 - mu) ** 2) / (2 * sigma**2) - 0.5).sum(-1).mean()
            if self.world_size > 1:
                torch.distributed.all_reduce(kl)
                kl /= self.world_size
            lower = torch.clamp(self.lr / 1.5, min=args.lr_min)
            higher = torch.clamp(self.lr * 1.5, max=args.lr_max)
            self.lr.copy_(torch.where(kl > 2.0 * args.desired_kl, lower,
                                      torch.where((kl > 0.0) & (kl < 0.5 * args.desired_kl), higher, self.lr)))
        self.optimizer.zero_grad(set_to_none=False)  # the gradients keep their addresses (the graph writes them)
        loss.backward()
        loss_all = loss.detach()
        if self.world_size > 1:  # gradients all-reduced (mean) over ranks
            grads = [p.grad for p in self.params if p.grad is not None]
            flat = torch.cat([g.flatten() for g in grads] + [loss_all.view(1)])  # the loss too: ranks skip together
            torch.distributed.all_reduce(flat)
            flat /= self.world_size
            off = 0
            for g in grads:
                g.copy_(flat[off:off + g.numel()].view_as(g))
                off += g.numel()
            loss_all = flat[-1]
        grad_norm = nn.utils.clip_grad_norm_(self.params, args.max_grad_norm)
        finite = torch.isfinite(loss_all) & torch.isfinite(grad_norm)
        self.skip.copy_((~finite).float())
        self.optimizer.step()  # skipped on the device where self.skip is 1
        with torch.no_grad():  # accumulated on the device, read once per update
            clipfrac = ((ratio - 1).abs() > args.clip_coef).float().mean()
            # TEACHER-STUDENT
            values = torch.stack([pg, v_loss, entropy, kl, clipfrac, self.lr, teacher_kl, bc]).detach()
            # end TEACHER-STUDENT
            self.sums += torch.cat([torch.where(finite, values, torch.zeros_like(values)),
                                    finite.float()[None], self.skip[None]])

    def _capture(self, batch: Batch, mb: int):
        """The mini-batch step as a CUDA graph over a static index tensor into the (static) rollout storage; None
        (eager from then on, with a warning) if the capture fails."""
        self.graph_idx = torch.zeros(mb, dtype=torch.long, device=batch.data.device)
        self.graph_data = batch.data.data_ptr()  # the storage the graph gathers from
        try:
            graph, _ = capture_graph(lambda idx: self.minibatch_step(batch.rows(idx)), self.graph_idx)
        except RuntimeError as e:
            print(f"warning: the PPO update's CUDA graph could not be captured, updating eagerly: {e}", flush=True)
            self.use_graph = False
            return None
        return graph

    def state_dict(self) -> dict:
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict, lr: float):
        """Adam's state of a checkpoint (this optimizer's settings kept: the lr tensor, fused, capturable; the step
        counts moved to the parameters' device, as fused Adam needs) and the learning rate."""
        settings = [{k: g[k] for k in ("lr", "fused", "capturable", "foreach")} for g in self.optimizer.param_groups]
        self.optimizer.load_state_dict(state)
        for g, s in zip(self.optimizer.param_groups, settings):
            g.update(s)
        for p, st in self.optimizer.state.items():
            if "step" in st:
                st["step"] = torch.as_tensor(st["step"], dtype=torch.float32).to(p.device)
        self.lr.fill_(lr)




def compute_gae(rewards, values, dones, last_value, gamma, lam):
    """GAE over (T, N) tensors. rewards already include gamma * V(terminal state) for time-outs; the
    recursion stops at every episode end (terminated or truncated)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_value)
    for t in reversed(range(T)):
        next_v = last_value if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t].float()
        delta = rewards[t] + gamma * next_v * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


# ======================================================================================================
# CHECKPOINTS AND ONNX EXPORT (FORMATS.md "Checkpoints", "ONNX metadata")
# ======================================================================================================
def checkpoint_meta(args: Args) -> dict:
    prof, lay = actuation_profile(args.actuation), obs_layout(args.ref_vel, args.history, args.future)
    return {"joint_names": JOINT_NAMES, "tracked_bodies": TRACKED_BODIES, "anchor_body": "pelvis",
            "physics_dt": PHYSICS_DT, "control_dt": CONTROL_DT, "decimation": DECIMATION, "actuation": args.actuation,
            "kp": prof["kp"].tolist(), "kd": prof["kd"].tolist(), "action_scale": prof["action_scale"].tolist(),
            "effort_limit": prof["effort_limit"].tolist(), "default_joint_pos": DEFAULT_JOINT_POS.tolist(),
            "residual": args.residual, "ref_vel": args.ref_vel, "history": args.history,
            "command_dim": lay["command_dim"], "block_dim": lay["block_dim"], "obs_dim": lay["obs_dim"],
            "obs_layout": lay["obs_layout"], "privileged_dim": PRIVILEGED_DIM,
            **({"future": args.future, "future_spacing": FUTURE_SPACING} if args.future > 0 else {})}


def replace_atomic(path: Path, tmp: Path, write, mode: str):
    """write(f) into `tmp` (same folder), fsync, then os.replace onto `path`: a crash leaves the old file or the new
    one, never a torn file; `tmp` is removed if anything fails."""
    try:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_checkpoint(path: Path, payload: dict):
    """Atomic and durable (replace_atomic); a stale checkpoint.pt.tmp of a killed run is removed when the run
    starts."""
    replace_atomic(path, path.with_name(path.name + ".tmp"), lambda f: torch.save(payload, f), "wb")


def read_checkpoint(path: str) -> dict:
    """torch.load with a clear error for a missing, unreadable or foreign file (never a traceback)."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise SystemExit(f"error: {path}: cannot read checkpoint ({type(e).__name__}: {e})")
    if not isinstance(ck, dict) or ck.get("format") not in ("yahmp-1", "yahmp-teacher-1"):
        raise SystemExit(f"error: {path}: not a YAHMP checkpoint")
    return ck


def export_onnx(ckpt_path: str, overwrite: bool = False) -> Path:
    """ONNX actor (normalizer + encoder + MLP mean), input `obs` [N, obs_dim], output `actions` [N, 29], with
    metadata_props like the authors' released policy. Written atomically; an existing .onnx only with overwrite."""
    import onnx
    ck = read_checkpoint(ckpt_path)
    meta = ck.get("meta")
    if not isinstance(meta, dict) or not {"block_dim", "history", "obs_dim", "obs_layout"} <= set(meta):
        raise SystemExit(f"error: {ckpt_path}: the checkpoint has no actor meta (block_dim, history, obs_dim)")
    actor = Actor(meta["block_dim"], meta["history"], future=meta.get("future", 0))
    try:
        actor.load_state_dict(ck["actor"])
    except (KeyError, RuntimeError, TypeError, AttributeError) as e:
        raise SystemExit(f"error: {ckpt_path}: the actor weights do not match the meta (history {meta['history']}, "
                         f"block_dim {meta['block_dim']}): {str(e).strip().splitlines()[0]}") from None
    actor.eval()
    out = Path(ckpt_path).with_suffix(".onnx")
    if out.exists() and not overwrite:
        raise SystemExit(f"error: {out} exists; pass --overwrite to replace it")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        dummy = torch.zeros(1, meta["obs_dim"])
        torch.onnx.export(actor, (dummy,), str(tmp), input_names=["obs"], output_names=["actions"],
                          dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}}, opset_version=18, dynamo=False)
        model = onnx.load(str(tmp))
        csv_ = lambda xs: ",".join(repr(float(x)) if not isinstance(x, str) else x for x in xs)  # noqa: E731
        layout = [{"name": k, "shape": [hi - lo], "flat_dim": hi - lo, "slice": [lo, hi], "history_length": 0,
                   "flatten_history_dim": True} for k, (lo, hi) in meta["obs_layout"].items()]
        props = {"physics_dt": str(meta["physics_dt"]), "control_dt": str(meta["control_dt"]),
                 "joint_names": ",".join(meta["joint_names"]), "joint_stiffness": csv_(meta["kp"]),
                 "joint_damping": csv_(meta["kd"]), "default_joint_pos": csv_(meta["default_joint_pos"]),
                 "action_semantics": "residual_joint_position" if meta["residual"] else "default_offset_joint_position",
                 "action_dim": "29", "action_target_names": ",".join(meta["joint_names"]),
                 "action_scale": csv_(meta["action_scale"]), "action_offset": "0.0", "observation_group": "actor",
                 "observation_dim": str(meta["obs_dim"]), "observation_terms_layout": json.dumps(layout),
                 "motion_command_class":
                     "JointRefAnchorRpMotionCommand" if meta["ref_vel"] else "JointPosAnchorRpMotionCommand",
                 "motion_command_dim": str(meta["command_dim"]), "anchor_body_name": "pelvis",
                 "body_names": ",".join(meta["tracked_bodies"]), "root_body_name": "pelvis",
                 "effort_limit": csv_(meta["effort_limit"]), "history_length": str(meta["history"]),
                 "actuation": meta["actuation"], "format": ck.get("format", "yahmp-1")}
        if meta.get("future", 0) > 0:  # --future K: the future block's length and spacing (YAHMP-Future)
            props.update({"future_length": str(meta["future"]), "future_spacing": str(meta["future_spacing"])})
        del model.metadata_props[:]
        for k, v in props.items():
            p = model.metadata_props.add()
            p.key, p.value = k, v
        onnx.save(model, str(tmp))
        os.replace(tmp, out)
    except OSError as e:
        raise SystemExit(f"error: {out}: cannot write the ONNX file ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


# ======================================================================================================
# BENCHMARK (--benchmark): a time split that costs nothing in training, and the one table it prints
# ======================================================================================================
class Timer:
    """`with timer("policy"):` adds the block's wall time, synchronized with the device, to timer.split; while
    timer.on is False (training, and the first benchmark phases) it does nothing and never synchronizes."""

    def __init__(self, device: torch.device):
        self.on, self.split = False, {}
        self.sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    @contextlib.contextmanager
    def __call__(self, name: str):
        if not self.on:
            yield
            return
        self.sync()
        t = time.perf_counter()
        yield
        self.sync()
        self.split[name] = self.split.get(name, 0.0) + time.perf_counter() - t


class Benchmark:
    """--benchmark's phases over 2 + 2n (+ 1) iterations: 2 warm-up iterations (kernel loads, graph capture, cuDNN
    autotuning), n timed end to end without any sync, then n more with the synchronized split (the trainer's Timer
    and the env's own split of its step), and with --benchmark-profile one more under torch.profiler; report() adds
    physics alone, prints one table and returns its figures (benchmark_sweep writes them to benchmark.json)."""

    SPLIT = ["physics", "observation", "obs_reward_reset", "sampling", "policy", "ppo_update"]

    def __init__(self, args: Args, env: "TrackingEnv", timer: Timer, start_iter: int):
        self.args, self.env, self.timer, self.start, self.n = args, env, timer, start_iter, args.benchmark_iterations
        self.iterations = 2 + 2 * self.n + (1 if args.benchmark_profile else 0)
        self.t_e2e = self.t_split = 0.0
        self.profiler = None

    def begin_iteration(self, iteration: int):
        k = iteration - self.start
        if k in (2, 2 + self.n, 2 + 2 * self.n):
            self.timer.sync()
        if k == 2:
            self._t0 = time.perf_counter()
        elif k == 2 + self.n:
            self.t_e2e = time.perf_counter() - self._t0
            self.env.timing, self.timer.on = {}, True
            self._t0 = time.perf_counter()
        elif k == 2 + 2 * self.n:  # the profiled iteration (--benchmark-profile)
            self._end_split()
            from torch.profiler import ProfilerActivity, profile
            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.env.cuda else [])
            self.profiler = profile(activities=acts)
            self.profiler.__enter__()

    def _end_split(self):
        self.timer.sync()
        self.t_split = time.perf_counter() - self._t0
        self.split = {**self.timer.split, **self.env.timing}
        self.env.timing, self.timer.on = None, False

    def physics_only(self, device: torch.device) -> float:
        """env steps/s of the physics alone: zero actions, the same model and contact settings."""
        env = self.env
        env.ctrl.copy_(env.joint_targets(torch.zeros(env.N, 29, device=device)))
        env.physics()
        self.timer.sync()
        t, n = time.perf_counter(), max(20, 2 * self.args.num_steps)
        for _ in range(n):
            env.physics()
        self.timer.sync()
        return n * env.N / (time.perf_counter() - t)

    def report(self, device: torch.device, world_size: int) -> dict:
        args, env, n_it, T, N = self.args, self.env, self.n, self.args.num_steps, self.env.N
        profile_table = ""
        if self.profiler is not None:
            self.timer.sync()
            self.profiler.__exit__(None, None, None)
            sort = "self_cuda_time_total" if env.cuda else "self_cpu_time_total"
            profile_table = self.profiler.key_averages().table(sort_by=sort, row_limit=40)
        else:
            self._end_split()
        phys_sps, e2e = self.physics_only(device), n_it * T * N / self.t_e2e
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
        r = {"device": name, "envs": N * world_size, "ranks": world_size, "cuda_graphs": env.cuda and args.cuda_graphs,
             "sim": env.sim, "clips": env.lib.num_clips, "iterations": n_it, "steps_per_iteration": T,
             "e2e_sps": e2e, "physics_sps": phys_sps, "e2e_over_physics": e2e / phys_sps,
             "iteration_ms": 1000 * self.t_e2e / n_it, "split_iteration_ms": 1000 * self.t_split / n_it,
             "split_ms": {k: 1000 * self.split.get(k, 0.0) / n_it for k in self.SPLIT},
             "flags": {k: getattr(args, k) for k in DESIGN_FLAGS + ("domain_rand", "nconmax", "njmax")},
             "versions": {"torch": torch.__version__, "mujoco": mujoco.__version__}}
        if env.sim == "warp":
            r["versions"]["warp"] = env.wp.__version__
        if device.type == "cuda":
            free, total = torch.cuda.mem_get_info(device)
            r["memory_gib"] = {"torch_peak": torch.cuda.max_memory_allocated(device) / 2**30,
                               "device_used": (total - free) / 2**30}
        print("\n" + "=" * 76)
        print(f"YAHMP benchmark: {name}, {N} envs x {world_size} rank(s), {n_it} iterations x {T} steps per phase, "
              f"CUDA graphs {'on' if r['cuda_graphs'] else 'off'}")
        print(f"flags: ref_vel={args.ref_vel} history={args.history} residual={args.residual} "
              f"actuation={args.actuation} hand_force={args.hand_force} domain_rand={args.domain_rand} "
              f"nconmax={args.nconmax} njmax={args.njmax} clips={env.lib.num_clips}")
        print("-" * 76)
        print(f"{'end-to-end env steps/s (collection + learning)':52s} {e2e:14.0f}")
        print(f"{'physics-only env steps/s (zero actions, 4 substeps)':52s} {phys_sps:14.0f}")
        print(f"{'end-to-end / physics-only':52s} {e2e / phys_sps:14.1%}")
        mem = r.get("memory_gib")
        print(f"{'memory (GiB)':40s} " + (f"torch peak {mem['torch_peak']:.2f}, device used {mem['device_used']:.2f}"
                                        if mem else "n/a (cpu)").rjust(26))
        print("-" * 76)
        print("time split per iteration, synchronized (ms):")
        for k, v in r["split_ms"].items():
            print(f"  {k:50s} {v:12.1f}")
        print(f"  {'total with the split (wall)':50s} {r['split_iteration_ms']:12.1f}")
        print(f"  {'total end to end, unsynchronized (wall)':50s} {r['iteration_ms']:12.1f}")
        print("=" * 76, flush=True)
        if profile_table:
            r["profile"] = profile_table
            print(f"torch.profiler, one iteration (by self {'CUDA' if env.cuda else 'CPU'} time):\n{profile_table}",
                  flush=True)
        return r


def behaviour_statistics(actor, critic, rollout: Batch, buf: dict, critic_obs, args: Args, world_size: int) -> Batch:
    """The rollout as one flat batch for the PPO update (a view of its storage). The running normalizers are updated
    from it first; the inputs are then normalized in place, once for the whole update (the PPO update's networks read
    them through from_normalized), and the behaviour statistics (mu, sigma, log-prob, value) evaluated on them in
    num_minibatches slices, so that the update's ratios and KL start from 0 (first iteration: raw -> normalized inputs
    would otherwise look like a huge policy change); GAE advantages (normalized) and returns, written in place."""
    T, N = buf["rewards"].shape
    flat = rollout.flat()  # (T * N, width): obs, critic_obs, actions, logprobs, mu, sigma, values, ...
    actor.normalizer.update(flat["obs"])
    critic.normalizer.update(flat["critic_obs"])
    if world_size > 1:  # average over ranks so all ranks keep identical normalizers
        for nrm in (actor.normalizer, critic.normalizer):
            for b in (nrm.mean, nrm.var):
                torch.distributed.all_reduce(b)
                b /= world_size
    size = -(-T * N // args.num_minibatches)
    for rows in (slice(lo, lo + size) for lo in range(0, T * N, size)):
        obs, cobs = flat["obs"][rows], flat["critic_obs"][rows]
        obs.copy_(actor.normalizer(obs))
        cobs.copy_(critic.normalizer(cobs))
        mu = actor.from_normalized(obs)
        sigma = actor.log_std.exp().expand_as(mu)
        flat["mu"][rows], flat["sigma"][rows] = mu, sigma
        dist = torch.distributions.Normal(mu, sigma, validate_args=False)
        flat["logprobs"][rows] = dist.log_prob(flat["actions"][rows]).sum(-1)
        flat["values"][rows] = critic.from_normalized(cobs)
    last_value = critic(critic_obs)
    adv, ret = compute_gae(buf["rewards"], buf["values"], buf["dones"], last_value, args.gamma, args.gae_lambda)
    flat["returns"].copy_(ret.flatten())
    a = adv.flatten()
    flat["advantages"].copy_((a - a.mean()) / (a.std() + 1e-8))
    return flat


# ======================================================================================================
# WATCHING A RUN (CleanRL's --track and --capture-video): tensorboard and Weights & Biases, videos of world 0
# ======================================================================================================
WANDB_PIN = "wandb==0.31.0"  # the version tested (requirements.txt)
VIDEO_S, VIDEO_STRIDE = 4.0, 2  # --capture-video: seconds of rollout per video; every 2nd control step (25 fps)


def import_wandb():
    """wandb, imported only with --track; where it is missing, a one-line error that says how to install it."""
    try:
        import wandb
    except ImportError:
        raise SystemExit(f"error: --track needs the wandb package: pip install {WANDB_PIN}") from None
    return wandb


def validate_watch(args):
    """--track and --capture-video flags: a one-line error for a bad one (before any work); wandb is importable."""
    if args.video_every < 1:
        raise SystemExit(f"error: --video-every must be >= 1 (got {args.video_every})")
    for flag, name in (("--wandb-project-name", args.wandb_project_name), ("--wandb-entity", args.wandb_entity)):
        if name is not None and (not name.strip() or len(name) > 128 or any(c in name for c in "/\\#?%:")):
            raise SystemExit(f"error: {flag} {name!r}: 1 to 128 characters, none of / \\ # ? % :")
    if args.track:
        import_wandb()


class RunLog:
    """A run's scalars and videos (main rank): tensorboard events in the run directory, as always (after a resume,
    what a killed run logged past its checkpoint is hidden: purge_step), and with --track a W&B run: the same scalars
    under the same names at the same steps (PPO iterations), config = every flag, name = the run directory's (a
    teacher-student stage: group/stage); W&B's files in <run dir>/wandb, or $WANDB_DIR/wandb where it is set. The W&B
    id and the last step logged to it are kept in <run dir>/wandb.json (either way), so a resumed run continues the
    same W&B run and logs no step twice (steps a killed run logged there past its checkpoint keep their first
    values). A W&B failure (no network, a bad key) is one warning: the training and
    tensorboard go on without it."""

    def __init__(self, run_dir: Path, args, start_iter: int, group: Optional[str] = None):
        from torch.utils.tensorboard import SummaryWriter
        self.tb = SummaryWriter(str(run_dir), purge_step=start_iter + 1)  # hides what a killed run logged after it
        self.tb.add_text("config", "\n".join(f"{k}: {v}" for k, v in dataclasses.asdict(args).items()))
        self.wandb, self.state_path = None, run_dir / "wandb.json"
        if args.track:
            self._start_wandb(run_dir, args, group)

    def _start_wandb(self, run_dir: Path, args, group: Optional[str]):
        wandb = import_wandb()
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else \
            {"id": secrets.token_hex(4), "step": 0}  # a new run: a new id (not from the seeded RNGs)
        self.logged_before = self.state["step"]  # this process logs only later steps
        own_dir = not os.environ.get("WANDB_DIR")  # W&B's convention: where it is set, its files go to $WANDB_DIR/wandb
        try:
            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, group=group,
                                    name=run_dir.name if group is None else f"{group}/{run_dir.name}",
                                    id=self.state["id"], resume="allow", config=dataclasses.asdict(args),
                                    dir=str(run_dir) if own_dir else None)
        except Exception as e:  # noqa: BLE001 - no network, no or a bad API key, a bad entity, ...
            return self._fail(e)
        write_atomic(self.state_path, json.dumps(self.state))
        offline = self.wandb.settings.mode == "offline"
        files = f"{run_dir / 'wandb'}/offline-run-*" if own_dir else \
            f"{self.wandb.settings.wandb_dir}/offline-run-*-{self.state['id']}"  # other runs' beside it there
        mode = f" (offline: `wandb sync {files}` uploads it)" if offline else ""
        print(f"W&B run {self.state['id']}{mode}", flush=True)

    def _fail(self, e: Exception):
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"warning: W&B (--track): {type(e).__name__}: {first}; the run goes on without W&B (tensorboard has "
              f"every scalar)", flush=True)
        self.wandb = None

    def _to_wandb(self, data: dict, step: int):
        if self.wandb is None or step <= self.logged_before:
            return
        try:
            self.wandb.log(data, step=step)
        except Exception as e:  # noqa: BLE001
            return self._fail(e)
        if step > self.state["step"]:
            self.state["step"] = step
            write_atomic(self.state_path, json.dumps(self.state))

    def scalars(self, scalars: dict[str, float], step: int):
        for k, v in scalars.items():
            self.tb.add_scalar(k, v, step)
        self._to_wandb(scalars, step)

    def video(self, tag: str, path: Path, frames: list, fps: float, step: int):
        """An MP4 on disk: to W&B as it is; to tensorboard (its image tab) as an animated GIF at half size (what
        SummaryWriter.add_video writes, without its moviepy dependency)."""
        import io
        from PIL import Image
        from tensorboard.compat.proto.summary_pb2 import Summary
        gif, small = io.BytesIO(), [Image.fromarray(f[::2, ::2]) for f in frames]
        small[0].save(gif, format="GIF", save_all=True, append_images=small[1:], duration=round(1000 / fps), loop=0)
        image = Summary.Image(height=small[0].height, width=small[0].width, colorspace=3,
                              encoded_image_string=gif.getvalue())
        self.tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        if self.wandb is not None:
            self._to_wandb({tag: import_wandb().Video(str(path), format="mp4")}, step)

    def close(self):
        self.tb.close()
        if self.wandb is not None:
            with contextlib.suppress(Exception):
                self.wandb.finish()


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


class VideoRecorder:
    """--capture-video (main rank): world 0 of the rollout that runs anyway, never simulated a second time. After each
    env step its qpos and (clip, frame) go into a ring of the last VIDEO_S seconds on the device (two small copies
    from the rollout loop, outside the step's CUDA graphs; no host sync); every --video-every iterations and at the
    run's last one the ring comes to the host once, the reference poses are read from the motion library and the
    frames rendered offscreen with the reference as a ghost (render_frames: yahmp_eval.py's), to
    <run dir>/videos/iter_<n>.mp4 and the RunLog. One small frame is rendered at start-up: where offscreen rendering
    fails (no OpenGL), or a video fails later, one warning, then no video for the rest of the run. on=False (no
    --capture-video, other ranks): does nothing."""

    def __init__(self, env: "TrackingEnv", run_dir: Path, every: int, last: int, on: bool = True):
        self.env, self.every, self.last, self.dir, self.on = env, every, last, run_dir / "videos", on
        if not on:
            return
        L = int(round(VIDEO_S / CONTROL_DT))
        self.qpos = torch.zeros(L, env.qpos.shape[1], device=env.device)  # (L, 36) world 0, ring
        self.clip_frame = torch.zeros(L, 2, dtype=torch.long, device=env.device)  # (L, 2) its reference frame
        self.n = 0  # steps recorded
        q0 = env.mjm.qpos0[None]
        self._try(lambda: render_frames(env.mjm, q0, q0, 64, 48), "start-up")

    def record(self):
        """World 0's state after an env step into the ring."""
        if self.on:
            k = self.n % len(self.qpos)
            self.qpos[k].copy_(self.env.qpos[0])
            torch.stack([self.env.clip[0], self.env.frame[0]], out=self.clip_frame[k])
            self.n += 1

    def end_of_iteration(self, it_done: int, log: RunLog):
        if self.on and self.n and (it_done % self.every == 0 or it_done == self.last):
            self._try(lambda: self._write(it_done, log), f"iteration {it_done}")

    def _write(self, it_done: int, log: RunLog):
        import imageio.v2 as imageio
        t0, L, lib = time.time(), len(self.qpos), self.env.lib
        ring = torch.arange(self.n - min(self.n, L), self.n, device=self.qpos.device) % L  # oldest first
        clip, frame = self.clip_frame[ring].unbind(-1)
        c = lib.command[lib.clip_start[clip] + frame]  # (n, 71): joint_pos 0:29, pelvis pos 58:61, quat 61:65
        ref = torch.cat([c[:, 58:61], torch.nn.functional.normalize(c[:, 61:65], dim=-1), c[:, 0:29]], -1)
        frames = render_frames(self.env.mjm, self.qpos[ring].double().cpu().numpy(), ref.double().cpu().numpy(),
                               stride=VIDEO_STRIDE)
        self.dir.mkdir(parents=True, exist_ok=True)
        path, fps = self.dir / f"iter_{it_done}.mp4", 1.0 / (CONTROL_DT * VIDEO_STRIDE)
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
            for f in frames:
                w.append_data(f)
        log.video("video/world0", path, frames, fps, it_done)
        print(f"video: {path} ({len(frames)} frames, {time.time() - t0:.1f} s)", flush=True)

    def _try(self, fn, when: str):
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - no OpenGL, no ffmpeg, a full disk: the training goes on
            self.on = False
            print(f"warning: --capture-video failed at {when} ({type(e).__name__}: {str(e).strip()[:200]}); no more "
                  f"videos in this run ({gl_help()})", flush=True)


# ======================================================================================================
# STOP AND GO: signals, diverging runs, and what to run next (README "Stopping and resuming")
# ======================================================================================================
class StopSignals:
    """SIGINT (Ctrl-C) and SIGTERM (what a cluster sends before it kills a job) end a training run cleanly, within
    `with StopSignals() as stop:` (the script's entry point; main() called from Python keeps Python's handlers).
    Outside the training loop (start-up, env build; all of --benchmark and --export-onnx) a signal ends the process
    at once, saying so (`outside`): nothing is lost. In the loop the first one is noted: the loop finishes the
    current iteration and stops there (RunGuard), so the checkpoint it writes is at an iteration boundary, as a
    periodic save's. A second one ends the process at once without saving:
    checkpoint.pt stays the previous one (the write is atomic; the temporary file it leaves is removed at the next
    start). Exit status 128 + the signal (130, 143). A repeat within REPEAT_S of the first is the same request sent
    twice (a cluster signals every process of a job, and torchrun forwards the signal to its workers again)."""

    REPEAT_S = 2.0

    def __init__(self, outside: str = "stopped before the training loop (nothing to save)"):
        self.signum, self.in_loop, self.t_first, self.previous, self.outside = None, False, 0.0, {}, outside
        self.verbose = os.environ.get("RANK", "0") == "0"  # one rank speaks

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self.previous[s] = signal.signal(s, self.on_signal)
        return self

    def __exit__(self, *exc):
        if self.signum is not None:  # stopping: a repeat that comes while the process exits is the same request
            return
        for s, handler in self.previous.items():
            signal.signal(s, handler)
        self.previous = {}

    def say(self, text: str):
        if self.verbose:  # os.write: a signal may arrive inside a print (a buffered write is not reentrant)
            with contextlib.suppress(OSError):
                os.write(1, f"\n{text}\n".encode())

    def on_signal(self, signum: int, frame):
        name = signal.Signals(signum).name
        if self.in_loop and self.signum is None:
            self.signum, self.t_first = signum, time.monotonic()
            self.say(f"{name}: stopping after this iteration, then writing the checkpoint; Ctrl-C again to stop now "
                     f"without saving")
        elif self.signum is not None and time.monotonic() - self.t_first < self.REPEAT_S:
            self.say(f"{name} again within {self.REPEAT_S:.0f} s: taken as the same request (again later: stop now)")
        else:
            self.say(f"{name}: stopped now, without saving (the last checkpoint.pt is kept)" if self.in_loop else
                     f"{name}: {self.outside}")
            os._exit(128 + signum)


NONFINITE_STOP = 3  # iterations in a row with skipped (non-finite) mini-batches that stop a run as diverged


class RunGuard:
    """The end of a training iteration: whether to write checkpoint.pt (and why: "periodic", "signal", "end") and
    whether to stop. The loop stops after an iteration in which a signal came (StopSignals), and a diverging run
    stops: after NONFINITE_STOP iterations in a row that skipped mini-batches (ppo_update skips a step whose loss
    or gradient is not finite), or at once when a parameter or normalizer statistic is not finite. A checkpoint is
    written only after an iteration with neither (a save due at another one waits for the next clean iteration),
    so checkpoint.pt is always the last good state. Under torchrun all ranks decide together (an all_reduce of two
    numbers per iteration) and stop at the same iteration."""

    def __init__(self, signals: StopSignals, save_every: int, last: int, saved: Optional[int], device: torch.device,
                 world_size: int):
        self.signals, self.save_every, self.last, self.saved = signals, save_every, last, saved
        self.device, self.world_size = device, world_size
        self.iteration, self.bad, self.save_due, self.signum, self.stop, self.diverged = saved, 0, False, 0, False, ""
        signals.in_loop = True  # from here on a signal stops the loop after its current iteration

    def end_of_iteration(self, it_done: int, stats: dict, nets: tuple) -> Optional[str]:
        """Called by every rank after iteration it_done; returns the reason to save now (None: no save)."""
        skipped = stats.get("loss/skipped_minibatches", 0.0)
        finite = bool(torch.stack([torch.isfinite(t).all() for net in nets for t in net.state_dict().values()]).all())
        self.bad = 0 if skipped == 0 and finite else self.bad + 1
        flags = [self.signals.signum or 0, int(not finite or self.bad >= NONFINITE_STOP)]
        if self.world_size > 1:  # every rank takes the same decision
            both = torch.tensor(flags, device=self.device)
            torch.distributed.all_reduce(both, op=torch.distributed.ReduceOp.MAX)
            flags = both.tolist()
        self.iteration, self.signum, self.stop = it_done, flags[0], bool(flags[0] or flags[1])
        if flags[1]:
            self.diverged = (f"a parameter or normalizer statistic is not finite after iteration {it_done}" if not
                             finite else f"{NONFINITE_STOP} iterations in a row (to {it_done}) had non-finite losses "
                             f"or gradients ({int(skipped)} mini-batch steps skipped in the last)")
        self.save_due |= it_done % self.save_every == 0 or it_done == self.last or bool(self.signum)
        if not self.save_due or self.bad:
            return None
        self.save_due, self.saved = False, it_done
        return "end" if it_done == self.last else "signal" if self.signum else "periodic"

    def summary(self, ckpt: Path, args, resume_dir: Path, world_size: int, evaluable: bool = True) -> list[str]:
        """The lines printed when a run ends or is stopped: its checkpoint (and the command that continues it), the
        commands that evaluate it and that draw its curves."""
        run, mot = shlex.quote(str(ckpt.parent)), shlex.quote(str(args.motions))
        where = f"{shlex.quote(str(ckpt))} (iteration {self.saved})" if self.saved is not None else "none written"
        first = f"checkpoint: {where}"
        if self.signum:
            first = (f"stopped by {signal.Signals(self.signum).name} after iteration {self.iteration} of {self.last}: "
                     f"checkpoint {where}; continue with: {resume_command(args, resume_dir, world_size)}")
        lines = [first]
        if evaluable and self.saved is not None:
            lines.append(f"evaluate:   python yahmp_eval.py --ckpt {shlex.quote(str(ckpt))} --motions {mot} "
                         f"--sim {args.sim} --out {shlex.quote(str(ckpt.parent / 'eval'))}")
        lines.append(f"curves:     python yahmp_eval.py --curves {run} --out {run}   (or: tensorboard --logdir {run})")
        return lines

    def finish(self, ckpt: Path, args, resume_dir: Path, world_size: int, is_main: bool, final: bool = True,
               evaluable: bool = True):
        """After the loop: the summary (main rank, at the run's end or when stopped); then a stopped run exits, its
        process group closed: status 128 + the signal, or the divergence's one-line error (status 1). Otherwise
        (between teacher-student stages) a signal stops at once again: the checkpoint is written."""
        if is_main and (self.stop or final):
            print("\n".join(self.summary(ckpt, args, resume_dir, world_size, evaluable)), flush=True)
        if not self.stop:
            self.signals.in_loop = False
            return
        if world_size > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
        if self.diverged:
            last = f"{ckpt} (iteration {self.saved}) is the last good checkpoint" if self.saved is not None else \
                "no checkpoint was written"
            raise SystemExit(f"error: the run diverged and stopped: {self.diverged}; {last}" if is_main else 1)
        raise SystemExit(128 + self.signum)


def resume_command(args, resume_dir: Path, world_size: int) -> str:
    """The command line that continues this run: --resume of its folder, plus the settings a resume takes from the
    command line rather than from the checkpoint (device, backend, save and log intervals, CUDA graphs: RESUME_USES)
    where not the default."""
    script = ["torchrun", "--nproc_per_node", str(world_size)] if world_size > 1 else ["python"]
    words = script + [Path(__file__).name, "--resume", str(resume_dir)]
    default = resolve_device(Args.device)
    if torch.device(args.device).type != default.type or (world_size == 1 and args.device != str(default)):
        words += ["--device", args.device]
    if args.sim != ("mujoco" if args.device == "cpu" else "warp"):
        words += ["--sim", args.sim]
    for k in ("save_every", "log_every", *WATCH_FLAGS):
        v = getattr(args, k)
        if v != getattr(Args, k):
            words += [f"--{k.replace('_', '-')}"] + ([] if isinstance(v, bool) else [str(v)])
    if not args.cuda_graphs:
        words.append("--no-cuda-graphs")
    return " ".join(shlex.quote(w) for w in words)


# ======================================================================================================
# MAIN: the training loop (CleanRL skeleton)
# ======================================================================================================
def parse_hand_force_stages(spec: str) -> list[tuple[int, float, float]]:
    """'S:LO,HI S:LO,HI ...' -> [(S, LO, HI), ...]: S PPO iterations, strictly increasing from 0; 0 <= LO <= HI <= 1
    (fractions of the feasible force). A malformed spec is a one-line error."""
    stages = []
    for item in spec.replace(";", " ").split():
        try:
            s, rng = item.split(":")
            lo, hi = (float(v) for v in rng.split(","))
            stages.append((int(s), lo, hi))
        except ValueError:
            raise SystemExit(f"error: --hand-force-stages: {item!r} is not STEP:LOW,HIGH (e.g. 4000:0.0,0.6)")
    if not stages or stages[0][0] != 0:
        raise SystemExit(f"error: --hand-force-stages {spec!r}: the first stage must start at iteration 0")
    for (s0, _, _), (s1, lo, hi) in zip([(-1, 0, 0)] + stages[:-1], stages):
        if s1 <= s0:
            raise SystemExit(f"error: --hand-force-stages {spec!r}: stage iterations must increase ({s0}, {s1})")
        if not 0.0 <= lo <= hi <= 1.0:
            raise SystemExit(f"error: --hand-force-stages {spec!r}: need 0 <= LOW <= HIGH <= 1 in {s1}:{lo},{hi}")
    return stages


def hand_force_range(stages: list[tuple[int, float, float]], iteration: int) -> tuple[float, float]:
    """(LO, HI) of the last stage that started at or before `iteration` (0-based PPO iteration)."""
    return next((lo, hi) for s, lo, hi in reversed(stages) if iteration >= s)


WATCH_FLAGS = ("track", "wandb_project_name", "wandb_entity", "capture_video", "video_every")  # from the command line
DESIGN_FLAGS = ("ref_vel", "history", "residual", "actuation", "hand_force", "future", "teacher_future",
                "teacher_future_spacing", "distill")  # a resumed run keeps its own
# what a resume takes from the command line (README "Stopping and resuming"): where and how it runs, how often it
# saves and logs, and (when given) --iterations, the new total; every other flag is the checkpoint's
RESUME_USES = ("resume", "device", "sim", "cuda_graphs", "run_dir", "overwrite", "save_every", "log_every",
               *WATCH_FLAGS, "export_onnx", "benchmark", "benchmark_iterations", "benchmark_profile", "teacher")


TYPED_FLAGS: Optional[frozenset] = None  # the fields named on the command line (typed_fields); None: not parsed


def typed_fields(argv: list[str]) -> frozenset:
    """The Args fields that the command line names (`--num-envs 8192`, `--num-envs=8192`, `--no-residual`), so that
    a resume tells a flag typed with its default value from a flag left out."""
    names = {f.name for f in dataclasses.fields(Args)}
    typed = set()
    for word in argv:
        name = word[2:].split("=", 1)[0].replace("-", "_") if word.startswith("--") else ""
        if name in names:
            typed.add(name)
        elif name.startswith("no_") and name[3:] in names:  # a boolean's negation, as tyro writes it
            typed.add(name[3:])
    return frozenset(typed)


def resume_flags(args, saved: dict):
    """--resume: args take the checkpoint's configuration `saved`, but for RESUME_USES and a given --iterations.
    A flag given with another value than the checkpoint's is refused (the resumed run would not use it: drop it, or
    start a new run); one left out where the checkpoint's differs is named in one line, "kept from the checkpoint:
    --motions X, ...". Given = named on the command line (TYPED_FLAGS, also at its default value), or, where the
    command line was not parsed (Args built in Python), different from the default. Flags the checkpoint does not
    record keep the command line's value."""
    kept = []
    for k, v in saved.items():
        if k in RESUME_USES or not hasattr(args, k):
            continue
        given, default, flag = getattr(args, k), getattr(type(args), k), "--" + k.replace("_", "-")
        typed = k in TYPED_FLAGS if TYPED_FLAGS is not None else given != default
        if given == v or (k == "iterations" and typed):  # --iterations N: the run's new total
            continue
        if typed:
            what = "design" if k in DESIGN_FLAGS else "configuration"
            raise SystemExit(f"error: {args.resume}: {flag} {given} differs from the checkpoint's {v}; a resumed run "
                             f"keeps its {what} (drop the flag, or start a new run)")
        kept.append(f"{flag} {v}")
        setattr(args, k, v)
    if kept and os.environ.get("RANK", "0") == "0":
        print(f"kept from the checkpoint: {', '.join(kept)}", flush=True)


def check_writable(path: Path, what: str, flag: str):
    """Stop with `error: <flag> <path>: ...` unless a file can be created in the folder `path` (existing or to be
    made): a probe file in its nearest existing ancestor, so a read-only place fails here, before any work."""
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
        raise SystemExit(f"error: {flag} {path}: cannot write the {what} ({e.strerror or e})") from None


def check_rank_split(args, world_size: int):
    """The envs split evenly over the torchrun ranks, and each rank's batch over the mini-batches."""
    if args.num_envs % world_size:
        raise SystemExit(f"error: --num-envs {args.num_envs} does not split over {world_size} ranks")
    if (args.num_envs // world_size * args.num_steps) % args.num_minibatches:
        raise SystemExit("error: each rank's num_envs x num_steps must be divisible by --num-minibatches")


def write_atomic(path: Path, text: str):
    """A text file written atomically (replace_atomic): readers never see a partial file."""
    replace_atomic(path, path.with_name(f".{path.name}.{os.getpid()}.tmp"), lambda f: f.write(text), "w")


def prepare_run_dir(run_dir: Path, args: Args):
    """Makes the run folder, removes a checkpoint write left there by a run killed while saving (checkpoint.pt
    itself is whole: os.replace) and writes the run's config.json (atomically)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    stale = run_dir / "checkpoint.pt.tmp"
    if stale.exists():
        stale.unlink()
        print(f"removed {stale} (a checkpoint write that did not finish)", flush=True)
    write_atomic(run_dir / "config.json", json.dumps(dataclasses.asdict(args), indent=2))


def check_range(args, name: str, lo: float, hi: float = math.inf, why: str = "", above: bool = False):
    """A one-line error naming --name unless lo <= its value <= hi (lo < value with `above`; NaN and infinity never
    pass); a tuple flag: each of its values; None (an optional flag left unset) passes."""
    values = getattr(args, name)
    num = lambda x: f"{x:g}" if isinstance(x, float) else str(x)  # noqa: E731
    for v in values if isinstance(values, tuple) else (values,):
        finite = not isinstance(v, float) or math.isfinite(v)
        if v is not None and not (finite and (lo < v if above else lo <= v) and v <= hi):
            bound = f"{'>' if above else '>='} {num(lo)}" + (f" and <= {num(hi)}" if hi < math.inf else "")
            raise SystemExit(f"error: --{name.replace('_', '-')} {v}: must be {bound}" + (f" ({why})" if why else ""))


BENCHMARK_IGNORES = ("iterations", "save_every", "log_every", "resume", "run_dir", "overwrite")  # unread by --benchmark
MAX_ENVS = 2**20  # more simulated robots than any GPU holds (8,192 use a few GiB)


def check_mode_flags(args):
    """A flag the mode of this command line does not read is refused in one line, rather than dropped: with
    --export-onnx every training flag, with --benchmark BENCHMARK_IGNORES (it runs its own iterations and writes no
    checkpoint), and a --benchmark-* flag without --benchmark. A flag counts as given as in resume_flags: typed
    (TYPED_FLAGS, also at its default value), or, where the command line was not parsed, not at its default."""
    fields = [f for f in dataclasses.fields(args) if f.name != "device"]
    given = ([f.name for f in fields if f.name in TYPED_FLAGS] if TYPED_FLAGS is not None else
             [f.name for f in fields if getattr(args, f.name) != f.default])
    if args.export_onnx:
        unused = [k for k in given if k not in ("export_onnx", "overwrite", "sim")]
        why = "--export-onnx writes the checkpoint's ONNX file and exits"
    elif args.benchmark:
        unused = [k for k in given if k in BENCHMARK_IGNORES]
        why = "--benchmark times 2 + 2 x --benchmark-iterations iterations from a fresh start and writes no checkpoint"
    else:
        unused = [k for k in given if k.startswith("benchmark_")]
        why = "it is a setting of --benchmark"
    if unused:
        v = getattr(args, unused[0])
        v = " ".join(map(str, v)) if isinstance(v, tuple) else v
        raise SystemExit(f"error: --{unused[0].replace('_', '-')} {v}: not used ({why}); drop it")


def validate(args: Args):
    """The command line checked before any work: every number in its range, the paths there (an output folder
    writable); a bad value is a one-line error naming its flag (tests/test_flags.py tries 0, a negative value, NaN,
    a huge value and bad paths on every flag). A resumed run's motions are its checkpoint's (resume_config)."""
    for name in ("iterations", "update_epochs", "num_minibatches", "save_every", "log_every", "benchmark_iterations"):
        check_range(args, name, 1)
    check_range(args, "num_envs", 1, MAX_ENVS, "more robots than any GPU holds")
    check_range(args, "num_steps", 1, 1000, "20 s of rollout per iteration")
    if args.history != 0:
        check_range(args, "history", 4, 100, "0 = no history; the conv encoder needs 4 steps; 100 = 2 s")
    check_range(args, "future", 0, 100, "0 = no future commands; 100 = 8 s ahead")
    check_range(args, "teacher_future", 0, 100, "0 = none; 100 = 8 s ahead at 4-step spacing")
    check_range(args, "teacher_future_spacing", 1, 100, "control steps")
    for name in ("kl_coef_iterations", "action_coef_iterations"):
        check_range(args, name, 1)
    check_range(args, "seed", 0, 2**31 - 1, "numpy seeds are 32-bit; each torchrun rank adds its rank")
    check_range(args, "max_episode_s", CONTROL_DT, 86400.0, "at least one control step")
    for name in ("nconmax", "njmax"):
        check_range(args, name, 1, 4096, "a G1 world needs about 30 contacts and 150 rows")
    for name in ("gamma", "gae_lambda"):
        check_range(args, name, 0.0, 1.0)
    for name in ("learning_rate", "student_learning_rate", "lr_max", "desired_kl", "student_desired_kl", "clip_coef",
                 "max_grad_norm"):
        check_range(args, name, 0.0, above=True)
    for name in ("lr_min", "vf_coef", "ent_coef", "kl_coef_start", "kl_coef_end", "action_coef_start",
                 "action_coef_end"):
        check_range(args, name, 0.0)
    for name in ("init_std", "student_init_std"):
        check_range(args, name, 0.0, 10.0, "in action units: 10 throws every joint past its range", above=True)
    for name in ("learning_rate", "student_learning_rate"):
        check_range(args, name, args.lr_min, args.lr_max, "within --lr-min and --lr-max, the adaptive rule's floor "
                    "and ceiling")
    validate_watch(args)
    check_mode_flags(args)
    if args.hand_force_stages is not None:
        if not args.hand_force:
            raise SystemExit("error: --hand-force-stages needs --hand-force")
        parse_hand_force_stages(args.hand_force_stages)
    if (args.num_envs * args.num_steps) % args.num_minibatches:
        raise SystemExit("error: num_envs x num_steps must be divisible by --num-minibatches")
    if args.stage == "student" and not args.teacher and not args.resume:
        raise SystemExit("error: --stage student needs --teacher CKPT (the teacher/checkpoint.pt of --stage teacher)")
    if args.teacher is not None and not Path(args.teacher).is_file():
        raise SystemExit(f"error: --teacher {args.teacher}: no such checkpoint file")
    if args.resume is None and args.export_onnx is None:
        resolve_motion_paths(args.motions)
    elif args.resume is not None and not Path(args.resume).is_file():  # a run directory: resumed or started there
        check_writable(Path(args.resume), "run directory", "--resume")
    if args.run_dir is not None:
        check_writable(Path(args.run_dir), "run directory" if not args.benchmark else "benchmark folder", "--run-dir")
    if args.export_onnx is not None and not Path(args.export_onnx).is_file():
        raise SystemExit(f"error: --export-onnx {args.export_onnx}: no such checkpoint file")


def seed_everything(seed: int):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def rng_state(device: torch.device) -> dict:
    s = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if device.type == "cuda":
        s["cuda"] = torch.cuda.get_rng_state(device)
    return s


def set_rng_state(s: dict, device: torch.device):
    random.setstate(s["python"])
    np.random.set_state(s["numpy"])
    torch.set_rng_state(s["torch"])
    if device.type == "cuda" and "cuda" in s:
        torch.cuda.set_rng_state(s["cuda"], device)


def resume_target(args, candidates: list[str]) -> bool:
    """--resume PATH: a checkpoint file is kept; a run directory (one that exists, or a path not named *.pt) becomes
    its first checkpoint among `candidates` (relative paths). A directory with none yet: a fresh run there (the
    run directory; --resume cleared), so a cluster's requeue can re-run one command line. True if resuming."""
    p = Path(args.resume)
    if p.is_file() or (not p.exists() and p.suffix == ".pt"):
        return True  # a checkpoint (read_checkpoint names a missing one)
    found = [p / c for c in candidates if (p / c).is_file()]
    if found:
        args.resume = str(found[0])
        return True
    if args.run_dir is not None and Path(args.run_dir).resolve() != p.resolve():
        raise SystemExit(f"error: --resume {p} holds no checkpoint yet, and --run-dir {args.run_dir} is another "
                         f"folder (drop --run-dir: the run starts there)")
    args.run_dir, args.overwrite, args.resume = str(p), True, None
    if os.environ.get("RANK", "0") == "0":
        print(f"{p} holds no checkpoint yet: a fresh run there", flush=True)
    return False


def stage_args(args: Args, stage: str) -> Args:
    """The configuration a stage trains with: the teacher uses the PPO column of the paper's PPO table, the
    student the teacher-student column (lr 3e-4, desired KL 0.008, initial std 0.4). The student's checkpoint
    config records these effective values, so it reads like a yahmp_ppo.py config."""
    if stage == "student":
        return dataclasses.replace(args, learning_rate=args.student_learning_rate, desired_kl=args.student_desired_kl,
                                   init_std=args.student_init_std)
    return args


def resolve_stage(args: Args, stage: str, teacher_source, device: torch.device):
    """What a stage trains on. Returns (args, teacher, teacher_obs, fmt, meta, obs_dim): the stage's configuration
    (stage_args; the student's names its teacher), the frozen teacher (student stage, checked against it; None for
    the teacher stage), the teacher's input (TeacherInput), the checkpoint's format and meta, and the width of the
    input the policy acts on."""
    args = stage_args(args, stage)
    if stage == "teacher":  # the teacher's input: [c_t, p_t, privileged, history, future] (teacher_layout)
        teacher_obs = TeacherInput(args.teacher_future, args.teacher_future_spacing, args.history)
        obs_dim = teacher_layout(args.ref_vel, args.history, args.teacher_future)["teacher_obs_dim"]
        return args, None, teacher_obs, TEACHER_FORMAT, teacher_meta(args), obs_dim
    teacher, tmeta = load_teacher(teacher_source, args, device)
    if not isinstance(teacher_source, dict):  # the student's config names its teacher
        args = dataclasses.replace(args, teacher=str(teacher_source))
    # the student's input: yahmp_ppo.py's actor input; the teacher's future settings from its checkpoint
    teacher_obs = TeacherInput(tmeta["teacher_future"], tmeta["teacher_future_spacing"], tmeta["history"])
    obs_dim = obs_layout(args.ref_vel, args.history, args.future)["obs_dim"]
    return args, teacher, teacher_obs, "yahmp-1", checkpoint_meta(args), obs_dim


def open_stage(args: Args, stage: str, run_dir: Path, world_size: int, is_main: bool, obs_dim: int, on_ready=None,
               ckpt: Optional[dict] = None):
    """The stage's environment (this rank's share of the envs); on the main rank, once the motions have loaded (a
    failed start leaves nothing behind), on_ready(), the stage folder (prepare_run_dir), the console line and the
    stage's RunLog (tensorboard; W&B with --track) (after the iteration of ckpt, the resumed checkpoint: what a killed run logged after
    it is hidden). Returns (env, writer); writer is None on the other ranks and with --benchmark."""
    t0 = time.time()
    env = TrackingEnv(dataclasses.replace(args, num_envs=args.num_envs // world_size))
    if not is_main:
        return env, None
    if on_ready is not None:
        on_ready()
    prepare_run_dir(run_dir, args)
    print(f"[{stage}] env: {env.N} worlds x {world_size} rank(s) on {args.device}, {env.lib.num_clips} clips "
          f"({env.lib.num_frames * CONTROL_DT:.0f} s), actor input {obs_dim}, critic {env.critic_dim}, "
          f"ready in {time.time() - t0:.1f} s", flush=True)
    writer = RunLog(run_dir, args, (ckpt or {}).get("iteration", 0), group=run_dir.parent.name)  # W&B: group/stage
    return env, writer


def make_agent(args: Args, env: TrackingEnv, device: torch.device, world_size: int, rank: int,
               ckpt: Optional[dict], stage: str):
    """yahmp_ppo.py's make_agent with the stage's actor: the privileged TeacherActor (stage "teacher") or
    yahmp_ppo.py's deployable Actor (CleanRL init, policy head gain 0.01: the residual policy starts by playing the
    reference); critic and the PPO update (Adam, the learning rate), identical on every rank; with --resume their exact
    state (and the sampler's, the RNG's). Returns (actor, critic, learner, start_iter, env_steps)."""
    # TEACHER-STUDENT: the teacher stage's actor acts on the privileged teacher input
    if stage == "teacher":
        net = TeacherActor(env.block_dim, args.history, env.command_dim, args.teacher_future, init_std=args.init_std)
        actor = layer_init(net, head_gain=0.01).to(device)
    else:
        actor = layer_init(Actor(env.block_dim, args.history, init_std=args.init_std, future=args.future),
                           head_gain=0.01).to(device)
    # end TEACHER-STUDENT
    critic = layer_init(Critic(env.block_dim, args.history, future=args.future), head_gain=1.0).to(device)
    if world_size > 1:  # identical initial parameters on every rank
        for p in list(actor.parameters()) + list(critic.parameters()) + list(actor.buffers()) + list(critic.buffers()):
            torch.distributed.broadcast(p.data, 0)
    learner = PPOUpdate(actor, critic, args, device, world_size)
    start_iter, env_steps = 0, 0
    if ckpt is not None:
        actor.load_state_dict(ckpt["actor"])
        critic.load_state_dict(ckpt["critic"])
        learner.load_state_dict(ckpt["optimizer"], ckpt.get("lr", args.learning_rate))
        start_iter, env_steps = ckpt["iteration"], ckpt["env_steps"]
        if "sampler" in ckpt:
            env.sampler.load_state_dict({k: v.to(device) for k, v in ckpt["sampler"].items()})
        if "rng" in ckpt and rank == 0:
            set_rng_state(ckpt["rng"], device)
        env.reset()
        # TEACHER-STUDENT: the stage on the console
        print(f"[{stage}] resumed {args.resume} at iteration {start_iter}", flush=True)
        # end TEACHER-STUDENT
    return actor, critic, learner, start_iter, env_steps


def teacher_targets(teacher: Optional[TeacherActor], teacher_obs: TeacherInput, env: TrackingEnv, flat: Batch,
                    buf: dict, args: Args, iteration: int, iterations: int) -> tuple[float, float]:
    """The frozen teacher's action distribution at the batch states, into flat["teacher_mu"] and
    flat["teacher_sigma"] (inference mode, in mini-batch-sized chunks; its std is a constant). Returns this
    iteration's coefficients (lam, beta): lambda linear 0.1 -> 0.07 over `iterations` (--distill kl), or beta linear
    1.0 -> 0.0 over 10,000 iterations (--distill action); the other is 0. Both are 0 without a teacher (teacher
    stage), and flat is left as it is."""
    if teacher is None:
        return 0.0, 0.0
    n, device = flat["obs"].shape[0], flat["obs"].device  # n = T * N
    clip, frame = buf["clip"].flatten(), buf["frame"].flatten()
    for chunk in torch.arange(n, device=device).chunk(args.num_minibatches):
        with torch.inference_mode():
            t_obs = teacher_obs(env, flat["obs"][chunk], flat["critic_obs"][chunk], clip[chunk], frame[chunk])
            t_mu = teacher(t_obs)
        flat["teacher_mu"][chunk] = t_mu
    flat["teacher_sigma"].copy_(teacher.log_std.exp().expand_as(flat["teacher_mu"]))
    if args.distill == "kl":
        return kl_lambda(iteration, args.kl_coef_iterations or iterations, args.kl_coef_start, args.kl_coef_end), 0.0
    return 0.0, kl_lambda(iteration, args.action_coef_iterations, args.action_coef_start, args.action_coef_end)


def train_stage(args: Args, stage: str, run_dir: Path, rank: int, world_size: int, ckpt: Optional[dict],
                teacher_source, on_ready, stop: StopSignals, final: bool):
    """One PPO run (yahmp_ppo.py's training loop) of stage "teacher" (TeacherActor on privileged inputs) or "student"
    (the deployable Actor, PPO + lambda KL(student || frozen teacher)) into run_dir; on_ready: see open_stage; stop:
    main's StopSignals (a stopped or diverged stage exits: RunGuard); final: the run's last stage. Returns the
    checkpoint path it wrote (with --benchmark, where nothing is written, the teacher's weights in memory)."""
    device, t_start = resolve_device(args.device), time.time() - (ckpt or {}).get("wall_time_s", 0.0)  # over resumes
    # ---- the stage: configuration, inputs, checkpoint format, frozen teacher (checked before anything is built) ----
    args, teacher, teacher_obs, fmt, meta, obs_dim = resolve_stage(args, stage, teacher_source, device)
    is_main = rank == 0 and not args.benchmark
    seed_everything(args.seed + rank)

    # ---- environment, agent, optimizer ----
    env, writer = open_stage(args, stage, run_dir, world_size, is_main, obs_dim, on_ready, ckpt)
    actor, critic, learner, start_iter, env_steps = make_agent(args, env, device, world_size, rank, ckpt, stage)
    hf_stages = parse_hand_force_stages(args.hand_force_stages) if args.hand_force_stages else None

    def save(iteration: int, reason: str):
        if not is_main:
            return
        payload = {"format": fmt, "iteration": iteration, "env_steps": env_steps, "reason": reason,
                   "wall_time_s": time.time() - t_start, "config": dataclasses.asdict(args),
                   "actor": actor.state_dict(), "critic": critic.state_dict(), "optimizer": learner.state_dict(),
                   "meta": meta, "lr": float(learner.lr), "sampler": env.sampler.state_dict(), "rng": rng_state(device)}
        save_checkpoint(run_dir / "checkpoint.pt", payload)
        env.sampler.write_csv(run_dir / "clip_stats.csv")

    # ---- rollout policy (a CUDA graph each on GPU) and storage (all on the device) ----
    sample_action, bootstrap = rollout_policy(actor, critic, args, device.type == "cuda" and args.cuda_graphs)
    T, N = args.num_steps, env.N  # N: this rank's envs
    # TEACHER-STUDENT: obs holds the input the policy acts on (the teacher's privileged one is wider); the student's
    # batch also holds the teacher's distribution at its states (teacher_targets)
    widths = {"obs": obs_dim, "critic_obs": env.critic_dim, "actions": 29, "logprobs": 1, "mu": 29, "sigma": 29,
              "values": 1, "advantages": 1, "returns": 1,
              **({"teacher_mu": 29, "teacher_sigma": 29} if teacher is not None else {})}
    # end TEACHER-STUDENT
    rollout = Batch.zeros(widths, T, N, device=device)  # one tensor: a mini-batch is one gather (PPOUpdate)
    buf = {**rollout.fields, "rewards": torch.zeros(T, N, device=device),
           "dones": torch.zeros(T, N, dtype=torch.bool, device=device)}
    # TEACHER-STUDENT: clip and frame of every rollout state (the teacher's future commands)
    if teacher is not None:
        buf.update({k: torch.zeros(T, N, dtype=torch.long, device=device) for k in ("clip", "frame")})
    # end TEACHER-STUDENT
    _, obs, critic_obs = env.observations()
    # --iterations is the total of the run (a resumed run goes on up to it)
    timer = Timer(device)  # --benchmark's time split (a no-op otherwise)
    bench = Benchmark(args, env, timer, start_iter) if args.benchmark else None
    iterations = bench.iterations if bench else max(args.iterations - start_iter, 0)
    ep_return = torch.zeros(N, device=device)
    ret_sum = torch.zeros((), device=device, dtype=torch.float64)
    ret_count = torch.zeros((), device=device, dtype=torch.float64)
    it_times = []
    if iterations == 0 and is_main:
        print(f"nothing to do: the run is at iteration {start_iter} of {args.iterations}")
    guard = RunGuard(stop, args.save_every, start_iter + iterations, start_iter if ckpt else None, device, world_size)
    video = VideoRecorder(env, run_dir, args.video_every, start_iter + iterations, on=is_main and args.capture_video)

    for iteration in range(start_iter, start_iter + iterations):
        if bench is not None:
            bench.begin_iteration(iteration)
        t_iter = time.time()
        t_collect = time.time()
        if hf_stages is not None:  # hand-force curriculum: the fraction range of this iteration's stage
            env.set_hand_force_range(*hand_force_range(hf_stages, iteration))
        # ======================= ROLLOUT =======================
        with torch.no_grad():
            for step in range(T):
                with timer("policy"):  # (log-probs, means and values of the batch: behaviour_statistics)
                    # TEACHER-STUDENT: the teacher acts on (and the batch keeps) its privileged input; the student
                    # records the states' (clip, frame) for the teacher's future commands
                    obs = teacher_obs(env, obs, critic_obs) if stage == "teacher" else obs
                    if teacher is not None:
                        buf["clip"][step], buf["frame"][step] = env.clip, env.frame
                    # end TEACHER-STUDENT
                    action = sample_action(obs)
                buf["obs"][step], buf["critic_obs"][step], buf["actions"][step] = obs, critic_obs, action
                obs, critic_obs, reward, terminated, truncated, terminal_critic = env.step(action)
                video.record()  # world 0 into the --capture-video ring (nothing without it)
                with timer("policy"):  # bootstrap time-outs with the value of the state at the time-out
                    reward = bootstrap(reward, terminal_critic, truncated)
                buf["rewards"][step], buf["dones"][step] = reward, terminated | truncated
                ep_return += reward
                done = terminated | truncated
                ret_sum += (ep_return * done.float()).sum().double()
                ret_count += done.float().sum().double()
                ep_return.masked_fill_(done, 0.0)
        timer.sync()  # one sync per iteration: an honest collection / learning time split in the logs
        t_collect = time.time() - t_collect
        env_steps += T * N * world_size

        # ======================= LEARNING =======================
        t_learn = time.time()
        with timer("ppo_update"):
            with torch.no_grad():
                flat = behaviour_statistics(actor, critic, rollout, buf, critic_obs, args, world_size)
                # TEACHER-STUDENT: the teacher's targets at the batch states and this iteration's coefficient
                lam, beta = teacher_targets(teacher, teacher_obs, env, flat, buf, args, iteration,
                                            start_iter + iterations)
            stats = learner(flat, kl_coef=lam, action_coef=beta)
            # end TEACHER-STUDENT
        t_learn = time.time() - t_learn
        with timer("sampling"):
            env.sampler.refresh()
        it_times.append(time.time() - t_iter)
        if bench is not None and rank == 0:
            print(f"benchmark iteration {iteration - start_iter + 1}/{iterations}: {it_times[-1]:.3f} s", flush=True)

        # ======================= LOGGING / CHECKPOINTS =======================
        it_done = iteration + 1
        if is_main and (it_done % args.log_every == 0 or it_done == start_iter + iterations):
            es = env.read_stats()
            n_ret = float(ret_count)
            mean_ret = float(ret_sum) / max(n_ret, 1.0)
            ret_sum.zero_(); ret_count.zero_()
            sps = T * N * world_size / max(it_times[-1], 1e-9)
            scalars = {**es, **stats, "charts/learning_rate": float(learner.lr), "charts/episode_return": mean_ret,
                       "charts/SPS": sps, "charts/SPS_collection": T * N * world_size / max(t_collect, 1e-9),
                       "charts/SPS_learning": T * N * world_size / max(t_learn, 1e-9),
                       "charts/time_collection_s": t_collect, "charts/time_learning_s": t_learn,
                       "charts/action_std": float(actor.log_std.detach().exp().mean()),
                       "charts/sampling_entropy": float(env.sampler.entropy())}
            # TEACHER-STUDENT: the coefficient of the term the student trains with
            if teacher is not None:
                scalars.update({"charts/kl_coef": lam} if args.distill == "kl" else {"charts/action_coef": beta})
            # end TEACHER-STUDENT
            if hf_stages is not None:
                scalars["charts/hand_force_frac_low"] = env.hf_frac_lo
                scalars["charts/hand_force_frac_high"] = env.hf_frac_lo + env.hf_frac_span
            writer.scalars(scalars, it_done)
            eta = (start_iter + iterations - it_done) * (sum(it_times[-10:]) / len(it_times[-10:]))
            # TEACHER-STUDENT: the stage and the distillation term on the console
            distill = "" if teacher is None else (f"tkl {stats['loss/teacher_kl']:.4f} lam {lam:.3f} | "
                                                  if args.distill == "kl" else
                                                  f"bc {stats['loss/action_matching']:.4f} beta {beta:.3f} | ")
            print(f"[{stage}] " + console_line(it_done, start_iter + iterations, env_steps, sps, mean_ret, es, stats,
                                               scalars["charts/action_std"], eta, distill), flush=True)
            # end TEACHER-STUDENT
        reason = guard.end_of_iteration(it_done, stats, (actor, critic))  # signals, divergence, periodic saves
        if is_main and reason is not None:
            save(it_done, reason)
        if guard.stop:
            break
        video.end_of_iteration(it_done, writer)  # --capture-video: a video every --video-every and at the last

    # TEACHER-STUDENT: the figures are on the console (yahmp_ppo.py's benchmark sweep also writes them to files)
    if bench is not None and rank == 0:
        bench.report(device, world_size)
    # end TEACHER-STUDENT
    if writer is not None:
        writer.close()
    guard.finish(run_dir / "checkpoint.pt", args, run_dir.parent, world_size, is_main, final, fmt == "yahmp-1")
    if args.benchmark and stage == "teacher":  # nothing was written: the student takes this teacher from memory
        return {"format": fmt, "meta": meta, "actor": actor.state_dict()}
    return run_dir / "checkpoint.pt"


STAGES = {"teacher": ["teacher"], "student": ["student"], "both": ["teacher", "student"]}  # what --stage runs


def resume_config(args: Args) -> tuple[Optional[dict], Optional[str]]:
    """--resume: a teacher checkpoint continues the teacher stage (then the student, with --stage both), a student
    checkpoint (yahmp-1) the student stage; a run directory its student/checkpoint.pt, else its teacher/ one, of
    the stages --stage runs (resume_target: none yet is a fresh run there). args take the run's own configuration
    (resume_flags: a flag given on the command line must agree with it), its own folder by default. Returns (the
    checkpoint, its stage), (None, None) without one."""
    if not args.resume:
        return None, None
    if not resume_target(args, [f"{st}/checkpoint.pt" for st in reversed(STAGES[args.stage])] + ["checkpoint.pt"]):
        validate(args)  # a fresh run: --stage student needs its --teacher
        return None, None
    try:
        ckpt = read_checkpoint(args.resume)
    except Exception as e:  # noqa: BLE001
        raise SystemExit(f"error: {args.resume}: cannot load checkpoint ({e})")
    if not isinstance(ckpt, dict) or ckpt.get("format") not in ("yahmp-1", TEACHER_FORMAT):
        raise SystemExit(f"error: {args.resume}: not a yahmp-1 (student) or {TEACHER_FORMAT} checkpoint")
    m = ckpt["meta"]
    if m["joint_names"] != JOINT_NAMES or m["physics_dt"] != PHYSICS_DT or m["control_dt"] != CONTROL_DT:
        raise SystemExit(f"error: {args.resume}: joint names or time steps differ from this model's")
    resume_stage = "teacher" if ckpt["format"] == TEACHER_FORMAT else "student"
    saved = ckpt["config"]
    if resume_stage == "student":  # its learning rate, KL target and std are the student's (stage_args): not compared
        saved = {k: v for k, v in saved.items() if k not in ("learning_rate", "desired_kl", "init_std")}
    resume_flags(args, saved)
    if resume_stage == "student":
        args.teacher = args.teacher or saved.get("teacher")
        if not args.teacher:
            raise SystemExit(f"error: {args.resume}: the checkpoint names no teacher; pass --teacher CKPT")
    own_dir = Path(args.resume).resolve().parent.parent  # <run-dir>/<stage>/checkpoint.pt
    if args.run_dir is None:
        args.run_dir = str(own_dir)
    if Path(args.run_dir).resolve() == own_dir:  # the run's own folder; another one only with --overwrite
        args.overwrite = True
    return ckpt, resume_stage


def main(args: Args, stop: Optional[StopSignals] = None):
    """The stages (--stage), --export-onnx or --benchmark; stop: the entry point's StopSignals (None: Python's
    handlers stay)."""
    validate(args)
    if args.export_onnx:  # a student checkpoint (yahmp-1); a teacher is not deployable
        print(f"wrote {export_onnx(args.export_onnx, args.overwrite)}")
        return

    # ---- distributed (torchrun): one process per GPU, envs split, gradients all-reduced ----
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world_size > 1:
        import torch.distributed as dist
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if args.device.startswith("cuda"):
            args.device = f"cuda:{local}"
        dist.init_process_group("nccl" if args.device.startswith("cuda") else "gloo")
    args.device = str(resolve_device(args.device))  # every later use (env, Warp, checkpoints) sees the indexed name
    args.sim = physics_backend(args)  # filled at run time: config.json and the checkpoint name the backend used
    # GPU learning speed (README Performance): TF32 matmuls (10-bit mantissa products, float32 accumulation) for the
    # networks' GEMMs, the encoders' among them (conv1d_time_major: no cuDNN convolution). Physics is unaffected.
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    if torch.device(args.device).type == "cpu":  # Warp's CPU device is serial: one torch thread (no oversubscribing);
        # C MuJoCo (--sim mujoco) steps on its own pool, idle while torch runs: the PPO update gets every core
        torch.set_num_threads(torch.get_num_threads() if args.sim == "mujoco" and world_size == 1 else 1)

    # ---- resume: the run continues with its own configuration ----
    ckpt, resume_stage = resume_config(args)
    stages = STAGES[args.stage]
    if resume_stage is not None:
        stages = stages[stages.index(resume_stage):] if resume_stage in stages else [resume_stage]
    run_dir = Path(args.run_dir or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
    if rank == 0 and not args.benchmark:
        for st in stages:
            d = run_dir / st
            if d.exists() and any(d.iterdir()) and not args.overwrite:
                raise SystemExit(f"error: {d} exists; pass --overwrite to write into it")
        check_writable(run_dir, "run directory", "--run-dir")
    check_rank_split(args, world_size)

    def open_run_dir():  # by the first stage, once its motions have loaded
        run_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(run_dir / "config.json", json.dumps(dataclasses.asdict(args), indent=2))

    # ---- the stages, one after the other ----
    teacher_source, stop = args.teacher, stop or StopSignals()
    for i, st in enumerate(stages):
        resumed = ckpt if st == resume_stage else None
        out = train_stage(args, st, run_dir / st, rank, world_size, resumed, teacher_source,
                          open_run_dir if i == 0 else None, stop, final=i == len(stages) - 1)
        if st == "teacher":
            teacher_source = out  # the student reads the teacher checkpoint just written
            if world_size > 1:
                torch.distributed.barrier()
    if world_size > 1:
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    cli = tyro.cli(Args)
    TYPED_FLAGS = typed_fields(sys.argv[1:])
    outside = ("--export-onnx stopped: its .onnx is written whole or not at all" if cli.export_onnx else
               "--benchmark stopped: it writes no file" if cli.benchmark else
               "stopped before the training loop (nothing to save)")
    with StopSignals(outside) as signals:
        main(cli, signals)
