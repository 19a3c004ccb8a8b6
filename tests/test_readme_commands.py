"""Every fenced bash command of README.md and of the docs/*.md pages, run in a tiny form, so that a page drifting from
the code fails here.

Each command (a `&&` chain counts as its parts) is either RUN (in one scratch folder laid out as the pages assume:
`data/` made by their own convert/split commands, `runs/...` by their own training commands; tiny
--num-envs/--iterations, 0.2 s of evaluation, --sim deployment with short phases), PARSED (ROS-only and
multi-GPU commands: their arguments go through the script's tyro parser), CHECKED (a file the command names
exists) or listed in NOT_RUN with the reason. A command in none of these fails the test, and so does a NOT_RUN
entry that no command of any page matches. The pages are read in a fixed order (PAGES: the README, then docs/*.md by
name) and share the scratch folder, so a page's command may use what another page's command made (`runs/nominal`,
`data/train.txt`); a command written on several pages is run once.

The files the pages tell the user to download (docs/motion-data.md, "Get the released policies and motion data") are
mapped onto ../shared where it is present ($YAHMP_SHARED points elsewhere, e.g. at a missing folder to check a lonely
clone): data/sources/<repo> -> the originals in ../shared/motions/original, policies/<file> -> ../shared/policies.
A RUN command whose downloaded input is absent is skipped alone, and the test says which and why (a warning);
the released YAHMP policy, where absent, is stood in for by the pages' own `--export-onnx` output, so the
commands that name it still run."""
import glob as globlib
import os
import pickle
import re
import shlex
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import tyro

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("YAHMP_SHARED", ROOT.parent / "shared"))
ORIGINALS = SHARED / "motions" / "original"
# download folder of docs/motion-data.md -> the copy of the same repository's files in ../shared (None: no copy there)
SOURCES = {"data/sources/LAFAN1_Retargeting_Dataset": None, "data/sources/g1-moves": "experientialtech__g1-moves",
           "data/sources/TWIST2": "amazon-far__TWIST2", "data/sources/wbc-mjlab": "wbc-mjlab__wbc-mjlab",
           "data/sources/unitree_rl_mjlab": "sesteban951__unitree_rl_mjlab", "data/sources/holosoma": None}
POLICIES = ("g1_yahmp.onnx", "twist2_1017_25k.onnx")  # policies/<name> -> ../shared/policies/<name>

