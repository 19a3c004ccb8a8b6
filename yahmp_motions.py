"""yahmp_motions.py: motion data for YAHMP (convert, inspect, split, synthesize, view, render).

Every YAHMP script reads one clip format: an .npz per clip at 50 Hz, compatible with the mjlab / BeyondMimic
motion files (fps, joint_pos, joint_vel, body_pos_w, body_quat_w (w,x,y,z), body_lin_vel_w, body_ang_vel_w; all
robot bodies in MuJoCo order) plus joint_names, body_names and source. This script gets data into it.

    python yahmp_motions.py convert SRC... --out DIR     # GMR/TWIST2 pkl, LAFAN1 csv, mjlab npz, minimal npz
    python yahmp_motions.py info PATH                    # per-clip table and the problems to know about
    python yahmp_motions.py split PATH --test-fraction 0.25 --seed 0
    python yahmp_motions.py synth --out assets/motions   # regenerate the built-in library
    python yahmp_motions.py view CLIP | render CLIP --out clip.mp4
"""

# ======================================================================================================
# CONVERT / INFO / SPLIT / VIEW / RENDER
# ======================================================================================================
import glob as globlib
import multiprocessing
import os
import pickle
import re
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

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
import tyro  # noqa: E402

try:
    from tqdm import tqdm
except ImportError:  # the progress bar is optional

    def tqdm(iterable=None, **_):
        return iterable


ROOT = Path(__file__).resolve().parent
SCENE_XML = ROOT / "assets" / "scene.xml"
FPS = 50.0  # every YAHMP clip is at the policy rate (control dt 0.02 s)
JOINT_NAMES = [
    n + "_joint"
    for n in (
        "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
        "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
        "waist_yaw", "waist_roll", "waist_pitch",
        "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
        "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw",
        "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow",
        "right_wrist_roll", "right_wrist_pitch", "right_wrist_yaw",
    )
]  # fmt: skip
BODY_NAMES = [  # the 30 robot bodies in MuJoCo order (body ids 1..30), pelvis first
    "pelvis",
    "left_hip_pitch_link", "left_hip_roll_link", "left_hip_yaw_link", "left_knee_link",
    "left_ankle_pitch_link", "left_ankle_roll_link",
    "right_hip_pitch_link", "right_hip_roll_link", "right_hip_yaw_link", "right_knee_link",
    "right_ankle_pitch_link", "right_ankle_roll_link",
    "waist_yaw_link", "waist_roll_link", "torso_link",
    "left_shoulder_pitch_link", "left_shoulder_roll_link", "left_shoulder_yaw_link", "left_elbow_link",
    "left_wrist_roll_link", "left_wrist_pitch_link", "left_wrist_yaw_link",
    "right_shoulder_pitch_link", "right_shoulder_roll_link", "right_shoulder_yaw_link", "right_elbow_link",
    "right_wrist_roll_link", "right_wrist_pitch_link", "right_wrist_yaw_link",
]  # fmt: skip
CLIP_KEYS = ("fps", "joint_names", "body_names", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w",
             "body_lin_vel_w", "body_ang_vel_w", "source")  # fmt: skip
SOURCE_SUFFIXES = (".pkl", ".pickle", ".csv", ".npz")
# Glitch thresholds of the velocity scan of `info` and `convert --trim-glitches` (speeds between consecutive frames).
ROOT_JUMP_MPS = 6.0
JOINT_JUMP_RADPS = 30.0


class ClipError(Exception):
    """Bad input. The command line prints it as `error: <file>: <problem>` and exits with code 2."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = str(path), problem

    def __reduce__(self):  # picklable across worker processes
        return (ClipError, (self.path, self.problem))


_MODEL = None


def g1_model() -> mujoco.MjModel:
    """assets/scene.xml, loaded once per process; its joint and body order is checked against the constants."""
    global _MODEL
    if _MODEL is None:
        model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
        assert [model.joint(i).name for i in range(1, model.njnt)] == JOINT_NAMES, "joint order of the model"
        assert [model.body(i).name for i in range(1, model.nbody)] == BODY_NAMES, "body order of the model"
        _MODEL = model
    return _MODEL


def isaac_order(model: mujoco.MjModel) -> tuple[list[int], list[int]]:
    """Isaac Lab orders the kinematic tree breadth-first (children in file order), MuJoCo depth-first.
    Returns (joint_perm, body_perm): Isaac joint k is MuJoCo joint joint_perm[k] (0..28), Isaac body k is MuJoCo
    robot body body_perm[k] (0..29, pelvis 0). Gives the BeyondMimic G1 order left_hip_pitch, right_hip_pitch,
    waist_yaw, left_hip_roll, ..."""
    children = defaultdict(list)
    for b in range(2, model.nbody):
        children[int(model.body_parentid[b])].append(b)
    order, queue = [], [1]
    while queue:
        b = queue.pop(0)
        order.append(b)
        queue += children[b]
    return [int(model.body_jntadr[b]) - 1 for b in order[1:]], [b - 1 for b in order]


# ------------------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z), batched over leading axes
# ------------------------------------------------------------------------------------------------------
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)  # fmt: skip


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi]) of unit quaternions."""
    q = np.where(q[..., :1] < 0, -q, q)
    v, w = q[..., 1:], q[..., 0]
    s = np.linalg.norm(v, axis=-1)
    scale = np.where(s > 1e-9, 2.0 * np.arctan2(s, w) / np.maximum(s, 1e-12), 2.0 / np.maximum(w, 1e-12))
    return v * scale[..., None]


def quat_slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation q0 -> q1 (shortest arc) by fraction a; (N,4), (N,4), (N,) -> (N,4)."""
    d = np.sum(q0 * q1, axis=-1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    theta = np.arccos(np.clip(np.abs(d), 0.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-6
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------------------------
# Readers: every source format becomes a "raw" clip at its own frame rate:
#   {fps, root_pos (T,3), root_quat (T,4) w,x,y,z unit, joint_pos (T,29) MuJoCo order, source (provenance),
#    path (the file read), quat_norm_err (max |norm - 1| of the stored root quaternions)}
# ------------------------------------------------------------------------------------------------------
class _SafeUnpickler(pickle.Unpickler):
    """GMR/TWIST2 pickles are dicts of numpy arrays and lists: allow exactly that, never code."""

    NUMPY = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}
    BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "float", "int", "str", "bytes", "bytearray", "complex",
                "OrderedDict", "slice", "range"}  # fmt: skip

    def find_class(self, module, name):
        if (module.split(".")[0] == "numpy" and name in self.NUMPY) or (
            module in ("builtins", "collections", "copy_reg", "__builtin__") and name in self.BUILTINS
        ):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (only numpy arrays and plain containers)")


def _numeric(path, d: dict, key: str) -> np.ndarray:
    try:
        return np.asarray(d[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ClipError(path, f"'{key}' is not numeric ({e})") from None


def _columns(path, a: np.ndarray, key: str, n: int, what: str) -> np.ndarray:
    if a.ndim == 2 and a.shape[1] != n:
        hint = f": a {a.shape[1]}-DoF robot? only the G1 29-DoF model is supported" if n == 29 else ""
        raise ClipError(path, f"{key} have {a.shape[1]} values per frame, expected {n} ({what}){hint}")
    if a.ndim != 2:
        raise ClipError(path, f"{key} have shape {a.shape}, expected (frames, {n}) ({what})")
    return a


def make_raw(path, fps, root_pos, root_quat, joint_pos, source: str) -> dict:
    """Check and normalise a clip given as arrays (root_quat w,x,y,z; joints in MuJoCo order)."""
    fps = np.asarray(fps, dtype=np.float64).reshape(-1)
    if fps.size != 1 or not np.isfinite(fps[0]) or fps[0] <= 0:
        raise ClipError(path, f"bad frame rate fps={fps.tolist()}")
    root_pos = _columns(path, np.asarray(root_pos, dtype=np.float64), "root position", 3, "x, y, z")
    root_quat = _columns(path, np.asarray(root_quat, dtype=np.float64), "root quaternion", 4, "w, x, y, z")
    joint_pos = _columns(path, np.asarray(joint_pos, dtype=np.float64), "joint positions", 29, "joint angles")
    lengths = {len(root_pos), len(root_quat), len(joint_pos)}
    if len(lengths) != 1:
        raise ClipError(path, f"root position, root quaternion and joints have different frame counts {sorted(lengths)}")
    if len(root_pos) == 0:
        raise ClipError(path, "zero-length clip (no frames)")
    for name, a in (("root position", root_pos), ("root quaternion", root_quat), ("joint positions", joint_pos)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ClipError(path, f"NaN or inf in {name} ({bad.sum()} frame(s), first at frame {np.argmax(bad)})")
    norm = np.linalg.norm(root_quat, axis=1)
    if (norm < 1e-6).any():
        raise ClipError(path, f"zero root quaternion at frame {np.argmax(norm < 1e-6)}")
    root_quat = root_quat / norm[:, None]
    # one hemisphere (q and -q are the same rotation): interpolation and differences then take the short way
    flip = np.cumsum(np.r_[False, np.sum(root_quat[1:] * root_quat[:-1], axis=1) < 0]) % 2 == 1
    root_quat[flip] *= -1
    return {"fps": float(fps[0]), "root_pos": root_pos, "root_quat": root_quat, "joint_pos": joint_pos,
            "source": str(source), "path": str(path), "quat_norm_err": float(np.abs(norm - 1.0).max())}  # fmt: skip


def read_gmr_pickle(path: Path) -> dict:
    """GMR / TWIST2 pickle: dict with fps, root_pos (T,3), root_rot (T,4) x,y,z,w, dof_pos (T,29); other keys
    (local_body_pos, link_body_list) are ignored."""
    try:
        with open(path, "rb") as f:
            d = _SafeUnpickler(f).load()
    except Exception as e:
        raise ClipError(path, f"unreadable pickle ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict):
        raise ClipError(path, f"the pickle holds a {type(d).__name__}, expected a dict (GMR format)")
    if not {"fps", "root_pos", "root_rot", "dof_pos"} <= set(d):
        raise ClipError(path, f"unknown keys {sorted(map(str, d))}: a GMR/TWIST2 pickle has fps, root_pos, "
                              "root_rot (x,y,z,w), dof_pos")  # fmt: skip
    root_rot = _columns(path, _numeric(path, d, "root_rot"), "root_rot", 4, "x, y, z, w")
    return make_raw(path, _numeric(path, d, "fps"), _numeric(path, d, "root_pos"), root_rot[:, [3, 0, 1, 2]],
                    _numeric(path, d, "dof_pos"), str(path))  # fmt: skip


def read_lafan_csv(path: Path, fps: Optional[float]) -> dict:
    """Unitree LAFAN1-style CSV: no header, 36 columns (root x,y,z, quaternion x,y,z,w, 29 joints); the frame
    rate is not in the file: 30 Hz (LAFAN1) unless given (g1-moves CSVs are 60 Hz)."""
    try:
        with open(path) as f:
            first = f.readline()
        header = 1 if re.search(r"[a-df-zA-DF-Z]", first) else 0  # tolerate a header row of names
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below
            a = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2, skiprows=header)
    except Exception as e:
        raise ClipError(path, f"unreadable CSV ({type(e).__name__}: {str(e)[:200]})") from None
    if a.size == 0:
        raise ClipError(path, "zero-length clip (no frames)")
    if a.shape[1] != 36:
        raise ClipError(path, f"{a.shape[1]} columns, expected 36 (root x,y,z, quaternion x,y,z,w, 29 joints)"
                              + (f"; {a.shape[1] - 7} joints: not the G1 29-DoF model?" if a.shape[1] > 7 else ""))  # fmt: skip
    return make_raw(path, 30.0 if fps is None else fps, a[:, :3], a[:, [6, 3, 4, 5]], a[:, 7:], str(path))


def read_npz(path: Path, isaac: bool = False) -> dict:
    """Motion npz files:
    - minimal: fps, root_pos, root_quat (w,x,y,z), dof_pos (MuJoCo order), source;
    - mjlab / BeyondMimic / YAHMP: fps, joint_pos (T,29), body_pos_w / body_quat_w (T,B,.) with the pelvis first
      (or named in body_names); joints re-mapped by joint_names where present, else MuJoCo order, or Isaac Lab
      order with `isaac=True`;
    - holosoma: joint_pos (T,36) = MuJoCo qpos (root pos, quat w,x,y,z, joints), joint_names."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:
        raise ClipError(path, f"unreadable npz ({type(e).__name__}: {e})") from None
    source = str(d["source"]) if "source" in d and d["source"].dtype.kind == "U" else str(path)
    if {"fps", "root_pos", "root_quat", "dof_pos"} <= set(d):
        return make_raw(path, _numeric(path, d, "fps"), _numeric(path, d, "root_pos"), _numeric(path, d, "root_quat"),
                        _numeric(path, d, "dof_pos"), source)  # fmt: skip
    if not {"fps", "joint_pos", "body_pos_w", "body_quat_w"} <= set(d):
        raise ClipError(path, f"unknown keys {sorted(d)}: expected a motion npz with fps, root_pos, root_quat, dof_pos "
                              "(minimal) or fps, joint_pos, body_pos_w, body_quat_w (mjlab / BeyondMimic)")  # fmt: skip
    joint_pos = _numeric(path, d, "joint_pos")
    if joint_pos.ndim == 2 and joint_pos.shape[1] == 36:  # holosoma: full qpos
        root_pos, root_quat, joint_pos = joint_pos[:, :3], joint_pos[:, 3:7], joint_pos[:, 7:]
    else:
        body_pos, body_quat = _numeric(path, d, "body_pos_w"), _numeric(path, d, "body_quat_w")
        if body_pos.ndim != 3 or body_pos.shape[2] != 3 or body_quat.ndim != 3 or body_quat.shape[2] != 4:
            raise ClipError(path, f"body_pos_w {body_pos.shape} / body_quat_w {body_quat.shape}: expected (T,B,3) / (T,B,4)")
        pelvis = 0
        if "body_names" in d:
            names = [str(n) for n in d["body_names"]]
            if "pelvis" not in names:
                raise ClipError(path, "body_names has no 'pelvis' (the root body)")
            pelvis = names.index("pelvis")
        root_pos, root_quat = body_pos[:, pelvis], body_quat[:, pelvis]
    joint_pos = _columns(path, joint_pos, "joint_pos", 29, "joint angles")
    if "joint_names" in d:
        names = [str(n) for n in d["joint_names"]]
        missing = [n for n in JOINT_NAMES if n not in names]
        if missing or len(names) != joint_pos.shape[1]:
            raise ClipError(path, f"joint_names do not match the G1 joints (missing {missing[:3]}, {len(names)} names)")
        joint_pos = joint_pos[:, [names.index(n) for n in JOINT_NAMES]]
    elif isaac:
        joint_perm, _ = isaac_order(g1_model())
        remapped = np.empty_like(joint_pos)
        remapped[:, joint_perm] = joint_pos
        joint_pos = remapped
    raw = make_raw(path, _numeric(path, d, "fps"), root_pos, root_quat, joint_pos, source)
    if "joint_names" not in d and "body_names" not in d and d["body_pos_w"].shape[1:] == (30, 3):
        _check_joint_order(path, raw, _numeric(path, d, "body_pos_w"), isaac)
    return raw


