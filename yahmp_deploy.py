"""yahmp_deploy.py: run a YAHMP policy on the Unitree G1 over ROS 2 (unitree_hg LowCmd/LowState), or the same
control loop against MuJoCo (sim-to-sim).

    python yahmp_deploy.py --ckpt model.pt --motion clip.npz                   # real robot (ROS 2, /lowstate, /lowcmd)
    python yahmp_deploy.py --ckpt model.pt --motion a.npz b.npz --sim --autostart --viewer
    python yahmp_deploy.py --onnx policies/g1_yahmp.onnx --wrist-ref zero --motion clip.npz --sim --autostart
    python yahmp_deploy.py --sim-robot-node                                      # MuJoCo G1 as a ROS 2 node

Control loop (paper Sec. "Real-Robot Evaluation"; docs/robot.md "4. Start"), one tick every 20 ms on a monotonic clock:
  wait (fresh /lowstate) -> damp_init (kp 0, kd small) -> approach (smoothstep from the measured pose to the first
  reference frame's joints) -> hold (until the start trigger) -> policy (50 Hz; paper eqs. 1-6) -> end (the policy
  tracks the last frame held still, or a blend to the default pose) -> damping -> exit.
Safety: damping at once (latched) on Ctrl-C, the e-stop button, /lowstate older than --stale-ms, pelvis tilt beyond
--max-tilt-deg, NaN/inf in observation or action, a joint target outside the joint limits by more than
--limit-margin (targets inside the margin are clipped to the limits).

The observation is built here, by `build_observation` (a pure numpy function; FORMATS.md "Observations"), and a test
checks it against yahmp_ppo.py. rclpy and unitree_hg are imported only for the ROS modes, so --sim needs neither.
"""

from __future__ import annotations

import gc
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import mujoco
import numpy as np
import torch
import torch.nn as nn
import tyro

ROOT = Path(__file__).resolve().parent


@dataclass
class Args:
    # --- policy -------------------------------------------------------------------------------------------
    ckpt: Optional[str] = None
    """yahmp-1 checkpoint (.pt, FORMATS.md "Checkpoints") to run with PyTorch on the CPU"""
    onnx: Optional[str] = None
    """ONNX policy to run with ONNX Runtime instead: the authors' released g1_yahmp.onnx or our --export-onnx file
    (gains, default pose, action scale, joint names and observation layout are read from its metadata_props)"""
    wrist_ref: Literal["recorded", "zero"] = "recorded"
    """wrist joints of the reference as recorded, or set to 0 (command, residual base and approach target;
    FORMATS.md "ONNX metadata": the released policy was trained with the wrist reference at 0)"""
    threads: int = 1
    """intra-op threads of the inference engine (torch.set_num_threads / ORT intra_op_num_threads)"""
    cpus: tuple[int, ...] = ()
    """CPU cores to pin this process to (os.sched_setaffinity); empty = leave as is"""
    # --- motions ------------------------------------------------------------------------------------------
    motion: tuple[str, ...] = ()
    """motion clips (.npz, FORMATS.md "Motion clip"), a directory, a .txt list file or a glob; several are played
    back to back"""
    loop: bool = False
    """play the motion list again and again (until Ctrl-C, the e-stop button or --duration)"""
    blend_s: float = 1.0
    """seconds of blending between consecutive clips (joints lerp, pelvis slerp; the policy is not reset)"""
    end: Literal["hold", "default"] = "hold"
    """after the motion list: the policy tracks the last frame held still, or a blend to the default pose"""
    end_hold_s: Optional[float] = None
    """seconds in the end state before damping and exit; None = until Ctrl-C / e-stop (2 s with --autostart)"""
    duration: Optional[float] = None
    """stop (damping, exit) after this many seconds of policy control, whatever the motion list says"""
    # --- robot / simulation -------------------------------------------------------------------------------
    sim: bool = False
    """in-process MuJoCo G1 (C MuJoCo, assets/scene.xml, 0.005 s) instead of the robot: no ROS needed"""
    sim_robot_node: bool = False
    """run ONLY the simulated robot, as a ROS 2 node that publishes /lowstate and subscribes /lowcmd"""
    sim_pd: Literal["explicit", "implicit"] = "explicit"
    """simulated motor drivers: explicit = tau = clip(kp (q* - q) + kd (dq* - dq) + tau_ff) computed every 5 ms and
    applied as motor torques; implicit = MuJoCo position actuators loaded with the command's kp/kd (the integration
    used in training, implicit in kd)"""
    sim_band: bool = True
    """simulated gantry: an elastic band holds the pelvis at the first reference frame's pose until the policy
    starts (in-process) or --sim-band-release-s (node)"""
    sim_band_release_s: float = 5.0
    """--sim-robot-node: release the band this many seconds after the first LowCmd (negative: never)"""
    sim_log: Optional[str] = None
    """--sim-robot-node: write the received LowCmds (time, crc ok, modes, gains, targets) to this .npz on exit"""
    sim_remote: tuple[str, ...] = ()
    """--sim-robot-node: scripted wireless-remote presses BUTTONS@T (held 0.2 s, T s after the first LowCmd), e.g.
    A@4 select@9: exercises --start and --estop over ROS 2"""
    sim_bad_crc: tuple[str, ...] = ()
    """--sim-robot-node: time windows T0-T1 (s after the first LowCmd) in which every LowState has a wrong CRC,
    e.g. 4-4.05: exercises --bad-crc-limit over ROS 2"""
    sim_duration: Optional[float] = None
    """--sim-robot-node: exit after this many seconds (None: until SIGINT/SIGTERM)"""
    realtime: bool = True
    """--sim: pace the loop on the wall clock (False: as fast as possible; times are then simulated time)"""
    viewer: bool = False
    """--sim: show the MuJoCo viewer with the reference as a transparent ghost"""
    scene: str = str(ROOT / "assets" / "scene.xml")
    """MuJoCo scene (joint limits, effort limits and the simulated robot)"""
    lowstate_topic: str = "/lowstate"
    """ROS 2 topic of unitree_hg/msg/LowState"""
    lowcmd_topic: str = "/lowcmd"
    """ROS 2 topic of unitree_hg/msg/LowCmd"""
    # --- state machine and safety -------------------------------------------------------------------------
    autostart: bool = False
    """start the policy as soon as the approach is done (simulation, tests) instead of waiting for a trigger"""
    start: str = "A"
    """wireless-remote button(s) that start the policy from hold, e.g. A, start, L1+A (Enter on the keyboard too)"""
    estop: str = "select"
    """wireless-remote button(s) that put the robot into damping at once (e-stop), e.g. select, L2+B"""
    pre_damping_s: float = 1.0
    """seconds of damping after the first fresh /lowstate, before the approach"""
    approach_s: float = 2.5
    """seconds of the smooth move from the measured pose to the first reference frame's joint pose"""
    damping_kd: Optional[float] = None
    """kd (N m s/rad) of the damping mode (kp = 0); None = the policy's kd per joint (0.9-6.3 for the mechanics
    profile; also stable for the 5 ms explicit PD of the simulated robot, a flat 3 is not on the wrists)"""
    exit_damping_s: float = 1.0
    """seconds of damping commands sent before the process exits"""
    wait_timeout_s: Optional[float] = None
    """exit (code 3) when no fresh /lowstate arrived within this many seconds (None: wait forever)"""
    stale_ms: float = 100.0
    """damping when the latest /lowstate is older than this (checked every 5 ms between ticks on the robot)"""
    max_tilt_deg: float = 60.0
    """damping when the pelvis z axis tilts more than this from vertical"""
    limit_margin: float = 1.0
    """damping when a joint target leaves the joint range by more than this (rad); inside it targets are clipped
    (the released policy's residual targets reach 0.6 rad beyond the ankle-pitch limit in normal tracking)"""
    bad_crc_limit: int = 5
    """a /lowstate message whose CRC is wrong is dropped and counted; this many in a row -> damping (0: no CRC
    check, for bridges that do not fill it)"""
    rt_priority: int = 80
    """SCHED_FIFO priority (1-99) of the ROS modes (control loop, stale-/lowstate watchdog, DDS thread), so that a
    busy laptop cannot delay the safety stop; where not permitted: nice -10, else normal priority with a warning.
    0: leave the scheduler alone"""
    log: Optional[str] = None
    """write a 50 Hz log (.npz: t, state, q, qd, tau_est, targets, kp, kd, reference, action, compute time);
    checked writable at start-up, written atomically at exit"""


# ======================================================================================================
# MODEL CONSTANTS (FORMATS.md "Model")
# ======================================================================================================
JOINT_NAMES = [n + "_joint" for n in [
    "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
    "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
    "waist_yaw", "waist_roll", "waist_pitch", "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw",
    "left_elbow", "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
    "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll", "right_wrist_pitch",
    "right_wrist_yaw"]]
NUM_JOINTS, NUM_MOTORS = 29, 35  # LowCmd/LowState carry 35 motor slots; 0..28 are the joints
DEFAULT_JOINT_POS = np.zeros(NUM_JOINTS, np.float32)
for _name, _v in [("left_hip_pitch", -0.312), ("right_hip_pitch", -0.312), ("left_knee", 0.669), ("right_knee", 0.669),
                  ("left_ankle_pitch", -0.363), ("right_ankle_pitch", -0.363), ("left_shoulder_pitch", 0.2),
                  ("right_shoulder_pitch", 0.2), ("left_shoulder_roll", 0.2), ("right_shoulder_roll", -0.2),
                  ("left_elbow", 0.6), ("right_elbow", 0.6)]:
    DEFAULT_JOINT_POS[JOINT_NAMES.index(_name + "_joint")] = _v
WRIST_IDS = [JOINT_NAMES.index(n) for n in JOINT_NAMES if "wrist" in n]
PHYSICS_DT, CONTROL_DT, DECIMATION = 0.005, 0.02, 4
STATES = ["wait", "damp_init", "approach", "hold", "policy", "end", "damping"]


# ======================================================================================================
# ACTOR (FORMATS.md "Actor network", copied verbatim)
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


