"""yahmp_motions.py: every real source format converts, the result agrees with ../shared/motions (root pose and
joints to 1e-5), our forward kinematics agrees with the mjlab npz files (bodies to 1e-4 m), `info` flags the known
glitches, bad input ends with one clear message, split is reproducible, finite differences are exact.
The shared clips are read in place (never copied into the repo); outputs go to tmp_path."""
import os
import pickle
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import yahmp_motions as ym

ORIGINAL = "motions/original"
# frame rate of each original CSV (not in the file): ../shared/motions/README.md
CSV_FPS = {"g1-moves": 60.0, "sesteban951": 50.0, "wbc-mjlab": 30.0}


def csv_fps(path: Path):
    return next((fps for key, fps in CSV_FPS.items() if key in str(path)), None) if path.suffix == ".csv" else None


def originals(shared_dir: Path) -> list[Path]:
    files = sorted(p for p in (shared_dir / ORIGINAL).rglob("*") if p.suffix in (".csv", ".pkl", ".npz"))
    assert {p.suffix for p in files} == {".csv", ".pkl", ".npz"}, "every format is represented in original/"
    return files


def readme_originals(shared_dir: Path) -> dict[Path, str]:
    """original file -> minimal clip name, from the README's table of original files."""
    table = {}
    for line in (shared_dir / "motions" / "README.md").read_text().splitlines():
        m = re.match(r"\|\s*(original/\S+)\s*\|[^|]*\|\s*(\S+)", line)
        if m:
            table[shared_dir / "motions" / m.group(1)] = m.group(2)
    return table