def _check_joint_order(path, raw: dict, body_pos: np.ndarray, isaac: bool):
    """Without names, the joint order is a guess: check it against the stored body positions (3 frames)."""
    frames = np.unique(np.linspace(0, len(body_pos) - 1, 3).astype(int))
    fk_pos, _ = forward_kinematics(raw["root_pos"][frames], raw["root_quat"][frames], raw["joint_pos"][frames])
    if isaac:
        fk_pos = fk_pos[:, isaac_order(g1_model())[1]]
    err = np.abs(fk_pos - body_pos[frames]).max()
    if err > 0.01:
        hint = "without --isaac-order" if isaac else "with --isaac-order (Isaac Lab joint order?)"
        raise ClipError(path, f"stored body positions differ from forward kinematics by {err:.3f} m in the "
                              f"{'Isaac Lab' if isaac else 'MuJoCo'} joint order; try {hint}")  # fmt: skip


def read_source(path, fps: Optional[float] = None, isaac: bool = False) -> dict:
    """Any supported source file -> raw clip (by extension, then by keys). `fps` applies to CSV files only."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ClipError(path, "no such file")
    if suffix in (".pkl", ".pickle"):
        return read_gmr_pickle(path)
    if suffix == ".csv":
        return read_lafan_csv(path, fps)
    if suffix == ".npz":
        return read_npz(path, isaac)
    raise ClipError(path, f"unknown file type '{suffix}' (expected .pkl, .csv or .npz)")


# ------------------------------------------------------------------------------------------------------
# Resampling (linear / slerp), forward kinematics, finite differences -> the YAHMP clip
# ------------------------------------------------------------------------------------------------------
def resample(raw: dict, fps_out: float = FPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Root position, root quaternion and joints at t_k = k / fps_out for every t_k inside the clip: linear for
    positions and joints, slerp for the rotation."""
    n_in, fps = len(raw["root_pos"]), raw["fps"]
    n_out = int(np.floor((n_in - 1) / fps * fps_out + 1e-6)) + 1
    s = np.arange(n_out) * (fps / fps_out)  # fractional source frame of each output frame
    s = np.where(np.abs(s - np.round(s)) < 1e-6, np.round(s), s)
    i0 = np.clip(np.floor(s).astype(int), 0, n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    a = np.clip(s - i0, 0.0, 1.0)

    def lerp(x):
        return x[i0] + a[:, None] * (x[i1] - x[i0])

    return lerp(raw["root_pos"]), quat_slerp(raw["root_quat"][i0], raw["root_quat"][i1], a), lerp(raw["joint_pos"])


_FOOT_GEOMS = None


def forward_kinematics(root_pos, root_quat, joint_pos, feet: bool = False):
    """MuJoCo forward kinematics of every frame on assets/scene.xml (mj_kinematics, ~200k frames/s).
    Returns body_pos_w (T,30,3), body_quat_w (T,30,4) w,x,y,z, and with feet=True also the height of the lowest
    point of each foot's collision capsules (T,2: left, right)."""
    global _FOOT_GEOMS
    model = g1_model()
    data = mujoco.MjData(model)
    T = len(root_pos)
    qpos = np.concatenate([root_pos, root_quat, joint_pos], axis=1)
    body_pos, body_quat = np.empty((T, 30, 3)), np.empty((T, 30, 4))
    if feet and _FOOT_GEOMS is None:
        _FOOT_GEOMS = [[g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(f"{side}_ankle_roll_link").id
                        and model.geom_contype[g] + model.geom_conaffinity[g] > 0] for side in ("left", "right")]  # fmt: skip
    foot_z = np.empty((T, 2))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        body_pos[t] = data.xpos[1:]
        body_quat[t] = data.xquat[1:]
        if feet:
            for k, geoms in enumerate(_FOOT_GEOMS):
                # capsule: centre z - |axis_z| * half length - radius (a sphere has half length 0 here)
                half = np.where(model.geom_type[geoms] == mujoco.mjtGeom.mjGEOM_CAPSULE, model.geom_size[geoms, 1], 0.0)
                z = data.geom_xpos[geoms, 2] - np.abs(data.geom_xmat[geoms, 8]) * half - model.geom_size[geoms, 0]
                foot_z[t, k] = z.min()
    return (body_pos, body_quat, foot_z) if feet else (body_pos, body_quat)


def finite_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """np.gradient along time: central differences, one-sided at the ends; zero for a single frame."""
    return np.gradient(x, dt, axis=0) if len(x) >= 2 else np.zeros_like(x)


def angular_velocity_w(q: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity from consecutive quaternions (T,...,4): w = log(q_{t+1} q_{t-1}^*) / (2 dt),
    one-sided at the ends (the same stencil as np.gradient)."""
    w = np.zeros(q.shape[:-1] + (3,))
    if len(q) < 2:
        return w
    w[0] = quat_to_rotvec(quat_mul(q[1], quat_conj(q[0]))) / dt
    w[-1] = quat_to_rotvec(quat_mul(q[-1], quat_conj(q[-2]))) / dt
    if len(q) > 2:
        w[1:-1] = quat_to_rotvec(quat_mul(q[2:], quat_conj(q[:-2]))) / (2 * dt)
    return w


def build_clip(raw: dict, fps_out: float = FPS) -> dict:
    """Raw clip -> YAHMP clip (FORMATS.md "Motion clip"): resampled to 50 Hz, FK on every frame, velocities by
    finite differences on the resampled frames."""
    root_pos, root_quat, joint_pos = resample(raw, fps_out)
    body_pos, body_quat = forward_kinematics(root_pos, root_quat, joint_pos)
    dt = 1.0 / fps_out
    f32 = np.float32
    return {
        "fps": np.float64(fps_out),
        "joint_names": np.array(JOINT_NAMES),
        "body_names": np.array(BODY_NAMES),
        "joint_pos": joint_pos.astype(f32),
        "joint_vel": finite_difference(joint_pos, dt).astype(f32),
        "body_pos_w": body_pos.astype(f32),
        "body_quat_w": body_quat.astype(f32),
        "body_lin_vel_w": finite_difference(body_pos, dt).astype(f32),
        "body_ang_vel_w": angular_velocity_w(body_quat, dt).astype(f32),
        "source": np.array(raw["source"]),
    }


def write_clip(path: Path, clip: dict, compress: bool = True):
    """Write atomically: a temporary file in the same folder, then os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **clip)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_clip(path) -> dict:
    """Read and check a YAHMP clip: all keys, joint/body names equal to the model's, fps 50, consistent shapes,
    finite values. Raises ClipError (printed as `error: <file>: <problem>`)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:
        raise ClipError(path, f"unreadable npz ({type(e).__name__}: {e})") from None
    missing = [k for k in CLIP_KEYS if k not in d]
    if missing:
        raise ClipError(path, f"not a YAHMP clip: missing {missing} (convert it with `yahmp_motions.py convert`)")
    if [str(n) for n in d["joint_names"]] != JOINT_NAMES:
        raise ClipError(path, "joint_names differ from the model's joint order")
    if [str(n) for n in d["body_names"]] != BODY_NAMES:
        raise ClipError(path, "body_names differ from the model's body order")
    fps = np.asarray(d["fps"]).reshape(-1)
    if fps.size != 1 or fps.dtype.kind not in "fiu" or float(fps[0]) != FPS:
        raise ClipError(path, f"fps is {fps.tolist()}, expected {FPS} (convert it again)")
    T = len(d["joint_pos"])
    shapes = {"joint_pos": (T, 29), "joint_vel": (T, 29), "body_pos_w": (T, 30, 3), "body_quat_w": (T, 30, 4),
              "body_lin_vel_w": (T, 30, 3), "body_ang_vel_w": (T, 30, 3)}  # fmt: skip
    for k, shape in shapes.items():
        if d[k].shape != shape:
            raise ClipError(path, f"'{k}' has shape {d[k].shape}, expected {shape}")
        if not np.isfinite(d[k]).all():
            raise ClipError(path, f"NaN or inf in '{k}'")
    if T < 2:
        raise ClipError(path, f"{T} frame(s): a clip needs at least 2 (one control step)")
    clip = {k: d[k].astype(np.float32) for k in shapes}
    norm = np.linalg.norm(clip["body_quat_w"].astype(np.float64), axis=-1)  # (T, 30): w, x, y, z
    if (norm < 1e-6).any():
        t, b = np.argwhere(norm < 1e-6)[0]
        raise ClipError(path, f"body_quat_w is zero at frame {t} ({BODY_NAMES[b]})")
    if np.abs(norm - 1.0).max() > 1e-4:
        t, b = np.unravel_index(np.argmax(np.abs(norm - 1.0)), norm.shape)
        print(f"warning: {path}: body_quat_w is not unit (norm {norm[t, b]:.4g} at frame {t}, {BODY_NAMES[b]}); "
              "normalised", file=sys.stderr)
        clip["body_quat_w"] = (clip["body_quat_w"] / norm[..., None]).astype(np.float32)
    clip.update(fps=FPS, joint_names=list(JOINT_NAMES), body_names=list(BODY_NAMES), source=str(d["source"]))
    return clip


def _has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def resolve_library(path) -> list[Path]:
    """A library: a .npz file, a directory (recursive *.npz, sorted), a .txt list file (one path per line, relative
    to the list file's folder, '#' comments; entries may themselves be folders or globs), or a glob."""
    path = Path(path)
    if _has_magic(str(path)) and not path.exists():
        clips = sorted(Path(p) for p in globlib.glob(str(path), recursive=True) if p.endswith(".npz"))
        if not clips:
            raise ClipError(path, "no .npz file matches this pattern")
        return clips
    if path.is_dir():
        clips = sorted(p for p in path.rglob("*.npz") if p.is_file())
        if not clips:
            raise ClipError(path, "no .npz clip in this folder")
        return clips
    if path.suffix == ".txt" and path.is_file():
        clips = []
        for line in path.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                entry = Path(line) if Path(line).is_absolute() else path.parent / line
                if not entry.exists() and not _has_magic(line):
                    raise ClipError(path, f"listed clip {line} does not exist")
                clips += resolve_library(entry)
        if not clips:
            raise ClipError(path, "the list file names no clip")
        return clips
    if path.is_file():
        return [path]
    raise ClipError(path, "no such file, folder or list file")


# ------------------------------------------------------------------------------------------------------
# Glitches and checks (info, convert --trim-glitches)
# ------------------------------------------------------------------------------------------------------
def jump_speeds(raw: dict) -> tuple[np.ndarray, np.ndarray]:
    """Speeds between frames t and t+1: root (T-1,) in m/s and joints (T-1,29) in rad/s."""
    fps = raw["fps"]
    return (np.linalg.norm(np.diff(raw["root_pos"], axis=0), axis=1) * fps,
            np.abs(np.diff(raw["joint_pos"], axis=0)) * fps)  # fmt: skip


def trim_glitches(raw: dict, window: int = 5) -> tuple[dict, Optional[str]]:
    """Drop leading/trailing glitch frames: a jump (root > 6 m/s or joint > 30 rad/s) between frames i and i+1
    within the first `window` frames drops frames 0..i; within the last `window`, frames i+1..T-1."""
    root_speed, joint_speed = jump_speeds(raw)
    bad = (root_speed > ROOT_JUMP_MPS) | (joint_speed.max(axis=1, initial=0.0) > JOINT_JUMP_RADPS)
    n = len(bad)
    lead = max([i + 1 for i in range(min(window, n)) if bad[i]], default=0)
    trail = max([n - i for i in range(max(n - window, 0), n) if bad[i]], default=0)
    if lead == 0 and trail == 0:
        return raw, None
    T = n + 1
    if lead + trail >= T:
        raise ClipError(raw["path"], "nothing left after --trim-glitches")

    def why(idx):
        idx = [i for i in idx if 0 <= i < n and bad[i]]
        return f"root {root_speed[idx].max():.0f} m/s, joints {joint_speed[idx].max():.0f} rad/s"

    out = dict(raw)
    for k in ("root_pos", "root_quat", "joint_pos"):
        out[k] = raw[k][lead : T - trail]
    parts = []
    if lead:
        parts.append(f"{lead} leading frame(s) ({why(range(lead))})")
    if trail:
        parts.append(f"{trail} trailing frame(s) ({why(range(n - trail, n))})")
    return out, "trimmed glitches: dropped " + " and ".join(parts)


def _frames(idx: np.ndarray, most: int = 8) -> str:
    s = ",".join(str(i) for i in idx[:most])
    return s + (f",... ({len(idx)} in all)" if len(idx) > most else "")


def clip_problems(raw: dict, limit_tol: float = 0.02, floor_tol: float = 0.02) -> tuple[dict, list[str]]:
    """Per-clip numbers (fps, frames, seconds, root height range, lowest foot point) and the problems a user
    must know about: non-unit quaternions, joint-limit violations, joint or root jumps, feet below the floor."""
    model = g1_model()
    T, fps = len(raw["root_pos"]), raw["fps"]
    _, _, foot_z = forward_kinematics(raw["root_pos"], raw["root_quat"], raw["joint_pos"], feet=True)
    z = raw["root_pos"][:, 2]
    stats = {"fps": fps, "frames": T, "seconds": T / fps, "root_z": (float(z.min()), float(z.max())),
             "foot_z": float(foot_z.min())}  # fmt: skip
    problems = []
    if T < 2:
        problems.append(f"{T} frame(s) ({(T - 1) / fps if T else 0:g} s): nothing to track; convert refuses it")
    if raw["quat_norm_err"] > 1e-3:
        problems.append(f"non-unit root quaternion (max |norm - 1| = {raw['quat_norm_err']:.3g}); normalised")
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    limited = model.jnt_limited[1:].astype(bool)
    excess = np.maximum(lo - raw["joint_pos"], raw["joint_pos"] - hi) * limited  # (T, 29), > 0 outside
    viol = excess > limit_tol
    if viol.any():
        t, j = np.unravel_index(np.argmax(excess), excess.shape)
        problems.append(f"joint-limit violation in {viol.any(axis=1).sum()} frame(s), worst {JOINT_NAMES[j]} "
                        f"by {excess[t, j]:.3f} rad at frame {t}")  # fmt: skip
    if T >= 2:
        root_speed, joint_speed = jump_speeds(raw)
        jj = np.flatnonzero(joint_speed.max(axis=1) > JOINT_JUMP_RADPS)
        if len(jj):
            t, j = np.unravel_index(np.argmax(joint_speed), joint_speed.shape)
            problems.append(f"{len(jj)} frame(s) with a joint jump >{JOINT_JUMP_RADPS:.0f} rad/s (max "
                            f"{joint_speed[t, j]:.0f}, {JOINT_NAMES[j]} at frame {t}; frames {_frames(jj)})")  # fmt: skip
        rj = np.flatnonzero(root_speed > ROOT_JUMP_MPS)
        if len(rj):
            problems.append(f"root jump >{ROOT_JUMP_MPS:.0f} m/s at frame(s) {_frames(rj)} (max "
                            f"{root_speed.max():.0f} m/s)")  # fmt: skip
    below = np.flatnonzero(foot_z.min(axis=1) < -floor_tol)
    if len(below):
        problems.append(f"feet below the floor by more than {floor_tol * 100:.0f} cm in {len(below)} frame(s) "
                        f"(lowest {foot_z.min():.3f} m at frame {np.argmin(foot_z.min(axis=1))})")  # fmt: skip
    return stats, problems


# ------------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------------
def check_writable(out: Path):
    """ClipError unless files can be created in the folder `out` (existing or to be made): a probe file in its
    nearest existing ancestor, before any work."""
    base = Path(out).absolute()
    while not base.exists():
        base = base.parent
    try:
        if not base.is_dir():
            raise NotADirectoryError(f"{base} is not a folder")
        fd, probe = tempfile.mkstemp(prefix=".yahmp-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ClipError(f"--out {out}", f"cannot write the output folder ({e.strerror or e})") from None


def find_sources(paths, exclude: Optional[Path] = None) -> list[tuple[Path, Path]]:
    """(source file, output path relative to the output folder) for files, folders (recursive) and globs.
    Output name = source stem, sub-folders of a source folder kept; where two sources give the same name
    (x.csv and x.npz side by side) both get their format as a suffix (x_csv.npz, x_npz.npz)."""
    exclude = exclude.resolve() if exclude is not None else None
    pairs = []
    for p in map(Path, paths):
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if (f.is_file() and f.suffix.lower() in SOURCE_SUFFIXES and not f.name.startswith(".")
                        and not (exclude and f.resolve().is_relative_to(exclude))):  # fmt: skip
                    pairs.append((f, f.relative_to(p).with_suffix(".npz")))
        elif p.is_file() and p.suffix == ".txt":  # a list file of clips
            pairs += find_sources(resolve_library(p), exclude)
        elif p.is_file():
            pairs.append((p, Path(p.stem + ".npz")))
        elif _has_magic(str(p)):
            matches = sorted(globlib.glob(str(p), recursive=True))
            if not matches:
                raise ClipError(p, "no file matches this pattern")
            pairs += find_sources(matches, exclude)
        else:
            raise ClipError(p, "no such file or folder")
    by_dst = defaultdict(list)
    for src, rel in pairs:
        by_dst[rel].append(src)
    out, seen = [], set()
    for rel, srcs in by_dst.items():
        for src in srcs:
            dst = rel if len(srcs) == 1 else rel.with_name(f"{rel.stem}_{src.suffix[1:].lower()}.npz")
            if dst in seen:
                raise ClipError(src, f"gives the same output name {dst} as another source; convert them separately")
            seen.add(dst)
            out.append((src, dst))
    return out


def _convert_one(job) -> tuple:
    """Worker: (src, dst, options) -> (src, dst, frames in, frames out, note, error)."""
    src, dst, opt = job
    try:
        raw = read_source(src, opt["fps"], opt["isaac"])
        n_in, note = len(raw["root_pos"]), None
        if opt["trim"]:
            raw, note = trim_glitches(raw, opt["trim_window"])
        clip = build_clip(raw)
        if len(clip["joint_pos"]) < 2:  # 0 s: no control step, every training/eval script refuses it
            raise ClipError(src, f"{n_in} source frame(s) give {len(clip['joint_pos'])} frame at {FPS:g} Hz; a clip "
                                 "needs at least 2 (one control step)")
        write_clip(dst, clip, opt["compress"])
        return str(src), str(dst), n_in, len(clip["joint_pos"]), note, None
    except ClipError as e:
        return str(src), str(dst), 0, 0, None, e.problem
    except OSError as e:  # the output (disk full, a folder turned read-only)
        return str(src), str(dst), 0, 0, None, f"cannot write {dst} ({e.strerror or e})"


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


def convert(srcs, out: Path, fps=None, isaac=False, trim=False, trim_window=5, workers=1, force=False,
            skip_bad=False, compress=False, progress=True) -> dict:  # fmt: skip
    """Convert source files/folders/globs into YAHMP clips under `out`. Returns counts and the bad clips."""
    out = Path(out)
    jobs = [(src, out / rel) for src, rel in find_sources(srcs, exclude=out)]
    if not jobs:
        raise ClipError(" ".join(map(str, srcs)) or "convert", "no source file (.pkl, .csv, .npz) given or found")
    todo = [(s, d) for s, d in jobs if force or not (d.exists() and d.stat().st_mtime >= s.stat().st_mtime)]
    check_writable(out)
    g1_model()  # loaded here (FK of the main process); each spawned worker loads its own copy
    opt = dict(fps=fps, isaac=isaac, trim=trim, trim_window=trim_window, compress=compress)
    workers = max(1, min(workers, len(todo)))
    print(f"{len(jobs)} source file(s): {len(jobs) - len(todo)} already converted, converting {len(todo)} "
          f"with {workers} worker(s) -> {out}", flush=True)  # fmt: skip
    report = {"converted": 0, "skipped": len(jobs) - len(todo), "bad": [], "frames_in": 0, "frames_out": 0,
              "seconds": 0.0}  # fmt: skip
    t0 = time.perf_counter()
    pool = spawn_pool(workers) if workers > 1 else None
    try:
        results = (pool.imap_unordered if pool else map)(_convert_one, [(s, d, opt) for s, d in todo])
        bar = tqdm(results, total=len(todo), desc="convert", unit="clip", disable=not progress or len(todo) < 2)
        for src, dst, n_in, n_out, note, error in bar:
            if error is not None:
                if not skip_bad:
                    raise ClipError(src, error)
                report["bad"].append((src, error))
                continue
            if note:
                (getattr(tqdm, "write", None) or print)(f"{src}: {note}", file=sys.stderr)
            report["converted"] += 1
            report["frames_in"] += n_in
            report["frames_out"] += n_out
    finally:
        if pool:
            pool.terminate()
    report["seconds"] = time.perf_counter() - t0
    rate = report["frames_in"] / max(report["seconds"], 1e-9)
    print(f"converted {report['converted']} clip(s): {report['frames_in']} source frames -> {report['frames_out']} "
          f"frames at 50 Hz ({report['frames_out'] / FPS:.1f} s) in {report['seconds']:.1f} s ({rate:.0f} source "
          f"frames/s)")  # fmt: skip
    if report["bad"]:
        print(f"skipped {len(report['bad'])} bad clip(s):")
        for src, error in report["bad"]:
            print(f"  {src}: {error}")
    return report


def info(paths, fps=None, isaac=False, skip_bad=False, limit_tol=0.02, floor_tol=0.02) -> list[dict]:
    """Print a table per clip and its problems; returns one dict per clip (path, stats, problems)."""
    rows, bad = [], []
    sources = find_sources(paths)
    if not sources:
        raise ClipError(" ".join(map(str, paths)) or "info", "no clip or source file (.pkl, .csv, .npz) given or found")
    for src, _ in sources:
        try:
            raw = read_source(src, fps, isaac)
        except ClipError as e:
            if not skip_bad:
                raise
            bad.append((src, e.problem))
            continue
        stats, problems = clip_problems(raw, limit_tol, floor_tol)
        rows.append({"path": str(src), **stats, "problems": problems})
    base = os.path.commonpath([os.path.dirname(os.path.abspath(r["path"])) for r in rows]) if rows else ""
    for r in rows:
        r["name"] = os.path.relpath(os.path.abspath(r["path"]), base)
    width = max([len(r["name"]) for r in rows] + [4])
    print(f"{'clip':<{width}}  {'fps':>7}  {'frames':>7}  {'seconds':>8}  {'root z [m]':>11}  {'foot z':>7}  problems")
    for r in rows:
        print(f"{r['name']:<{width}}  {r['fps']:>7.3f}  {r['frames']:>7d}  {r['seconds']:>8.1f}  "
              f"{r['root_z'][0]:>5.2f}-{r['root_z'][1]:<5.2f}  {r['foot_z']:>7.3f}  {len(r['problems']) or '-'}")  # fmt: skip
        for p in r["problems"]:
            print(f"    - {p}")
    print(f"{len(rows)} clip(s), {sum(r['seconds'] for r in rows):.1f} s, {sum(bool(r['problems']) for r in rows)} "
          "with problems")  # fmt: skip
    if bad:
        print(f"skipped {len(bad)} bad clip(s):")
        for src, error in bad:
            print(f"  {src}: {error}")
    return rows


def split(path, test_fraction: float, seed: int, out: Optional[Path] = None) -> tuple[list[Path], list[Path]]:
    """Reproducible train/test split of a library, written as out/train.txt and out/test.txt (list files)."""
    clips = resolve_library(path)
    if not 0.0 < test_fraction < 1.0:
        raise ClipError(path, f"--test-fraction must be in (0, 1), got {test_fraction}")
    if len(clips) < 2:
        raise ClipError(path, f"a split needs at least 2 clips, the library has {len(clips)}")
    n_test = min(max(int(round(test_fraction * len(clips))), 1), len(clips) - 1)
    perm = np.random.default_rng(seed).permutation(len(clips))
    test = sorted(clips[i] for i in perm[:n_test])
    train = sorted(clips[i] for i in perm[n_test:])
    path = Path(path)
    out = Path(out) if out is not None else (path if path.is_dir() else path.parent)
    check_writable(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, part in (("train", train), ("test", test)):
        lines = [f"# {name} clips of {path}: {len(part)} of {len(clips)}, test fraction {test_fraction}, seed {seed}"]
        lines += [os.path.relpath(c.resolve(), out.resolve()) for c in part]
        tmp = out / f".{name}.txt.tmp"
        tmp.write_text("\n".join(lines) + "\n")
        os.replace(tmp, out / f"{name}.txt")
    print(f"{len(train)} train / {len(test)} test clip(s) -> {out / 'train.txt'}, {out / 'test.txt'}")
    return train, test


def load_any(path, fps=None, isaac=False) -> dict:
    """A YAHMP clip as is, or any source file converted in memory (for view / render)."""
    try:
        return load_clip(path)
    except ClipError:
        return build_clip(read_source(path, fps, isaac))


def _set_pose(model, data, clip: dict, f: int):
    data.qpos[:3] = clip["body_pos_w"][f, 0]
    data.qpos[3:7] = clip["body_quat_w"][f, 0]
    data.qpos[7:] = clip["joint_pos"][f]
    mujoco.mj_forward(model, data)


def view(path, fps=None, isaac=False, speed=1.0, loop=True):
    """Kinematic playback in the MuJoCo viewer (needs a display)."""
    import mujoco.viewer

    clip = load_any(path, fps, isaac)
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ClipError(path, "the viewer needs a display (DISPLAY is not set); on a headless machine use `render`")
    model = g1_model()
    data = mujoco.MjData(model)
    T = len(clip["joint_pos"])
    print(f"{path}: {T} frames ({T / FPS:.1f} s); close the window to stop")
    with mujoco.viewer.launch_passive(model, data) as viewer:
        t0 = time.perf_counter()
        while viewer.is_running():
            f = int((time.perf_counter() - t0) * FPS * speed)
            if f >= T and not loop:
                break
            _set_pose(model, data, clip, f % T)
            viewer.sync()
            time.sleep(1.0 / FPS / 2)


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


def render(path, out: Path, fps=None, isaac=False, width=640, height=360, video_fps=50.0, distance=3.0,
           azimuth=135.0, elevation=-15.0, seconds=None, shadows=True) -> Path:  # fmt: skip
    """Offscreen rendering (mujoco.Renderer) with a camera following the pelvis; mp4 through imageio-ffmpeg when
    installed, else an animated GIF (PIL). Returns the written file. Where no GL context can be made, a ClipError
    that says what would help (gl_help)."""
    _offscreen_gl()  # GLFW needs a display: where mujoco was imported before choose_gl(), the offscreen backend
    clip = load_any(path, fps, isaac)
    model = g1_model()
    data = mujoco.MjData(model)
    T = len(clip["joint_pos"])
    stride = max(1, int(round(FPS / video_fps)))
    last = T if seconds is None else min(T, int(seconds * FPS))
    frames_idx = range(0, last, stride)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary)

        have_ffmpeg = True
    except ImportError:
        have_ffmpeg = False
    if out.suffix.lower() != ".gif" and not have_ffmpeg:
        out = out.with_suffix(".gif")
        print(f"imageio-ffmpeg is not installed: writing a GIF instead ({out})", file=sys.stderr)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance, camera.azimuth, camera.elevation = distance, azimuth, elevation
    images = []
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # noqa: BLE001 - no OpenGL here
        raise ClipError(path, f"offscreen rendering failed ({type(e).__name__}: {str(e).strip()[:200]}); "
                              f"{gl_help()}") from None  # fmt: skip
    with renderer:
        for f in tqdm(frames_idx, desc="render", unit="frame"):
            _set_pose(model, data, clip, f)
            camera.lookat[:] = [data.qpos[0], data.qpos[1], 0.75]
            renderer.update_scene(data, camera)
            if not shadows:  # the costly passes of a software renderer (~4x faster without)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
            images.append(renderer.render().copy())
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp{out.suffix}")
    try:
        if out.suffix.lower() == ".gif":
            from PIL import Image

            pil = [Image.fromarray(im) for im in images]
            pil[0].save(tmp, save_all=True, append_images=pil[1:], duration=int(1000 * stride / FPS), loop=0)
        else:
            imageio.mimwrite(tmp, images, fps=FPS / stride, codec="libx264", quality=7, macro_block_size=8,
                             format="FFMPEG")  # fmt: skip
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    print(f"wrote {out} ({len(images)} frames, {width}x{height})")
    return out



# ======================================================================================================
# SYNTH: the built-in library (entry point `synth_library(out_dir, ...)`)
# ======================================================================================================
# The built-in library is made from a plan per clip: pelvis height and roll/pitch/yaw, the two feet (ankle-roll
# link origin and yaw, flat on the floor in stance), a target for the horizontal centre of mass and joint-space
# patterns for the waist and arms. Whole-body inverse kinematics (damped least squares on mj_jacBody /
# mj_jacSubtreeCom, warm-started frame to frame) then finds pelvis x, y and the 12 leg joints so that both feet
# and the COM are where the plan wants them. Quasi-static motions keep the COM over the feet; gaits get their
# COM from a footstep plan through the linear inverted pendulum (the ZMP p = c - (h/g) c'' follows the stance
# foot; the COM is the exact two-point boundary-value solution of that equation).
_SYNTH_FPS = 50.0
_SYNTH_DT = 1.0 / _SYNTH_FPS
_SYNTH_SOURCE = "yahmp_motions.py synth (seed {seed})"
_SYNTH_SCENE = Path(__file__).resolve().parent / "assets" / "scene.xml"
_SYNTH_JOINTS = [
    "left_hip_pitch", "left_hip_roll", "left_hip_yaw", "left_knee", "left_ankle_pitch", "left_ankle_roll",
    "right_hip_pitch", "right_hip_roll", "right_hip_yaw", "right_knee", "right_ankle_pitch", "right_ankle_roll",
    "waist_yaw", "waist_roll", "waist_pitch", "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw",
    "left_elbow", "left_wrist_roll", "left_wrist_pitch", "left_wrist_yaw", "right_shoulder_pitch",
    "right_shoulder_roll", "right_shoulder_yaw", "right_elbow", "right_wrist_roll", "right_wrist_pitch",
    "right_wrist_yaw"]
_SJ = {n: i for i, n in enumerate(_SYNTH_JOINTS)}  # short joint name -> motor index
_SYNTH_Q_NOM = np.zeros(29)
for _n, _v in [("left_hip_pitch", -0.312), ("right_hip_pitch", -0.312), ("left_knee", 0.669), ("right_knee", 0.669),
               ("left_ankle_pitch", -0.363), ("right_ankle_pitch", -0.363), ("left_shoulder_pitch", 0.2),
               ("right_shoulder_pitch", 0.2), ("left_shoulder_roll", 0.2), ("right_shoulder_roll", -0.2),
               ("left_elbow", 0.6), ("right_elbow", 0.6)]:
    _SYNTH_Q_NOM[_SJ[_n]] = _v  # default pose q_nom (FORMATS.md "Joint order")
del _n, _v
_SOLE_Z = 0.035      # ankle_roll_link origin above the sole (foot capsules at z = -0.025, radius 0.01)
_FOOT_CENTER = 0.039  # sole centre ahead of the ankle_roll_link origin (capsules span x -0.064 .. 0.142)
_FOOT_Y = 0.1185     # nominal lateral position of each ankle (default pose)
_PELVIS_Z = 0.7567   # default pose with flat feet on the floor
_GRAVITY = 9.81


def _qmul(a, b):
    """Hamilton product of (..., 4) quaternions w,x,y,z."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _quat_rpy(roll, pitch, yaw):
    """q = qz(yaw) qy(pitch) qx(roll), arrays broadcast, (..., 4)."""
    roll, pitch, yaw = np.broadcast_arrays(roll, pitch, yaw)
    z = np.zeros_like(roll)
    qx = np.stack([np.cos(roll / 2), np.sin(roll / 2), z, z], -1)
    qy = np.stack([np.cos(pitch / 2), z, np.sin(pitch / 2), z], -1)
    qz = np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], -1)
    return _qmul(qz, _qmul(qy, qx))


def _quat_to_rotvec(q):
    """(..., 4) unit quaternions -> (..., 3) rotation vectors (shortest way)."""
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-9, angle / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * scale


def _smoothstep(s):
    """Minimum-jerk 0 -> 1 ramp (zero velocity and acceleration at both ends), clipped outside [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


def _keys(t, times, values):
    """Minimum-jerk interpolation through key values (K,) or (K, D) at key times (K,); held outside."""
    values = np.asarray(values, float)
    out = np.repeat(values[:1], len(t), axis=0).astype(float)
    for k in range(1, len(times)):
        s = _smoothstep((t - times[k - 1]) / max(times[k] - times[k - 1], 1e-9))
        delta = values[k] - values[k - 1]
        out = out + (np.multiply.outer(s, delta) if values.ndim > 1 else s * delta)
    return out


def _envelope(t, t0, t1, ramp=1.0):
    """1 inside [t0 + ramp, t1 - ramp], smoothly 0 outside [t0, t1]."""
    return _smoothstep((t - t0) / ramp) * _smoothstep((t1 - t) / ramp)


class _Plan:
    """What the IK must realise at each of T frames (world frame, metres, radians)."""

    def __init__(self, duration: float):
        self.t = np.arange(int(round(duration * _SYNTH_FPS))) * _SYNTH_DT
        T = len(self.t)
        self.pelvis_z = np.full(T, _PELVIS_Z)
        self.pelvis_rpy = np.zeros((T, 3))
        self.joints = np.tile(_SYNTH_Q_NOM, (T, 1))  # waist and arm columns are used as given; legs are solved
        self.feet_pos = np.zeros((T, 2, 3))  # ankle_roll_link origins, left then right
        self.feet_pos[:, 0] = [0.0, _FOOT_Y, _SOLE_Z]
        self.feet_pos[:, 1] = [0.0, -_FOOT_Y, _SOLE_Z]
        self.feet_yaw = np.zeros((T, 2))
        self.feet_pitch = np.zeros((T, 2))  # toe down > 0 (swing feet only)
        self.com_xy = None  # (T, 2); None: the middle of the two sole centres

    def sole_centers(self):
        c, s = np.cos(self.feet_yaw), np.sin(self.feet_yaw)
        return self.feet_pos[..., :2] + _FOOT_CENTER * np.stack([c, s], -1)

    def set(self, name, values):
        self.joints[:, _SJ[name]] = values

    def add(self, name, values):
        self.joints[:, _SJ[name]] += values


class _Rig:
    """The G1 model and the index sets the IK needs."""

    def __init__(self):
        self.model = mujoco.MjModel.from_xml_path(str(_SYNTH_SCENE))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.foot_ids = [m.body("left_ankle_roll_link").id, m.body("right_ankle_roll_link").id]
        self.cols = np.array([0, 1] + list(range(6, 18)))  # pelvis x, y and the 12 leg dofs
        self.lo, self.hi = m.jnt_range[1:, 0].copy(), m.jnt_range[1:, 1].copy()
        self.jacp = np.zeros((3, m.nv))
        self.jacr = np.zeros((3, m.nv))
        self.jcom = np.zeros((3, m.nv))

    def solve(self, qpos, pelvis_z, pelvis_quat, joints, feet_pos, feet_quat, com_xy, iters=40, tol=1e-6):
        """Damped least squares for pelvis x, y and the leg joints; returns qpos and the final task error."""
        m, d = self.model, self.data
        qpos = qpos.copy()
        qpos[2], qpos[3:7] = pelvis_z, pelvis_quat
        qpos[19:36] = joints[12:]
        err_norm = np.inf
        for _ in range(iters):
            d.qpos[:] = qpos
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            rows, errs = [], []
            for k, b in enumerate(self.foot_ids):
                mujoco.mj_jacBody(m, d, self.jacp, self.jacr, b)
                rows += [self.jacp.copy(), self.jacr.copy()]
                errs += [feet_pos[k] - d.xpos[b], _quat_to_rotvec(_qmul(feet_quat[k], d.xquat[b] * [1, -1, -1, -1]))]
            mujoco.mj_jacSubtreeCom(m, d, self.jcom, 1)
            rows.append(self.jcom[:2].copy())
            errs.append(com_xy - d.subtree_com[1, :2])
            J = np.concatenate(rows)[:, self.cols]
            e = np.concatenate(errs)
            err_norm = np.abs(e).max()
            if err_norm < tol:
                break
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(len(e)), e)
            dq *= min(1.0, 0.2 / np.abs(dq).max())  # trust region: no jumps to another IK branch
            qpos[:2] += dq[:2]
            qpos[7:19] = np.clip(qpos[7:19] + dq[2:], self.lo[:12], self.hi[:12])
        return qpos, err_norm

    def fk(self, qpos):
        """Body poses (T, 30, 3), (T, 30, 4) and the whole-body COM (T, 3) for qpos (T, 36)."""
        m, d = self.model, self.data
        T = len(qpos)
        pos, quat, com = np.zeros((T, m.nbody - 1, 3)), np.zeros((T, m.nbody - 1, 4)), np.zeros((T, 3))
        for i in range(T):
            d.qpos[:] = qpos[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            pos[i], quat[i], com[i] = d.xpos[1:], d.xquat[1:], d.subtree_com[1]
        return pos, quat, com


def _lipm_com(zmp, height):
    """COM (T,) whose cart-table ZMP c - (h/g) c'' equals zmp (T,) (c'' by central differences), with c = zmp
    at both ends: the two-point boundary-value problem of the linear inverted pendulum, one tridiagonal solve."""
    T = len(zmp)
    k = height / _GRAVITY / _SYNTH_DT ** 2
    A = np.zeros((T, T))
    A[0, 0] = A[-1, -1] = 1.0  # c = zmp at the ends (at rest there: the plan starts and ends standing)
    i = np.arange(1, T - 1)
    A[i, i - 1], A[i, i], A[i, i + 1] = -k, 1 + 2 * k, -k
    return np.linalg.solve(A, zmp)


# ----------------------------------------------------------------------------------------------------------
# Quasi-static motions: both feet stay put, the COM stays over the feet, the waist and arms move.
# ----------------------------------------------------------------------------------------------------------
def _sway(t, rng, amp, periods=(7.0, 11.0, 17.0)):
    """Smooth pseudo-random sway: a sum of slow sines with random phases (zero mean)."""
    out = np.zeros_like(t)
    for p in periods:
        out += np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi)) / len(periods)
    return amp * out


def _mid_com(plan, dx=0.0, dy=0.0):
    c = plan.sole_centers().mean(1)
    return c + np.stack(np.broadcast_arrays(dx, dy), -1)


def _m_stand_sway(rng, duration=14.0, amp=0.02):
    p = _Plan(duration)
    t = p.t
    env = _envelope(t, 0, duration, 1.5)
    p.com_xy = _mid_com(p, env * _sway(t, rng, amp * 0.8), env * _sway(t, rng, amp))
    p.pelvis_z = _PELVIS_Z - 0.01 + env * _sway(t, rng, 0.008, (5.0, 9.0))
    p.pelvis_rpy[:, 2] = env * _sway(t, rng, 0.05)
    p.add("waist_yaw", env * _sway(t, rng, 0.1))
    for side in ("left", "right"):
        p.add(f"{side}_shoulder_pitch", env * _sway(t, rng, 0.15))
        p.add(f"{side}_elbow", env * _sway(t, rng, 0.15))
    return p


def _m_squat(rng, depth, period, reps, arms_forward=True):
    duration = 2.0 + period * reps
    p = _Plan(duration)
    t = p.t
    phase = np.clip((t - 1.0) / period, 0, reps)
    s = 0.5 - 0.5 * np.cos(2 * np.pi * phase)  # 0 standing, 1 at the bottom
    p.pelvis_z = _PELVIS_Z - depth * s
    p.pelvis_rpy[:, 1] = 0.35 * s * depth / 0.25  # lean forward as the hips go back
    p.add("waist_pitch", 0.1 * s)
    if arms_forward:
        for side in ("left", "right"):
            p.add(f"{side}_shoulder_pitch", -1.3 * s)
            p.add(f"{side}_elbow", -0.4 * s)
    p.com_xy = _mid_com(p, 0.0)
    return p


def _m_crouch_hold(rng):
    p = _Plan(10.0)
    t = p.t
    s = _keys(t, [1, 2.8, 5, 6.5, 7.8, 9.2], [0, 1, 1, 0.5, 0.5, 0])
    p.pelvis_z = _PELVIS_Z - 0.27 * s
    p.pelvis_rpy[:, 1] = 0.4 * s
    p.add("waist_pitch", 0.15 * s)
    for side, sg in (("left", 1), ("right", -1)):
        p.add(f"{side}_shoulder_pitch", -0.8 * s)
        p.add(f"{side}_shoulder_roll", sg * 0.2 * s)
    p.com_xy = _mid_com(p)
    return p


def _arm_keys(p, side, times, keys):
    """keys: list of dicts {joint suffix: absolute value or None for nominal} applied to one arm."""
    for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw"):
        name = f"{side}_{j}"
        vals = [k.get(j, _SYNTH_Q_NOM[_SJ[name]]) for k in keys]
        p.set(name, _keys(p.t, times, vals))


def _mirror(key):
    """Right-arm version of a left-arm key (roll and yaw change sign)."""
    return {j: (-v if j in ("shoulder_roll", "shoulder_yaw", "wrist_roll", "wrist_yaw") else v) for j, v in key.items()}


def _m_reach(rng, kind):
    n = {}
    fwd = dict(shoulder_pitch=-1.45, shoulder_roll=0.1, elbow=0.1)
    up = dict(shoulder_pitch=-2.8, shoulder_roll=0.2, elbow=0.1)
    side = dict(shoulder_pitch=0.0, shoulder_roll=1.5, elbow=0.1, shoulder_yaw=0.3)
    low = dict(shoulder_pitch=-0.5, shoulder_roll=0.15, elbow=0.2)
    cross = dict(shoulder_pitch=-1.3, shoulder_roll=-0.3, shoulder_yaw=-0.4, elbow=0.5)
    if kind == "forward":
        seq = [(n, n), (fwd, n), (n, n), (n, fwd), (n, n), (fwd, fwd), (fwd, fwd), (n, n)]
        lean = [0, 0.1, 0, 0.1, 0, 0.2, 0.2, 0]
    elif kind == "up":
        seq = [(n, n), (up, n), (n, n), (n, up), (n, n), (up, up), (up, up), (n, n)]
        lean = [0, -0.05, 0, -0.05, 0, -0.1, -0.1, 0]
    elif kind == "side":
        seq = [(n, n), (side, n), (n, n), (n, side), (n, n), (side, side), (side, side), (n, n)]
        lean = [0] * 8
    elif kind == "low":
        seq = [(n, n), (low, low), (low, low), (n, n), (cross, n), (n, n), (n, cross), (n, n)]
        lean = [0, 0.7, 0.7, 0, 0.15, 0, 0.15, 0]
    times = 1.0 + 1.1 * np.arange(len(seq))
    p = _Plan(times[-1] + 1.0)
    _arm_keys(p, "left", times, [a for a, _ in seq])
    _arm_keys(p, "right", times, [_mirror(b) for _, b in seq])
    lean = _keys(p.t, times, lean)
    p.pelvis_rpy[:, 1] = 0.6 * lean
    p.add("waist_pitch", 0.5 * lean)
    p.pelvis_z = _PELVIS_Z - 0.12 * lean
    if kind == "side":  # lean away from the reaching arm
        roll = _keys(p.t, times, [0, -0.15, 0, 0.15, 0, 0, 0, 0])
        p.add("waist_roll", roll)
    p.com_xy = _mid_com(p)
    return p


def _m_wave(rng, side):
    p = _Plan(8.0)
    t = p.t
    up = _envelope(t, 0.8, 7.4, 1.2)
    sg = 1 if side == "left" else -1
    p.set(f"{side}_shoulder_pitch", _SYNTH_Q_NOM[_SJ[f"{side}_shoulder_pitch"]] * (1 - up) - 1.2 * up)
    p.set(f"{side}_shoulder_roll", _SYNTH_Q_NOM[_SJ[f"{side}_shoulder_roll"]] * (1 - up) + sg * 1.2 * up)
    wave = _envelope(t, 1.8, 6.4, 0.8) * np.sin(2 * np.pi * 1.4 * (t - 2.0))
    p.set(f"{side}_elbow", 0.6 * (1 - up) + 1.2 * up + 0.45 * wave)
    p.add(f"{side}_shoulder_yaw", sg * 0.25 * wave)
    p.add(f"{side}_wrist_roll", sg * 0.4 * up)
    p.add("waist_roll", -sg * 0.06 * up)
    p.com_xy = _mid_com(p)
    return p


def _m_arm_circles(rng):
    p = _Plan(10.0)
    t = p.t
    env = _envelope(t, 0.8, 9.2, 1.5)
    direction = np.where(t < 5.0, 1.0, -1.0) * _smoothstep(np.abs(t - 5.0) / 0.8)
    ang = 2 * np.pi * 0.5 * t
    for side, sg in (("left", 1), ("right", -1)):
        p.add(f"{side}_shoulder_roll", sg * env * (0.9 + 0.4 * np.cos(ang)))
        p.add(f"{side}_shoulder_pitch", env * (-0.2 + 0.5 * np.sin(ang) * direction))
        p.add(f"{side}_elbow", -0.4 * env)
    p.com_xy = _mid_com(p)
    return p


def _m_torso_twist(rng):
    p = _Plan(10.0)
    t = p.t
    env = _envelope(t, 0.8, 9.2, 1.5)
    yaw = env * np.sin(2 * np.pi * (t - 1.0) / 3.3)
    p.add("waist_yaw", 0.9 * yaw)
    p.pelvis_rpy[:, 2] = 0.15 * yaw
    for side, sg in (("left", 1), ("right", -1)):
        p.add(f"{side}_shoulder_roll", sg * 0.3 * env)
        p.add(f"{side}_shoulder_pitch", -0.3 * sg * yaw)
        p.add(f"{side}_elbow", 0.5 * env)
    p.com_xy = _mid_com(p)
    return p


def _m_torso_bend(rng):
    p = _Plan(12.0)
    t = p.t
    fwd = _keys(t, [1, 2.5, 3.3, 4.6], [0, 1, 1, 0])
    back = _keys(t, [4.6, 5.7, 6.2, 7.2], [0, 1, 1, 0])
    side = _keys(t, [7.2, 8.3, 8.8, 9.9, 10.4, 11.2], [0, 1, 1, -1, -1, 0])
    p.pelvis_rpy[:, 1] = 0.4 * fwd - 0.08 * back
    p.add("waist_pitch", 0.5 * fwd - 0.3 * back)
    p.add("waist_roll", 0.4 * side)
    p.pelvis_z = _PELVIS_Z - 0.08 * fwd
    for s, sg in (("left", 1), ("right", -1)):
        p.add(f"{s}_shoulder_pitch", -0.8 * fwd)
        p.add(f"{s}_shoulder_roll", -0.1 * sg * side)
    p.com_xy = _mid_com(p)
    return p


def _m_weight_shift(rng, axis):
    p = _Plan(11.0)
    t = p.t
    if axis == "lateral":
        # COM from the middle over each sole centre in turn (holding there), and back.
        s = _keys(t, [1, 2.2, 3.2, 4.6, 5.6, 6.8, 8, 9.2, 10.2], [0, 0.9, 0.9, -0.9, -0.9, 0.5, -0.5, 0, 0])
        c = p.sole_centers()
        p.com_xy = _mid_com(p, 0.0, s * (c[:, 0, 1] - c[:, 1, 1]) / 2)
        p.pelvis_rpy[:, 0] = -0.06 * s
        p.add("waist_roll", 0.08 * s)
        p.pelvis_z = _PELVIS_Z - 0.02 * np.abs(s)
    else:
        s = _keys(t, [1, 2.2, 3.2, 4.8, 5.8, 7.3, 8.6, 10], [0, 1, 1, -1, -1, 0.6, -0.6, 0])
        p.com_xy = _mid_com(p, 0.05 * s)
        p.pelvis_rpy[:, 1] = 0.05 * s
        for side in ("left", "right"):
            p.add(f"{side}_shoulder_pitch", -0.4 * s)
    return p


# ----------------------------------------------------------------------------------------------------------
# Gaits: a footstep plan (from a velocity command integrated into a path), swing arcs, ZMP reference, LIPM COM.
# ----------------------------------------------------------------------------------------------------------
def _swing_height(s):
    """0 -> 1 -> 0 over the swing phase s in [0, 1]: a minimum-jerk bump."""
    return _smoothstep(s / 0.5) * _smoothstep((1 - s) / 0.5)


def _swing_pitch(s, amplitude):
    """Toe-down pitch of the swing foot (early swing: the foot leaves the floor behind the body, where a flat
    foot would need more ankle dorsiflexion than the G1 has). The foot pitches about its toe (see _gait)."""
    return amplitude * _swing_height(s) * _smoothstep((0.7 - s) / 0.4)


def _gait(rng, duration, vx=0.0, vy=0.0, wz=0.0, step_time=0.6, ds_frac=0.2, lift=0.06, commands=None,
          height=_PELVIS_Z - 0.02, arm_swing=1.0, toe_pitch=0.35):
    """A walk: stand 1 s, step along the path of the (ramped) velocity command vx, vy (m/s, pelvis frame) and wz
    (rad/s), close with two steps that bring the feet side by side, stand. commands: optional list of
    (t0, t1, vx, vy, wz) segments (ramped, summed) instead of one segment over the clip. step_time: one step
    (single + double support), ds_frac: its double-support part, lift: swing height of the toe (m)."""
    p = _Plan(duration)
    t = p.t
    T = len(t)
    t_walk0, t_walk1 = 1.0, duration - 1.2 - 2 * step_time  # standing before, closing steps and standing after
    if commands is None:
        commands = [(t_walk0 + 0.3, t_walk1 - 0.3, vx, vy, wz)]
    cmd = np.zeros((T, 3))
    for (a, b, cx, cy, cw) in commands:
        cmd += np.multiply.outer(_envelope(t, a, b, min(1.0, (b - a) / 3)), [cx, cy, cw])
    # path in the world (body frame velocity integrated)
    yaw = np.concatenate([[0.0], np.cumsum((cmd[1:, 2] + cmd[:-1, 2]) / 2) * _SYNTH_DT])
    c, s_ = np.cos(yaw), np.sin(yaw)
    vw = np.stack([c * cmd[:, 0] - s_ * cmd[:, 1], s_ * cmd[:, 0] + c * cmd[:, 1]], -1)
    path = np.concatenate([[[0.0, 0.0]], np.cumsum((vw[1:] + vw[:-1]) / 2, 0) * _SYNTH_DT])

    def at(time):
        i = int(np.clip(round(time / _SYNTH_DT), 0, T - 1))
        return path[i], yaw[i], cmd[i]

    # footsteps: (foot, lift-off time, landing time, target xy of the ankle, target yaw)
    t_ss = step_time * (1 - ds_frac)
    t_ds = step_time * ds_frac
    feet_xy = np.array([[0.0, _FOOT_Y], [0.0, -_FOOT_Y]])
    feet_yaw = np.zeros(2)
    first = 1 if (cmd[:, 1].sum() < 0 or cmd[:, 2].sum() < 0) else 0  # lead with the foot on the side we go
    steps = []
    tk = t_walk0 + 0.4  # first lift-off: after the COM has moved over the first stance foot
    k = 0
    while True:
        foot = (first + k) % 2
        t_land = tk + t_ss
        if t_land > t_walk1:
            break
        side = 1.0 if foot == 0 else -1.0
        pos, th, c = at(t_land + step_time / 2)
        # sideways: the stance width alternates between 2 a and 2 a + 2 |vy| T (never narrower than 16 cm)
        lat = side * (max(_FOOT_Y - abs(c[1]) * step_time / 2, 0.08) + abs(c[1]) * step_time / 2)
        xy = pos + np.array([-np.sin(th) * lat, np.cos(th) * lat])
        steps.append((foot, tk, t_land, xy, th))
        tk = t_land + t_ds
        k += 1
    # two closing steps bring the feet side by side at the end of the path
    pos, th, _ = at(duration)
    for _ in range(2):
        foot = (first + k) % 2
        side = 1.0 if foot == 0 else -1.0
        xy = pos + np.array([-np.sin(th) * side * _FOOT_Y, np.cos(th) * side * _FOOT_Y])
        steps.append((foot, tk, tk + t_ss, xy, th))
        tk = tk + t_ss + t_ds
        k += 1
    assert tk < duration - 0.5, "gait plan longer than the clip"
    # foot trajectories: flat on the floor between steps; swing: min-jerk height bump, xy and yaw while lifted
    fpos = np.zeros((T, 2, 2))
    fyaw = np.zeros((T, 2))
    fz = np.full((T, 2), _SOLE_Z)
    fpitch = np.zeros((T, 2))
    cur_xy, cur_yaw = feet_xy.copy(), feet_yaw.copy()
    fpos[:] = cur_xy
    fyaw[:] = cur_yaw
    for foot, t0, t1, xy, th in steps:
        s = np.clip((t - t0) / (t1 - t0), 0, 1)
        moving = (t >= t0)
        h = _smoothstep((s - 0.15) / 0.7)  # no horizontal motion while the foot is near the floor
        th = cur_yaw[foot] + np.angle(np.exp(1j * (th - cur_yaw[foot])))
        fpos[moving, foot] = cur_xy[foot] + np.multiply.outer(h[moving], xy - cur_xy[foot])
        fyaw[moving, foot] = cur_yaw[foot] + h[moving] * (th - cur_yaw[foot])
        air = (t >= t0) & (t <= t1)
        fz[air, foot] = _SOLE_Z + lift * _swing_height(s[air])
        fpitch[air, foot] = _swing_pitch(s[air], toe_pitch)
        cur_xy[foot], cur_yaw[foot] = xy, th
    # pitch the swing foot about the bottom of its toe, so the toe follows the swing path and never dips
    px, pz = 0.142, -_SOLE_Z
    dx = px - (px * np.cos(fpitch) + pz * np.sin(fpitch))
    dz = pz - (-px * np.sin(fpitch) + pz * np.cos(fpitch))
    fpos = fpos + dx[..., None] * np.stack([np.cos(fyaw), np.sin(fyaw)], -1)
    fz = fz + dz
    p.feet_pos = np.concatenate([fpos, fz[..., None]], -1)
    p.feet_yaw = fyaw
    p.feet_pitch = fpitch
    # ZMP reference: middle of the feet while standing, stance sole centre in single support, moving between
    # the sole centres in double support (min-jerk)
    centers = p.sole_centers()
    zmp = centers[0].mean(0) + np.zeros((T, 2))
    prev = centers[0].mean(0)
    prev_t = t_walk0
    for foot, t0, t1, xy, th in steps:
        stance = 1 - foot
        c_st = centers[int(round(t0 / _SYNTH_DT)), stance]
        s = _smoothstep((t - prev_t) / max(t0 - prev_t, 1e-6))
        zmp[t >= prev_t] = prev + np.multiply.outer(s[t >= prev_t], c_st - prev)
        prev, prev_t = c_st, t1
    end = centers[-1].mean(0)
    s = _smoothstep((t - prev_t) / 0.6)
    zmp[t >= prev_t] = prev + np.multiply.outer(s[t >= prev_t], end - prev)
    com_h = height - 0.088
    p.com_xy = np.stack([_lipm_com(zmp[:, 0], com_h), _lipm_com(zmp[:, 1], com_h)], -1)
    p.pelvis_z = np.full(T, height)
    p.pelvis_rpy[:, 2] = yaw
    # arms swing against the legs: from the feet's fore-aft offset in the pelvis frame
    c, s_ = np.cos(yaw), np.sin(yaw)
    rel = (fpos[:, 0, 0] - fpos[:, 1, 0]) * c + (fpos[:, 0, 1] - fpos[:, 1, 1]) * s_
    p.add("left_shoulder_pitch", arm_swing * 0.8 * rel)
    p.add("right_shoulder_pitch", -arm_swing * 0.8 * rel)
    p.add("waist_yaw", -arm_swing * 0.15 * rel)
    return p


# ----------------------------------------------------------------------------------------------------------
# Library: name -> plan; synth_library solves and writes them.
# ----------------------------------------------------------------------------------------------------------
def _synth_catalogue():
    return {
        "stand_sway": lambda r: _m_stand_sway(r, 10.0, 0.02),
        "stand_quiet": lambda r: _m_stand_sway(r, 6.0, 0.008),
        "squat_slow": lambda r: _m_squat(r, 0.22, 3.5, 2),
        "squat_fast": lambda r: _m_squat(r, 0.15, 2.0, 3),
        "crouch_hold": _m_crouch_hold,
        "reach_forward": lambda r: _m_reach(r, "forward"),
        "reach_up": lambda r: _m_reach(r, "up"),
        "reach_side": lambda r: _m_reach(r, "side"),
        "reach_low": lambda r: _m_reach(r, "low"),
        "wave_left": lambda r: _m_wave(r, "left"),
        "wave_right": lambda r: _m_wave(r, "right"),
        "arm_circles": _m_arm_circles,
        "torso_twist": _m_torso_twist,
        "torso_bend": _m_torso_bend,
        "weight_shift_lateral": lambda r: _m_weight_shift(r, "lateral"),
        "weight_shift_forward": lambda r: _m_weight_shift(r, "sagittal"),
        "step_in_place_slow": lambda r: _gait(r, 9.0, step_time=1.2, ds_frac=0.4, lift=0.06),
        "step_in_place": lambda r: _gait(r, 8.0, step_time=0.6, lift=0.08),
        "walk_forward_0p3": lambda r: _gait(r, 9.0, vx=0.3),
        "walk_forward_0p5": lambda r: _gait(r, 9.0, vx=0.5, step_time=0.55),
        "walk_forward_0p6": lambda r: _gait(r, 9.0, vx=0.6, step_time=0.5, ds_frac=0.15, lift=0.05, toe_pitch=0.2,
                                            height=_PELVIS_Z - 0.04),
        "walk_backward_0p3": lambda r: _gait(r, 8.0, vx=-0.3),
        "walk_backward_0p5": lambda r: _gait(r, 8.0, vx=-0.5, step_time=0.55, lift=0.05, toe_pitch=0.2),
        "walk_sideways_left_0p15": lambda r: _gait(r, 8.0, vy=0.15, step_time=0.5),
        "walk_sideways_right_0p15": lambda r: _gait(r, 8.0, vy=-0.15, step_time=0.5),
        "walk_sideways_left_0p2": lambda r: _gait(r, 8.0, vy=0.2, step_time=0.4, lift=0.05),
        "walk_sideways_right_0p08": lambda r: _gait(r, 8.0, vy=-0.08, step_time=0.6),
        "turn_left_0p5": lambda r: _gait(r, 8.0, wz=0.5),
        "turn_right_0p8": lambda r: _gait(r, 8.0, wz=-0.8),
        "walk_arc_left_0p4": lambda r: _gait(r, 9.0, vx=0.4, wz=0.4),
        "walk_arc_right_0p4": lambda r: _gait(r, 9.0, vx=0.4, wz=-0.4),
        "walk_mixed": lambda r: _gait(r, 16.0, commands=[(1.3, 5.0, 0.4, 0.0, 0.0), (4.5, 8.0, 0.2, 0.0, 0.6),
                                                          (7.5, 10.5, 0.0, -0.12, 0.0), (10.0, 13.8, -0.3, 0.0, -0.3)]),
    }


def _finite_diff_ang_vel(quat, dt):
    """World-frame angular velocity (T, B, 3) from consecutive quaternions (T, B, 4): central differences,
    one-sided at the ends."""
    conj = quat * np.array([1, -1, -1, -1])
    w = np.zeros(quat.shape[:-1] + (3,))
    if len(quat) < 2:
        return w
    step = _quat_to_rotvec(_qmul(quat[1:], conj[:-1])) / dt  # rotation from frame i to i + 1, world frame
    w[0], w[-1] = step[0], step[-1]
    if len(quat) > 2:
        w[1:-1] = _quat_to_rotvec(_qmul(quat[2:], conj[:-2])) / (2 * dt)
    return w


def _write_npz(path: Path, arrays: dict):
    """Like np.savez_compressed (np.load reads it), but reproducible: fixed zip time stamps, so the same arrays
    give the same bytes; and LZMA instead of deflate (Python's zipfile reads both), which halves the library."""
    import io
    import zipfile

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_LZMA) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_LZMA
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(value), allow_pickle=False)
            zf.writestr(info, buf.getvalue())
    tmp.replace(path)