# ======================================================================================================
# QUATERNIONS (w, x, y, z)
# ======================================================================================================
def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) w,x,y,z -> (..., 3, 3) rotation matrix (body -> world)."""
    w, x, y, z = np.moveaxis(np.asarray(q), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_slerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + s * (b - a)
    else:
        th = math.acos(d)
        q = (math.sin((1 - s) * th) * a + math.sin(s * th) * b) / math.sin(th)
    return q / np.linalg.norm(q)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 3) axis * angle, shortest way."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2 * np.arctan2(n, q[..., :1])
    return np.where(n > 1e-12, v / np.maximum(n, 1e-12) * ang, 2 * v)


# ======================================================================================================
# OBSERVATION (paper eqs. 1-3; FORMATS.md "Observations"): pure functions over numpy arrays
# ======================================================================================================
def quat_apply_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by q^-1 (world -> body) in float32: v + 2w (u x v) + 2 u x (u x v) with u = -q_xyz (the same
    operations, in the same order, as the training script's torch version, so the results agree bit for bit)."""
    q, v = np.asarray(q, np.float32), np.asarray(v, np.float32)
    w, u = q[..., :1], -q[..., 1:]
    t = np.float32(2.0) * np.cross(u, v)
    return v + w * t + np.cross(u, t)


GRAVITY_W = np.array([0.0, 0.0, -1.0], np.float32)


def motion_command(ref: dict, ref_vel: bool = True) -> np.ndarray:
    """c_t (64, or 35 without reference joint velocities) from one reference frame (float32): q_ref, qd_ref, the
    reference pelvis linear velocity xy and yaw rate in the reference pelvis frame, its height, roll, pitch."""
    quat = np.asarray(ref["root_quat"], np.float32)
    v_loc = quat_apply_inv(quat, ref["root_lin_vel_w"])
    w_loc = quat_apply_inv(quat, ref["root_ang_vel_w"])
    w, x, y, z = quat
    roll = np.arctan2(np.float32(2) * (w * x + y * z), np.float32(1) - np.float32(2) * (x * x + y * y))
    pitch = np.arcsin(np.clip(np.float32(2) * (w * y - z * x), np.float32(-1), np.float32(1)))
    parts = [np.asarray(ref["joint_pos"], np.float32)]
    if ref_vel:
        parts.append(np.asarray(ref["joint_vel"], np.float32))
    parts += [v_loc[:2], w_loc[2:3], np.asarray(ref["root_pos"], np.float32)[2:3], np.array([roll, pitch], np.float32)]
    return np.concatenate(parts)


def proprioception(state: dict, last_action: np.ndarray, q_nom: np.ndarray) -> np.ndarray:
    """p_t (93, float32): IMU gyro (pelvis frame), projected gravity R_pelvis^T [0,0,-1] from the IMU
    quaternion, q - q_nom, qd, last action."""
    gravity = quat_apply_inv(state["quat"], GRAVITY_W)
    return np.concatenate([np.asarray(state["gyro"], np.float32), gravity,
                           np.asarray(state["q"], np.float32) - np.asarray(q_nom, np.float32),
                           np.asarray(state["dq"], np.float32), np.asarray(last_action, np.float32)])


def build_observation(state: dict, ref_frame: dict, last_action: np.ndarray, history: Optional[np.ndarray], *,
                      q_nom: np.ndarray = DEFAULT_JOINT_POS, ref_vel: bool = True, history_len: int = 10,
                      future_frames: Optional[list] = None):
    """Actor input [c_t, p_t, b_{t-H} .. b_{t-1}] (eq. 3; history oldest first, time-major) -> (obs, new_history),
    followed, for a --future K policy, by the commands of the K reference frames ahead (future_frames, nearest
    first: ReferencePlayer.ahead).

    state: quat (4, w,x,y,z) and gyro (3) of the pelvis IMU, q and dq (29) of the motors. ref_frame: joint_pos,
    joint_vel (29), root_pos (3), root_quat (4), root_lin_vel_w, root_ang_vel_w (3, world). history: (H, block)
    noise-free previous blocks, or None at the first step (filled with the current block). Pure: inputs are not
    modified; new_history is the history to pass at the next step (the current block appended)."""
    block = np.concatenate([motion_command(ref_frame, ref_vel), proprioception(state, last_action, q_nom)])
    if history is None:
        history = np.repeat(block[None], history_len, axis=0)
    fut = [motion_command(f, ref_vel) for f in future_frames] if future_frames else []
    obs = np.concatenate([block, history.reshape(-1)] + fut).astype(np.float32)
    new_history = np.concatenate([history[1:], block[None]], axis=0) if len(history) else history
    return obs, new_history


# ======================================================================================================
# POLICY: yahmp-1 checkpoint (PyTorch) or ONNX (ONNX Runtime), with the metadata the loop needs
# ======================================================================================================
class Policy:
    """Deterministic policy: __call__(obs (obs_dim,) float32) -> action (29,) float32; .meta holds kp, kd,
    action_scale, default_joint_pos, residual, ref_vel, history, block_dim, obs_dim."""

    def __init__(self, args: Args, model: mujoco.MjModel):
        if (args.ckpt is None) == (args.onnx is None):
            raise SystemExit("error: give exactly one of --ckpt or --onnx")
        torch.set_num_threads(max(1, args.threads))  # inference thread pinning (and no inter-op pool: __main__)
        if args.ckpt:
            self._load_ckpt(args.ckpt)
        else:
            self._load_onnx(args.onnx, args.threads)
        m = self.meta
        names = list(m["joint_names"])
        model_names = [model.joint(j).name for j in range(1, model.njnt)]
        if names != JOINT_NAMES or model_names != JOINT_NAMES:
            raise SystemExit(f"error: {args.ckpt or args.onnx}: joint_names differ from the model's")
        if abs(float(m["physics_dt"]) - PHYSICS_DT) > 1e-9 or abs(float(m["control_dt"]) - CONTROL_DT) > 1e-9:
            raise SystemExit(f"error: {args.ckpt or args.onnx}: physics_dt/control_dt differ from 0.005/0.02")
        for k in ("kp", "kd", "action_scale", "default_joint_pos"):
            m[k] = np.asarray(m[k], np.float32)
            if m[k].shape != (NUM_JOINTS,):
                raise SystemExit(f"error: {args.ckpt or args.onnx}: {k} must have 29 values")
        expect = m["block_dim"] * (1 + m["history"]) + (m["block_dim"] - 93) * int(m.get("future", 0))
        if m["obs_dim"] != expect or m["block_dim"] != (64 if m["ref_vel"] else 35) + 93:
            raise SystemExit(f"error: {args.ckpt or args.onnx}: observation layout {m['obs_dim']} is not ours")

    def _load_ckpt(self, path: str):
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # noqa: BLE001
            raise SystemExit(f"error: {path}: cannot read checkpoint ({type(e).__name__}: {e})")
        if not isinstance(ckpt, dict) or ckpt.get("format") != "yahmp-1":
            raise SystemExit(f"error: {path}: not a yahmp-1 checkpoint")
        meta = dict(ckpt.get("meta") or {})
        need = {"joint_names", "physics_dt", "control_dt", "kp", "kd", "action_scale", "default_joint_pos",
                "residual", "ref_vel", "history", "block_dim", "obs_dim"}
        if need - set(meta):
            raise SystemExit(f"error: {path}: the checkpoint meta lacks {sorted(need - set(meta))}")
        self.actor = Actor(meta["block_dim"], meta["history"], future=meta.get("future", 0))
        try:
            self.actor.load_state_dict(ckpt["actor"])
        except (KeyError, RuntimeError, TypeError, AttributeError) as e:
            raise SystemExit(f"error: {path}: the actor weights do not match the meta (history {meta['history']}, "
                             f"block_dim {meta['block_dim']}): {str(e).strip().splitlines()[0]}") from None
        self.actor.eval()
        self.meta = meta
        self.engine = "torch"

    def _load_onnx(self, path: str, threads: int):
        import onnx
        import onnxruntime as ort
        try:
            md = {p.key: p.value for p in onnx.load(path, load_external_data=False).metadata_props}
        except Exception as e:  # noqa: BLE001 (missing file, random bytes: protobuf's DecodeError)
            raise SystemExit(f"error: {path}: not a readable ONNX model ({type(e).__name__}: "
                             f"{str(e).strip()[:200]})") from None
        if "yahmp_meta" not in md and ("joint_names" not in md or
                                       not {"observation_terms_layout", "obs_layout"} & set(md)):
            raise SystemExit(f"error: {path}: not a YAHMP policy (its metadata has no joint_names and "
                             "observation_terms_layout)")
        try:
            meta = self._onnx_meta(path, md)
        except (ValueError, KeyError, TypeError, IndexError, ZeroDivisionError) as e:
            raise SystemExit(f"error: {path}: unreadable YAHMP metadata ({type(e).__name__}: {e})") from None
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = max(1, threads), 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001
            raise SystemExit(f"error: {path}: onnxruntime cannot load it ({str(e).strip()[:200]})") from None
        shape = self.sess.get_inputs()[0].shape
        if len(shape) != 2 or shape[1] != meta["obs_dim"]:
            raise SystemExit(f"error: {path}: input shape {shape} does not match observation_dim {meta['obs_dim']}")
        self.input_name = self.sess.get_inputs()[0].name
        self.meta = meta
        self.engine = "onnxruntime"

    @staticmethod
    def _onnx_meta(path: str, md: dict) -> dict:
        """The loop's meta from metadata_props (the released policy's keys, or our --export-onnx's)."""

        def floats(*keys):
            for k in keys:
                if k in md:
                    return [float(v) for v in md[k].replace("[", "").replace("]", "").split(",")]
            raise SystemExit(f"error: {path}: metadata lacks {keys[0]}")
        if "yahmp_meta" in md:  # an ONNX file may carry the checkpoint meta as JSON (FORMATS.md "Checkpoints")
            meta = json.loads(md["yahmp_meta"])
        else:
            layout = json.loads(md.get("observation_terms_layout", md.get("obs_layout", "{}")))
            if isinstance(layout, list):
                layout = {t["name"]: t["slice"] for t in layout}
            if "command" not in layout or "actions" not in layout:
                raise SystemExit(f"error: {path}: metadata lacks the observation layout")
            block = int(layout["actions"][1])
            hist = layout.get("history", [block, block])
            semantics = md.get("action_semantics", "residual_joint_position")
            meta = {"joint_names": md["joint_names"].split(","), "kp": floats("joint_stiffness", "kp"),
                    "kd": floats("joint_damping", "kd"), "action_scale": floats("action_scale"),
                    "default_joint_pos": floats("default_joint_pos"),
                    "residual": semantics.startswith("residual") if "residual" not in md
                    else md["residual"].lower() in ("1", "true"),
                    "ref_vel": int(layout["command"][1] - layout["command"][0]) == 64,
                    "history": int(md["history_length"]) if "history_length" in md
                    else (int(hist[1]) - int(hist[0])) // block, "block_dim": block,
                    "obs_dim": int(md.get("observation_dim", hist[1])),
                    "physics_dt": float(md.get("physics_dt", PHYSICS_DT)),
                    "control_dt": float(md.get("control_dt", CONTROL_DT))}
            if "future" in layout:  # --future K of yahmp_ppo.py: K commands after the history
                meta["future"] = (int(layout["future"][1]) - int(layout["future"][0])) // (block - 93)
                meta["future_spacing"] = int(md.get("future_spacing", 4))
            if float(md.get("action_offset", "0") or 0) != 0:
                raise SystemExit(f"error: {path}: non-zero action_offset is not supported")
        return meta

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.engine == "torch":
            with torch.inference_mode():
                return self.actor(torch.from_numpy(obs)[None])[0].numpy()
        return self.sess.run(None, {self.input_name: obs[None]})[0][0]


