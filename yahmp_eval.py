"""YAHMP evaluation: the paper's tracking-error table, torque table, box plots, joint trace and videos from
checkpoints (or the released ONNX policy) alone, on CPU MuJoCo (`--sim mujoco`) or batched MuJoCo Warp
(`--sim warp`). Paper Sec. "Simulation Evaluation"; issues 4 and 10.

Protocol: every test clip (or window of it) is played from its first frame to its end, the robot starts in the
reference state of that frame, the policy is deterministic (action mean), no observation noise, no pushes,
physics dt 0.005 s, control 50 Hz (decimation 4). A rollout fails when a torso_link geom touches the geom named
"floor"; a clip whose first reference frame already has that contact is invalid and skipped.

Usage:
  python yahmp_eval.py --ckpt A.pt --ckpt B.pt --motions TEST --names nominal,no-res --out runs/eval
  python yahmp_eval.py --onnx ../shared/policies/g1_yahmp.onnx --motions TEST --wrist-ref zero
  python yahmp_eval.py --onnx P.onnx P.onnx --names zero,recorded --wrist-ref zero,recorded --motions TEST
Outputs (in --out): table.md / table.tex (booktabs) / table.csv (first policy = reference, relative change in
parentheses, bold = best mean), table_categories.md (with --categories), summary.json (all numbers, conventions,
Wilcoxon signed-rank tests vs the reference, Holm-corrected), per_clip.csv, box_plots.png/.pdf,
trace_<clip>_<joint>.png/.pdf, video_<policy>_<clip>.mp4 (or .gif).
Videos render offscreen: EGL on a GPU machine, OSMesa on CPU (Debian/Ubuntu package `libosmesa6`); MP4 needs the
optional Python packages imageio + imageio-ffmpeg, otherwise a GIF is written.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import glob
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl" if os.path.exists("/dev/nvidia0") else "osmesa")  # offscreen video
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
    """ONNX policies with YAHMP metadata (e.g. ../shared/policies/g1_yahmp.onnx), evaluated with the same protocol"""
    motions: str = "assets/motions"
    """test clips: a .npz, a directory (recursive), a .txt list or a glob (SPEC clip format, 50 Hz)"""
    names: str = ""
    """comma-separated display names, one per policy (default: file stems)"""
    sim: str = ""
    """simulator: `warp` (batched MuJoCo Warp, one world per clip) or `mujoco` (C MuJoCo, clips over processes); default warp on a GPU, else mujoco"""
    device: str = ""
    """Warp/torch device for --sim warp (`cuda` or `cpu`; default cuda if available)"""
    out: str = "runs/eval"
    """output folder: tables, summary.json, per-clip CSV, figures, videos"""
    wrist_ref: str = "recorded"
    """`recorded` or `zero`: set the 6 wrist joints of the reference to 0 (command, residual base, start state and the reference bodies used by the metrics); issue 10. One value, or one per policy (comma-separated) to compare both in one table"""
    max_seconds: float = 0.0
    """cap each clip at this many seconds (0 = no cap)"""
    windows: float = 0.0
    """cut clips into windows of this many seconds, each started from the reference state of its first frame (0 = whole clips)"""
    categories: str = ""
    """optional Markdown table (columns `file` and `category`, e.g. ../shared/motions/README.md) or CSV (file,category): adds per-category results"""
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
    steps, from its tensorboard events) and exit; no policy needed"""


# ----------------------------------------------------------------------------------------------------------
# Robot constants (SPEC "Model")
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
# mechanics profile (SPEC; issue 2 motor table): armature I and effort limit per motor, kp = I w0^2, kd = 2 zeta I w0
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
# Model and motion clips (SPEC "Motion clip format")
# ----------------------------------------------------------------------------------------------------------
class EvalError(Exception):
    """A user-facing error: printed as `error: <message>` without a traceback."""