def readme_notes(shared_dir: Path) -> dict[str, str]:
    """clip file name -> notes column, from the README's table of clips."""
    notes = {}
    for line in (shared_dir / "motions" / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 9 and cells[0].endswith(".npz"):
            notes[cells[0]] = cells[8]
    return notes


def synthetic_raw(T=40, fps=30.0, seed=0, source="synthetic"):
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / fps
    root_pos = np.array([0.0, 0.0, 0.78]) + t * rng.uniform(-0.5, 0.5, 3) * [1, 1, 0]
    yaw = 0.3 * t[:, 0]
    root_quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    joint_pos = np.full(29, 0.05) + 0.05 * t
    return ym.make_raw(source, fps, root_pos, root_quat, joint_pos, source)


# ----------------------------------------------------------------------------------------------------------
# every format converts; the results agree with ../shared/motions and the mjlab npz files
# ----------------------------------------------------------------------------------------------------------
def test_convert_every_original_format(shared_dir, tmp_path, capsys):
    report = ym.convert([shared_dir / ORIGINAL], tmp_path, workers=2, progress=False)
    files = originals(shared_dir)
    assert report["converted"] == len(files) and not report["bad"]
    outputs = sorted(tmp_path.rglob("*.npz"))
    assert len(outputs) == len(files)  # sub-folders kept; x.csv + x.npz side by side -> x_csv.npz, x_npz.npz
    assert (tmp_path / "amazon-far__TWIST2/assets/example_motions/0807_yanjie_walk_008.npz").is_file()
    assert (tmp_path / "sesteban951__unitree_rl_mjlab/src/assets/motions/g1/srb_ik_jump_csv.npz").is_file()
    for out in outputs:
        clip = ym.load_clip(out)
        T = len(clip["joint_pos"])
        assert T > 100 and clip["fps"] == 50.0
        assert clip["body_pos_w"].shape == (T, 30, 3) and clip["body_ang_vel_w"].shape == (T, 30, 3)
        with np.load(out) as z:
            assert set(z.files) == set(ym.CLIP_KEYS) and z["fps"].dtype.kind == "f"
            arrays = ("joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")
            assert all(z[k].dtype == np.float32 for k in arrays) and z["joint_names"].dtype.kind == "U"
    # a re-run skips what is converted; --force converts again
    mtimes = [o.stat().st_mtime_ns for o in outputs]
    again = ym.convert([shared_dir / ORIGINAL], tmp_path, workers=2, progress=False)
    assert again["converted"] == 0 and again["skipped"] == len(files)
    assert mtimes == [o.stat().st_mtime_ns for o in outputs]
    one = shared_dir / ORIGINAL / "amazon-far__TWIST2/assets/example_motions/0807_yanjie_walk_010.pkl"
    assert ym.convert([one], tmp_path / "f", force=True, progress=False)["converted"] == 1
    assert ym.convert([one], tmp_path / "f", force=True, progress=False)["converted"] == 1
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave nothing behind


def test_converted_originals_match_shared_clips(shared_dir):
    """Root pose and joints of each original, converted, equal the shared minimal npz of the same clip resampled
    by the same code (1e-5). The mjlab npz files hold N-1 frames of the clip (compare the common frames) and were
    made by mjlab's own conversion: their joints agree to 1e-5, but the sesteban951 npz's pelvis quaternion lags
    the CSV by a frame in a few places (data property, up to 8e-4): 1e-3 there."""
    table = readme_originals(shared_dir)
    assert set(table) == set(originals(shared_dir))
    for orig, name in table.items():
        minimal = ym.read_source(shared_dir / "motions" / f"{name}.npz")
        mine = ym.resample(ym.read_source(orig, fps=minimal["fps"] if orig.suffix == ".csv" else None))
        ref = ym.resample(minimal)
        n = min(len(mine[0]), len(ref[0]))
        assert n >= len(ref[0]) - 2, orig
        assert np.abs(mine[0][:n] - ref[0][:n]).max() < 1e-5, orig
        sign = np.sign(np.sum(mine[1][:n] * ref[1][:n], axis=1))[:, None]
        quat_tol = 1e-3 if "sesteban951" in str(orig) and orig.suffix == ".npz" else 1e-5
        assert np.abs(mine[1][:n] - sign * ref[1][:n]).max() < quat_tol, orig
        assert np.abs(mine[2][:n] - ref[2][:n]).max() < 1e-5, orig
    # the full pipeline (build_clip) keeps the same root pose and joints
    orig = shared_dir / ORIGINAL / "amazon-far__TWIST2/assets/example_motions/0807_yanjie_walk_008.pkl"
    clip = ym.build_clip(ym.read_source(orig))
    ref = ym.resample(ym.read_source(shared_dir / "motions/twist2_0807_yanjie_walk_008.npz"))
    assert np.abs(clip["body_pos_w"][:, 0] - ref[0]).max() < 1e-5
    assert np.abs(clip["joint_pos"] - ref[2]).max() < 1e-5


def test_forward_kinematics_matches_mjlab_npz(shared_dir):
    for npz in sorted((shared_dir / ORIGINAL).rglob("*.npz")):
        with np.load(npz) as z:
            ref = {k: z[k].astype(np.float64) for k in z.files}
        pos, quat = ym.forward_kinematics(ref["body_pos_w"][:, 0], ref["body_quat_w"][:, 0], ref["joint_pos"])
        assert np.abs(pos - ref["body_pos_w"]).max() < 1e-4, npz
        assert (np.abs(np.sum(quat * ref["body_quat_w"], axis=-1)) > 1 - 1e-6).all(), npz
    # converted from the CSV: sesteban951 at 50 Hz (no resampling, the npz has one frame fewer; its pelvis
    # quaternion lags the CSV by a frame in a few places, see above: 2e-3 m there) ...
    g1 = shared_dir / ORIGINAL / "sesteban951__unitree_rl_mjlab/src/assets/motions/g1"
    clip = ym.build_clip(ym.read_source(g1 / "srb_ik_jump.csv", fps=50.0))
    with np.load(g1 / "srb_ik_jump.npz") as z:
        ref_pos = z["body_pos_w"]
    assert np.abs(clip["body_pos_w"][: len(ref_pos)] - ref_pos).max() < 2e-3
    assert np.median(np.abs(clip["body_pos_w"][: len(ref_pos)] - ref_pos).max(axis=(1, 2))) < 1e-5
    # ... and g1-moves at 60 Hz resampled to 50: common timestamps t = k/50 = j/60 (k = 5m, j = 6m)
    hands = shared_dir / ORIGINAL / "experientialtech__g1-moves/bonus/B_HandsUp"
    clip = ym.build_clip(ym.read_source(hands / "retarget/B_HandsUp.csv", fps=60.0))
    with np.load(hands / "training/B_HandsUp.npz") as z:
        ref_pos = z["body_pos_w"]
    m = np.arange(0, len(ref_pos) // 6)
    assert len(m) > 50
    assert np.abs(clip["body_pos_w"][5 * m] - ref_pos[6 * m]).max() < 1e-4


# ----------------------------------------------------------------------------------------------------------
# info and --trim-glitches
# ----------------------------------------------------------------------------------------------------------
def test_info_flags_known_glitches(shared_dir):
    notes = readme_notes(shared_dir)
    assert len(notes) >= 40
    checked = 0
    for name, note in notes.items():
        _, problems = ym.clip_problems(ym.read_source(shared_dir / "motions" / name))
        text = "\n".join(problems)
        joint = re.search(r"(\d+) frame\(s\) with a joint jump >30 rad/s \(max (\d+)\)", note)
        if joint:
            assert f"{joint.group(1)} frame(s) with a joint jump >30 rad/s (max {joint.group(2)}," in text, name
            checked += 1
        else:
            assert "joint jump" not in text, name
        root = re.search(r"root teleport at frame\(s\) ([\d,]+) \(max (\d+) m/s\)", note)
        if root:
            assert f"root jump >6 m/s at frame(s) {root.group(1)} (max {root.group(2)} m/s)" in text, name
            checked += 1
        else:
            assert "root jump" not in text, name
        assert "joint-limit" not in text and "non-unit" not in text, name  # README: zero violations
    assert checked >= 20
    # the command on a raw original prints the table and the problems
    rows = ym.info([shared_dir / ORIGINAL / "amazon-far__TWIST2"])
    by_name = {Path(r["path"]).name: r for r in rows}
    assert any("root jump >6 m/s at frame(s) 0 " in p for p in by_name["0807_yanjie_walk_010.pkl"]["problems"])
    assert not any("jump" in p for p in by_name["0807_yanjie_walk_008.pkl"]["problems"])
    assert 0.7 < by_name["0807_yanjie_walk_008.pkl"]["root_z"][0] < 0.8


def test_info_flags_limits_floor_and_quaternions():
    raw = synthetic_raw()
    raw["joint_pos"][5, 3] = 3.5  # left knee beyond its range (-0.087, 2.88)
    raw["root_pos"][10:, 2] -= 0.3  # feet into the floor
    raw["quat_norm_err"] = 0.1
    _, problems = ym.clip_problems(raw)
    text = "\n".join(problems)
    assert "joint-limit violation in 1 frame(s), worst left_knee_joint" in text
    assert "feet below the floor" in text and "non-unit root quaternion" in text


def test_trim_glitches(shared_dir, tmp_path, capsys):
    src = shared_dir / "motions/twist2_0807_yanjie_walk_004.npz"  # first 2 frames are outliers
    ym.convert([src, shared_dir / "motions/twist2_0807_yanjie_walk_008.npz"], tmp_path, trim=True, progress=False)
    err = capsys.readouterr().err
    assert "walk_004.npz: trimmed glitches: dropped 2 leading frame(s)" in err and "walk_008" not in err
    raw = ym.read_source(src)
    trimmed, note = ym.trim_glitches(raw)
    assert len(trimmed["root_pos"]) == len(raw["root_pos"]) - 2
    assert np.array_equal(trimmed["root_pos"][0], raw["root_pos"][2])
    clip = ym.load_clip(tmp_path / "twist2_0807_yanjie_walk_004.npz")
    assert np.allclose(clip["body_pos_w"][0, 0], raw["root_pos"][2], atol=1e-6)
    _, problems = ym.clip_problems(ym.read_source(tmp_path / "twist2_0807_yanjie_walk_004.npz"))
    assert not any("root jump" in p for p in problems)
    # trailing glitch: a teleport in the last frame
    raw = synthetic_raw()
    raw["root_pos"][-1] += 2.0
    trimmed, note = ym.trim_glitches(raw)
    assert len(trimmed["root_pos"]) == len(raw["root_pos"]) - 1 and "1 trailing frame(s)" in note
    assert ym.trim_glitches(synthetic_raw())[1] is None


# ----------------------------------------------------------------------------------------------------------
# bad input: one clear message, exit code 2; --skip-bad lists them
# ----------------------------------------------------------------------------------------------------------
def bad_files(d: Path) -> dict[str, Path]:
    d.mkdir(parents=True, exist_ok=True)
    q = np.tile([1.0, 0, 0, 0], (10, 1))
    files = {"23 joints": d / "j23.npz", "NaN": d / "nan.npz", "zero-length": d / "empty.npz",
             "unknown keys": d / "keys.npz", "unreadable pickle": d / "bad.pkl", "csv 30 columns": d / "c30.csv",
             "code in pickle": d / "evil.pkl", "empty csv": d / "empty.csv"}  # fmt: skip
    np.savez(files["23 joints"], fps=30.0, root_pos=np.zeros((10, 3)), root_quat=q, dof_pos=np.zeros((10, 23)))
    nan = np.zeros((10, 29))
    nan[4, 2] = np.nan
    np.savez(files["NaN"], fps=30.0, root_pos=np.zeros((10, 3)), root_quat=q, dof_pos=nan)
    np.savez(files["zero-length"], fps=30.0, root_pos=np.zeros((0, 3)), root_quat=np.zeros((0, 4)), dof_pos=np.zeros((0, 29)))
    np.savez(files["unknown keys"], positions=np.zeros((10, 36)), rate=30)
    files["unreadable pickle"].write_bytes(b"\x80\x04this is not a pickle")
    np.savetxt(files["csv 30 columns"], np.zeros((5, 30)), delimiter=",")
    with open(files["code in pickle"], "wb") as f:
        pickle.dump(os.getcwd, f)
    files["empty csv"].write_text("")
    return files


EXPECTED = {"23 joints": "23 values per frame, expected 29", "NaN": "NaN or inf in joint positions",
            "zero-length": "zero-length clip", "unknown keys": "unknown keys ['positions', 'rate']",
            "unreadable pickle": "unreadable pickle", "csv 30 columns": "30 columns, expected 36",
            "code in pickle": "refusing to load", "empty csv": "zero-length clip"}  # fmt: skip


def test_bad_input_one_clear_message(tmp_path, capsys):
    for what, path in bad_files(tmp_path).items():
        for argv in (["convert", str(path), "--out", str(tmp_path / "out")], ["info", str(path)]):
            assert ym.main(argv) == 2, what
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"error: {path}: ") and EXPECTED[what] in err[0], (what, err)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").rglob("*.npz"))


def test_bad_input_exit_code_no_traceback(tmp_path):
    path = bad_files(tmp_path)["23 joints"]
    r = subprocess.run([sys.executable, str(Path(ym.__file__)), "convert", str(path), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"error: {path}: joint positions have 23 values per frame")


def test_skip_bad_lists_bad_clips(shared_dir, tmp_path, capsys):
    bad = bad_files(tmp_path / "in")
    good = shared_dir / "motions/synth_srb_ik_jump.npz"
    report = ym.convert([tmp_path / "in", good], tmp_path / "out", skip_bad=True, workers=2, progress=False)
    assert report["converted"] == 1 and len(report["bad"]) == len(bad)
    out = capsys.readouterr().out
    assert f"skipped {len(bad)} bad clip(s)" in out and all(str(p) in out for p in bad.values())
    with pytest.raises(ym.ClipError):
        ym.convert([tmp_path / "in"], tmp_path / "out2", progress=False)


def test_load_clip_checks(tmp_path):
    clip = ym.build_clip(synthetic_raw())
    ym.write_clip(tmp_path / "ok.npz", clip)
    assert len(ym.load_clip(tmp_path / "ok.npz")["joint_pos"]) == len(clip["joint_pos"])
    for key, value, problem in [("fps", np.float64(30.0), "fps is [30.0]"),
                                ("body_names", clip["body_names"][::-1], "body_names differ"),
                                ("joint_names", clip["joint_names"][::-1], "joint_names differ"),
                                ("joint_vel", np.full_like(clip["joint_vel"], np.nan), "NaN or inf in 'joint_vel'")]:  # fmt: skip
        ym.write_clip(tmp_path / "bad.npz", {**clip, key: value})
        with pytest.raises(ym.ClipError, match=re.escape(problem)):
            ym.load_clip(tmp_path / "bad.npz")
    np.savez(tmp_path / "minimal.npz", fps=30.0, root_pos=np.zeros((3, 3)))
    with pytest.raises(ym.ClipError, match="not a YAHMP clip"):
        ym.load_clip(tmp_path / "minimal.npz")


# ----------------------------------------------------------------------------------------------------------
# mjlab / BeyondMimic npz: joint order by names, Isaac Lab order by flag (checked against the stored bodies)
# ----------------------------------------------------------------------------------------------------------
def test_isaac_order_and_joint_names(tmp_path):
    model = ym.g1_model()
    joint_perm, body_perm = ym.isaac_order(model)
    isaac_names = [ym.JOINT_NAMES[j] for j in joint_perm]
    assert isaac_names[:6] == ["left_hip_pitch_joint", "right_hip_pitch_joint", "waist_yaw_joint",
                               "left_hip_roll_joint", "right_hip_roll_joint", "waist_roll_joint"]  # fmt: skip
    assert isaac_names[-2:] == ["left_wrist_yaw_joint", "right_wrist_yaw_joint"] and body_perm[0] == 0
    raw = synthetic_raw()
    raw["joint_pos"] += np.linspace(0, 0.5, 29)  # every joint different
    clip = ym.build_clip(raw)
    isaac = {"fps": np.array([50.0]), "joint_pos": clip["joint_pos"][:, joint_perm],
             "body_pos_w": clip["body_pos_w"][:, body_perm], "body_quat_w": clip["body_quat_w"][:, body_perm]}  # fmt: skip
    np.savez(tmp_path / "isaac.npz", **isaac)
    with pytest.raises(ym.ClipError, match="try with --isaac-order"):
        ym.read_source(tmp_path / "isaac.npz")
    back = ym.read_source(tmp_path / "isaac.npz", isaac=True)
    assert np.abs(back["joint_pos"] - clip["joint_pos"]).max() < 1e-6
    mujoco_order = {"fps": np.array([50.0]), **{k: clip[k] for k in ("joint_pos", "body_pos_w", "body_quat_w")}}
    np.savez(tmp_path / "mj.npz", **mujoco_order)
    assert np.abs(ym.read_source(tmp_path / "mj.npz")["joint_pos"] - clip["joint_pos"]).max() < 1e-6
    with pytest.raises(ym.ClipError, match="without --isaac-order"):
        ym.read_source(tmp_path / "mj.npz", isaac=True)
    named = {**isaac, "joint_names": np.array(isaac_names)}
    np.savez(tmp_path / "named.npz", **named)
    assert np.abs(ym.read_source(tmp_path / "named.npz")["joint_pos"] - clip["joint_pos"]).max() < 1e-6
    # holosoma: joint_pos = full qpos (T,36), its own joint_names, 51 bodies
    qpos = np.concatenate([clip["body_pos_w"][:, 0], clip["body_quat_w"][:, 0], clip["joint_pos"][:, joint_perm]], 1)
    T = len(qpos)
    np.savez(tmp_path / "holosoma_mj.npz", fps=np.array([50]), joint_pos=qpos, joint_vel=np.zeros((T, 35)),
             body_pos_w=np.zeros((T, 51, 3)), body_quat_w=np.zeros((T, 51, 4)), joint_names=np.array(isaac_names))  # fmt: skip
    holo = ym.read_source(tmp_path / "holosoma_mj.npz")
    assert np.abs(holo["joint_pos"] - clip["joint_pos"]).max() < 1e-6
    assert np.abs(holo["root_pos"] - clip["body_pos_w"][:, 0]).max() < 1e-6


# ----------------------------------------------------------------------------------------------------------
# resampling and finite differences
# ----------------------------------------------------------------------------------------------------------
def test_finite_differences_of_linear_motion_are_exact():
    T, fps = 61, 30.0
    t = np.arange(T)[:, None] / fps
    v, qd, w = np.array([0.4, -0.2, 0.05]), np.linspace(-0.5, 0.5, 29), 0.8  # m/s, rad/s, rad/s about z
    axis = np.array([0.0, 0.6, 0.8])
    half = w * t[:, 0] / 2
    quat = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], axis=1)
    raw = ym.make_raw("linear", fps, [0, 0, 0.8] + v * t, quat, 0.1 + qd * t, "linear")
    clip = ym.build_clip(raw)
    assert len(clip["joint_pos"]) == 101  # 2 s at 50 Hz, both ends included
    assert np.abs(clip["joint_vel"] - qd).max() < 1e-5
    assert np.abs(clip["body_lin_vel_w"][:, 0] - v).max() < 1e-5
    assert np.abs(clip["body_ang_vel_w"][:, 0] - w * axis).max() < 1e-5
    # every body turns with the pelvis: all bodies' angular velocity = pelvis + joint rates; check pelvis-only
    # motion (joints fixed) gives the same world angular velocity for every body
    rigid = ym.build_clip(ym.make_raw("rigid", fps, [0, 0, 0.8] + v * t, quat, np.zeros((T, 29)), "rigid"))
    assert np.abs(rigid["body_ang_vel_w"] - w * axis).max() < 1e-5
    # velocities are np.gradient of the resampled positions
    assert np.allclose(clip["body_lin_vel_w"], np.gradient(clip["body_pos_w"].astype(np.float64), 0.02, axis=0), atol=1e-3)