# ======================================================================================================
# MOTIONS: clips (FORMATS.md "Motion clip"), library paths, back-to-back playback with blends, end behaviour
# ======================================================================================================
def expand_library(paths) -> list[Path]:
    """A .npz file, a directory (recursive *.npz, sorted), a .txt list (one path per line relative to the list's
    folder, '#' comments) or a glob -> list of .npz paths (order kept)."""
    import glob
    out = []
    for p in paths:
        p = Path(p)
        if p.suffix == ".txt" and p.is_file():
            for line in p.read_text().splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    out += expand_library([str((p.parent / line) if not Path(line).is_absolute() else line)])
        elif p.is_dir():
            out += sorted(p.rglob("*.npz"))
        elif p.is_file() and p.suffix == ".npz":
            out.append(p)
        elif p.is_file():
            raise SystemExit(f"error: --motion {p}: not a .npz clip or a .txt list")
        else:
            hits = sorted(glob.glob(str(p), recursive=True))
            if not hits:
                raise SystemExit(f"error: --motion {p}: no such motion file")
            out += [Path(h) for h in hits]
    return out


def load_clip(path: Path, model: mujoco.MjModel) -> dict:
    """One clip (FORMATS.md "Motion clip") -> dict of the pelvis and joint arrays the command needs (checked
    against the model)."""
    try:
        d = np.load(path, allow_pickle=False)
        keys = ["fps", "joint_names", "body_names", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w",
                "body_lin_vel_w", "body_ang_vel_w"]
        missing = [k for k in keys if k not in d]
    except Exception as e:
        raise SystemExit(f"error: {path}: cannot read ({e})")
    if missing:
        raise SystemExit(f"error: {path}: missing keys {missing}")
    body_names = [model.body(b).name for b in range(1, model.nbody)]
    T, B = (len(d["joint_pos"]) if d["joint_pos"].ndim else 0), len(body_names)
    for k in keys[3:]:
        want = (T, 29) if k.startswith("joint") else (T, B, 4 if k == "body_quat_w" else 3)
        if d[k].shape != want:
            raise SystemExit(f"error: {path}: {k} has shape {d[k].shape}, expected {want} (29 joint_names, {B} "
                             "body_names)")
    if [str(s) for s in d["joint_names"]] != JOINT_NAMES:
        raise SystemExit(f"error: {path}: joint_names differ from the model's")
    if [str(s) for s in d["body_names"]] != body_names:
        raise SystemExit(f"error: {path}: body_names differ from the model's")
    if abs(float(d["fps"]) - 50.0) > 1e-6:
        raise SystemExit(f"error: {path}: fps is {float(d['fps'])}, expected 50")
    clip = {"joint_pos": d["joint_pos"], "joint_vel": d["joint_vel"], "root_pos": d["body_pos_w"][:, 0],
            "root_quat": d["body_quat_w"][:, 0], "root_lin_vel_w": d["body_lin_vel_w"][:, 0],
            "root_ang_vel_w": d["body_ang_vel_w"][:, 0]}
    clip = {k: np.asarray(v, np.float64) for k, v in clip.items()}
    if len(clip["joint_pos"]) < 1 or not all(np.isfinite(v).all() for v in clip.values()):
        raise SystemExit(f"error: {path}: empty clip or non-finite values")
    # pelvis quaternion (w, x, y, z): a zero norm has no rotation; others are normalised
    norm = np.linalg.norm(clip["root_quat"], axis=-1)
    if (norm < 1e-6).any():
        raise SystemExit(f"error: {path}: body_quat_w of the pelvis is zero at frame {int(np.argmax(norm < 1e-6))}")
    if np.abs(norm - 1.0).max() > 1e-4:
        t = int(np.argmax(np.abs(norm - 1.0)))
        print(f"warning: {path}: the pelvis quaternion is not unit (norm {norm[t]:.4g} at frame {t}); normalised",
              file=sys.stderr)
        clip["root_quat"] = clip["root_quat"] / norm[:, None]
    clip["name"] = path.name
    return clip


def align_clip(clip: dict, to_frame: Optional[dict]) -> dict:
    """Rotate (about z) and shift (xy) a clip so its first pelvis pose has the heading and xy of `to_frame`
    (continuity of the world pose for the ghost and the log; the command itself is heading/xy invariant)."""
    if to_frame is None:
        return clip
    dyaw = quat_yaw(to_frame["root_quat"]) - quat_yaw(clip["root_quat"][0])
    rz, qz = quat_to_mat(yaw_quat(dyaw)), yaw_quat(dyaw)
    out = dict(clip)
    p = clip["root_pos"] - np.r_[clip["root_pos"][0, :2], 0.0]
    out["root_pos"] = p @ rz.T + np.r_[to_frame["root_pos"][:2], 0.0]
    out["root_quat"] = quat_mul(np.broadcast_to(qz, clip["root_quat"].shape), clip["root_quat"])
    out["root_lin_vel_w"] = clip["root_lin_vel_w"] @ rz.T
    out["root_ang_vel_w"] = clip["root_ang_vel_w"] @ rz.T
    return out


def blend_frames(a: dict, b: dict, n: int) -> dict:
    """n frames strictly between frames a and b: smoothstep lerp of joints and pelvis position, slerp of the pelvis
    orientation; velocities by central differences over [a, blend, b] (angular velocity in the world frame)."""
    s = np.arange(1, n + 1) / (n + 1)
    w = s * s * (3 - 2 * s)
    jp = a["joint_pos"] + w[:, None] * (b["joint_pos"] - a["joint_pos"])
    rp = a["root_pos"] + w[:, None] * (b["root_pos"] - a["root_pos"])
    rq = np.stack([quat_slerp(a["root_quat"], b["root_quat"], wi) for wi in w])
    jp_all, rp_all = np.vstack([a["joint_pos"], jp, b["joint_pos"]]), np.vstack([a["root_pos"], rp, b["root_pos"]])
    rq_all = np.vstack([a["root_quat"], rq, b["root_quat"]])
    jv = np.gradient(jp_all, CONTROL_DT, axis=0)[1:-1]
    lv = np.gradient(rp_all, CONTROL_DT, axis=0)[1:-1]
    av = quat_to_rotvec(quat_mul(rq_all[2:], quat_conj(rq_all[:-2]))) / (2 * CONTROL_DT)
    return {"joint_pos": jp, "joint_vel": jv, "root_pos": rp, "root_quat": rq, "root_lin_vel_w": lv,
            "root_ang_vel_w": av}


FRAME_KEYS = ["joint_pos", "joint_vel", "root_pos", "root_quat", "root_lin_vel_w", "root_ang_vel_w"]


class ReferencePlayer:
    """Plays clips back to back at 50 Hz (blend of --blend-s between clips, --loop), then the end segment:
    'hold' = the last frame with zero velocities, 'default' = a blend to the default pose (level pelvis), held."""

    def __init__(self, clips: list[dict], *, loop: bool, blend_s: float, end: str, wrist_zero: bool,
                 q_nom: np.ndarray = DEFAULT_JOINT_POS):
        self.clips, self.loop, self.end, self.q_nom = clips, loop, end, np.asarray(q_nom, np.float64)
        self.n_blend = max(0, int(round(blend_s / CONTROL_DT)))
        self.wrist_zero = wrist_zero
        self.next_clip = 1
        self.seg = self._prep(clips[0])
        self.i = 0
        self.finished = False  # True once the end segment plays
        self.clip_name = clips[0]["name"]

    def _prep(self, clip: dict) -> dict:
        clip = {k: clip[k] for k in FRAME_KEYS}
        if self.wrist_zero:
            clip["joint_pos"] = clip["joint_pos"].copy(); clip["joint_pos"][:, WRIST_IDS] = 0.0
            clip["joint_vel"] = clip["joint_vel"].copy(); clip["joint_vel"][:, WRIST_IDS] = 0.0
        return clip

    def _at(self, seg: dict, i: int) -> dict:
        return {k: seg[k][i] for k in FRAME_KEYS}

    def frame(self) -> dict:
        return self._at(self.seg, self.i)

    def first_frame(self) -> dict:
        return self._at(self._prep(self.clips[0]), 0)

    def ahead(self, future: int, spacing: int) -> list[dict]:
        """The frames spacing, 2 spacing, ..., K spacing steps ahead in the playing segment, clamped to its last
        frame (the clip's end, as in training); what a --future K policy sees."""
        last = len(self.seg["joint_pos"]) - 1
        return [self._at(self.seg, min(self.i + spacing * j, last)) for j in range(1, future + 1)]

    def advance(self):
        if self.i + 1 < len(self.seg["joint_pos"]):
            self.i += 1
            return
        if self.finished:
            return
        last = self.frame()
        if self.next_clip < len(self.clips) or self.loop:
            clip = self.clips[self.next_clip % len(self.clips)]
            self.next_clip += 1
            nxt = align_clip(self._prep(clip), last)
            mid = blend_frames(last, self._at(nxt, 0), self.n_blend)
            self.seg = {k: np.concatenate([mid[k], nxt[k]]) for k in FRAME_KEYS}
            self.clip_name = clip["name"]
        else:
            final = dict(last)
            if self.end == "default":
                final["joint_pos"] = self.q_nom.copy()
                final["root_quat"] = yaw_quat(quat_yaw(last["root_quat"]))
            for k in ("joint_vel", "root_lin_vel_w", "root_ang_vel_w"):
                final[k] = np.zeros_like(last[k])
            mid = blend_frames(last, final, self.n_blend) if self.end == "default" else \
                {k: np.zeros((0,) + np.shape(last[k])) for k in FRAME_KEYS}
            self.seg = {k: np.concatenate([mid[k], np.asarray(final[k])[None]]) for k in FRAME_KEYS}
            self.finished, self.clip_name = True, f"end:{self.end}"
        self.i = 0


