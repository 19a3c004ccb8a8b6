"""FORMATS.md against the code: every table a reader relies on (joint order, default pose, gains, motor classes,
body order, clip keys, observation layouts, checkpoint meta, actor state_dict) is compared with the objects the
scripts build, so the document cannot drift. The checkpoint's and the ONNX file's own keys are checked where a
test writes them (tests/test_ppo.py::test_short_run_writes_events_and_checkpoint_that_resumes)."""
import re

import mujoco
import numpy as np
import pytest

import yahmp_motions as M
import yahmp_ppo as Y
import yahmp_teacher_student as TS
from conftest import backticked, formats_sections

DOC = formats_sections()
YAHMP1 = "yahmp-1 (`yahmp_ppo.py`, and the student of `yahmp_teacher_student.py`)"  # section headings
TEACHER1 = "yahmp-teacher-1 (`yahmp_teacher_student.py --stage teacher`: `<run>/teacher/checkpoint.pt`)"


def test_joint_order_default_pose_and_gains():
    (rows,) = DOC["Joint order"]
    mech, stiff = Y.actuation_profile("mechanics"), Y.actuation_profile("stiff")
    assert [backticked(r[1])[0] for r in rows[1:]] == Y.JOINT_NAMES
    for r in rows[1:]:
        j = int(r[0])
        n = Y.JOINT_NAMES[j]
        assert r[2] == Y.joint_motor(n), n
        assert float(r[3]) == pytest.approx(float(Y.DEFAULT_JOINT_POS[j]), abs=1e-6), n
        for col, val, tol in [(4, mech["kp"][j], 0.005), (5, mech["kd"][j], 5e-4), (6, mech["action_scale"][j], 5e-5),
                              (7, stiff["kp"][j], 0), (8, stiff["kd"][j], 0)]:
            assert abs(float(r[col]) - val) <= tol + 1e-9, (n, rows[0][col])


def test_motor_classes():
    (rows,) = DOC["Motor classes"]
    assert {r[0]: (float(r[1]), float(r[2])) for r in rows[1:]} == Y.MOTORS
    for r in rows[1:]:
        assert int(r[3].split(":")[0]) == sum(Y.joint_motor(n) == r[0] for n in Y.JOINT_NAMES)
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))  # the armature the table names is the model's
    np.testing.assert_allclose(m.dof_armature[6:], [Y.MOTORS[Y.joint_motor(n)][0] for n in Y.JOINT_NAMES])


def test_body_order_and_roles():
    (rows,) = DOC["Body order"]
    m = mujoco.MjModel.from_xml_path(str(Y.SCENE_XML))
    names = [backticked(r[1])[0] for r in rows[1:]]
    assert names == [m.body(i).name for i in range(1, m.nbody)] == M.BODY_NAMES
    assert [int(r[0]) for r in rows[1:]] == list(range(30))
    tracked = {int(r[2]): backticked(r[1])[0] for r in rows[1:] if r[2]}
    assert [tracked[i] for i in range(13)] == Y.TRACKED_BODIES
    assert {backticked(r[1])[0] for r in rows[1:] if r[3] == "yes"} == set(Y.EVAL_BODIES)
    assert [backticked(r[1])[0] for r in rows[1:] if "foot" in r[4]] == Y.FEET
    assert {backticked(r[1])[0] for r in rows[1:] if "end effector" in r[4]} == set(Y.EE_BODIES)


def test_clip_keys_shapes_dtypes_match_a_builtin_clip(repo_root):
    (rows,) = DOC["Motion clip"]
    keys = [backticked(r[0])[0] for r in rows[1:]]
    assert tuple(keys) == M.CLIP_KEYS
    path = sorted((repo_root / "assets" / "motions").glob("*.npz"))[0]
    with np.load(path) as z:
        T = len(z["joint_pos"])
        for r in rows[1:]:
            k, shape, dtype = backticked(r[0])[0], r[1], r[2]
            want = tuple(T if s.strip() == "T" else int(s) for s in shape.strip("()").split(",") if s.strip())
            assert z[k].shape == want, k
            assert (z[k].dtype.kind == "U") if dtype == "str" else (z[k].dtype == np.dtype(dtype)), k
        assert float(z["fps"]) == 50.0


def _slices(text: str) -> list:
    lo_hi = []
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        lo_hi.append((int(a), int(b or a) + 1))
    return lo_hi


def test_command_table_sizes():
    (rows,) = DOC["Motion command c_t (eq. 2)"]
    for col, dim in ((0, 64), (1, 35)):
        spans = [_slices(r[col])[0] for r in rows[1:] if r[col] != "-"]
        assert spans[0][0] == 0 and all(a[1] == b[0] for a, b in zip(spans, spans[1:])) and spans[-1][1] == dim
    assert Y.obs_layout(True, 10)["command_dim"] == 64 and Y.obs_layout(False, 10)["command_dim"] == 35


