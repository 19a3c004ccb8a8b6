"""The built-in motion library (assets/motions, made by `yahmp_motions.py synth`) is kinematically sound.

Checked on EVERY clip: the format of FORMATS.md "Motion clip", 50 Hz, the library's size and coverage, feet never more than 1 cm
into the floor, no stance-foot sliding, joint limits, joint speed and acceleration, and balance: the cart-table
ZMP of the whole-body centre of mass inside the support polygon in every frame, and the centre of mass itself
over the support polygon in quasi-static frames. Also: `synth_library` gives the same bytes twice.

Definitions (from the model: the sole is the seven foot capsules of each ankle_roll_link, radius 0.01):
- a foot's lowest point = the lowest capsule point; penetration = max(0, -lowest point);
- a foot is in STANCE when its lowest point is within 1.5 cm of the floor. Only the height is used (not the
  foot's speed), so a foot that slides while on the floor cannot escape the sliding check by moving fast;
- sliding = within each run of stance frames, the largest horizontal displacement of any capsule end of the
  sole (toe and heel included, so a stance foot that spins in place is caught too) from where it was at the
  run's first frame;
- support polygon = the convex hull of the capsule ends (inflated by the radius) of the feet in stance;
- ZMP = c_xy - (c_z / g) c''_xy (cart-table model, c = whole-body COM, c'' by finite differences);
- quasi-static frame = pelvis horizontal speed < 0.1 m/s and COM horizontal acceleration < 0.3 m/s^2.
"""
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial import ConvexHull

ROOT = Path(__file__).resolve().parents[1]
MOTIONS = ROOT / "assets" / "motions"
KEYS = {"fps", "joint_names", "body_names", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w",
        "body_lin_vel_w", "body_ang_vel_w", "source"}
STANCE_HEIGHT = 0.015
MAX_PENETRATION = 0.01
MAX_SLIDE = 0.01
MAX_JOINT_SPEED = 10.0  # rad/s
MAX_JOINT_ACC = 200.0  # rad/s^2
ZMP_MARGIN = 0.02  # m outside the support polygon
COM_MARGIN = 0.01
CLIPS = sorted(MOTIONS.glob("*.npz"))


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(ROOT / "assets" / "scene.xml"))


def _qrot(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) w,x,y,z."""
    w, u = q[..., :1], q[..., 1:]
    t = 2 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _sole_points(model, clip):
    """(T, 2, P, 3) world positions of the foot capsules' segment ends, left then right."""
    out = []
    body_names = list(clip["body_names"])
    for side in ("left", "right"):
        b = model.body(f"{side}_ankle_roll_link").id
        ends = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] == b and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                axis = _qrot(model.geom_quat[g], np.array([0.0, 0.0, model.geom_size[g, 1]]))
                ends += [model.geom_pos[g] + axis, model.geom_pos[g] - axis]
        ends = np.array(ends)
        i = body_names.index(f"{side}_ankle_roll_link")
        pos, quat = clip["body_pos_w"][:, i].astype(float), clip["body_quat_w"][:, i].astype(float)
        out.append(pos[:, None] + _qrot(quat[:, None], ends[None]))
    return np.stack(out, 1)


def _com(model, clip):
    """(T, 3) whole-body centre of mass from the stored body poses."""
    mass = model.body_mass[1:]
    pos, quat = clip["body_pos_w"].astype(float), clip["body_quat_w"].astype(float)
    com_b = pos + _qrot(quat, np.broadcast_to(model.body_ipos[1:], pos.shape))
    return (com_b * mass[None, :, None]).sum(1) / mass.sum()


def _outside(points_xy, x):
    """Signed distance-like measure of x outside the convex hull of points (<= 0 inside)."""
    hull = ConvexHull(points_xy)
    return float(np.max(hull.equations[:, :2] @ x + hull.equations[:, 2]))