# ======================================================================================================
# UNITREE LowCmd: C layout, CRC32, wireless remote
# ======================================================================================================
def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
            c &= 0xFFFFFFFF
        table.append(c)
    return table


CRC_TABLE = _crc_table()


def crc32_mpeg2(data: bytes, crc: int = 0xFFFFFFFF) -> int:
    """CRC-32/MPEG-2: poly 0x04C11DB7, init 0xFFFFFFFF, MSB first, no reflection, no final xor."""
    t = CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ t[(crc >> 24) ^ b]
    return crc


def crc32_core(words: np.ndarray) -> int:
    """Unitree's crc32_core(uint32_t *ptr, len): the 32-bit words fed MSB first = CRC-32/MPEG-2 over the words'
    big-endian bytes."""
    return crc32_mpeg2(np.asarray(words, dtype="<u4").astype(">u4").tobytes())


MOTOR_CMD_DTYPE = np.dtype({"names": ["mode", "q", "dq", "tau", "kp", "kd", "reserve"],
                            "formats": ["u1", "<f4", "<f4", "<f4", "<f4", "<f4", "<u4"],
                            "offsets": [0, 4, 8, 12, 16, 20, 24], "itemsize": 28})
LOW_CMD_DTYPE = np.dtype({"names": ["mode_pr", "mode_machine", "motor_cmd", "reserve", "crc"],
                          "formats": ["u1", "u1", (MOTOR_CMD_DTYPE, (NUM_MOTORS,)), ("<u4", (4,)), "<u4"],
                          "offsets": [0, 1, 4, 984, 1000], "itemsize": 1004})


def pack_lowcmd(mode_pr: int, mode_machine: int, mode, q, dq, tau, kp, kd, reserve=(0, 0, 0, 0),
                motor_reserve=None) -> bytes:
    """The 1004-byte little-endian C struct of unitree_hg LowCmd (padding zero) with its crc filled:
    crc32_core over the first 250 words (everything but the crc)."""
    raw = np.zeros((), LOW_CMD_DTYPE)
    raw["mode_pr"], raw["mode_machine"] = mode_pr, mode_machine
    mc = raw["motor_cmd"]
    mc["mode"], mc["q"], mc["dq"], mc["tau"], mc["kp"], mc["kd"] = mode, q, dq, tau, kp, kd
    if motor_reserve is not None:
        mc["reserve"] = motor_reserve
    raw["reserve"] = reserve
    buf = bytearray(raw.tobytes())
    crc = crc32_core(np.frombuffer(bytes(buf[:1000]), "<u4"))
    buf[1000:1004] = crc.to_bytes(4, "little")
    return bytes(buf)


def lowcmd_crc(cmd: dict) -> int:
    """crc of a command dict (35-long arrays mode, q, dq, tau, kp, kd; mode_pr, mode_machine)."""
    b = pack_lowcmd(cmd["mode_pr"], cmd["mode_machine"], cmd["mode"], cmd["q"], cmd["dq"], cmd["tau"], cmd["kp"],
                    cmd["kd"], cmd.get("reserve", (0, 0, 0, 0)), cmd.get("motor_reserve"))
    return int.from_bytes(b[1000:1004], "little")


# unitree_hg LowState as the C struct the robot's CRC covers: unitree_sdk2's LowState_ (2092 bytes; the same layout
# as unitree_sdk2_python's __packFmtHGLowState '<2I2B2xI' + '13fh2x' + 'B3x4f2hf7I' * 35 + '40B5I'). The G1
# examples of unitree_sdk2 drop a state whose crc != crc32_core(&state, (sizeof(LowState_) >> 2) - 1).
IMU_STATE_DTYPE = np.dtype({"names": ["quaternion", "gyroscope", "accelerometer", "rpy", "temperature"],
                            "formats": [("<f4", (4,)), ("<f4", (3,)), ("<f4", (3,)), ("<f4", (3,)), "<i2"],
                            "offsets": [0, 16, 28, 40, 52], "itemsize": 56})
MOTOR_STATE_DTYPE = np.dtype({"names": ["mode", "q", "dq", "ddq", "tau_est", "temperature", "vol", "sensor",
                                        "motorstate", "reserve"],
                              "formats": ["u1", "<f4", "<f4", "<f4", "<f4", ("<i2", (2,)), "<f4", ("<u4", (2,)),
                                          "<u4", ("<u4", (4,))],
                              "offsets": [0, 4, 8, 12, 16, 20, 24, 28, 36, 40], "itemsize": 56})
LOW_STATE_DTYPE = np.dtype({"names": ["version", "mode_pr", "mode_machine", "tick", "imu_state", "motor_state",
                                      "wireless_remote", "reserve", "crc"],
                            "formats": [("<u4", (2,)), "u1", "u1", "<u4", IMU_STATE_DTYPE,
                                        (MOTOR_STATE_DTYPE, (NUM_MOTORS,)), ("u1", (40,)), ("<u4", (4,)), "<u4"],
                            "offsets": [0, 8, 9, 12, 16, 72, 2032, 2072, 2088], "itemsize": 2092})
_CRC_BITS: dict = {}


def crc32_core_fast(words: np.ndarray) -> int:
    """crc32_core (= CRC-32/MPEG-2 over the words' big-endian bytes) in a few numpy calls: the CRC is affine in the
    data bits, crc = crc(zeros) ^ XOR of one 32-bit column per set bit; the columns are built once per length
    (bit k from the end contributes T^k(poly), T = one register shift with feedback)."""
    words = np.asarray(words, dtype="<u4")
    n = 32 * len(words)
    if n not in _CRC_BITS:
        col, r = np.empty(n, np.uint32), 0x04C11DB7
        for k in range(n - 1, -1, -1):
            col[k] = r
            r = ((r << 1) & 0xFFFFFFFF) ^ (0x04C11DB7 if r & 0x80000000 else 0)
        init = 0xFFFFFFFF
        for _ in range(n):
            init = ((init << 1) & 0xFFFFFFFF) ^ (0x04C11DB7 if init & 0x80000000 else 0)
        _CRC_BITS[n] = (col, init)
    col, init = _CRC_BITS[n]
    bits = np.unpackbits(words.astype(">u4").view(np.uint8)).view(bool)
    return int(init ^ int(np.bitwise_xor.reduce(col[bits])))


def lowstate_raw(msg) -> np.ndarray:
    """A unitree_hg LowState message (rclpy, or any object with its fields) -> its C struct (LOW_STATE_DTYPE)."""
    raw = np.zeros((), LOW_STATE_DTYPE)
    raw["version"], raw["mode_pr"], raw["mode_machine"], raw["tick"] = msg.version, msg.mode_pr, msg.mode_machine, \
        msg.tick
    imu, ri = msg.imu_state, raw["imu_state"]
    ri["quaternion"], ri["gyroscope"], ri["accelerometer"] = imu.quaternion, imu.gyroscope, imu.accelerometer
    ri["rpy"], ri["temperature"] = imu.rpy, imu.temperature
    ms = raw["motor_state"]
    for i, m in enumerate(msg.motor_state):
        ms[i] = (m.mode, m.q, m.dq, m.ddq, m.tau_est, m.temperature, m.vol, m.sensor, m.motorstate, m.reserve)
    raw["wireless_remote"], raw["reserve"], raw["crc"] = msg.wireless_remote, msg.reserve, msg.crc
    return raw


def lowstate_crc(raw: np.ndarray) -> int:
    """The CRC the robot puts in LowState.crc: crc32_core over the first 522 words (everything but the crc). The
    first call builds the bit table (~35 ms): the ROS modes call it once before the first message."""
    return crc32_core_fast(np.frombuffer(raw.tobytes(), "<u4")[:522])


REMOTE_BUTTONS = ["R1", "L1", "start", "select", "R2", "L2", "F1", "F2", "A", "B", "X", "Y",
                  "up", "right", "down", "left"]  # bit order of the 16-bit key field (unitree gamepad.hpp)


def remote_buttons(remote) -> set[str]:
    """wireless_remote[40] (head[2], uint16 keys little-endian, floats lx, rx, ry, L2, ly) -> set of pressed names."""
    r = bytes(bytearray(np.asarray(remote, np.uint8).tobytes())) if remote is not None else b""
    if len(r) < 4:
        return set()
    keys = r[2] | (r[3] << 8)
    return {n for i, n in enumerate(REMOTE_BUTTONS) if keys >> i & 1}


def parse_combo(s: str) -> frozenset:
    names = frozenset(p.strip() for p in s.split("+") if p.strip())
    bad = names - set(REMOTE_BUTTONS)
    if bad or not names:
        raise SystemExit(f"error: unknown remote button(s) {sorted(bad) or s!r}; known: {REMOTE_BUTTONS}")
    return names