def _write_clip(path: Path, rig: _Rig, qpos: np.ndarray, source: str):
    """One clip (FORMATS.md "Motion clip") from floating-base qpos (T, 36) at 50 Hz (FK on the G1 model)."""
    m = rig.model
    pos, quat, _ = rig.fk(qpos)
    quat = quat * np.where(quat[..., :1] < 0, -1.0, 1.0)
    joint_pos = qpos[:, 7:]

    def grad(x):  # np.gradient: central differences, one-sided at the ends
        return np.gradient(x, _SYNTH_DT, axis=0) if len(x) > 1 else np.zeros_like(x)

    # Values are rounded to binary grids (2^-15 rad or m = 3e-5, quaternions 2^-17, velocities 2^-11 = 5e-4 per
    # second): float32 with trailing zero bits compresses about twice as well, and the library stays a few MiB.
    def grid(x, bits):
        return (np.round(x * 2.0 ** bits) / 2.0 ** bits).astype(np.float32)

    _write_npz(path, {
        "fps": np.array(_SYNTH_FPS),
        "joint_names": np.array([m.joint(j).name for j in range(1, m.njnt)]),
        "body_names": np.array([m.body(b).name for b in range(1, m.nbody)]),
        "joint_pos": grid(joint_pos, 15),
        "joint_vel": grid(grad(joint_pos), 11),
        "body_pos_w": grid(pos, 15),
        "body_quat_w": grid(quat, 17),
        "body_lin_vel_w": grid(grad(pos), 11),
        "body_ang_vel_w": grid(_finite_diff_ang_vel(quat, _SYNTH_DT), 11),
        "source": np.array(source),
    })