NOT_RUN = {  # command (prefix) of a page -> why it is neither run nor parsed here
    "python3 -m venv .venv": "creates the virtual environment (.ci/run does it on a clean machine)",
    ".venv/bin/pip install -r requirements.txt": "installs the requirements (.ci/run does it)",
    "git clone https://github.com/": "downloads a public repository (the test maps data/sources/ onto ../shared)",
    "hf download ": "downloads a Hugging Face dataset (no copy in ../shared: its convert command is skipped)",
    "mkdir -p policies": "makes the folder of the released policies (the test links them from ../shared)",
    "cp data/sources/yahmp/assets/models/": "copies the released policies (the test links them from ../shared)",
    ".venv/bin/python -m pytest -q tests": "the test suite that runs this test",
    "python yahmp_study.py": "the study (tests/test_study.py checks the README's and docs/study.md's study commands "
                             "and runs its subcommands on tiny studies)",
    "cp tools/study.sbatch": "copies the study's sbatch template (tests/test_study.py runs docs/study.md's commands)",
    "bash tools/gpu_check.sh": "measures a GPU machine (tests/test_gpu_check.py runs it at tiny sizes on the CPU)",
    "source /opt/ros/jazzy/setup.bash": "ROS 2 set-up of the robot laptop (not a script of this repo)",
    "source ~/unitree_ros2/cyclonedds_ws/install/setup.bash": "ROS 2 set-up of the robot laptop",
    "export RMW_IMPLEMENTATION=rmw_cyclonedds_cpp": "DDS setting of the robot laptop",
    "export CYCLONEDDS_URI=": "DDS setting of the robot laptop (its network interface)",
    "python -c import rclpy; from unitree_hg.msg import LowCmd, LowState":
        "needs a ROS 2 install (tests/test_deploy_ros.py builds rclpy + unitree_hg and runs the ROS path)",
    "python3 -m venv --system-site-packages ~/yahmp-venv": "creates the robot laptop's virtual environment",
    ". ~/yahmp-venv/bin/activate": "activates the robot laptop's virtual environment",
    "pip install -r requirements.txt": "installs the requirements (.ci/run does it)",
    "wandb sync ": "uploads an offline W&B run (needs the network and an account; tests/test_watch.py reads the files)",
}
CHECKED = {"export FASTDDS_DEFAULT_PROFILES_FILE=$PWD/ros2/fastdds_interop.xml": ROOT / "ros2" / "fastdds_interop.xml"}
# the tiny form of each script's commands (appended: the last value of a flag wins)
TINY = {
    "yahmp_ppo.py": ["--num-envs", "2", "--num-steps", "2", "--num-minibatches", "1", "--update-epochs", "1",
                     "--device", "cpu"],
    "yahmp_eval.py": ["--max-seconds", "0.2", "--num-procs", "1"],
    "yahmp_deploy.py": ["--no-realtime", "--pre-damping-s", "0.1", "--approach-s", "0.2", "--duration", "0.4",
                        "--end-hold-s", "0.1", "--exit-damping-s", "0.1"],  # 0.4 s: an untrained policy falls later
    "yahmp_motions.py": [],
}
TINY["yahmp_teacher_student.py"] = list(TINY["yahmp_ppo.py"])
# the trainers refuse a flag their mode does not read (check_mode_flags): --benchmark's own, or --iterations
BENCHMARK_TINY = {"yahmp_ppo.py": ["--benchmark-iterations", "1", "--benchmark-envs", "2"],  # a sweep at 2 envs
                  "yahmp_teacher_student.py": ["--benchmark-iterations", "1"]}
RUN_DIRS = {"python yahmp_ppo.py": "runs/nominal",  # the checkpoints the later commands name
            "python yahmp_ppo.py --no-residual --history 20": "runs/nores"}
RUN_ENV = {"WANDB_MODE=offline"}  # leading assignments a command may have: the run sets them for every command
DROPPED = {"--viewer": "needs a display"}  # flags left out of the run, with the reason


PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]  # the order their commands are read and run in
WORDS: dict[str, list[str]] = {}  # command -> its shell words (filled by page_commands)
PAGES_OF: dict[str, list[str]] = {}  # command -> the pages that hold it (filled by readme_commands)


def command_words(cmd: str) -> list[str]:
    return WORDS.get(cmd) or cmd.split()


def readme_commands() -> list[str]:
    """The commands of every page of PAGES, in order, each once (the first page that holds it decides its place)."""
    out = []
    for page in PAGES:
        name = str(page.relative_to(ROOT))
        for cmd in page_commands(page):
            if cmd not in out:
                out.append(cmd)
            PAGES_OF.setdefault(cmd, [])
            if name not in PAGES_OF[cmd]:
                PAGES_OF[cmd].append(name)
    return out


def where(cmd: str) -> str:
    return f"`{cmd}` ({', '.join(PAGES_OF.get(cmd, []))})"