# ======================================================================================================
# CONTROLLER: the state machine of docs/robot.md "4. Start" (pure logic: state dict in, command dict out)
# ======================================================================================================
class Controller:
    """tick(state, now) -> command dict (29 joints: q, dq, kp, kd, tau; mode_pr, mode_machine) or None.

    state: None or a LowState dict (t = receive time, quat, gyro, q, dq, tau_est, mode_machine, remote)."""

    def __init__(self, args: Args, policy: Policy, player: ReferencePlayer, joint_range: np.ndarray):
        self.args, self.policy, self.player = args, policy, player
        m = policy.meta
        self.kp, self.kd, self.alpha = m["kp"], m["kd"], m["action_scale"]
        self.q_nom, self.residual, self.ref_vel, self.history_len = \
            m["default_joint_pos"], bool(m["residual"]), bool(m["ref_vel"]), int(m["history"])
        self.future, self.future_spacing = int(m.get("future", 0)), int(m.get("future_spacing", 4))
        self.lo, self.hi = joint_range[:, 0].astype(np.float32), joint_range[:, 1].astype(np.float32)
        self.start_combo, self.estop_combo = parse_combo(args.start), parse_combo(args.estop)
        self.end_hold_s = args.end_hold_s if args.end_hold_s is not None else (2.0 if args.autostart else math.inf)
        self.mode, self.t_enter, self.reason, self.t_wait = "wait", 0.0, "", None
        self.events: list[dict] = []
        self.keyboard_start = threading.Event()
        self.stop_request: Optional[str] = None  # set from a signal handler
        self.prev_buttons: set[str] = set()
        self.q0 = self.q1 = None
        self.history, self.last_action = None, np.zeros(NUM_JOINTS, np.float32)
        self.compute_s: list[float] = []
        self.policy_steps, self.t_policy = 0, None
        self.last = {}  # latest obs, action, target, ref frame (for the log)
        first = player.first_frame()
        self.q1 = np.clip(np.asarray(first["joint_pos"], np.float32), self.lo, self.hi)

    # --- helpers --------------------------------------------------------------------------------------
    def _enter(self, mode: str, now: float, reason: str = ""):
        self.mode, self.t_enter, self.reason = mode, now, reason
        self.events.append({"t": now, "state": mode, "reason": reason})
        print(f"[deploy] t={now:9.3f}  -> {mode}" + (f"  ({reason})" if reason else ""), flush=True)

    def fault(self, now: float, reason: str):
        if self.mode != "damping":
            self._enter("damping", now, reason)

    def _cmd(self, st: dict, q, kp, kd) -> dict:
        return {"mode_pr": 0, "mode_machine": int(st["mode_machine"]) if st else 0,
                "q": np.asarray(q, np.float32), "dq": np.zeros(NUM_JOINTS, np.float32),
                "tau": np.zeros(NUM_JOINTS, np.float32), "kp": np.asarray(kp, np.float32),
                "kd": np.asarray(kd, np.float32)}

    def damping_cmd(self, st: Optional[dict]) -> dict:
        q = np.nan_to_num(np.asarray(st["q"], np.float32)) if st is not None else np.zeros(NUM_JOINTS)  # kp 0 anyway
        kd = self.kd if self.args.damping_kd is None else np.full(NUM_JOINTS, self.args.damping_kd)
        return self._cmd(st, q, np.zeros(NUM_JOINTS), kd)

    def tilt(self, st: dict) -> float:
        return math.degrees(math.acos(float(np.clip(quat_to_mat(np.asarray(st["quat"], np.float64))[2, 2], -1, 1))))

    # --- one control tick -------------------------------------------------------------------------------
    def tick(self, st: Optional[dict], now: float) -> Optional[dict]:
        a = self.args
        fresh = st is not None and now - st["t"] <= a.stale_ms / 1000.0
        if self.stop_request and self.mode not in ("damping",):
            self.fault(now, self.stop_request)
        if self.mode == "wait":
            if self.t_wait is None:
                self.t_wait = now
            if not fresh:
                if a.wait_timeout_s is not None and now - self.t_wait > a.wait_timeout_s:
                    self._enter("damping", now, "no /lowstate")
                return None  # nothing is sent before the robot has been heard
            self._enter("damp_init", now, "fresh /lowstate")
        if self.mode == "damping":
            return self.damping_cmd(st) if st is not None else None  # never command a robot not heard from
        # ---- safety checks (every active state) ----
        if not fresh:
            age = (now - st["t"]) * 1000 if st is not None else math.inf
            if self.mode == "damp_init" and age < 1000.0:  # already damping: a gap in the first states (DDS start-up)
                self.t_enter = now  # restarts the pre-damping time; the approach starts on a steady stream only
                return self.damping_cmd(st)
            self.fault(now, f"/lowstate stale ({age:.0f} ms)")
            return self.damping_cmd(st)
        buttons = remote_buttons(st.get("remote"))
        if self.estop_combo <= buttons:
            self.fault(now, "e-stop button")
            return self.damping_cmd(st)
        if self.tilt(st) > a.max_tilt_deg:
            self.fault(now, f"pelvis tilt {self.tilt(st):.0f} deg")
            return self.damping_cmd(st)
        if not (np.isfinite(st["q"]).all() and np.isfinite(st["dq"]).all() and np.isfinite(st["quat"]).all()):
            self.fault(now, "non-finite robot state")
            return self.damping_cmd(st)
        pressed = self.start_combo <= buttons and not self.start_combo <= self.prev_buttons
        self.prev_buttons = buttons
        # ---- states ----
        if self.mode == "damp_init":
            if now - self.t_enter < a.pre_damping_s:
                return self.damping_cmd(st)
            self.q0 = np.asarray(st["q"], np.float32).copy()
            self._enter("approach", now, f"{a.approach_s:.1f} s to the first reference frame")
        if self.mode == "approach":
            s = min(1.0, (now - self.t_enter) / max(a.approach_s, 1e-6))
            w = s * s * (3 - 2 * s)
            target = self.q0 + w * (self.q1 - self.q0)
            if s >= 1.0:
                self._enter("hold", now, "press " + "+".join(sorted(self.start_combo)) + " or Enter to start"
                            if not a.autostart else "autostart")
            else:
                return self._checked(st, now, target)
        if self.mode == "hold":
            if a.autostart or pressed or self.keyboard_start.is_set():
                self._enter("policy", now, self.player.clip_name)
                self.t_policy = now
            else:
                return self._checked(st, now, self.q1)
        # policy / end: the policy runs at every tick
        if self.mode == "policy" and (self.player.finished or (a.duration is not None and
                                                                now - self.t_policy >= a.duration - 1e-9)):
            if self.player.finished:
                self._enter("end", now, f"end of the motion list: {a.end}")
            else:
                self.fault(now, "--duration reached")
                return self.damping_cmd(st)
        if self.mode == "end" and now - self.t_enter >= self.end_hold_s - 1e-9:
            self.fault(now, "end hold done")
            return self.damping_cmd(st)
        target = self.policy_step(st, now)
        if target is None:
            return self.damping_cmd(st)
        return self._checked(st, now, target)

    def policy_step(self, st: dict, now: float) -> Optional[np.ndarray]:
        """Observation (eqs. 1-3) -> action -> joint target (eqs. 4-6); advances the reference by one frame."""
        ref = self.player.frame()
        t0 = time.perf_counter()
        ahead = self.player.ahead(self.future, self.future_spacing) if self.future > 0 else None
        obs, new_hist = build_observation(st, ref, self.last_action, self.history, q_nom=self.q_nom,
                                          ref_vel=self.ref_vel, history_len=self.history_len, future_frames=ahead)
        action = self.policy(obs) if np.isfinite(obs).all() else None
        self.compute_s.append(time.perf_counter() - t0)
        if action is None or not np.isfinite(action).all():
            self.fault(now, "non-finite " + ("observation" if action is None else "action"))
            return None
        self.history, self.last_action = new_hist, np.asarray(action, np.float32)
        base = np.asarray(ref["joint_pos"], np.float32) if self.residual else self.q_nom
        target = base + self.alpha * self.last_action
        self.last = {"ref": ref, "action": self.last_action}
        self.policy_steps += 1
        self.player.advance()
        return target

    def _checked(self, st: dict, now: float, target: np.ndarray) -> dict:
        """Joint limit check (beyond --limit-margin: damping), clip to the limits, command with the profile gains."""
        m = self.args.limit_margin
        if not np.isfinite(target).all() or (target < self.lo - m).any() or (target > self.hi + m).any():
            bad = int(np.argmax(np.maximum(self.lo - target, target - self.hi))) if np.isfinite(target).all() else -1
            self.fault(now, "joint target outside the limits" + (f" ({JOINT_NAMES[bad]} "
                                                                 f"{float(target[bad]):+.2f})" if bad >= 0 else ""))
            return self.damping_cmd(st)
        return self._cmd(st, np.clip(target, self.lo, self.hi), self.kp, self.kd)


# ======================================================================================================
# SIMULATED ROBOT (C MuJoCo at 0.005 s): LowCmd in, LowState out
# ======================================================================================================
class SimRobot:
    """The G1 scene driven like the real motor drivers. explicit: every physics step
    tau = clip(kp (q* - q) + kd (dq* - dq) + tau_ff, +-effort) on 'motor' actuators (gain 1, no bias: the
    position actuators of the model are turned into torque actuators, forcerange = effort limit); implicit: the
    position actuators carry the command's kp/kd (gainprm = kp, biasprm = (0, -kp, -kd), implicitfast as in
    training) plus kd dq* + tau_ff as a generalized force. An elastic band (gravity compensation + 6-DoF spring)
    stands in for the gantry until release_band()."""

    def __init__(self, scene: str, pd: str = "explicit", root_pos=(0.0, 0.0, 0.793), root_quat=(1.0, 0, 0, 0),
                 q=DEFAULT_JOINT_POS, band: bool = True, mode_machine: int = 5):
        self.model = mujoco.MjModel.from_xml_path(scene)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.pd = pd
        self.effort = m.actuator_forcerange[:, 1].copy()
        if pd == "explicit":
            m.actuator_gainprm[:, 0] = 1.0
            m.actuator_biasprm[:, :3] = 0.0
            m.actuator_ctrllimited[:] = 0
        self.data.qpos[:3], self.data.qpos[3:7], self.data.qpos[7:] = root_pos, root_quat, q
        mujoco.mj_forward(m, self.data)
        self.anchor_pos, self.anchor_quat = np.array(root_pos, float), np.array(root_quat, float)
        self.band = band
        self.mass = float(m.body_subtreemass[1])
        self.cmd = {"q": np.zeros(NUM_MOTORS), "dq": np.zeros(NUM_MOTORS), "tau": np.zeros(NUM_MOTORS),
                    "kp": np.zeros(NUM_MOTORS), "kd": np.zeros(NUM_MOTORS), "mode": np.zeros(NUM_MOTORS)}
        self.tau = np.zeros(NUM_JOINTS)
        self.mode_machine = mode_machine
        self.tick = 0
        self.acc_adr = m.sensor("imu_lin_acc").adr[0]
        self.remote = np.zeros(40, np.uint8)

    def release_band(self):
        self.band = False
        self.data.xfrc_applied[1] = 0.0

    def apply_command(self, cmd: dict):
        """Latch a command (29 or 35 long arrays); motors with mode 0 are disabled (no torque)."""
        for k in ("q", "dq", "tau", "kp", "kd"):
            self.cmd[k][: len(cmd[k])] = cmd[k]
        self.cmd["mode"][:NUM_JOINTS] = cmd.get("mode", np.ones(NUM_MOTORS))[:NUM_JOINTS]

    def physics_step(self):
        m, d, c = self.model, self.data, self.cmd
        on = c["mode"][:NUM_JOINTS] > 0
        q, dq = d.qpos[7:], d.qvel[6:]
        kp, kd = c["kp"][:NUM_JOINTS] * on, c["kd"][:NUM_JOINTS] * on
        qs, dqs, tff = c["q"][:NUM_JOINTS], c["dq"][:NUM_JOINTS], c["tau"][:NUM_JOINTS] * on
        if self.pd == "explicit":
            self.tau = np.clip(kp * (qs - q) + kd * (dqs - dq) + tff, -self.effort, self.effort)
            d.ctrl[:] = self.tau
        else:
            m.actuator_gainprm[:, 0] = kp
            m.actuator_biasprm[:, 1], m.actuator_biasprm[:, 2] = -kp, -kd
            d.ctrl[:] = qs
            d.qfrc_applied[6:] = kd * dqs + tff
        if self.band:
            rot_err = quat_to_rotvec(quat_mul(self.anchor_quat, quat_conj(d.qpos[3:7])))
            w_world = quat_to_mat(d.qpos[3:7]) @ d.qvel[3:6]
            d.xfrc_applied[1, :3] = np.r_[0, 0, self.mass * 9.81] + 3000 * (self.anchor_pos - d.qpos[:3]) \
                - 300 * d.qvel[:3]
            d.xfrc_applied[1, 3:] = 200 * rot_err - 1.0 * w_world  # explicit: kd dt / I_pelvis must stay < 1
        mujoco.mj_step(m, d)
        if self.pd == "implicit":
            self.tau = d.actuator_force.copy() + d.qfrc_applied[6:]
        self.tick += 1

    def low_state(self, t: float) -> dict:
        d = self.data
        return {"t": t, "quat": d.qpos[3:7].astype(np.float32), "gyro": d.qvel[3:6].astype(np.float32),
                "acc": d.sensordata[self.acc_adr:self.acc_adr + 3].astype(np.float32),
                "q": d.qpos[7:].astype(np.float32), "dq": d.qvel[6:].astype(np.float32),
                "tau_est": self.tau.astype(np.float32), "mode_machine": self.mode_machine,
                "remote": self.remote, "tick": self.tick}


