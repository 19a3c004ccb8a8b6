"""yahmp_study.py (docs/study.md): the study's runs, commands and bad input (fast); then, behind YAHMP_SLOW=1, real
studies on the CPU (two variants x one seed, a few iterations, --sim mujoco, 8 envs): `run` stopped with Ctrl-C
mid-run and started again (the stopped run continues from its checkpoint, the finished one is not run again),
`table` on held-out clips (its numbers equal yahmp_eval.py's own table of the same checkpoints; a second call reuses
the evaluations); and a real single-node SLURM (munged, slurmctld, slurmd from Debian's slurm-wlm and munge, as
processes with a generated slurm.conf in a temporary folder): an array of two runs, one requeued mid-run with
`scontrol requeue`, the other sent the time limit's USR1; both resume from their checkpoints to the target, and
`table` reads both. The SLURM test skips, saying why, where the daemons are absent, and fails instead with
YAHMP_REQUIRE_SLURM=1 (.ci/run)."""
import csv
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import yahmp_eval as E
import yahmp_study as S

ROOT = Path(__file__).resolve().parents[1]
STUDY = str(ROOT / "yahmp_study.py")
TRAIN_CLIP = str(ROOT / "assets" / "motions" / "stand_sway.npz")
TINY = ["--num-envs", "8", "--num-steps", "8", "--update-epochs", "1", "--num-minibatches", "1", "--sim", "mujoco",
        "--device", "cpu"]
SLOW = pytest.mark.skipif(not os.environ.get("YAHMP_SLOW"),
                          reason="slow (real studies on the CPU, about 6 min on 2 cores; CI runs it): YAHMP_SLOW=1")


def one_line_error(argv: list[str], *, cwd: Path = ROOT) -> str:
    """The study's refusal of argv: exit status, one line starting with `error:`, no traceback."""
    r = subprocess.run([sys.executable, STUDY, *argv], capture_output=True, text=True, cwd=cwd, timeout=300)
    assert r.returncode != 0, r.stdout
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def refusal(argv: list[str]) -> str:
    """The same in this process (faster): the SystemExit message of S.main."""
    with pytest.raises(SystemExit) as e:
        S.main(argv)
    msg = str(e.value.code)
    assert msg.startswith("error: ") and "\n" not in msg, msg
    return msg