def load_model(path: str = "assets/scene.xml") -> mujoco.MjModel:
    p = Path(path)
    p = p if p.is_absolute() or p.exists() else ROOT / p
    m = mujoco.MjModel.from_xml_path(str(p))
    names = [m.joint(i + 1).name for i in range(29)]
    if m.nq != 36 or m.nu != 29 or names != JOINT_NAMES:
        raise EvalError(f"{p}: not the 29-DoF G1 of the SPEC (nq {m.nq}, nu {m.nu})")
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
        raise EvalError(f"{path}: no motion clips found")
    return files


def load_clip(path, body_names: list[str]) -> dict:
    """Read and check one SPEC clip (joint/body names, fps 50, finite values)."""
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
    T = len(clip["joint_pos"])
    for k, v in clip.items():
        if len(v) != T or not np.all(np.isfinite(v)):
            raise EvalError(f"{path}: {k} has {'a wrong length' if len(v) != T else 'non-finite values'}")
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
# Observations (paper eqs. 1-3; SPEC "Observations")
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


def obs_layout(ref_vel: bool, history: int) -> dict:
    c = 64 if ref_vel else 35
    b = c + 93
    return {"command": [0, c], "base_ang_vel": [c, c + 3], "projected_gravity": [c + 3, c + 6],
            "joint_pos": [c + 6, c + 35], "joint_vel": [c + 35, c + 64], "actions": [c + 64, b],
            "history": [b, b * (1 + history)]}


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
# Policies: SPEC Actor (verbatim) from checkpoints, and ONNX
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
        return self.net(hist.view(-1, self.history, self.block_dim).transpose(1, 2))

def mlp(inp: int, out: int) -> nn.Sequential:
    """(512, 512, 256, 128) ELU MLP, LayerNorm on the last hidden layer."""
    return nn.Sequential(nn.Linear(inp, 512), nn.ELU(), nn.Linear(512, 512), nn.ELU(), nn.Linear(512, 256), nn.ELU(),
                         nn.Linear(256, 128), nn.LayerNorm(128), nn.ELU(), nn.Linear(128, out))

class Actor(nn.Module):
    def __init__(self, block_dim: int, history: int, num_actions: int = 29, init_std: float = 1.0):
        super().__init__()
        self.block_dim, self.history = block_dim, history
        self.normalizer = Normalizer(block_dim * (1 + history))
        self.encoder = HistoryEncoder(block_dim, history) if history > 0 else None
        self.mlp = mlp(block_dim + (128 if history > 0 else 0), num_actions)
        self.log_std = nn.Parameter(torch.full((num_actions,), math.log(init_std)))
    def forward(self, obs):  # (N, obs_dim) -> action mean (N, 29)
        x = self.normalizer(obs)
        cur, hist = x[:, : self.block_dim], x[:, self.block_dim :]
        if self.encoder is not None:
            cur = torch.cat([cur, self.encoder(hist)], dim=-1)
        return self.mlp(cur)


def check_meta(meta: dict, source: str) -> None:
    """Refuse a policy whose joints, dt or observation layout do not match this script's model and convention."""
    if list(meta["joint_names"]) != JOINT_NAMES:
        raise EvalError(f"{source}: joint_names differ from the model")
    if abs(meta["physics_dt"] - PHYSICS_DT) > 1e-9 or abs(meta["control_dt"] - CONTROL_DT) > 1e-9:
        raise EvalError(f"{source}: dt {meta['physics_dt']}/{meta['control_dt']} != {PHYSICS_DT}/{CONTROL_DT}")
    want = obs_layout(meta["ref_vel"], meta["history"])
    if {k: list(v) for k, v in meta["obs_layout"].items()} != want:
        raise EvalError(f"{source}: observation layout {meta['obs_layout']} != {want}")
    for k in ("kp", "kd", "action_scale", "effort_limit", "default_joint_pos"):
        if len(meta[k]) != 29:
            raise EvalError(f"{source}: meta[{k}] has {len(meta[k])} entries")