# ======================================================================================================
# ROS 2 (rclpy + unitree_hg, imported lazily): the robot side of the deploy node, and the simulated robot node
# ======================================================================================================
def _ros_imports():
    try:
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
        from unitree_hg.msg import LowCmd, LowState
    except ImportError as e:
        raise SystemExit(f"error: ROS 2 mode needs rclpy and the unitree_hg messages ({e}); source ROS 2 and the "
                         "unitree_ros2 workspace, or build the venv of ros2/setup_unitree_hg.sh; or use --sim")
    return rclpy, QoSProfile, ReliabilityPolicy, HistoryPolicy, LowCmd, LowState


def lowcmd_msg_to_dict(msg) -> dict:
    mc = msg.motor_cmd
    return {"mode_pr": msg.mode_pr, "mode_machine": msg.mode_machine,
            "mode": np.array([m.mode for m in mc]), "q": np.array([m.q for m in mc], np.float32),
            "dq": np.array([m.dq for m in mc], np.float32), "tau": np.array([m.tau for m in mc], np.float32),
            "kp": np.array([m.kp for m in mc], np.float32), "kd": np.array([m.kd for m in mc], np.float32),
            "reserve": np.array(msg.reserve, np.uint32), "motor_reserve": np.array([m.reserve for m in mc]),
            "crc": msg.crc}


class RosRobot:
    """Deploy side: latest /lowstate with a right CRC (stored raw in the callback, converted at read time; a wrong
    CRC is dropped and counted), /lowcmd publisher."""

    def __init__(self, args: Args):
        rclpy, QoSProfile, Rel, Hist, self.LowCmd, LowState = _ros_imports()
        self.rclpy = rclpy
        rclpy.init()
        self.node = rclpy.create_node("yahmp_deploy")
        best_effort = QoSProfile(depth=1, reliability=Rel.BEST_EFFORT, history=Hist.KEEP_LAST)
        self.sub = self.node.create_subscription(LowState, args.lowstate_topic, self._on_state, best_effort)
        self.pub = self.node.create_publisher(self.LowCmd, args.lowcmd_topic, 1)
        self._latest = None
        self._lock = threading.Lock()
        self.n_states = 0
        self.check_crc = args.bad_crc_limit > 0
        lowstate_crc(np.zeros((), LOW_STATE_DTYPE))  # the bit table now, not in the first callback
        self.n_bad_crc, self.bad_crc_run = 0, 0  # dropped messages: in all, and in a row (reset by a good one)
        self.write_lock = threading.Lock()  # the control loop and the watchdog both publish
        self.executor = rclpy.executors.SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:
            pass

    def _on_state(self, msg):
        t = time.monotonic()
        ok = not self.check_crc or lowstate_crc(lowstate_raw(msg)) == msg.crc
        with self._lock:
            if ok:
                self._latest = (t, msg)
                self.n_states += 1
                self.bad_crc_run = 0
            else:
                self.n_bad_crc += 1
                self.bad_crc_run += 1

    def last_state_time(self) -> float:
        with self._lock:
            return self._latest[0] if self._latest is not None else -math.inf

    def read(self) -> Optional[dict]:
        with self._lock:
            latest = self._latest
        if latest is None:
            return None
        t, msg = latest
        ms = msg.motor_state[:NUM_JOINTS]
        return {"t": t, "quat": np.array(msg.imu_state.quaternion, np.float32),
                "gyro": np.array(msg.imu_state.gyroscope, np.float32),
                "q": np.array([m.q for m in ms], np.float32), "dq": np.array([m.dq for m in ms], np.float32),
                "tau_est": np.array([m.tau_est for m in ms], np.float32), "mode_machine": msg.mode_machine,
                "remote": np.array(msg.wireless_remote, np.uint8), "tick": msg.tick}

    def write(self, cmd: dict):
        mode = np.zeros(NUM_MOTORS, np.uint8); mode[:NUM_JOINTS] = 1
        full = {"mode_pr": 0, "mode_machine": cmd["mode_machine"], "mode": mode}
        for k in ("q", "dq", "tau", "kp", "kd"):
            v = np.zeros(NUM_MOTORS, np.float32); v[:NUM_JOINTS] = cmd[k]; full[k] = v
        msg = self.LowCmd()
        msg.mode_pr, msg.mode_machine = 0, int(cmd["mode_machine"])
        for i, mc in enumerate(msg.motor_cmd):
            mc.mode, mc.q, mc.dq = int(mode[i]), float(full["q"][i]), float(full["dq"][i])
            mc.tau, mc.kp, mc.kd = float(full["tau"][i]), float(full["kp"][i]), float(full["kd"][i])
        msg.crc = lowcmd_crc(full)
        with self.write_lock:
            self.pub.publish(msg)

    def close(self):
        """Stop the executor and wait for its thread to leave spin() before the node goes: a node destroyed under a
        spinning executor, or a daemon thread still inside rclpy at interpreter exit, can hang the process."""
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.thread.join(2.0)
            if self.thread.is_alive():
                print("[deploy] warning: the ROS executor thread did not stop within 2 s", flush=True)
            self.node.destroy_node()
            self.rclpy.try_shutdown()
        except Exception as e:
            print(f"[deploy] warning: ROS shutdown: {e}", flush=True)