def short_clips(folder: Path, names=("squat_slow", "wave_left"), frames: int = 50) -> Path:
    """Held-out test clips: the first second of built-in clips the tiny studies do not train on."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        with np.load(ROOT / "assets" / "motions" / f"{name}.npz") as z:
            arrays = {k: z[k][:frames] if z[k].ndim >= 2 else z[k] for k in z.files}
        np.savez(folder / f"{name}_1s.npz", **arrays)
    return folder


def record_runs(root: Path, argv: list[str]) -> list:
    """The runs of a study with their study_run.json written, as `run` and `slurm` write it before starting them."""
    cmd, extra = S.parse(["plan", "--root", str(root), *argv])
    runs = S.study_runs(cmd, extra)
    for r in runs:
        r.run_dir.mkdir(parents=True, exist_ok=True)
        S.write_atomic(r.run_dir / "study_run.json", json.dumps(r.record()))
    return runs


# ------------------------------------------------------------------------------------------------ fast
def test_plan_is_the_papers_study(capsys, tmp_path):
    """Defaults: the paper's eight variants x seeds 1 and 2, the teacher-student through its own trainer, every
    command ending with --resume of its run directory; future and custom variants; pass-through trainer flags."""
    S.main(["plan", "--root", str(tmp_path / "s")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "16 runs: 16 not started"
    names = [ln.split()[0] for ln in lines[:-1]]
    assert names == [f"{v}-s{s}" for v in ("nominal", "pos-ref-only", "no-history", "history-20", "no-residual",
                                          "stiff", "hand-force", "teacher-student") for s in (1, 2)]
    flags = {"nominal": "", "pos-ref-only": "--no-ref-vel", "no-history": "--history 0", "history-20": "--history 20",
             "no-residual": "--no-residual", "stiff": "--actuation stiff", "hand-force": "--hand-force"}
    for ln in lines[:-1]:
        name = ln.split()[0]
        variant, seed = name.rsplit("-s", 1)
        cmd = ln[ln.index(sys.executable if sys.executable in ln else "python"):]
        script = "yahmp_teacher_student.py" if variant == "teacher-student" else "yahmp_ppo.py"
        assert f" {script} {flags.get(variant, '')}".replace("  ", " ") in cmd, ln
        assert cmd.endswith(f"--seed {seed} --motions assets/motions --resume {tmp_path / 's' / name}"), ln
        assert "not started" in ln and str(tmp_path / "s" / name) in ln
    S.main(["plan", "--root", str(tmp_path / "s"), "--variants", "future", "wide=--history 20 --no-residual",
            "tsh=yahmp_teacher_student.py --history 0", "--seeds", "7", "--iterations", "3", "--num-envs", "8"])
    out = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in out[:-1]] == ["future-s7", "wide-s7", "tsh-s7"]
    assert "yahmp_ppo.py --future 12 --seed 7" in out[0]
    assert "yahmp_ppo.py --history 20 --no-residual --seed 7" in out[1]
    assert "yahmp_teacher_student.py --history 0 --seed 7" in out[2]
    assert all("--iterations 3 --num-envs 8 --resume" in ln for ln in out[:-1])


def test_bad_input_is_one_line(tmp_path):
    """Each refusal is one line naming the flag or file and the problem, before anything starts or is written."""
    root = tmp_path / "s"
    assert "unknown variant 'bogus'" in refusal(["plan", "--root", str(root), "--variants", "bogus"])
    msg = refusal(["plan", "--root", str(root), "--variants", "x=--histroy 3"])  # the trainer's own parser
    assert "variant x" in msg and "yahmp_ppo.py refuses" in msg and "--histroy" in msg
    msg = refusal(["run", "--root", str(root), "--variants", "x=--history 2"])  # the trainer's own validate()
    assert "variant x" in msg and "--history 2: must be >= 4" in msg
    msg = refusal(["plan", "--root", str(root), "--variants", "ts=yahmp_teacher_student.py --actuation soft"])
    assert "variant ts" in msg and "yahmp_teacher_student.py refuses" in msg and "'soft'" in msg
    assert "--seed is not for a study run" in refusal(["plan", "--root", str(root), "--seed", "3"])
    assert "design axis" in refusal(["plan", "--root", str(root), "--no-residual"])
    assert "--resume is not for a study run" in refusal(["plan", "--variants", "x=--resume foo"])
    assert "nope" in refusal(["plan", "--root", str(root), "--motions", str(tmp_path / "nope")])
    assert not root.exists()  # nothing was written
    # a run directory that holds another study's run, or files no study wrote
    record_runs(root, ["--variants", "nominal", "--seeds", "1", "--num-envs", "8"])
    msg = refusal(["plan", "--root", str(root), "--variants", "nominal", "--seeds", "1", "--num-envs", "16"])
    assert f"{root / 'nominal-s1'} holds another study's run" in msg and "--num-envs 8" in msg
    S.main(["plan", "--root", str(root), "--variants", "nominal", "--seeds", "1", "--num-envs", "8",
            "--iterations", "5", "--save-every", "7", "--device", "cpu"])  # longer, elsewhere: the same run
    (root / "stiff-s1").mkdir()
    (root / "stiff-s1" / "checkpoint.pt").write_bytes(b"")
    msg = refusal(["run", "--root", str(root), "--variants", "stiff", "--seeds", "1"])
    assert "stiff-s1 holds files that yahmp_study.py did not start" in msg
    # table: no --motions, no finished run, test clips that are training clips
    assert "table needs --motions" in refusal(["table", "--root", str(root)])
    clips = short_clips(tmp_path / "clips")
    msg = refusal(["table", "--root", str(root), "--motions", str(clips)])
    assert f"no finished run in {root}" in msg
    overlap = tmp_path / "overlap"
    overlap.mkdir()
    shutil.copy(ROOT / "assets" / "motions" / "stand_quiet.npz", overlap / "copy_of_a_training_clip.npz")
    shutil.copy(clips / "squat_slow_1s.npz", overlap)
    msg = refusal(["table", "--root", str(root), "--motions", str(overlap)])  # nominal-s1 trains on assets/motions
    assert "1 test clip(s) are training clips of nominal-s1" in msg and "copy_of_a_training_clip.npz" in msg
    assert "unknown flag(s) --num-envs" in refusal(["table", "--root", str(root), "--motions", str(clips),
                                                    "--num-envs", "8"])
    # the same through the command line: exit status, one line, no traceback
    assert "unknown variant" in one_line_error(["run", "--variants", "nominal", "bogus", "--root", str(root)])


def test_slurm_script(capsys, tmp_path):
    """--dry-run prints the filled template: the array of the unfinished runs, --requeue, the signal before the time
    limit, each task's run directory and command (--resume of it); bash reads it; a template without the fields is
    refused."""
    S.main(["slurm", "--root", str(tmp_path / "s"), "--dry-run", "--iterations", "100"])
    script = capsys.readouterr().out
    for line in ("#SBATCH --array=0-15", "#SBATCH --requeue", "#SBATCH --signal=B:USR1@120", "#SBATCH --gres=gpu:1",
                 "#SBATCH --open-mode=append", f"#SBATCH --output={(tmp_path / 's' / 'slurm').absolute()}/%A_%a.out",
                 "scontrol requeue", "trap 'kill -TERM \"$pid\" 2>/dev/null' TERM"):
        assert line in script, line
    cases = re.findall(r"^  (\d+)\) RUN_DIR=(\S+)  # (\S+)\n     CMD=\((.*)\) ;;$", script, re.M)
    assert [int(c[0]) for c in cases] == list(range(16))
    for _, run_dir, name, cmd in cases:
        words = shlex.split(cmd)
        assert words[-2:] == ["--resume", run_dir] and run_dir.endswith(name) and "--iterations" in words
    assert subprocess.run(["bash", "-n"], input=script, text=True).returncode == 0
    assert not (tmp_path / "s").exists()  # a dry run writes nothing
    bad = tmp_path / "bad.sbatch"
    bad.write_text("#!/bin/bash\n#SBATCH --array={{ARRAY}}\n")
    assert "lacks the field(s) {{JOB_NAME}}" in refusal(["slurm", "--root", str(tmp_path / "s"), "--template",
                                                          str(bad), "--dry-run"])


def test_table_metrics_are_yahmp_evals():
    """The study reads yahmp_eval.py's per_clip.csv: its metric names and headers are the evaluation's."""
    assert S.ERROR_METRICS == E.ERROR_METRICS and S.TORQUE_METRICS == E.TORQUE_METRICS
    assert all(S.HEADERS[k] == E.HEADERS[k] for k in S.ERROR_METRICS)
    assert set(E.PER_CLIP_COLS) >= {"clip", "valid", "success", "flag", *S.ERROR_METRICS, *S.TORQUE_METRICS}


def test_a_failed_run_is_reported_and_retried(tmp_path):
    """A run whose trainer fails (here a clip that is no npz file) is listed at the end with the last lines of its
    log (exit 1); `plan` says failed; the same `run` command tries it again."""
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a zip file")
    argv = ["run", "--root", str(tmp_path / "s"), "--variants", "nominal", "--seeds", "1", "--motions", str(bad),
            "--iterations", "2", *TINY]
    r = subprocess.run([sys.executable, STUDY, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "nominal-s1 FAILED (exit 1), the last lines of" in r.stdout and f"error: {bad}: cannot read" in r.stdout
    assert "run it again to retry the failed runs" in r.stdout
    plan = subprocess.run([sys.executable, STUDY, "plan", *argv[1:]], cwd=ROOT, capture_output=True, text=True)
    assert re.search(r"^nominal-s1\s+failed \(exit 1\) at iteration 0 of 2", plan.stdout, re.M), plan.stdout


def test_table_arithmetic():
    """Seeds averaged per motion before the mean and std over motions; changes relative to the first row; bold
    lowest; the per-seed signs of the trends check; Holm over the paired tests (as yahmp_eval.py's holm)."""
    def clips(values):  # per_clip.csv rows of two motions with e_q = values
        return {c: {"clip": c, "valid": "True", "success": "True", "flag": "", **{k: "1.0" for k in
                    S.ERROR_METRICS + S.TORQUE_METRICS}, "e_q": str(v)} for c, v in zip(("a", "b"), values)}
    nominal = S.Row("nominal", "Nominal", {1: clips([1.0, 3.0]), 2: clips([3.0, 5.0])})
    better = S.Row("x", "X", {1: clips([0.5, 2.5]), 2: clips([3.5, 5.5])})  # seed 1 lower, seed 2 higher
    t = S.metric_table([nominal, better], ["e_q"])
    assert t[0]["e_q"]["mean"] == 3.0 and t[0]["e_q"]["std"] == 1.0  # motions a = 2, b = 4
    assert t[1]["e_q"]["mean"] == 3.0 and t[1]["e_q"]["rel"] == 0.0 and t[0]["e_q"]["bold"] and t[1]["e_q"]["bold"]
    s1 = S.metric_table([nominal, better], ["e_q"], seed=1)
    assert s1[1]["e_q"]["rel"] == pytest.approx(-0.25) and s1[1]["e_q"]["bold"] and not s1[0]["e_q"]["bold"]
    tr = S.trends([nominal, better], [1, 2])[0]
    assert tr["e_q"]["rel"] == pytest.approx([-0.25, 0.125]) and not tr["e_q"]["consistent"]
    assert tr["e_base_p"]["rel"] == [0.0, 0.0] and tr["e_base_p"]["consistent"]
    assert "**3.000 ± 1.000** (+0%)" in S.render_table(t, ["e_q"], False)[3]
    for p in ([0.01, 0.04, 0.03, 0.5], [], list(np.random.default_rng(0).uniform(0, 0.2, 9))):
        assert S.holm(p) == E.holm(p)


def doc_commands() -> list[list[str]]:
    """The commands (words) of the fenced bash blocks of docs/study.md, then the study commands of README.md."""
    out = []
    for doc in ("docs/study.md", "README.md"):
        for block in re.findall(r"```bash\n(.*?)```", (ROOT / doc).read_text(), re.S):
            pending = ""
            for line in block.replace("\\\n", " ").splitlines():
                pending = f"{pending}\n{line}" if pending else line
                try:
                    words = shlex.split(pending, comments=True)
                except ValueError:  # an open quote: the command goes on
                    continue
                pending = ""
                if words and (doc == "docs/study.md" or "yahmp_study.py" in words):
                    out.append(words)
    return out


def test_doc_commands_work(tmp_path, monkeypatch, capsys):
    """Every command of docs/study.md (and the study commands of the README), in a folder laid out as they assume:
    the split and the copy of the template run; `plan`, `run` and `slurm` check their whole study (every run through
    its trainer's parser, the clips, the template; slurm as --dry-run); `table` parses and its clips exist. The slow
    tests below run the same subcommands for real."""
    monkeypatch.chdir(tmp_path)
    for name in ("assets", "tools"):
        (tmp_path / name).symlink_to(ROOT / name)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "clips").symlink_to(ROOT / "assets" / "motions")
    import yahmp_motions as M
    seen = set()
    for words in doc_commands():
        if words[0] == "cp":
            shutil.copy(words[1], words[2])
            continue
        assert words[0] == "python" and words[1] in ("yahmp_motions.py", "yahmp_study.py"), words
        if words[1] == "yahmp_motions.py":
            assert M.main(words[2:]) == 0
            continue
        cmd, extra = S.parse(words[2:])
        seen.add(words[2])
        if isinstance(cmd, S.Table):  # (its --root holds no study here)
            assert not extra and Path(cmd.motions).exists(), words
            continue
        S.validate(cmd)
        runs = S.study_runs(cmd, extra)
        assert runs and all(r.command()[-1] == str(r.run_dir) for r in runs)
        if isinstance(cmd, S.Slurm):
            S.main([*words[2:], "--dry-run"])
            assert "#SBATCH --array=0-" in capsys.readouterr().out
    assert seen == {"plan", "run", "slurm", "table"}