def _solve_plan(rig: _Rig, plan: _Plan):
    """Per-frame whole-body IK along the plan; returns qpos (T, 36) and the largest task error."""
    T = len(plan.t)
    com_xy = plan.com_xy if plan.com_xy is not None else _mid_com(plan)
    pelvis_quat = _quat_rpy(plan.pelvis_rpy[:, 0], plan.pelvis_rpy[:, 1], plan.pelvis_rpy[:, 2])
    feet_quat = _quat_rpy(0 * plan.feet_yaw, plan.feet_pitch, plan.feet_yaw)
    q = np.zeros(36)
    q[:2] = com_xy[0] - [0.03 * np.cos(plan.pelvis_rpy[0, 2]), 0.03 * np.sin(plan.pelvis_rpy[0, 2])]
    q[7:] = _SYNTH_Q_NOM
    out = np.zeros((T, 36))
    worst = 0.0
    for i in range(T):
        q, err = rig.solve(q, plan.pelvis_z[i], pelvis_quat[i], plan.joints[i], plan.feet_pos[i], feet_quat[i],
                           com_xy[i], iters=200 if i == 0 else 40)
        out[i] = q
        worst = max(worst, err)
    return out, worst


def synth_library(out_dir: Path, seed: int = 0, names=None) -> list[Path]:
    """Generate the built-in motion library into out_dir (one .npz per clip); returns the written paths.
    Deterministic: the same seed gives the same bytes. names: optional subset of the catalogue."""
    import zlib

    out_dir = Path(out_dir)
    rig = _Rig()
    written = []
    for name, make in sorted(_synth_catalogue().items()):
        if names is not None and name not in names:
            continue
        rng = np.random.default_rng([seed, zlib.crc32(name.encode())])  # per clip: adding a clip changes no other
        plan = make(rng)
        qpos, worst = _solve_plan(rig, plan)
        if worst > 1e-4:
            raise RuntimeError(f"synth: {name}: inverse kinematics missed its targets by {worst:.2e} m")
        path = out_dir / f"{name}.npz"
        _write_clip(path, rig, qpos, _SYNTH_SOURCE.format(seed=seed))
        written.append(path)
        print(f"synth: {path} ({len(qpos) / _SYNTH_FPS:.1f} s, IK error {worst:.1e} m)")
    return written