def run_sim_robot_node(args: Args, anchor: Optional[dict]):
    """--sim-robot-node: the MuJoCo G1 as a ROS 2 node. Every 5 ms (monotonic clock): apply the latest LowCmd whose
    CRC is right (like the robot, a bad CRC is ignored), step, publish LowState (IMU quaternion w,x,y,z and gyro of
    the pelvis IMU, accelerometer, rpy, motor q/dq/tau_est for 0..28, mode_machine, tick in ms)."""
    rclpy, QoSProfile, Rel, Hist, LowCmd, LowState = _ros_imports()
    root_pos = anchor["root_pos"] if anchor else (0.0, 0.0, 0.793)
    root_quat = anchor["root_quat"] if anchor else (1.0, 0.0, 0.0, 0.0)
    sim = SimRobot(args.scene, args.sim_pd, root_pos, root_quat, DEFAULT_JOINT_POS, band=args.sim_band)
    middleware_priority(args.rt_priority)  # DDS and executor threads at nice -10, this loop SCHED_FIFO (below)
    rclpy.init()
    node = rclpy.create_node("yahmp_sim_robot")
    pub = node.create_publisher(LowState, args.lowstate_topic, 1)
    rec = {"t": [], "crc_ok": [], "mode_pr": [], "mode_machine": [], "mode": [], "kp": [], "kd": [], "q": [],
           "dq": [], "tau": []}
    lock = threading.Lock()
    latest = {}

    def on_cmd(msg):
        t = time.monotonic()
        c = lowcmd_msg_to_dict(msg)
        ok = lowcmd_crc(c) == c["crc"]
        with lock:
            for k in ("mode_pr", "mode_machine", "mode", "kp", "kd", "q", "dq", "tau"):
                rec[k].append(c[k])
            rec["t"].append(t); rec["crc_ok"].append(ok)
            if ok:
                latest["cmd"] = c
                latest.setdefault("t_first", t)
    # depth 10: a LowCmd that arrives while this Python executor waits for the GIL (the loop below holds it) is kept,
    # not overwritten by the next one, so the --sim-log records every command the deploy node sent (depth 1 lost 9 %
    # of them in a 2-core CI run); the loop applies the newest
    node.create_subscription(LowCmd, args.lowcmd_topic, on_cmd,
                             QoSProfile(depth=10, reliability=Rel.BEST_EFFORT, history=Hist.KEEP_LAST))
    ex = rclpy.executors.SingleThreadedExecutor()
    ex.add_node(node)
    spin_thread = threading.Thread(target=ex.spin, daemon=True)
    spin_thread.start()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"[sim-robot] publishing {args.lowstate_topic} every {PHYSICS_DT * 1000:.0f} ms, listening on "
          f"{args.lowcmd_topic}", flush=True)
    bad_crc = [tuple(float(x) for x in w.split("-", 1)) for w in args.sim_bad_crc]
    presses = []
    for item in args.sim_remote:
        combo, _, at = item.partition("@")
        keys = sum(1 << REMOTE_BUTTONS.index(b) for b in parse_combo(combo))
        presses.append((float(at), keys))
    lowstate_crc(np.zeros((), LOW_STATE_DTYPE))  # the bit table now, not between the first two messages
    print(f"[sim-robot] priority: {realtime_priority(args.rt_priority, 'sim-robot')}", flush=True)  # this loop only
    gc_pauses = GcPauses().start()  # a collection over the start-up objects would stall /lowstate (GcPauses)
    t0 = next_t = time.monotonic()
    msg = LowState()
    while not stop.is_set():
        with lock:
            cmd = latest.get("cmd")
            t_first = latest.get("t_first")
        if cmd is not None:
            sim.apply_command(cmd)
        if presses and t_first is not None:
            t_rel = time.monotonic() - t_first
            keys = sum(k for at, k in presses if at <= t_rel < at + 0.2)
            sim.remote[2], sim.remote[3] = keys & 0xFF, keys >> 8
            msg.wireless_remote = sim.remote
        if sim.band and t_first is not None and args.sim_band_release_s >= 0 and \
                time.monotonic() - t_first >= args.sim_band_release_s:
            sim.release_band()
            print("[sim-robot] band released", flush=True)
        sim.physics_step()
        st = sim.low_state(0.0)
        msg.mode_machine, msg.tick = sim.mode_machine, int(sim.tick * PHYSICS_DT * 1000) & 0xFFFFFFFF
        msg.imu_state.quaternion = st["quat"].tolist()
        msg.imu_state.gyroscope = st["gyro"].tolist()
        msg.imu_state.accelerometer = st["acc"].tolist()
        w, x, y, z = st["quat"].astype(float)
        msg.imu_state.rpy = [math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                             math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                             math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))]
        for i in range(NUM_JOINTS):
            ms = msg.motor_state[i]
            ms.mode, ms.q, ms.dq, ms.tau_est = 1, float(st["q"][i]), float(st["dq"][i]), float(st["tau_est"][i])
        msg.crc = lowstate_crc(lowstate_raw(msg))  # like the robot
        if t_first is not None and any(a <= time.monotonic() - t_first < b for a, b in bad_crc):
            msg.crc ^= 1  # --sim-bad-crc: a corrupted message
        pub.publish(msg)
        if args.sim_duration is not None and time.monotonic() - t0 >= args.sim_duration:
            break
        next_t += PHYSICS_DT
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.1:
            next_t = time.monotonic()  # fell far behind: resynchronise instead of bursting
    if args.sim_log:
        with lock:
            save_npz(args.sim_log, {k: np.asarray(v) for k, v in rec.items()})
    n = len(rec["t"])
    gc_pauses.stop()
    print(f"[sim-robot] received {n} LowCmd, {n - int(np.sum(rec['crc_ok']))} with a bad CRC, longest garbage "
          f"collection in the loop {gc_pauses.max_s * 1000:.2f} ms", flush=True)
    ex.shutdown(timeout_sec=1.0)
    spin_thread.join(2.0)  # out of spin() before the node goes (see RosRobot.close)
    node.destroy_node()
    rclpy.try_shutdown()


# ======================================================================================================
# VIEWER (--sim --viewer): the robot plus the reference as a transparent ghost
# ======================================================================================================
class Viewer:
    def __init__(self, sim: SimRobot):
        import mujoco.viewer
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise SystemExit("error: --viewer needs a display (DISPLAY is not set); run without it on a headless "
                             "machine (yahmp_eval.py --video renders offscreen)")
        self.sim = sim
        self.v = mujoco.viewer.launch_passive(sim.model, sim.data)
        self.ghost = mujoco.MjData(sim.model)
        self.opt, self.pert = mujoco.MjvOption(), mujoco.MjvPerturb()

    def sync(self, ref: Optional[dict]):
        if not self.v.is_running():
            return False
        with self.v.lock():
            scn = self.v.user_scn
            scn.ngeom = 0
            if ref is not None:
                self.ghost.qpos[:3], self.ghost.qpos[3:7] = ref["root_pos"], ref["root_quat"]
                self.ghost.qpos[7:] = ref["joint_pos"]
                mujoco.mj_kinematics(self.sim.model, self.ghost)
                mujoco.mjv_addGeoms(self.sim.model, self.ghost, self.opt, self.pert, mujoco.mjtCatBit.mjCAT_DYNAMIC,
                                    scn)
                for i in range(scn.ngeom):
                    scn.geoms[i].rgba[:] = (0.3, 0.7, 1.0, 0.3)
        self.v.sync()
        return True


# ======================================================================================================
# MAIN LOOP: real-time priority, the stale-/lowstate watchdog, outputs
# ======================================================================================================
def middleware_priority(priority: int):
    """nice -10 (where permitted) for the calling thread and the threads it starts next: the DDS and ROS executor
    threads get ~10x the CPU share of a normal process under load, without real-time priority."""
    if priority > 0:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, -10)
        except (AttributeError, OSError):
            pass


def realtime_priority(priority: int, who: str) -> str:
    """SCHED_FIFO for the calling thread and the threads it starts later (Linux, root or CAP_SYS_NICE / rtprio
    limit); else nice -10; else nothing, with a warning. Called after the DDS and ROS executor threads exist: they
    stay at nice -10 (a middleware thread spinning at SCHED_FIFO starved both processes for seconds in a test).
    Returns what was set."""
    if priority <= 0:
        return "normal (--rt-priority 0)"
    sys.setswitchinterval(0.001)  # a thread waiting for the GIL (the watchdog) gets it within 1 ms, not 5
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
        return f"SCHED_FIFO {min(priority, 99)}"
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        got = "nice -10"
    except (AttributeError, OSError):
        got = "normal"
    print(f"[{who}] warning: SCHED_FIFO not permitted (run as root, or allow rtprio in /etc/security/limits.conf); "
          f"{got} priority: a loaded CPU can delay the control loop and the stale-/lowstate stop", file=sys.stderr,
          flush=True)
    return got


class Watchdog:
    """The stale-/lowstate safety stop, in its own thread: sleeps until the latest good LowState is --stale-ms old
    (at most 5 ms at a time), then latches damping and sends it at once, whatever the control loop is doing (in the
    states that send kp > 0: approach, hold, policy, end). The loop holds `lock` while it reads the state, ticks and
    writes, so the two never interleave."""

    def __init__(self, args: Args, ctl: "Controller", robot, lock: threading.Lock):
        self.args, self.ctl, self.robot, self.lock = args, ctl, robot, lock
        self.stale_s = args.stale_ms / 1000.0
        self.stop = threading.Event()
        self.fired_at = None  # monotonic time of the stop it sent, and the age of the state then
        self.age = None
        self.thread = threading.Thread(target=self._run, name="yahmp-watchdog", daemon=True)

    def start(self):
        self.thread.start()
        return self

    def _run(self):
        ctl, robot, stale_s = self.ctl, self.robot, self.stale_s
        while not self.stop.is_set():
            if ctl.mode in ("wait", "damp_init", "damping"):  # nothing to stop: no command or damping already
                time.sleep(0.005)
                continue
            deadline = robot.last_state_time() + stale_s
            now = time.monotonic()
            if now < deadline:
                time.sleep(min(deadline - now, 0.005))
                continue
            with self.lock:
                if ctl.mode in ("wait", "damp_init", "damping") or \
                        time.monotonic() < robot.last_state_time() + stale_s:
                    continue  # the loop got there first, or a state just came
                now = time.monotonic()
                st = robot.read()
                self.age = now - (st["t"] if st is not None else -math.inf)
                ctl.fault(now, f"/lowstate stale ({self.age * 1000:.0f} ms, watchdog)")
                if st is not None:
                    robot.write(ctl.damping_cmd(st))
                self.fired_at = now


def check_output(path: str, what: str, flag: str) -> Path:
    """Stop now (before the robot moves) unless a file can be created beside `path`: a probe file in the nearest
    existing folder above it."""
    p = Path(path).absolute()
    if p.is_dir():
        raise SystemExit(f"error: {flag} {path}: is a folder; the {what} takes a file name")
    base = p.parent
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
    return p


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


def validate(args: Args):
    """The command line checked before the robot moves: every number in its range (a NaN bound would switch a safety
    check off without a word), the policy and scene files there, the logs writable; a one-line error naming the
    flag otherwise (tests/test_flags.py tries 0, a negative value, NaN, a huge value and bad paths on every flag)."""
    check_range(args, "threads", 1, os.cpu_count() or 1, "at most the cores")
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    for c in args.cpus:
        if c not in cpus:
            raise SystemExit(f"error: --cpus {c}: not a CPU this process may run on ({cpus})")
    for name in ("end_hold_s", "duration", "sim_duration", "pre_damping_s", "exit_damping_s", "limit_margin",
                 "bad_crc_limit"):
        check_range(args, name, 0)
    check_range(args, "blend_s", 0, 60.0, "a minute")
    check_range(args, "sim_band_release_s", -math.inf, why="negative: never")
    for name in ("approach_s", "wait_timeout_s"):
        check_range(args, name, 0, above=True)
    check_range(args, "damping_kd", 0, 20.0, "the profiles' kd are 0.2-6.3", above=True)
    check_range(args, "stale_ms", 0, 1000.0, "a bound of a second would not protect the robot", above=True)
    check_range(args, "max_tilt_deg", 0, 180.0, above=True)
    check_range(args, "rt_priority", 0, 99, "SCHED_FIFO priorities are 1-99; 0 = leave the scheduler alone")
    for name in ("ckpt", "onnx", "scene"):
        p = getattr(args, name)
        if p is not None and not Path(p).is_file():
            problem = "is a folder, not a file" if Path(p).is_dir() else "no such file"
            raise SystemExit(f"error: --{name} {p}: {problem}")
    if args.motion and not expand_library(args.motion):
        raise SystemExit(f"error: --motion {' '.join(args.motion)}: no .npz clip there")
    for name in ("log", "sim_log"):
        if getattr(args, name) is not None:
            check_output(getattr(args, name), name.replace("_", " "), f"--{name.replace('_', '-')}")