def test_actor_input_table_is_obs_layout():
    (rows,) = DOC["Actor input (`obs`, `obs_layout`)"]
    doc = {backticked(r[0])[0]: [int(x) for x in re.findall(r"\d+", r[1])] for r in rows[1:]}
    assert doc == Y.obs_layout(True, 10)["obs_layout"]
    assert all(int(r[2]) == doc[backticked(r[0])[0]][1] - doc[backticked(r[0])[0]][0] for r in rows[1:])


def test_privileged_and_teacher_layouts():
    rows = DOC["Critic input"][0]
    spans = [_slices(r[0])[0] for r in rows[1:]]
    assert all(s[1] - s[0] == int(r[1]) for s, r in zip(spans, rows[1:]))
    assert spans[0][0] == 0 and all(a[1] == b[0] for a, b in zip(spans, spans[1:])) and spans[-1][1] == Y.PRIVILEGED_DIM
    text = (Y.ROOT / "FORMATS.md").read_text()
    nominal = text[text.index("(K = 12, s = 4)"):]
    nominal = nominal[:nominal.index("\n\n")]
    doc = {k: [int(a), int(b)] for k, a, b in re.findall(r"`(\w+)` \[(\d+), (\d+)\)", nominal)}
    lay = TS.teacher_layout(True, 10, 12)
    assert doc == {k: v for k, v in lay["teacher_obs_layout"].items() if k in doc} and len(doc) >= 4
    assert str(lay["teacher_obs_dim"]) in DOC[TEACHER1][0][2][2]


def test_checkpoint_meta_tables():
    (top, meta) = DOC[YAHMP1]
    assert [k for r in meta[1:] for k in backticked(r[0])] == list(Y.checkpoint_meta(Y.Args()))
    (extra,) = DOC[TEACHER1]
    tmeta = TS.teacher_meta(TS.Args())
    base = Y.checkpoint_meta(Y.Args())
    assert [k for r in extra[1:] for k in backticked(r[0])] == [k for k in tmeta if k not in base]
    assert set(tmeta) >= set(Y.checkpoint_meta(Y.Args()))


def test_actor_state_dict_table():
    (rows,) = DOC["Actor network"]
    sd = Y.Actor(157, 10).state_dict()
    doc = [k for r in rows[1:] for k in backticked(r[0])]
    assert sorted({k.rsplit(".", 1)[0] if k.rsplit(".", 1)[-1] in ("weight", "bias") else k for k in sd}) == sorted(doc)
    for r in rows[1:]:
        shape = re.match(r"\(([\d, ]*(block_dim|obs_dim|32 L)?[\d, ]*)\)", r[1])
        if shape and "32 L" not in r[1]:
            k = backticked(r[0])[0]
            got = tuple(sd[k].shape if k in sd else sd[k + ".weight"].shape)
            want = tuple(int(x) if x.strip().isdigit() else {"block_dim": 157, "obs_dim": 1727}[x.strip()]
                         for x in shape.group(1).split(",") if x.strip())
            assert got == want, k
    assert tuple(sd["encoder.net.5.weight"].shape) == (128, 32 * 3)  # L = 3 for H = 10


def checkpoint_keys() -> set:
    """The top-level keys of a yahmp-1 checkpoint FORMATS.md lists (test_ppo's short run compares them)."""
    return {backticked(r[0])[0] for r in DOC[YAHMP1][0][1:]}


def onnx_keys() -> set:
    """The metadata_props keys of an exported ONNX FORMATS.md lists (test_ppo's short run compares them)."""
    return {k for r in DOC["ONNX metadata"][0][1:] for k in backticked(r[0])}


def test_no_spec_or_issue_citations(repo_root):
    """Comments cite FORMATS.md sections or the paper's equations/tables, never a spec file or an issue number
    (neither is part of the repository)."""
    pattern = re.compile(r"\b" + "SP" + r"EC\b|\bissues? " + r"\d")
    files = sorted(repo_root.glob("*.py")) + sorted((repo_root / "tests").glob("*.py")) + [repo_root / "README.md",
                                                                                          repo_root / "FORMATS.md"]
    files += sorted((repo_root / "docs").glob("*.md"))  # the README's pages
    hits = [f"{f.name}:{i + 1}" for f in files for i, line in enumerate(f.read_text().splitlines())
            if pattern.search(line)]
    assert not hits, hits
    readme = (repo_root / "README.md").read_text()
    assert "(FORMATS.md)" in readme  # linked from the README