# ======================================================================================================
# COMMAND LINE
# ======================================================================================================
@dataclass
class Convert:
    """Convert motion files (GMR/TWIST2 .pkl, LAFAN1 .csv, mjlab/BeyondMimic .npz, minimal .npz) into YAHMP
    clips (50 Hz, forward kinematics on assets/scene.xml)."""

    src: tyro.conf.Positional[tuple[Path, ...]]
    """source files, folders (searched recursively for .pkl/.csv/.npz), .txt list files or globs"""
    out: Path
    """output folder: <out>/<source stem>.npz, keeping the sub-folders of a source folder"""
    fps: Optional[float] = None
    """frame rate of CSV sources (not stored in the file): 30 (LAFAN1) when not given; g1-moves CSVs are 60"""
    isaac_order: bool = False
    """mjlab/BeyondMimic npz without joint_names store the joints in Isaac Lab order (default: MuJoCo order)"""
    trim_glitches: bool = False
    """drop leading/trailing glitch frames (root jump > 6 m/s or joint jump > 30 rad/s) and say what was dropped"""
    trim_window: int = 5
    """with --trim-glitches: how many frames at each end may be dropped"""
    workers: int = os.cpu_count() or 1
    """parallel worker processes"""
    force: bool = False
    """convert again even where the output exists and is newer than the source"""
    skip_bad: bool = False
    """skip bad source files (listed at the end) instead of stopping at the first one"""
    compress: bool = False
    """write compressed npz (np.savez_compressed: ~10% smaller on float data, ~25x slower to write)"""