def test_resample_keeps_frames_at_50hz_and_interpolates():
    raw = synthetic_raw(T=11, fps=50.0)
    rp, rq, jp = ym.resample(raw)
    assert np.array_equal(rp, raw["root_pos"]) and np.allclose(rq, raw["root_quat"]) and np.array_equal(jp, raw["joint_pos"])
    raw = synthetic_raw(T=31, fps=30.0)  # 1 s -> 51 frames
    rp, rq, jp = ym.resample(raw)
    assert len(rp) == 51 and np.allclose(rp[-1], raw["root_pos"][-1]) and np.allclose(jp[25], raw["joint_pos"][15])
    assert np.allclose(np.linalg.norm(rq, axis=1), 1.0)
    one = ym.build_clip(synthetic_raw(T=1))
    assert len(one["joint_pos"]) == 1 and not one["joint_vel"].any() and not one["body_ang_vel_w"].any()


# ----------------------------------------------------------------------------------------------------------
# libraries and split
# ----------------------------------------------------------------------------------------------------------
def make_library(d: Path, n=10) -> list[Path]:
    paths = []
    for i in range(n):
        p = d / ("sub" if i % 3 == 0 else ".") / f"clip{i:02d}.npz"
        ym.write_clip(p, ym.build_clip(synthetic_raw(T=5, seed=i)))
        paths.append(p)
    return sorted(p.resolve() for p in paths)