class TorchPolicy:
    """Checkpoint (SPEC "Checkpoint"): Actor(meta.block_dim, meta.history), deterministic mean."""

    def __init__(self, path: str):
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001
            raise EvalError(f"{path}: cannot load checkpoint ({e})")
        if not isinstance(ck, dict) or ck.get("format") != "yahmp-1":
            raise EvalError(f"{path}: not a yahmp-1 checkpoint")
        meta = dict(ck["meta"])
        check_meta(meta, path)
        self.meta = meta
        self.actor = Actor(meta["block_dim"], meta["history"])
        self.actor.load_state_dict(ck["actor"])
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
    """The released policy's metadata_props as a SPEC-style meta dict (effort limits from the motor table)."""
    import onnx
    md = {p.key: p.value for p in onnx.load(path, load_external_data=False).metadata_props}
    floats = lambda k: [float(x) for x in md[k].strip(",").split(",")]  # noqa: E731
    layout = {t["name"]: list(t["slice"]) for t in json.loads(md["observation_terms_layout"])}
    cmd = int(md.get("motion_command_dim", layout["command"][1]))
    hist = (layout["history"][1] - layout["history"][0]) // layout["history"][0] if "history" in layout else 0
    if md.get("action_semantics") not in ("residual_joint_position", "joint_position"):
        raise EvalError(f"{path}: unknown action_semantics {md.get('action_semantics')}")
    if float(md.get("action_offset", 0) or 0) != 0.0:
        raise EvalError(f"{path}: action_offset != 0 is not supported")
    return {"joint_names": [s for s in md["joint_names"].split(",") if s], "tracked_bodies": md["body_names"].split(","),
            "anchor_body": md["anchor_body_name"], "physics_dt": float(md["physics_dt"]),
            "control_dt": float(md["control_dt"]), "decimation": round(float(md["control_dt"]) / float(md["physics_dt"])),
            "kp": floats("joint_stiffness"), "kd": floats("joint_damping"), "action_scale": floats("action_scale"),
            "effort_limit": list(mechanics_gains()[3]), "default_joint_pos": floats("default_joint_pos"),
            "residual": md["action_semantics"] == "residual_joint_position", "ref_vel": cmd == 64, "history": hist,
            "command_dim": cmd, "block_dim": layout["command"][1] + 93 if "actions" in layout else None,
            "obs_dim": int(md["observation_dim"]), "obs_layout": layout, "actuation": "mechanics",
            "motion_command_class": md.get("motion_command_class", "")}


class OnnxPolicy:
    """ONNX actor (input `obs` [N, obs_dim], output `actions` [N, 29], normalizer inside), run with onnxruntime."""

    def __init__(self, path: str):
        import onnxruntime as ort
        self.meta = onnx_meta(path)
        check_meta(self.meta, path)
        so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
        self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        self.inp = self.sess.get_inputs()[0].name
        self.batch1 = self.sess.get_inputs()[0].shape[0] == 1

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.ascontiguousarray(obs, np.float32)
        if self.batch1 and len(obs) != 1:
            return np.concatenate([self.sess.run(None, {self.inp: o[None]})[0] for o in obs]).astype(np.float64)
        return self.sess.run(None, {self.inp: obs})[0].astype(np.float64)