def save_npz(path: str, arrays: dict):
    """np.savez atomically (a temporary file in the same folder, fsync, os.replace); `.npz` added like np.savez."""
    p = Path(path if str(path).endswith(".npz") else f"{path}.npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except OSError as e:
        raise SystemExit(f"error: {p}: cannot write the log ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


class GcPauses:
    """Python's cyclic garbage collector in a control loop. The objects made at start-up (torch, mujoco, rclpy:
    about 190k) are frozen before the loop (gc.freeze): one full collection over them takes 80-110 ms on the 2-core
    machine, as long as the stale bound (--stale-ms), and it stops every Python thread of the process (a likely
    cause of a 118 ms stall of the loop seen once in the ROS test). The longest collection in the loop is kept for
    the summary (gc_max_ms)."""

    def start(self) -> "GcPauses":
        gc.collect()
        gc.freeze()
        self.max_s, self._t0 = 0.0, None
        gc.callbacks.append(self._on_gc)
        return self

    def _on_gc(self, phase: str, info: dict):
        if phase == "start":
            self._t0 = time.perf_counter()
        elif self._t0 is not None:
            self.max_s = max(self.max_s, time.perf_counter() - self._t0)

    def stop(self):
        gc.callbacks.remove(self._on_gc)
        gc.unfreeze()


def summarize(ctl: Controller, periods: list[float], overruns: int, ticks: int) -> dict:
    c = np.asarray(ctl.compute_s) * 1000
    p = np.asarray(periods) * 1000
    s = {"policy_steps": ctl.policy_steps, "ticks": ticks, "overruns": overruns}
    if len(c):
        s.update(compute_ms_mean=float(c.mean()), compute_ms_p50=float(np.percentile(c, 50)),
                 compute_ms_p99=float(np.percentile(c, 99)), compute_ms_max=float(c.max()),
                 compute_ms_std=float(c.std()))
    if len(p) > 1:
        s.update(period_ms_mean=float(p.mean()), period_ms_std=float(p.std()),
                 period_ms_max_dev=float(np.abs(p - CONTROL_DT * 1000).max()))
    return s


def main(args: Args, robot=None) -> dict:
    """Run the control loop; returns the timing summary (also printed). `robot` (tests) replaces the ROS robot:
    an object with read() -> state dict or None and write(cmd)."""
    validate(args)
    if args.cpus:
        os.sched_setaffinity(0, set(args.cpus))
    model = mujoco.MjModel.from_xml_path(args.scene)
    if not args.motion:
        raise SystemExit("error: give --motion (one or more clips)")
    clips = [load_clip(p, model) for p in expand_library(args.motion)]
    if not clips:
        raise SystemExit("error: --motion matched no clip")
    policy = Policy(args, model)
    player = ReferencePlayer(clips, loop=args.loop, blend_s=args.blend_s, end=args.end,
                             wrist_zero=args.wrist_ref == "zero", q_nom=policy.meta["default_joint_pos"])
    ctl = Controller(args, policy, player, model.jnt_range[1:].copy())
    print(f"[deploy] {policy.engine} policy, obs {policy.meta['obs_dim']}, residual={bool(policy.meta['residual'])}, "
          f"{len(clips)} clip(s){' looped' if args.loop else ''}, threads {args.threads}", flush=True)

    sim = viewer = None
    if args.viewer and not args.sim:
        raise SystemExit("error: --viewer shows the in-process simulation: it needs --sim")
    if args.sim:
        first = player.first_frame()
        sim = SimRobot(args.scene, args.sim_pd, first["root_pos"], first["root_quat"], DEFAULT_JOINT_POS,
                       band=args.sim_band)
        viewer = Viewer(sim) if args.viewer else None
    elif robot is None:
        middleware_priority(args.rt_priority)
        robot = RosRobot(args)  # its DDS and executor threads at nice -10; the loop and the watchdog:
        print(f"[deploy] priority: {realtime_priority(args.rt_priority, 'deploy')}", flush=True)
    loop_lock = threading.Lock()
    watchdog = Watchdog(args, ctl, robot, loop_lock).start() if hasattr(robot, "last_state_time") else None
    crc_limit = args.bad_crc_limit if hasattr(robot, "bad_crc_run") else 0

    def on_signal(signum, frame):
        if ctl.stop_request:  # second Ctrl-C: leave now
            raise KeyboardInterrupt
        ctl.stop_request = "Ctrl-C" if signum == signal.SIGINT else "SIGTERM"
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    if not args.autostart and sys.stdin is not None and sys.stdin.isatty():
        def keyboard():
            for _ in sys.stdin:
                ctl.keyboard_start.set()
        threading.Thread(target=keyboard, daemon=True).start()

    log = {k: [] for k in ["t", "state", "t_state", "q", "qd", "tau_est", "quat", "gyro", "target", "kp", "kd",
                           "ref_joint_pos", "ref_root_pos", "ref_root_quat", "action", "sent"]}
    periods, overruns, ticks, st = [], 0, 0, None
    paced = sim is None or args.realtime
    wall0 = time.monotonic()
    next_wall, prev_wall = wall0, None
    gc_pauses = GcPauses().start()
    try:
        while True:
            now_wall = time.monotonic()
            if prev_wall is not None:
                periods.append(now_wall - prev_wall)
            prev_wall = now_wall
            with loop_lock:  # the watchdog thread does not interleave with a tick
                if sim is not None:
                    now = ticks * CONTROL_DT
                    st = sim.low_state(now)
                else:
                    now = now_wall
                    st = robot.read()
                if crc_limit and robot.bad_crc_run >= crc_limit:
                    ctl.fault(now, f"{robot.bad_crc_run} /lowstate messages in a row with a wrong CRC")
                was_policy = ctl.mode in ("policy", "end")
                cmd = ctl.tick(st, now)
                if cmd is not None:
                    if sim is not None:
                        sim.apply_command(cmd)
                    else:
                        robot.write(cmd)
            if sim is not None and sim.band and ctl.mode == "policy":
                sim.release_band()
            # ---- log (50 Hz) ----
            if args.log:
                z = np.full(NUM_JOINTS, np.nan, np.float32)
                ref = ctl.last.get("ref") if was_policy or ctl.mode in ("policy", "end") else None
                log["t"].append(now); log["state"].append(STATES.index(ctl.mode))
                log["t_state"].append(st["t"] if st is not None else np.nan)
                for k, kk in (("q", "q"), ("qd", "dq"), ("tau_est", "tau_est")):
                    log[k].append(st[kk] if st is not None else z)
                log["quat"].append(st["quat"] if st is not None else np.full(4, np.nan))
                log["gyro"].append(st["gyro"] if st is not None else np.full(3, np.nan))
                for k in ("target", "kp", "kd"):
                    log[k].append(cmd[{"target": "q"}.get(k, k)] if cmd is not None else z)
                log["ref_joint_pos"].append(ref["joint_pos"] if ref is not None else z)
                log["ref_root_pos"].append(ref["root_pos"] if ref is not None else np.full(3, np.nan))
                log["ref_root_quat"].append(ref["root_quat"] if ref is not None else np.full(4, np.nan))
                log["action"].append(ctl.last["action"] if ref is not None else z)
                log["sent"].append(cmd is not None)
                ctl.last = {}
            ticks += 1
            if ctl.mode == "damping" and now - ctl.t_enter >= args.exit_damping_s - 1e-9:
                break
            # ---- advance: simulation or the wall clock ----
            if sim is not None:
                for _ in range(DECIMATION):
                    sim.physics_step()
                if viewer is not None and not viewer.sync(player.frame()):
                    ctl.stop_request = ctl.stop_request or "viewer closed"
            if paced:
                next_wall += CONTROL_DT
                delay = next_wall - time.monotonic()
                if delay <= 0:  # overrun: this tick took past the next one's start; stay on the grid
                    overruns += 1
                    if delay < -CONTROL_DT:  # more than a whole period late: skip the missed ticks
                        next_wall += int(-delay // CONTROL_DT) * CONTROL_DT
                elif sim is not None:
                    time.sleep(delay)
                else:  # robot: wait in 5 ms slices, and tick at once (-> damping) when /lowstate goes stale
                    # in the states whose tick then damps (the watchdog's); damp_init sends damping already and
                    # meets a gap at its regular tick: ticking at once there again and again spun this loop
                    # (SCHED_FIFO: it starved the DDS thread that brings the next state) and ran the grid ahead
                    watch = ctl.mode in ("approach", "hold", "policy", "end") and hasattr(robot, "last_state_time")
                    while (delay := next_wall - time.monotonic()) > 0:
                        stale_at = robot.last_state_time() + args.stale_ms / 1000.0 if watch else math.inf
                        if time.monotonic() > stale_at:
                            next_wall = time.monotonic()  # this early tick is the grid's new origin
                            break
                        time.sleep(min(delay, 0.005, max(stale_at - time.monotonic(), 0.0) + 1e-4))
    except KeyboardInterrupt:
        if robot is not None and st is not None:
            robot.write(ctl.damping_cmd(st))
    finally:
        gc_pauses.stop()
        if watchdog is not None:
            watchdog.stop.set()
            watchdog.thread.join(1.0)
        if robot is not None and hasattr(robot, "close"):
            robot.close()
    stats = summarize(ctl, periods if paced else [], overruns, ticks)
    stats["gc_max_ms"] = gc_pauses.max_s * 1000  # the longest garbage collection inside the loop
    if hasattr(robot, "n_bad_crc"):
        stats["bad_crc"] = robot.n_bad_crc  # /lowstate messages dropped for a wrong CRC
    if args.log:
        arrays = {k: np.asarray(v) for k, v in log.items()}
        save_npz(args.log, dict(arrays, events=json.dumps(ctl.events), stats=json.dumps(stats),
                                joint_names=np.array(JOINT_NAMES), states=np.array(STATES)))
    print("[deploy] " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()),
          flush=True)
    stats["exit_reason"] = ctl.reason
    stats["events"] = ctl.events
    return stats


SAFE_END_REASONS = ("end hold done", "--duration reached", "Ctrl-C", "SIGTERM", "viewer closed")

if __name__ == "__main__":
    torch.set_num_interop_threads(1)
    args = tyro.cli(Args)
    if args.sim_robot_node:
        validate(args)
        anchor = None
        if args.motion:
            m = mujoco.MjModel.from_xml_path(args.scene)
            c = load_clip(expand_library(args.motion)[0], m)
            anchor = {"root_pos": c["root_pos"][0], "root_quat": c["root_quat"][0]}
        run_sim_robot_node(args, anchor)
    else:
        stats = main(args)
        sys.exit(0 if stats["exit_reason"] in SAFE_END_REASONS else 3)