def test_resolve_library(tmp_path):
    lib = make_library(tmp_path / "lib")
    assert [p.resolve() for p in ym.resolve_library(tmp_path / "lib")] == sorted(lib)
    assert len(ym.resolve_library(str(tmp_path / "lib" / "clip0*.npz"))) == 6
    (tmp_path / "list.txt").write_text("# a comment\nlib/clip01.npz\n\nlib/sub  # a folder\n")
    got = [p.resolve() for p in ym.resolve_library(tmp_path / "list.txt")]
    assert got == [(tmp_path / "lib/clip01.npz").resolve()] + sorted(p for p in lib if p.parent.name == "sub")
    for bad in (tmp_path / "nothing", tmp_path / "lib" / "*.xyz"):
        with pytest.raises(ym.ClipError):
            ym.resolve_library(bad)
    (tmp_path / "bad.txt").write_text("missing.npz\n")
    with pytest.raises(ym.ClipError, match="does not exist"):
        ym.resolve_library(tmp_path / "bad.txt")


def test_split_reproducible_and_disjoint(tmp_path, capsys):
    lib = make_library(tmp_path / "lib", n=20)
    assert ym.main(["split", str(tmp_path / "lib"), "--test-fraction", "0.25", "--seed", "3"]) == 0
    train = [p.resolve() for p in ym.resolve_library(tmp_path / "lib" / "train.txt")]
    test = [p.resolve() for p in ym.resolve_library(tmp_path / "lib" / "test.txt")]
    assert len(test) == 5 and len(train) == 15
    assert not set(train) & set(test) and set(train) | set(test) == set(lib)
    first = (tmp_path / "lib" / "test.txt").read_text()
    ym.split(tmp_path / "lib", 0.25, 3, out=tmp_path / "again")
    assert [p.resolve() for p in ym.resolve_library(tmp_path / "again" / "test.txt")] == test
    ym.split(tmp_path / "lib", 0.25, 3)
    assert (tmp_path / "lib" / "test.txt").read_text() == first
    others = {tuple(ym.split(tmp_path / "lib", 0.25, s, out=tmp_path / f"s{s}")[1]) for s in range(4, 8)}
    assert len(others) > 1  # the seed matters
    with pytest.raises(ym.ClipError):
        ym.split(tmp_path / "lib", 1.5, 0)
    # a list file is a library for info and convert too
    assert len(ym.info([tmp_path / "lib" / "test.txt"])) == 5