@dataclass
class Info:
    """A table per clip (fps, frames, seconds, root height range, lowest foot point) and its problems: joint-limit
    violations, joint or root jumps, feet below the floor, non-unit quaternions."""

    path: tyro.conf.Positional[tuple[Path, ...]]
    """clips or source files (any format convert reads), folders (recursive), .txt list files or globs"""
    fps: Optional[float] = None
    """frame rate of CSV sources (not stored in the file): 30 when not given"""
    isaac_order: bool = False
    """mjlab/BeyondMimic npz without joint_names store the joints in Isaac Lab order"""
    skip_bad: bool = False
    """skip unreadable/bad files (listed at the end) instead of stopping at the first one"""
    limit_tol: float = 0.02
    """tolerance of the joint-limit check, rad"""
    floor_tol: float = 0.02
    """a foot's lowest collision point lower than this below the floor is reported, m"""


@dataclass
class Split:
    """A fixed, reproducible train/test split of a library, written as two list files (train.txt, test.txt)."""

    path: tyro.conf.Positional[Path]
    """the library: a folder (recursive *.npz), a .txt list file or a glob"""
    test_fraction: float = 0.2
    """fraction of the clips in the test list (at least one clip in each list)"""
    seed: int = 0
    """random seed of the split"""
    out: Optional[Path] = None
    """folder of train.txt and test.txt (default: the library folder, or the list file's folder)"""