# ------------------------------------------------------------------------------------------------ slow: on this machine
def wait_for(pred, timeout: float, what: str, poll: float = 0.5):
    t_end = time.time() + timeout
    while time.time() < t_end:
        if pred():
            return
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def log_has(path: Path, pattern: str) -> bool:
    return path.is_file() and re.search(pattern, path.read_text(errors="replace"), re.M) is not None


def iteration(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=False)["iteration"])


@SLOW
def test_local_study_stops_continues_and_tabulates(tmp_path):
    """docs/study.md's tiny CPU study, its two commands as written there (in a temporary --root). `run` (one
    worker): Ctrl-C while the second run trains stops it cleanly (130, how to continue); the same command again
    skips the finished run (not started again: one attempt in its log, its checkpoint untouched) and continues the
    stopped one from its checkpoint to the target. `table --partial` before that shows the stopped run at its
    iteration; `table` evaluates both on a held-out clip: the ablation and torque tables, box plots, tests, equal to
    yahmp_eval.py's own table of the two checkpoints; a second `table` reuses the evaluations; a second seed adds
    the per-seed tables and the trends check."""
    root = tmp_path / "tiny_study"
    tiny = [w for w in doc_commands() if "runs/tiny_study" in w]  # docs/study.md's CPU study, as written there
    assert [w[2] for w in tiny] == ["run", "table"]
    argv, table = ([str(root) if a == "runs/tiny_study" else a for a in w[2:]] for w in tiny)
    t0 = time.time()
    p = subprocess.Popen([sys.executable, STUDY, *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    stiff_log = root / "stiff-s1" / "train.log"
    wait_for(lambda: log_has(stiff_log, r"^it\s+1/10 "), 400, "the second run's first iteration")
    p.send_signal(signal.SIGINT)
    out = p.communicate(timeout=200)[0]
    assert p.returncode == 130, out
    assert "stopped (signal 2): every run checkpointed; continue with:" in out and "Traceback" not in out, out
    nominal_ck = root / "nominal-s1" / "checkpoint.pt"
    assert iteration(nominal_ck) == 10
    k = iteration(root / "stiff-s1" / "checkpoint.pt")
    assert 1 <= k < 10 and (root / "stiff-s1" / "exit_status").read_text().strip() == "130"
    plan = subprocess.run([sys.executable, STUDY, "plan", *argv[1:]], cwd=ROOT, capture_output=True, text=True)
    assert re.search(r"^nominal-s1\s+done \(10 of 10\)", plan.stdout, re.M), plan.stdout
    assert re.search(rf"^stiff-s1\s+iteration {k} of 10", plan.stdout, re.M), plan.stdout
    clips = table[table.index("--motions") + 1]
    partial = subprocess.run([sys.executable, STUDY, *table, "--partial"], cwd=ROOT, capture_output=True, text=True,
                             timeout=400)  # the stopped run at its latest checkpoint
    assert partial.returncode == 0, partial.stdout + partial.stderr
    assert f"| Stiffer fixed-scale (it {k}/10) |" in (root / "results" / "ablation.md").read_text()
    mtime = nominal_ck.stat().st_mtime_ns
    again = subprocess.run([sys.executable, STUDY, *argv], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "nominal-s1: done (10 of 10), skipped" in again.stdout and "1 of 2 runs to train" in again.stdout
    assert nominal_ck.stat().st_mtime_ns == mtime
    assert (root / "nominal-s1" / "train.log").read_text().count("==== yahmp_study.py") == 1
    assert log_has(stiff_log, rf"^resumed \S+stiff-s1/checkpoint.pt at iteration {k}$")
    assert iteration(root / "stiff-s1" / "checkpoint.pt") == 10 and "2 of 2 runs done" in again.stdout
    t_run = time.time() - t0

    r = subprocess.run([sys.executable, STUDY, *table], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0 and "nominal-s1: evaluation reused" in r.stdout, r.stdout + r.stderr
    res = root / "results"
    for f in ("ablation.md", "ablation.tex", "ablation.csv", "torque.md", "torque.tex", "box_plots.png",
              "box_plots.pdf", "wilcoxon.csv", "summary.json"):
        assert (res / f).is_file(), f
    md = (res / "ablation.md").read_text()
    assert "| Nominal | 100.0% |" in md or "| Nominal |" in md
    assert re.search(r"\| Stiffer fixed-scale \| [\d.]+% \| .*\(([+-]\d+)%\)", md), md
    assert "| Stiffer fixed-scale |" in (res / "torque.md").read_text()
    # the same two checkpoints in one yahmp_eval.py call: its table (relative to the first policy) is the study's
    ev = tmp_path / "eval"
    subprocess.run([sys.executable, str(ROOT / "yahmp_eval.py"), "--ckpt", str(nominal_ck),
                    str(root / "stiff-s1" / "checkpoint.pt"), "--names", "nominal,stiff", "--motions", clips,
                    "--sim", "mujoco", "--out", str(ev), "--no-plots"], cwd=ROOT, check=True, capture_output=True)
    with open(ev / "table.csv") as fh:
        theirs = {row["policy"]: row for row in csv.DictReader(fh) if row["subset"] == "all"}
    with open(res / "ablation.csv") as fh:
        ours = {row["variant"]: row for row in csv.DictReader(fh)}
    for label, name in (("Nominal", "nominal"), ("Stiffer fixed-scale", "stiff")):
        assert float(ours[label]["success_rate"]) == float(theirs[name]["success_rate_mean"])
        for k in S.ERROR_METRICS + S.TORQUE_METRICS:
            for s in ("mean", "std"):
                assert float(ours[label][f"{k}_{s}"]) == pytest.approx(float(theirs[name][f"{k}_{s}"]), rel=1e-9)
        if name == "stiff":
            for k in S.ERROR_METRICS:
                assert float(ours[label][f"{k}_rel"]) == pytest.approx(float(theirs[name][f"{k}_rel"]), rel=1e-9)
    r2 = subprocess.run([sys.executable, STUDY, *table], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0 and r2.stdout.count("evaluation reused") == 2, r2.stdout + r2.stderr
    t_table = time.time() - t0 - t_run
    # the study grown by a second seed: the first seed's runs are skipped, the tables gain the per-seed ones and the
    # trends check
    i = argv.index("--seeds")
    two = [*argv[:i + 1], "1", "2", *argv[i + 2:]]
    r3 = subprocess.run([sys.executable, STUDY, *two], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r3.returncode == 0 and "2 of 4 runs to train" in r3.stdout and "4 of 4 runs done" in r3.stdout, r3.stdout
    assert nominal_ck.stat().st_mtime_ns == mtime
    r4 = subprocess.run([sys.executable, STUDY, *table], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert r4.returncode == 0 and r4.stdout.count("evaluation reused") == 2, r4.stdout + r4.stderr
    md = (res / "ablation.md").read_text()
    assert "## Seed 1 only" in md and "## Seed 2 only" in md
    trends = (res / "trends.md").read_text()
    assert re.search(r"^\| Stiffer fixed-scale \| [+-]\d+% / [+-]\d+% (yes|no) \|", trends, re.M), trends
    print(f"run, stop, continue: {t_run:.0f} s; tables: {t_table:.0f} s; a second seed and its tables: "
          f"{time.time() - t0 - t_run - t_table:.0f} s")


# ------------------------------------------------------------------------------------------------ slow: SLURM
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def local_slurm(tmp_path_factory):
    """A single-node SLURM on localhost: munged, slurmctld and slurmd as processes (no systemd), a generated
    slurm.conf and munge key in a temporary folder; stopped at the end. Yields the environment its commands need."""
    need = ["munged", "slurmctld", "slurmd", "sbatch", "scontrol", "squeue", "scancel"]
    missing = [b for b in need if shutil.which(b) is None and not Path(f"/usr/sbin/{b}").exists()]
    if missing or os.geteuid() != 0:
        why = (f"needs SLURM and munge ({', '.join(missing)} not found; Debian: apt-get install slurm-wlm munge)"
               if missing else "needs root (slurmd runs the jobs as their user)")
        (pytest.fail if os.environ.get("YAHMP_REQUIRE_SLURM") == "1" else pytest.skip)(why)
    d = tmp_path_factory.mktemp("slurm")
    d.chmod(0o755)
    for sub in ("munge", "state", "spool", "log"):
        (d / sub).mkdir()
    (d / "munge").chmod(0o700)
    key = d / "munge" / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    host = socket.gethostname().split(".")[0]
    sock = d / "munge" / "munge.socket"
    conf = d / "slurm.conf"
    conf.write_text(f"""ClusterName=yahmptest
SlurmctldHost={host}(127.0.0.1)
SlurmctldPort={free_port()}
SlurmdPort={free_port()}
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket={sock}
CredType=cred/munge
StateSaveLocation={d / 'state'}
SlurmdSpoolDir={d / 'spool'}
SlurmctldPidFile={d / 'slurmctld.pid'}
SlurmdPidFile={d / 'slurmd.pid'}
SlurmctldLogFile={d / 'log' / 'slurmctld.log'}
SlurmdLogFile={d / 'log' / 'slurmd.log'}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MpiDefault=none
KillWait=60
NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count()} State=UNKNOWN
PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP
""")
    env = {**os.environ, "SLURM_CONF": str(conf)}
    sbin = lambda b: shutil.which(b) or f"/usr/sbin/{b}"  # noqa: E731
    daemons = [subprocess.Popen([sbin("munged"), "-F", "--force", f"--socket={sock}", f"--key-file={key}",
                                 f"--log-file={d / 'log' / 'munged.log'}", f"--pid-file={d / 'munge' / 'pid'}",
                                 f"--seed-file={d / 'munge' / 'seed'}"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)]
    try:
        wait_for(sock.exists, 30, "munged's socket")
        daemons.append(subprocess.Popen([sbin("slurmctld"), "-D", "-f", str(conf)], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        daemons.append(subprocess.Popen([sbin("slurmd"), "-D", "-f", str(conf), "-N", host], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        wait_for(lambda: "idle" in subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True,
                                                   text=True).stdout, 60, "the node to be idle")
        yield env
    finally:
        subprocess.run(["scancel", "--user", "root"], env=env, capture_output=True)  # this private cluster's jobs
        for p in reversed(daemons):  # slurmd, slurmctld, munged: the processes this fixture started
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def job_state(env: dict, job: str) -> str:
    """The states of job's tasks ("" once it has left the queue); a failed squeue (a busy slurmctld times out) is
    asked again, never read as an empty queue."""
    for _ in range(30):
        r = subprocess.run(["squeue", "-h", "-j", job, "-o", "%T"], env=env, capture_output=True, text=True)
        if r.returncode == 0:
            return r.stdout.strip()
        time.sleep(1)
    raise AssertionError(f"squeue -j {job} failed 30 times: {r.stderr.strip()}")


def release_when_pending(env: dict, job: str):
    """A requeued job waits for its begin time (SLURM holds it ~2 minutes): start it now once it is pending."""
    wait_for(lambda: job_state(env, job) == "PENDING", 120, f"{job} to be requeued (pending)")
    subprocess.run(["scontrol", "update", f"JobId={job}", "StartTime=now"], env=env, check=True)


@SLOW
def test_slurm_array_survives_requeue_and_time_limit(local_slurm, tmp_path):
    """`slurm` with the shipped template (its GPU, memory, CPU and time lines dropped: the test node has no GPU): an
    array of two runs. Task 0 (nominal) is requeued mid-run with `scontrol requeue` (what a preemption does), task 1
    (teacher-student) gets the batch-shell USR1 that --signal=B:USR1@120 sends before the time limit: it checkpoints
    and requeues itself alone (task 0 runs on). Both resume from their checkpoints and end at the target iteration,
    each started exactly twice; `table` reads both."""
    env = local_slurm
    template = tmp_path / "study.sbatch"
    template.write_text("".join(ln for ln in (ROOT / "tools" / "study.sbatch").read_text().splitlines(True)
                                if not re.match(r"#SBATCH --(gres|mem|cpus-per-task|time)=", ln)))
    root = tmp_path / "study"
    n = 12
    argv = ["--root", str(root), "--variants", "nominal", "teacher-student", "--seeds", "1", "--motions", TRAIN_CLIP,
            "--iterations", str(n), *TINY]
    t0 = time.time()
    r = subprocess.run([sys.executable, STUDY, "slurm", "--template", str(template), *argv], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    job = re.search(r"as job (\d+) \(2 tasks\)", r.stdout).group(1)
    nominal, ts = root / "nominal-s1", root / "teacher-student-s1"
    outs = lambda: "".join(f"\n--- {p.name}\n{p.read_text(errors='replace')}"  # noqa: E731
                           for p in sorted((root / "slurm").glob("*.out")))
    wait_for(lambda: log_has(nominal / "train.log", rf"^it\s+2/{n} "), 400, "nominal's iteration 2")
    wait_for(lambda: log_has(ts / "train.log", rf"^\[teacher\] it\s+2/{n} "), 400, "the teacher's iteration 2")
    subprocess.run(["scancel", "--batch", "--signal=USR1", f"{job}_1"], env=env, check=True)
    release_when_pending(env, f"{job}_1")
    # task 1 requeued itself alone: task 0 runs on (a requeue of $SLURM_JOB_ID, the array's id here, took it too)
    assert job_state(env, f"{job}_0") == "RUNNING", outs()
    assert f"requeueing {job}_1\n" in (root / "slurm" / f"{job}_1.out").read_text(), outs()
    subprocess.run(["scontrol", "requeue", f"{job}_0"], env=env, check=True)
    release_when_pending(env, f"{job}_0")
    wait_for(lambda: job_state(env, job) == "", 600, "the array to finish", poll=2)
    for run, ck in ((nominal, nominal / "checkpoint.pt"), (ts, ts / "student" / "checkpoint.pt")):
        log = (run / "train.log").read_text()
        assert re.findall(r"restart (\d+)", log) == ["0", "1"], log + outs()
        m = re.search(r"^(?:\[teacher\] )?resumed \S+ at iteration (\d+)$", log, re.M)
        assert m and 2 <= int(m.group(1)) < n, log
        assert iteration(ck) == n and (run / "exit_status").read_text().strip() == "0", log + outs()
    assert "time limit near" in (root / "slurm" / f"{job}_1.out").read_text()
    plan = subprocess.run([sys.executable, STUDY, "plan", *argv], cwd=ROOT, capture_output=True, text=True)
    assert "2 runs: 2 done" in plan.stdout and f"done (student {n} of {n})" in plan.stdout, plan.stdout
    t_slurm = time.time() - t0
    clips = short_clips(tmp_path / "test_clips", names=("squat_slow",))
    r = subprocess.run([sys.executable, STUDY, "table", "--root", str(root), "--motions", str(clips)], cwd=ROOT,
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    md = (root / "results" / "ablation.md").read_text()
    assert "| Nominal |" in md and "| Teacher-student |" in md
    print(f"slurm array with a requeue and a time-limit signal: {t_slurm:.0f} s; "
          f"table {time.time() - t0 - t_slurm:.0f} s")


@SLOW
def test_released_policies_join_the_table(tmp_path, shared_dir):
    """`table --onnx --twist2`: the released YAHMP policy (wrists' reference at 0, as it was trained) and TWIST2's
    (C MuJoCo) as extra rows beside a study's run, relative to its nominal."""
    root = tmp_path / "study"
    r = subprocess.run([sys.executable, STUDY, "run", "--root", str(root), "--variants", "nominal", "--seeds", "1",
                        "--motions", TRAIN_CLIP, "--iterations", "2", *TINY], cwd=ROOT, capture_output=True, text=True,
                       timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    clips = short_clips(tmp_path / "test_clips", names=("squat_slow",))
    onnx, twist2 = shared_dir / "policies" / "g1_yahmp.onnx", shared_dir / "policies" / "twist2_1017_25k.onnx"
    r = subprocess.run([sys.executable, STUDY, "table", "--root", str(root), "--motions", str(clips), "--onnx",
                        str(onnx), "--twist2", str(twist2)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    md = (root / "results" / "ablation.md").read_text()
    assert "| Nominal |" in md and re.search(r"\| g1_yahmp \| .*\([+-]\d+%\)", md) and "| twist2_1017_25k |" in md, md
    evals = root / "results" / "evals"
    assert json.loads((evals / "onnx-g1_yahmp" / "summary.json").read_text())["wrist_ref"] == "zero"
    assert json.loads((evals / "twist2-twist2_1017_25k" / "summary.json").read_text())["sim"] == "mujoco"