def page_commands(page: Path) -> list[str]:
    """The commands of the ```bash blocks of one page (a line continues while a quote is open), `&&` chains split,
    trailing comments dropped; each as its shell words joined by spaces (command_words() gives the words back, quoted
    arguments such as --hand-force-stages "0:0.0,0.3 4000:0.0,0.6" kept whole)."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", page.read_text(), re.S):
        pending = ""
        for line in block.splitlines():
            pending = f"{pending}\n{line}" if pending else line
            try:
                words = shlex.split(pending.replace("\\\n", " "), comments=True)  # `\` continues a line
            except ValueError:  # an open quote: the command goes on
                continue
            pending = ""
            part = []
            for w in words + ["&&"]:
                if w == "&&":
                    if part:
                        out.append(" ".join(part))
                        WORDS[out[-1]] = part
                    part = []
                else:
                    part.append(w)
        assert not pending, f"unclosed quote in a command of {page.name}: {pending!r}"
    return out


def classify(cmd: str) -> tuple[str, str]:
    """(kind, detail): run / parse / checked / not_run."""
    not_run = [k for k in NOT_RUN if cmd.startswith(k)]
    if not_run:
        return "not_run", NOT_RUN[not_run[0]]
    if cmd in CHECKED:
        return "checked", str(CHECKED[cmd])
    words = command_words(cmd)
    while words and words[0] in RUN_ENV:  # a leading VAR=value the run below sets for every command
        words = words[1:]
    if words[0] == "torchrun":
        return "parse", "several processes (tests/test_ppo.py runs 2 gloo ranks on the CPU)"
    script = next((w for w in words if w.startswith("yahmp_")), None)
    if words[0] in ("python", "python3", ".venv/bin/python") and script in TINY:
        if script == "yahmp_deploy.py" and "--sim" not in words:
            return "parse", "the real robot over ROS 2"
        return "run", script
    return "unknown", ""


def test_every_readme_command_is_covered():
    cmds = readme_commands()
    assert len(cmds) > 25 and cmds == readme_commands()  # the same list however often it is read
    pages = {page for c in cmds for page in PAGES_OF[c]}
    assert pages == {str(p.relative_to(ROOT)) for p in PAGES if page_commands(p)}
    assert "README.md" in pages and len(pages) > 4, pages  # the README and the docs pages with commands
    unknown = [where(c) for c in cmds if classify(c)[0] == "unknown"]
    assert not unknown, f"commands neither run, parsed nor listed in NOT_RUN: {unknown}"
    stale = [k for k in list(NOT_RUN) + list(CHECKED) if not any(c.startswith(k) for c in cmds)]
    assert not stale, f"NOT_RUN / CHECKED entries that no command of any page matches: {stale}"
    for cmd, path in CHECKED.items():
        assert path.exists(), f"{cmd}: {path} does not exist"


def _gl_env() -> dict:
    """For the video command: nothing (the script chooses MUJOCO_GL, EGL or OSMesa) where either can make a context
    here, else no_gl (the command runs without --video, and says so)."""
    import yahmp_eval
    return {"no_gl": "1"} if all(yahmp_eval.gl_probe(b) for b in ("egl", "osmesa")) else {}


def _sources(work: Path):
    """The source files the pages' convert commands name, small (1 s of a built-in clip)."""
    with np.load(ROOT / "assets" / "motions" / "squat_slow.npz") as z:
        q, pos, quat = z["joint_pos"][:50], z["body_pos_w"][:50, 0], z["body_quat_w"][:50, 0]
        mjlab = {k: z[k][:50] if z[k].ndim else z[k] for k in z.files}
    (work / "path/to/gmr_or_twist2").mkdir(parents=True)
    with open(work / "path/to/gmr_or_twist2/dance1.pkl", "wb") as f:  # GMR: root_rot x, y, z, w
        pickle.dump({"fps": 50.0, "root_pos": pos, "root_rot": quat[:, [1, 2, 3, 0]], "dof_pos": q}, f)
    (work / "path/to/lafan1_csv").mkdir(parents=True)
    idx = np.round(np.arange(30) * 50 / 30).astype(int)  # 30 Hz, as --fps 30 says
    np.savetxt(work / "path/to/lafan1_csv/walk1.csv",
               np.concatenate([pos[idx], quat[idx][:, [1, 2, 3, 0]], q[idx]], 1), delimiter=",")
    (work / "path/to/mjlab_npz").mkdir(parents=True)
    np.savez(work / "path/to/mjlab_npz/squat1.npz", **mjlab)