@dataclass
class Synth:
    """Generate the built-in motion library (deterministic) with inverse kinematics on the G1 model."""

    out: Path = Path("assets/motions")
    """output folder of the built-in clips"""


@dataclass
class View:
    """Kinematic playback of a clip in the MuJoCo viewer (needs a display)."""

    clip: tyro.conf.Positional[Path]
    """a YAHMP clip, or any source file convert reads (converted in memory)"""
    fps: Optional[float] = None
    """frame rate of a CSV source"""
    isaac_order: bool = False
    """an mjlab/BeyondMimic npz without joint_names is in Isaac Lab joint order"""
    speed: float = 1.0
    """playback speed (1 = real time)"""
    loop: bool = True
    """start again at the end"""


@dataclass
class Render:
    """Render a clip offscreen to a video (mp4 through imageio-ffmpeg, else GIF) with a camera following the
    pelvis. Headless with MUJOCO_GL unset: egl where it makes a context (GPU, or Mesa on CPU), else osmesa."""

    clip: tyro.conf.Positional[Path]
    """a YAHMP clip, or any source file convert reads (converted in memory)"""
    out: Path = Path("clip.mp4")
    """output video (.mp4, or .gif)"""
    fps: Optional[float] = None
    """frame rate of a CSV source"""
    isaac_order: bool = False
    """an mjlab/BeyondMimic npz without joint_names is in Isaac Lab joint order"""
    width: int = 640
    """image width, pixels (at most the scene's offscreen width 1280)"""
    height: int = 360
    """image height, pixels (at most 720)"""
    video_fps: float = 50.0
    """video frame rate (50 = every clip frame; 25 = every other)"""
    seconds: Optional[float] = None
    """render only the first this many seconds"""
    distance: float = 3.0
    """camera distance from the pelvis, m"""
    azimuth: float = 135.0
    """camera azimuth, degrees"""
    elevation: float = -15.0
    """camera elevation, degrees"""
    shadows: bool = True
    """shadows and floor reflection (--no-shadows is ~4x faster with the CPU software renderer)"""