def _check_clip(model, path):
    clip = dict(np.load(path, allow_pickle=False))
    problems = []
    assert set(clip) == KEYS, f"keys {sorted(clip)}"
    assert float(clip["fps"]) == 50.0
    assert [str(n) for n in clip["joint_names"]] == [model.joint(j).name for j in range(1, model.njnt)]
    assert [str(n) for n in clip["body_names"]] == [model.body(b).name for b in range(1, model.nbody)]
    T = len(clip["joint_pos"])
    for k, shape in [("joint_pos", (T, 29)), ("joint_vel", (T, 29)), ("body_pos_w", (T, 30, 3)),
                     ("body_quat_w", (T, 30, 4)), ("body_lin_vel_w", (T, 30, 3)), ("body_ang_vel_w", (T, 30, 3))]:
        assert clip[k].shape == shape and clip[k].dtype == np.float32, f"{k} {clip[k].shape} {clip[k].dtype}"
        assert np.isfinite(clip[k]).all(), f"{k} not finite"
    assert str(clip["source"]).startswith("yahmp_motions.py synth")
    assert np.allclose(np.linalg.norm(clip["body_quat_w"], axis=-1), 1, atol=1e-5)
    dt = 1 / 50
    # joints: limits, speed, acceleration
    q = clip["joint_pos"].astype(float)
    lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
    if (q < lo - 1e-3).any() or (q > hi + 1e-3).any():
        j = np.argmax(np.maximum(lo - q, q - hi).max(0))
        problems.append(f"joint limit: {model.joint(j + 1).name}")
    qd = np.gradient(q, dt, axis=0)
    if np.abs(qd).max() > MAX_JOINT_SPEED:
        problems.append(f"joint speed {np.abs(qd).max():.1f} rad/s")
    qdd = np.gradient(qd, dt, axis=0)
    if np.abs(qdd).max() > MAX_JOINT_ACC:
        problems.append(f"joint acceleration {np.abs(qdd).max():.0f} rad/s^2")
    assert np.allclose(clip["joint_vel"], qd, atol=2e-3), "joint_vel is not the finite difference of joint_pos"
    # feet: penetration, stance, sliding
    sole = _sole_points(model, clip)  # (T, 2, P, 3)
    lowest = sole[..., 2].min(-1) - 0.01
    if lowest.min() < -MAX_PENETRATION:
        problems.append(f"foot penetration {-lowest.min() * 100:.1f} cm")
    stance = lowest < STANCE_HEIGHT
    x_local = sole[..., :2]  # (T, 2, P, 2)
    slide = 0.0
    for f in range(2):
        t = 0
        while t < T:
            if not stance[t, f]:
                t += 1
                continue
            t1 = t
            while t1 < T and stance[t1, f]:
                t1 += 1
            disp = np.linalg.norm(x_local[t:t1, f] - x_local[t, f], axis=-1).max()
            slide = max(slide, disp)
            t = t1
    if slide > MAX_SLIDE:
        problems.append(f"stance foot sliding {slide * 100:.1f} cm")
    assert stance.any(1).all(), "a frame with no foot on the floor (synthetic motions never fly)"
    # balance
    com = _com(model, clip)
    acc = np.gradient(np.gradient(com[:, :2], dt, axis=0), dt, axis=0)
    zmp = com[:, :2] - com[:, 2:3] / 9.81 * acc
    pelvis_speed = np.linalg.norm(np.gradient(clip["body_pos_w"][:, 0, :2].astype(float), dt, axis=0), axis=-1)
    quasi = (pelvis_speed < 0.1) & (np.linalg.norm(acc, axis=-1) < 0.3)
    zmp_out, com_out = -1.0, -1.0
    radius_dirs = 0.01 * np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    for t in range(2, T - 2):  # ends: one-sided differences
        pts = sole[t, stance[t], :, :2].reshape(-1, 2)
        pts = (pts[:, None] + radius_dirs[None]).reshape(-1, 2)
        zmp_out = max(zmp_out, _outside(pts, zmp[t]))
        if quasi[t]:
            com_out = max(com_out, _outside(pts, com[t, :2]))
    if zmp_out > ZMP_MARGIN:
        problems.append(f"ZMP {zmp_out * 100:.1f} cm outside the support polygon")
    if com_out > COM_MARGIN:
        problems.append(f"quasi-static COM {com_out * 100:.1f} cm outside the support polygon")
    stats = dict(T=T, pen=-lowest.min(), slide=slide, qd=np.abs(qd).max(), qdd=np.abs(qdd).max(), zmp=zmp_out,
                 com=com_out, quasi=quasi.mean())
    return problems, stats


def test_library_size_and_coverage():
    assert len(CLIPS) >= 24, f"{len(CLIPS)} clips in {MOTIONS}"
    seconds = sum(len(np.load(p)["joint_pos"]) for p in CLIPS) / 50
    assert seconds >= 240, f"{seconds:.0f} s"
    names = {p.stem for p in CLIPS}
    for prefix in ["stand", "squat", "crouch", "reach", "wave", "arm_circles", "torso_twist", "torso_bend",
                   "weight_shift", "step_in_place", "walk_forward", "walk_backward", "walk_sideways", "turn"]:
        assert any(n.startswith(prefix) for n in names), prefix
    assert len({n for n in names if n.startswith("walk_forward")}) >= 2  # several speeds


@pytest.mark.parametrize("path", CLIPS, ids=[p.stem for p in CLIPS])
def test_clip_is_sound(model, path):
    problems, _ = _check_clip(model, path)
    assert not problems, f"{path.name}: " + "; ".join(problems)


def test_synth_is_deterministic(tmp_path):
    yahmp_motions = pytest.importorskip("yahmp_motions")
    name = "stand_quiet"
    a = yahmp_motions.synth_library(tmp_path / "a", seed=0, names=[name])
    b = yahmp_motions.synth_library(tmp_path / "b", seed=0, names=[name])
    assert [p.name for p in a] == [f"{name}.npz"]
    assert a[0].read_bytes() == b[0].read_bytes()
    committed = MOTIONS / f"{name}.npz"
    if committed.exists():  # the committed library is what the generator makes (to float rounding elsewhere)
        new, old = np.load(a[0]), np.load(committed)
        for key in ("joint_pos", "body_pos_w", "body_quat_w"):
            np.testing.assert_allclose(new[key], old[key], atol=1e-4, err_msg=key)