def load_policy(kind: str, path: str):
    return TorchPolicy(path) if kind == "ckpt" else OnnxPolicy(path)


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
    compare, act (q_target = q_ref[k] or q_nom, + alpha a; eqs. 4-6), mj_step2, then 3 more mj_step."""
    m = _copy_with_gains(m, meta)
    d, con = mujoco.MjData(m), Contacts(m)
    n = len(clip["joint_pos"]); rec = _new_record(n)
    cmd = motion_command(clip, meta["ref_vel"])
    q_nom, alpha = np.asarray(meta["default_joint_pos"]), np.asarray(meta["action_scale"])
    hist = History(1, meta["block_dim"], meta["history"])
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
        block = np.concatenate([cmd[k:k + 1], proprioception(d.qpos[None], d.qvel[None], last_action, q_nom)], 1)
        if k == 0:
            hist.reset(block)
        a = policy(hist.actor_input(block))  # (1, 29)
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
# Metrics (paper Sec. "Simulation Evaluation"; issue 4)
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
    out["completion"] = 1.0 if out["success"] else rec["fail_step"] / total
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


def run_mujoco(policies, units, args, keep: set) -> list[list[dict]]:
    nproc = args.num_procs or os.cpu_count() or 1
    wz = wrist_modes(args.wrist_ref, len(policies))
    tasks = [(p, u, wz[i], u[0] in keep and i == 0) for i, p in enumerate(policies) for u in units]
    if nproc == 1:
        _worker_init(args.model)
        flat = [_eval_unit(t) for t in tasks]
    else:
        order = sorted(range(len(tasks)), key=lambda i: -(tasks[i][1][3] - tasks[i][1][2]))  # longest clips first
        # spawn, not fork: a forked child of a process whose torch/Warp threads are running can deadlock
        with mp.get_context("spawn").Pool(nproc, _worker_init, (args.model,)) as pool:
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
# --sim warp: all clips in parallel, one world per clip, padded to the longest, finished worlds frozen
# ----------------------------------------------------------------------------------------------------------
WARP_SIZE_OVERFLOW = 1 | 2 | 4 | 8 | 16 | 128  # NEFC, NJMAX_NNZ, BROADPHASE, NARROWPHASE, CCD, NVMAX: rows/contacts dropped


def rollout_warp(m: mujoco.MjModel, clips: list[dict], policy, meta: dict, device: str = "cpu",
                 njmax: int = 300, nconmax: int = 64) -> list[dict]:
    """The same control loop as rollout_mujoco, batched over worlds in MuJoCo Warp (float32). A world that ended
    (clip over, torso on the floor, unstable) is frozen: its qpos/qvel are written back every control step."""
    import warp as wp
    import mujoco_warp as mjw
    m = _copy_with_gains(m, meta)
    N = len(clips); lens = np.array([len(c["joint_pos"]) for c in clips]); Tmax = int(lens.max())
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], Tmax - len(a), 0)]) if len(a) < Tmax else a  # noqa: E731
    cmd = np.stack([pad(motion_command(c, meta["ref_vel"])) for c in clips])  # (N, Tmax, 64)
    q_ref = np.stack([pad(c["joint_pos"]) for c in clips])  # (N, Tmax, 29)
    q_nom, alpha = np.asarray(meta["default_joint_pos"]), np.asarray(meta["action_scale"])
    recs = [_new_record(int(n)) for n in lens]
    con = Contacts(m)
    with wp.ScopedDevice(device):
        mw = mjw.put_model(m)
        mw.opt.warn_overflow = int(mw.opt.warn_overflow) & WARP_SIZE_OVERFLOW  # solver iteration caps are not errors
        dw = mjw.put_data(m, mujoco.MjData(m), nworld=N, nconmax=nconmax, njmax=njmax)
        s0 = [reference_state(c, 0) for c in clips]
        qpos, qvel = np.stack([s[0] for s in s0]), np.stack([s[1] for s in s0])
        dw.qpos.assign(qpos.astype(np.float32)); dw.qvel.assign(qvel.astype(np.float32))
        hist = History(N, meta["block_dim"], meta["history"])
        last_action = np.zeros((N, 29))
        done = np.zeros(N, bool)
        ctrl = np.zeros((N, 29))
        for k in range(Tmax):
            if k > 0 and done.any():  # freeze the finished worlds
                qpos[~done], qvel[~done] = dw.qpos.numpy()[~done], dw.qvel.numpy()[~done]
                dw.qpos.assign(qpos.astype(np.float32)); dw.qvel.assign(qvel.astype(np.float32))
            mjw.step1(mw, dw)  # kinematics, contacts at state k
            qpos, qvel = dw.qpos.numpy().astype(np.float64), dw.qvel.numpy().astype(np.float64)
            xpos, xquat = dw.xpos.numpy()[:, 1:], dw.xquat.numpy()[:, 1:]
            nacon = int(dw.nacon.numpy()[0])
            g, wid = dw.contact.geom.numpy()[:nacon], dw.contact.worldid.numpy()[:nacon]
            dist = dw.contact.dist.numpy()[:nacon]
            hit = ((((g[:, 0] == con.floor) & np.isin(g[:, 1], con.torso)) |
                    ((g[:, 1] == con.floor) & np.isin(g[:, 0], con.torso))) & (dist <= 0))
            fallen = np.zeros(N, bool); fallen[wid[hit]] = True
            qacc = dw.qacc.numpy()  # C MuJoCo's mjWARN_BADQACC: non-finite or |qacc| > mjMAXVAL (1e10)
            bad = ~(np.isfinite(qpos).all(1) & (np.abs(qvel) < MAX_QVEL).all(1) & (np.abs(qacc) < 1e10).all(1))
            over = (dw.overflow.numpy() & WARP_SIZE_OVERFLOW) if hasattr(dw, "overflow") else None
            for i in np.flatnonzero(~done):
                r = recs[i]
                if bad[i]:
                    r["flag"], r["fail_step"] = "unstable", k; done[i] = True; continue
                r["qpos"][k], r["qvel"][k], r["xpos"][k], r["xquat"][k] = qpos[i], qvel[i], xpos[i], xquat[i]
                if fallen[i]:
                    r["fail_step"] = k; done[i] = True
                elif k == lens[i] - 1:
                    done[i] = True
            if over is not None and np.any(over):
                for i in np.flatnonzero(over.reshape(-1)[:N]):
                    if not recs[i]["flag"]:
                        recs[i]["flag"] = "warp overflow"
            if done.all():
                break
            block = np.concatenate([cmd[:, k], proprioception(qpos, qvel, last_action, q_nom)], 1)
            if k == 0:
                hist.reset(block)
            a = policy(hist.actor_input(block))  # (N, 29)
            base = q_ref[:, k] if meta["residual"] else q_nom
            ctrl = np.where(done[:, None], ctrl, base + alpha * a)  # frozen worlds keep their last targets
            last_action = np.where(done[:, None], last_action, a)
            dw.ctrl.assign(ctrl.astype(np.float32))
            mjw.step2(mw, dw)
            taus = [dw.actuator_force.numpy().copy()]  # .numpy() is a view on CPU
            for s in range(1, DECIMATION):
                mjw.step(mw, dw)
                taus.append(dw.actuator_force.numpy().copy())
            taus = np.stack(taus, 1)  # (N, 4, 29)
            for i in np.flatnonzero(~done):
                recs[i]["tau"][k] = taus[i]
    return recs


def run_warp(policies, units, args, keep: set) -> list[list[dict]]:
    import warp as wp
    wp.config.quiet = True
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    m = load_model(args.model)
    body_names = [m.body(i).name for i in range(1, 31)]
    eval_ids = eval_body_ids(m)
    clips = [slice_clip(load_clip(f, body_names), lo, hi, name) for name, f, lo, hi in units]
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
        if isinstance(pol, TorchPolicy) and device.startswith("cuda"):
            pol.to(device)
        ids = [i for i, r in enumerate(out) if r["valid"]]
        ids.sort(key=lambda i: len(clips_p[i]["joint_pos"]))  # similar lengths share a batch
        for b in range(0, len(ids), args.max_worlds):
            chunk = ids[b:b + args.max_worlds]
            t0 = time.time()
            recs = rollout_warp(m, [clips_p[i] for i in chunk], pol, pol.meta, device, args.njmax, args.nconmax)
            wall = time.time() - t0
            print(f"[eval] warp: policy {pi}, batch of {len(chunk)} worlds x {max(r['n'] for r in recs)} steps in {wall:.0f} s", flush=True)
            for i, rec in zip(chunk, recs):
                out[i].update(clip_metrics(rec, clips_p[i], eval_ids), wall=wall / len(chunk))
                if pi == 0 and out[i]["clip"] in keep:
                    out[i]["trace"] = _trace(rec, clips_p[i])
        per_policy.append(out)
    return per_policy


# ----------------------------------------------------------------------------------------------------------
# --video: offscreen MuJoCo rendering (EGL on a GPU machine, OSMesa on CPU: apt package libosmesa6), the reference
# overlaid as a translucent green ghost robot; MP4 through imageio-ffmpeg where installed, else GIF (Pillow)
# ----------------------------------------------------------------------------------------------------------
def _offscreen_gl() -> None:
    """mujoco picks its GL backend when first imported; if that happened without MUJOCO_GL (GLFW) on a machine
    with no display, switch to EGL (GPU) or OSMesa (CPU) before the first context is made."""
    try:
        from mujoco.rendering.classic import gl_context as glc
    except ImportError:
        return
    if "DISPLAY" not in os.environ and getattr(glc, "GLContext", None) is not None and glc.GLContext.__module__.startswith("mujoco.glfw"):
        import importlib
        backend = "egl" if os.path.exists("/dev/nvidia0") else "osmesa"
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
def _merge_repeated_flags(argv: list[str], flags=("--ckpt", "--onnx", "--video")) -> list[str]:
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
    return path


def main(args: Args) -> dict:
    t_start = time.time()
    if args.curves:
        print(f"[eval] wrote {write_curves(args.curves, Path(args.out))}")
        return {}
    policies = [("ckpt", p) for p in args.ckpt] + [("onnx", p) for p in args.onnx]
    wrist_modes(args.wrist_ref, len(policies))
    if not policies:
        raise EvalError("give at least one --ckpt or --onnx")
    for _, p in policies:
        if not Path(p).is_file():
            raise EvalError(f"{p}: no such file")
    names = [s.strip() for s in args.names.split(",")] if args.names else [Path(p).stem for _, p in policies]
    if len(names) != len(policies) or len(set(names)) != len(names):
        raise EvalError(f"--names needs {len(policies)} distinct names, got {names}")
    sim = args.sim or ("warp" if torch.cuda.is_available() else "mujoco")
    m = load_model(args.model)
    for k, p in policies:  # fail early on a bad checkpoint / ONNX file
        load_policy(k, p)
    files = resolve_library(args.motions)
    body_names = [m.body(i).name for i in range(1, 31)]
    for f in files:  # check every clip before simulating anything
        load_clip(f, body_names)
    units = make_units(files, args.max_seconds, args.windows)
    cats = read_categories(args.categories)
    out = Path(args.out); out.mkdir(parents=True, exist_ok=True)
    keep = set(args.video) | {args.trace_clip or units[0][0]}
    print(f"[eval] {len(policies)} policies x {len(units)} clips, sim={sim}, wrist_ref={args.wrist_ref}")
    t0 = time.time()
    if sim == "mujoco":
        per_policy = run_mujoco(policies, units, args, keep)
    elif sim == "warp":
        per_policy = run_warp(policies, units, args, keep)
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
        print(f"[eval] video: {write_video(m, out, r, names[0], args.video_fps, args.video_size)}")
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    print((out / "table.md").read_text())
    for n, s in zip(names, summaries):
        print(f"[eval] {n}: success {s['successes']}/{s['valid']} ({100 * s['success_rate']:.1f}%), completion "
              f"{s['completion_mean']:.3f}, invalid {s['invalid']}, flagged {s['flagged']}")
    print(f"[eval] {sim_seconds:.0f} simulated clip-seconds in {wall:.1f} s wall: {sim_seconds / max(wall, 1e-9):.1f} clip-s/s; "
          f"outputs in {out} ({time.time() - t_start:.0f} s total)")
    return summary


if __name__ == "__main__":
    try:
        main(tyro.cli(Args, args=_merge_repeated_flags(sys.argv[1:])))
    except EvalError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