def check_range(cmd, name: str, lo: float, hi: float = float("inf"), why: str = "", above: bool = False):
    """ClipError naming --name unless lo <= its value <= hi (lo < value with `above`; NaN and infinity never pass;
    None, an optional flag left unset, passes)."""
    v = getattr(cmd, name)
    finite = not isinstance(v, float) or np.isfinite(v)
    if v is not None and not (finite and (lo < v if above else lo <= v) and v <= hi):
        bound = f"{'>' if above else '>='} {lo:g}" + (f" and <= {hi:g}" if hi < float("inf") else "")
        raise ClipError(f"--{name.replace('_', '-')} {v}", f"must be {bound}" + (f" ({why})" if why else ""))


def check_inputs(cmd):
    """ClipError unless the subcommand's inputs are there: source files of a known type (convert, info), a library
    with a clip (split), a file (view, render). What is in them is checked as they are read."""
    if isinstance(cmd, (Convert, Info)):
        paths = cmd.src if isinstance(cmd, Convert) else cmd.path
        sources = find_sources(paths)
        if not sources:
            raise ClipError(" ".join(map(str, paths)), "no source file (.pkl, .csv, .npz) given or found")
        for src, _ in sources:
            if src.suffix.lower() not in SOURCE_SUFFIXES:
                raise ClipError(src, f"unknown file type '{src.suffix}' (expected .pkl, .csv or .npz)")
    elif isinstance(cmd, Split) and len(clips := resolve_library(cmd.path)) < 2:
        raise ClipError(cmd.path, f"a split needs at least 2 clips, the library has {len(clips)}")
    elif isinstance(cmd, (View, Render)) and not Path(cmd.clip).is_file():
        raise ClipError(cmd.clip, "is a folder, not a clip" if Path(cmd.clip).is_dir() else "no such file")


def validate(cmd) -> None:
    """A subcommand's numbers in range, its inputs there (check_inputs) and its output place writable, before any
    work; a ClipError naming the flag (or the file) otherwise (tests/test_flags.py tries 0, a negative value, NaN,
    a huge value and bad paths on every flag)."""
    if hasattr(cmd, "fps"):
        check_range(cmd, "fps", 0, 1000.0, "frames per second of a CSV source", above=True)
    if isinstance(cmd, Convert):
        check_range(cmd, "trim_window", 0)
        check_range(cmd, "workers", 1, os.cpu_count() or 1, "at most the cores")
    elif isinstance(cmd, Info):
        for name in ("limit_tol", "floor_tol"):
            check_range(cmd, name, 0)
    elif isinstance(cmd, Split):
        check_range(cmd, "test_fraction", 0, 1, "at least one clip in each list", above=True)
        if cmd.test_fraction == 1:
            raise ClipError(f"--test-fraction {cmd.test_fraction}", "must be < 1 (at least one clip in each list)")
        check_range(cmd, "seed", 0)
    elif isinstance(cmd, View):
        check_range(cmd, "speed", 0, above=True)
    elif isinstance(cmd, Render):
        check_range(cmd, "width", 1, 1280, "the scene's offscreen buffer")
        check_range(cmd, "height", 1, 720, "the scene's offscreen buffer")
        check_range(cmd, "video_fps", 0, FPS, "the clip's 50 Hz frames, or every n-th", above=True)
        for name in ("seconds", "distance"):
            check_range(cmd, name, 0, above=True)
        check_range(cmd, "azimuth", -360.0, 360.0)
        check_range(cmd, "elevation", -90.0, 90.0)
        if Path(cmd.out).is_dir():
            raise ClipError(f"--out {cmd.out}", "is a folder; the video takes a file name")
        check_writable(Path(cmd.out).parent)
    check_inputs(cmd)
    if isinstance(cmd, (Convert, Synth)) or (isinstance(cmd, Split) and cmd.out is not None):
        check_writable(cmd.out)


def run_command(cmd) -> int:
    if isinstance(cmd, Convert):
        convert(cmd.src, cmd.out, cmd.fps, cmd.isaac_order, cmd.trim_glitches, cmd.trim_window, cmd.workers,
                cmd.force, cmd.skip_bad, cmd.compress)  # fmt: skip
    elif isinstance(cmd, Info):
        info(cmd.path, cmd.fps, cmd.isaac_order, cmd.skip_bad, cmd.limit_tol, cmd.floor_tol)
    elif isinstance(cmd, Split):
        split(cmd.path, cmd.test_fraction, cmd.seed, cmd.out)
    elif isinstance(cmd, Synth):
        synth_library(cmd.out)
    elif isinstance(cmd, View):
        view(cmd.clip, cmd.fps, cmd.isaac_order, cmd.speed, cmd.loop)
    elif isinstance(cmd, Render):
        render(cmd.clip, cmd.out, cmd.fps, cmd.isaac_order, cmd.width, cmd.height, cmd.video_fps, cmd.distance,
               cmd.azimuth, cmd.elevation, cmd.seconds, cmd.shadows)  # fmt: skip
    return 0


COMMANDS = {"convert": Convert, "info": Info, "split": Split, "synth": Synth, "view": View, "render": Render}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "" in argv:  # Path("") is the current folder: `convert "$UNSET"` would convert it without a word
        print(f"error: argument {argv.index('') + 1} is an empty path (an unset shell variable?)", file=sys.stderr)
        return 2
    cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv, description=__doc__)
    try:
        validate(cmd)
        return run_command(cmd)
    except ClipError as e:
        print(f"error: {e.path}: {e.problem}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # every clip is written atomically: those written are whole, nothing half is left
        name = signal.Signals(_STOPPED_BY[0]).name
        print(f"stopped by {name}: the clips written so far are whole; the same command converts the rest",
              file=sys.stderr)
        return 128 + _STOPPED_BY[0]


_STOPPED_BY = [signal.SIGINT]


def _raise_stop(signum, frame):
    _STOPPED_BY[0] = signum
    raise KeyboardInterrupt  # SIGTERM (a cluster's stop) ends the script as Ctrl-C does


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _raise_stop)
    sys.exit(main())