def _downloads(work: Path) -> dict:
    """Lay out the pages' downloads in `work` from ../shared where it has them: data/sources/<repo> and
    policies/<file> as links. Returns {path of the pages: why it is absent} for the rest."""
    absent = {}
    (work / "data" / "sources").mkdir(parents=True)
    for path, copy in SOURCES.items():
        if copy and (ORIGINALS / copy).is_dir():
            (work / path).symlink_to(ORIGINALS / copy)
        else:
            absent[path] = f"{ORIGINALS / copy} is absent" if copy else f"{SHARED} holds no copy of it"
    (work / "policies").mkdir()
    for name in POLICIES:
        if (SHARED / "policies" / name).is_file():
            (work / "policies" / name).symlink_to(SHARED / "policies" / name)
        elif name == "g1_yahmp.onnx":  # a stand-in with the same metadata, made by the pages' --export-onnx
            (work / "policies" / name).symlink_to(work / "runs/nominal/checkpoint.onnx")
            print(f"policies/{name}: {SHARED / 'policies' / name} is absent; runs/nominal/checkpoint.onnx stands in")
        else:
            absent[f"policies/{name}"] = f"{SHARED / 'policies' / name} is absent"
    return absent


def _absent_input(args: list[str], absent: dict, work: Path):
    """(path of the pages, why) of the first downloaded input of a command that is not there, else None."""
    for a in args:
        for path, why in absent.items():
            if a == path or a.startswith(path + "/"):
                return a, why
        if a.startswith(("data/sources/", "policies/")) and not (globlib.glob(str(work / a)) or (work / a).exists()):
            return a, "not found"
    return None


def _parse(script: str, args: list[str]):
    """The arguments through the script's own tyro parser (what the command line would do before any work)."""
    if script == "yahmp_motions.py":
        import yahmp_motions as M
        commands = {"convert": M.Convert, "info": M.Info, "split": M.Split, "synth": M.Synth, "view": M.View,
                    "render": M.Render}
        return tyro.extras.subcommand_cli_from_dict(commands, args=args)
    mod = __import__(script[:-3])
    if script == "yahmp_eval.py":
        args = mod._merge_repeated_flags(args)
    return tyro.cli(mod.Args, args=args)


def test_readme_commands_parse(capsys):
    """Fast (the default suite): every command of the scripts on the README and the docs pages, run or parsed by
    test_readme_commands_run, has arguments its script's parser takes, so a renamed or removed flag fails here at
    once."""
    failed, parsed = [], 0
    for cmd in readme_commands():
        kind, _ = classify(cmd)
        if kind not in ("run", "parse"):
            continue
        parsed += 1
        words = command_words(cmd)
        script = next(w for w in words if w.startswith("yahmp_"))
        try:
            _parse(script, [w for w in words[words.index(script) + 1:] if w not in DROPPED])
        except SystemExit as e:
            failed.append(f"{where(cmd)} (exit {e.code}): {capsys.readouterr().err.strip()[-300:]}")
    assert not failed, "commands the scripts' parsers refuse:\n" + "\n".join(failed)
    assert parsed > 40, parsed  # the scripts' commands of every page (46 today)


@pytest.mark.skipif(not os.environ.get("YAHMP_SLOW"),
                    reason="slow (every command of the README and docs/ run, about 4 min on 2 CPU cores; CI runs it): "
                           "YAHMP_SLOW=1")