# ----------------------------------------------------------------------------------------------------------
# synth entry point and render
# ----------------------------------------------------------------------------------------------------------
def test_synth_command_calls_synth_library(tmp_path, monkeypatch):
    called = []
    monkeypatch.setattr(ym, "synth_library", lambda out, *a, **k: called.append(out))
    assert ym.main(["synth", "--out", str(tmp_path)]) == 0 and called == [tmp_path]


@pytest.mark.parametrize("argv", [["convert", "", "--out", "x"], ["convert", "a.pkl", "--out", ""], ["info", ""],
                                  ["split", ""]])
def test_an_empty_path_is_an_error(argv, tmp_path, capsys, monkeypatch):
    """`convert "$UNSET"` must not convert the current folder (Path("") is "."): a one-line error, nothing written."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "clip.npz").write_bytes(b"")
    assert ym.main(argv) == 2
    assert "empty path" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.npz"]


def test_render_small_video(shared_dir, tmp_path):
    """In a fresh process (the GL backend is chosen when mujoco is first imported, and other tests import it)."""
    from conftest import skip_without_gl
    skip_without_gl()
    src = shared_dir / "motions/synth_srb_ik_jump.npz"
    code = (f"import sys; sys.path.insert(0, {str(Path(ym.__file__).parent)!r}); import yahmp_motions as ym\n"
            f"for s in ('.gif', '.mp4'):\n"
            f"    ym.render({str(src)!r}, {str(tmp_path)!r} + '/clip' + s, width=160, height=120, video_fps=25.0,"
            f" seconds=0.2, shadows=False)")  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    for s in (".gif", ".mp4"):
        assert (tmp_path / f"clip{s}").stat().st_size > 1000


def test_render_without_gl_says_what_would_help(tmp_path, monkeypatch, capsys):
    """Where no GL context can be made (simulated), `render` ends in one line that names what each backend said and
    the packages that would help; nothing is written."""
    def no_gl(*a, **k):
        raise RuntimeError("no OpenGL context (simulated)")
    monkeypatch.setattr(ym.mujoco, "Renderer", no_gl)
    monkeypatch.setattr(ym, "gl_probe", lambda b: f"no {b} (simulated)")
    clip = Path(ym.__file__).parent / "assets" / "motions" / "squat_slow.npz"
    assert ym.main(["render", str(clip), "--out", str(tmp_path / "v.mp4"), "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "offscreen rendering failed (RuntimeError: no OpenGL context (simulated))" in err
    assert "(EGL: no egl (simulated); OSMesa: no osmesa (simulated)): install libegl1 and libegl-mesa0" in err
    assert "or libosmesa6" in err and not list(tmp_path.iterdir())


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_stopped_convert_leaves_whole_clips_and_ends_in_one_line(tmp_path, sig):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) or SIGTERM (to the script alone) while 2
    spawned workers start and convert: exit 128 + the signal with one line and no traceback (a worker still starting
    printed one, before the workers were born ignoring SIGINT); every clip written loads, no temporary file is left,
    and the same command then converts the rest."""
    import signal
    import time
    from conftest import spawned_children
    src = tmp_path / "src"
    src.mkdir()
    q = np.tile([1.0, 0, 0, 0], (3000, 1))
    for i in range(60):  # 60 s clips at 50 fps: a few seconds of work for 2 workers
        np.savez(src / f"c{i:02d}.npz", fps=50.0, root_pos=np.tile([0, 0, 0.78], (3000, 1)), root_quat=q,
                 dof_pos=np.full((3000, 29), 0.01 * (i % 10)))
    cmd = [sys.executable, str(Path(ym.__file__)), "convert", str(src), "--out", str(tmp_path / "out"), "--workers", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as from a terminal
    t_end = time.time() + 60
    while time.time() < t_end and p.poll() is None and len(spawned_children(p.pid)) < 2:
        time.sleep(0.01)
    time.sleep(0.3)  # the pool has started; its workers import numpy and mujoco
    assert p.poll() is None, "convert ended before the signal: give it more clips"
    if sig == "SIGINT":
        os.killpg(p.pid, signal.SIGINT)
    else:
        p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + getattr(signal, sig), err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(f"stopped by {sig}: "), err
    done = sorted((tmp_path / "out").glob("*.npz")) if (tmp_path / "out").exists() else []
    assert len(done) < 60 and not list(tmp_path.rglob("*.tmp")), len(done)
    for f in done:
        ym.load_clip(f)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and f"{len(done)} already converted, converting {60 - len(done)}" in r.stdout, r.stdout