def test_readme_commands_run(tmp_path):
    """Runs (or parses) every command of the README and the docs pages in dependency order: motions, training,
    evaluation, deployment (within each, the README's first, then the pages' in PAGES order), in one scratch folder."""
    work = tmp_path
    (work / "assets").symlink_to(ROOT / "assets")  # the scripts' default --motions assets/motions
    (work / "docs").symlink_to(ROOT / "docs")  # clip lists and the developer set's categories the pages name
    _sources(work)
    absent = _downloads(work)
    skipped = []
    gl = _gl_env()
    order = {"yahmp_motions.py": 0, "yahmp_ppo.py": 1, "yahmp_teacher_student.py": 1, "yahmp_eval.py": 2,
             "yahmp_deploy.py": 3}
    cmds = [(c, *classify(c)) for c in readme_commands()]

    def rank(x):  # every page's convert before any info/split (they read the clips all converts made)
        words = command_words(x[0])
        later = x[2] == "yahmp_motions.py" and words[words.index(x[2]) + 1] != "convert"
        return order[x[2]] + 0.5 * later

    runs = sorted([x for x in cmds if x[1] == "run"], key=rank)
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "WANDB_DIR")}
    env["PYTHONWARNINGS"] = "ignore"
    env["WANDB_MODE"] = "offline"  # --track writes its W&B run into the run directory (no network, no account)
    for i, (cmd, _, script) in enumerate(runs):
        words = command_words(cmd)
        args = words[words.index(script) + 1:]
        missing = _absent_input(args, absent, work)
        if missing:  # this command alone; the rest still run
            skipped.append((cmd, *missing))
            print(f"skipped {where(cmd)}: {missing[0]}: {missing[1]}")
            continue
        subst = {"runs/X/checkpoint.pt": "runs/nominal/checkpoint.pt", "runs/x/model.pt": "runs/nominal/checkpoint.pt",
                 "A.pt": "runs/nominal/checkpoint.pt"}
        if script == "yahmp_eval.py" and "--video" in args:  # the first window of a test clip
            first = next(ln for ln in (work / "data/test.txt").read_text().splitlines() if not ln.startswith("#"))
            stem = Path(first.strip()).stem
            subst[args[args.index("--video") + 1]] = f"{stem}@0s"
        args = [subst.get(a, a) for a in args if a not in DROPPED]
        extra = list(TINY[script])
        if script == "yahmp_motions.py" and args[0] == "convert":
            extra += ["--workers", "1"]  # no process pool for a few tiny clips
        if script in ("yahmp_ppo.py", "yahmp_teacher_student.py"):
            if "--export-onnx" in args:
                extra = []  # (it reads no other flag)
            elif "--benchmark" in args:
                extra += BENCHMARK_TINY[script]
            elif "--resume" in args:
                extra += ["--iterations", "2"]  # one more iteration (the total)
            else:
                extra += ["--iterations", "1"] + (["--run-dir", RUN_DIRS.get(cmd, f"runs/cmd{i}")]
                                                  if "--run-dir" not in args else [])
        if script == "yahmp_eval.py" and "--out" not in args:
            extra += ["--out", f"runs/eval{i}"]
        if script == "yahmp_eval.py" and "--video" in args and "no_gl" in gl:
            warnings.warn(f"no offscreen GL: `{cmd}` runs without --video")
            j = args.index("--video")
            del args[j:j + 2]
        if script == "yahmp_deploy.py":
            (work / "clips").mkdir(exist_ok=True)
            shutil.copy(work / "data/clips/squat1.npz", work / "clips/dance.npz")
        r = subprocess.run([sys.executable, str(ROOT / script), *args, *extra], cwd=work, capture_output=True,
                           text=True, timeout=600, env={**env, **{k: v for k, v in gl.items() if k != "no_gl"}})
        assert r.returncode == 0, f"command {where(cmd)} failed (rc {r.returncode}):\n{(r.stdout + r.stderr)[-3000:]}"
        if script == "yahmp_eval.py" and "--video" in args:
            assert list((work / "runs/eval_a").glob("video_*")), f"`{cmd}` wrote no video"
    assert (work / "runs/nominal/checkpoint.onnx").exists() and (work / "runs/nores/checkpoint.pt").exists()
    assert (work / "runs/eval_a/summary.json").exists() and (work / "data/train.txt").exists()
    if skipped:  # said, not hidden: which commands did not run here and why
        warnings.warn("commands skipped (a downloaded input is absent):\n" +
                      "\n".join(f"  {where(cmd)}: {path}: {why}" for cmd, path, why in skipped))
    assert all(path.startswith(("data/sources/", "policies/")) for _, path, _ in skipped)
    # ROS-only and multi-GPU commands: their arguments parse (the scripts' own tyro parsers)
    import yahmp_deploy as D
    import yahmp_ppo as Y
    parsed = 0
    for cmd, kind, _ in cmds:
        if kind != "parse":
            continue
        words = command_words(cmd)
        script = next(w for w in words if w.startswith("yahmp_"))
        args = words[words.index(script) + 1:]
        mod = {"yahmp_deploy.py": D, "yahmp_ppo.py": Y}[script]
        a = tyro.cli(mod.Args, args=args)
        assert isinstance(a, mod.Args)
        parsed += 1
    assert parsed >= 3
    assert shutil.which("torchrun") or (Path(sys.executable).parent / "torchrun").exists()
