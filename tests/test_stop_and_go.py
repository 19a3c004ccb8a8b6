"""Stop and go (docs/training.md "Stopping and resuming"), on real training processes (CPU, --sim mujoco, 4 envs): SIGINT and
SIGTERM sent at a random time inside an iteration end the run after that iteration, exit 130 / 143 without a
traceback, and leave the checkpoint of that iteration (equal, bit for bit, to an uninterrupted run's at the same
iteration: iteration, env steps, optimizer, normalizers, sampler, RNG, learning rate), which resumes to the target;
a second signal during the write keeps the previous checkpoint; a signal before the loop exits at once; --resume
takes a run directory (a fresh run where it holds no checkpoint: the requeue of one command line), in both trainers
and both teacher-student stages; a non-finite loss is skipped and counted, a persistent one stops the run with the
last good checkpoint. 70 s on the idle 2-core machine (4 min when it is loaded; most of it the subprocesses'
start-up); YAHMP_SLOW=1 sends each signal 3 times (2 more minutes)."""
import dataclasses
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import yahmp_ppo as P
import yahmp_teacher_student as TS

ROOT = Path(__file__).resolve().parents[1]
CLIP = str(ROOT / "assets" / "motions" / "stand_sway.npz")
TINY = ["--sim", "mujoco", "--device", "cpu", "--motions", CLIP, "--num-envs", "4", "--num-steps", "8",
        "--num-minibatches", "2", "--update-epochs", "1", "--history", "0", "--seed", "3"]
TINY_TS = TINY + ["--teacher-future", "0"]
PER_ITERATION = 4 * 8  # env steps
REPEATS = 3 if os.environ.get("YAHMP_SLOW") else 1  # signals per kind at random times (YAHMP_SLOW=1: more)


# ------------------------------------------------------------------------------------------------ helpers
class Run:
    """A training subprocess whose output lines are read as they come (with their arrival times)."""

    def __init__(self, args: list, cwd: Path, **popen):
        self.proc = subprocess.Popen([sys.executable, *map(str, args)], cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1, **popen)
        self.lines, self.times = [], []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self.times.append(time.monotonic())

    def count(self, pattern: str) -> int:
        return sum(bool(re.match(pattern, ln)) for ln in list(self.lines))

    def wait_for(self, pattern: str, timeout: float = 300.0) -> float:
        """The arrival time of the first line matching `pattern` (fails if the process ends first)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for ln, t in zip(list(self.lines), list(self.times)):
                if re.match(pattern, ln):
                    return t
            if self.proc.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.05)
        self.proc.kill()
        raise AssertionError(f"no line {pattern!r}:\n" + "\n".join(self.lines[-40:]))

    def send(self, sig: int):
        self.proc.send_signal(sig)

    def finish(self, timeout: float = 300.0) -> tuple[int, str]:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError("still running:\n" + "\n".join(self.lines[-40:])) from None
        self.reader.join(10)
        return rc, "\n".join(self.lines)


def run_to_end(args: list, cwd: Path, rc: int = 0) -> str:
    code, out = Run(args, cwd).finish()
    assert code == rc, f"exit status {code}, expected {rc}:\n{out[-4000:]}"
    assert "Traceback" not in out, out[-4000:]
    return out


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


def assert_same(a, b, where="checkpoint"):
    """Equal, bit for bit: tensors, arrays, dicts, lists and tuples recursively."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


STATE = ["iteration", "env_steps", "lr", "actor", "critic", "optimizer", "sampler", "rng"]


WRAPPER = """import shutil, sys, time
from pathlib import Path
sys.path.insert(0, {root!r})
import tyro
import {module} as M
save = M.save_checkpoint
{patch}
cli = tyro.cli(M.Args)
with M.StopSignals() as signals:  # the scripts' own entry point
    M.main(cli, signals)
"""
KEEP_EVERY = """def keep_every(path, payload):  # a copy of every checkpoint: the reference states
    save(path, payload)
    shutil.copy(path, Path(path).with_name(f"ck{payload['iteration']}.pt"))
M.save_checkpoint = keep_every
"""
SLOW_SIGNAL_WRITE = """def slow(path, payload):  # the checkpoint of a signal takes long to write (a slow disk)
    if payload["reason"] != "signal":
        return save(path, payload)
    def write(f):
        M.torch.save(payload, f)
        f.flush()
        Path(path).with_name("writing").touch()
        time.sleep(120)
    M.replace_atomic(path, path.with_name(path.name + ".tmp"), write, "wb")
M.save_checkpoint = slow
"""
SLOW_ENV = """build = M.TrackingEnv.__init__
def slow_build(self, *a, **k):  # a long env build (a large library, a Warp compile)
    print("building the env", flush=True)
    time.sleep(120)
    build(self, *a, **k)
M.TrackingEnv.__init__ = slow_build
"""
FIRST_STEP = """step = M.TrackingEnv.step
def first_step(self, *a, **k):  # the first env step of the first iteration says so, and takes a second
    if not getattr(self, "_stepped", False):
        self._stepped = True
        print("first step", flush=True)
        time.sleep(1.0)
    return step(self, *a, **k)
M.TrackingEnv.step = first_step
"""
SLOW_PERIODIC_WRITE = """def slow(path, payload):  # the first periodic checkpoint takes long to write (a slow disk)
    if payload["reason"] != "periodic" or Path(path).with_name("writing").exists():
        return save(path, payload)
    def write(f):
        M.torch.save(payload, f)
        f.flush()
        Path(path).with_name("writing").touch()
        time.sleep(3)
    M.replace_atomic(path, path.with_name(path.name + ".tmp"), write, "wb")
M.save_checkpoint = slow
"""


def wrapper(tmp_path: Path, patch: str, module: str = "yahmp_ppo") -> Path:
    path = tmp_path / f"wrap_{abs(hash(patch)) % 10**6}.py"
    path.write_text(WRAPPER.format(root=str(ROOT), module=module, patch=patch))
    return path


REFERENCE_ITERATIONS = 5


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """An uninterrupted run's checkpoint after every iteration: {iteration: checkpoint}."""
    tmp = tmp_path_factory.mktemp("reference")
    run_to_end([wrapper(tmp, KEEP_EVERY), *TINY, "--iterations", REFERENCE_ITERATIONS, "--save-every", "1",
                "--run-dir", tmp / "run"], ROOT)
    return {i: load(tmp / "run" / f"ck{i}.pt") for i in range(1, REFERENCE_ITERATIONS + 1)}


# ------------------------------------------------------------------------------------------------ signals
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_iteration_leaves_the_checkpoint_of_that_iteration(sig, reference, tmp_path):
    """At a random time inside the third iteration (uniform over 10-90 % of the second one's length, seeded; once
    per signal, 3 times with YAHMP_SLOW=1): the run finishes that iteration, writes its checkpoint (the
    uninterrupted run's state at that iteration, bit for bit), prints where it is and the --resume command, exits
    128 + the signal without a traceback. The last SIGTERM is sent twice 50 ms apart (a cluster and torchrun both
    deliver it): the same request. The SIGINT run then resumes to its target."""
    rng = random.Random(int(sig))
    for rep in range(REPEATS):
        run = tmp_path / f"run{rep}"
        r = Run([ROOT / "yahmp_ppo.py", *TINY, "--iterations", "50", "--save-every", "1000", "--run-dir", run], ROOT)
        t1, t2 = r.wait_for(r"it +1/"), r.wait_for(r"it +2/")
        time.sleep(max(0.0, t2 + rng.uniform(0.1, 0.9) * (t2 - t1) - time.monotonic()))
        seen = r.count(r"it +\d+/")
        r.send(sig)
        if sig == signal.SIGTERM and rep == REPEATS - 1:
            time.sleep(0.05)
            r.send(sig)
        rc, out = r.finish()
        assert rc == 128 + sig and "Traceback" not in out, out[-3000:]
        ck = load(run / "checkpoint.pt")
        j = ck["iteration"]
        assert ck["reason"] == "signal" and ck["wall_time_s"] > 0
        assert seen <= j <= seen + 2 and len(re.findall(r"^it +\d+/", out, re.M)) == j, (seen, j, out[-3000:])
        assert j <= REFERENCE_ITERATIONS, f"the signal came late (iteration {j}): a very loaded machine?"
        assert_same({k: ck[k] for k in STATE}, {k: reference[j][k] for k in STATE})
        assert f"stopped by {sig.name} after iteration {j} of 50: checkpoint {run}/checkpoint.pt (iteration {j}); " \
               f"continue with: python yahmp_ppo.py --resume {run} --save-every 1000" in out
        assert f"evaluate:   python yahmp_eval.py --ckpt {run}/checkpoint.pt --motions {CLIP} --sim mujoco" in out
        assert (run / "clip_stats.csv").read_text().startswith("clip,") and not list(run.glob("*.tmp"))
    if sig == signal.SIGTERM:
        return  # (test_the_same_command_line_requeued_resumes_from_its_run_directory resumes after a SIGTERM)
    out = run_to_end([ROOT / "yahmp_ppo.py", "--resume", run / "checkpoint.pt", "--iterations", j + 2], ROOT)
    assert f"resumed {run}/checkpoint.pt at iteration {j}" in out
    end = load(run / "checkpoint.pt")
    assert (end["iteration"], end["env_steps"], end["reason"]) == (j + 2, (j + 2) * PER_ITERATION, "end")
    assert end["wall_time_s"] > ck["wall_time_s"]
    assert f"checkpoint: {run}/checkpoint.pt (iteration {j + 2})" in out


def test_a_second_signal_during_the_write_keeps_the_previous_checkpoint(tmp_path):
    """Ctrl-C, then Ctrl-C again while the signal's checkpoint is being written (a slow write, made so by the
    test): the process ends at once (130, no traceback), checkpoint.pt is the previous iteration's and loads; the
    unfinished temporary file is removed by the resume, which reaches its target."""
    run = tmp_path / "run"
    r = Run([wrapper(tmp_path, SLOW_SIGNAL_WRITE), *TINY, "--iterations", "50", "--save-every", "1", "--run-dir",
             run], ROOT)
    r.wait_for(r"it +2/")
    t_first = time.monotonic()
    r.send(signal.SIGINT)
    t_end = time.monotonic() + 120
    while not (run / "writing").exists():
        assert time.monotonic() < t_end and r.proc.poll() is None, "\n".join(r.lines[-30:])
        time.sleep(0.05)
    time.sleep(max(0.0, P.StopSignals.REPEAT_S + 0.5 - (time.monotonic() - t_first)))
    r.send(signal.SIGINT)
    rc, out = r.finish(timeout=60)
    assert rc == 130 and "Traceback" not in out, out[-3000:]
    assert "SIGINT: stopping after this iteration" in out and "SIGINT: stopped now, without saving" in out
    j = len(re.findall(r"^it +\d+/", out, re.M))
    ck = P.read_checkpoint(str(run / "checkpoint.pt"))
    assert (ck["iteration"], ck["reason"]) == (j - 1, "periodic")
    assert (run / "checkpoint.pt.tmp").exists()  # the write the second signal cut short
    out = run_to_end([ROOT / "yahmp_ppo.py", "--resume", run, "--iterations", j + 1], ROOT)
    assert "a checkpoint write that did not finish" in out and not (run / "checkpoint.pt.tmp").exists()
    assert load(run / "checkpoint.pt")["iteration"] == j + 1


def test_a_signal_before_the_training_loop_exits_at_once(tmp_path):
    r = Run([wrapper(tmp_path, SLOW_ENV), *TINY, "--iterations", "5", "--run-dir", tmp_path / "run"], ROOT)
    r.wait_for("building the env")
    t = time.monotonic()
    r.send(signal.SIGTERM)
    rc, out = r.finish(timeout=60)
    assert rc == 143 and time.monotonic() - t < 10 and "Traceback" not in out, out
    assert out.splitlines()[-1] == "SIGTERM: stopped before the training loop (nothing to save)"
    assert not (tmp_path / "run").exists()  # (the run folder is made once the env is built)


def test_a_signal_in_the_first_iteration_writes_its_checkpoint(tmp_path):
    """SIGINT during the first env step: the first iteration is finished and its checkpoint written (whole, reason
    "signal"), and the run says where it is."""
    run = tmp_path / "run"
    r = Run([wrapper(tmp_path, FIRST_STEP), *TINY, "--iterations", "50", "--run-dir", run], ROOT)
    r.wait_for("first step")
    r.send(signal.SIGINT)
    rc, out = r.finish()
    assert rc == 130 and "Traceback" not in out, out[-3000:]
    ck = P.read_checkpoint(str(run / "checkpoint.pt"))
    assert (ck["iteration"], ck["reason"], ck["env_steps"]) == (1, "signal", PER_ITERATION)
    assert f"stopped by SIGINT after iteration 1 of 50: checkpoint {run}/checkpoint.pt (iteration 1)" in out


def test_a_signal_while_a_checkpoint_is_written_lets_it_finish(tmp_path):
    """SIGTERM while the periodic checkpoint of iteration 1 is being written (slowly): the write finishes (the signal
    is only noted), the next iteration ends the run with its own checkpoint, whole; no temporary file is left."""
    run = tmp_path / "run"
    r = Run([wrapper(tmp_path, SLOW_PERIODIC_WRITE), *TINY, "--iterations", "50", "--save-every", "1", "--run-dir",
             run], ROOT)
    t_end = time.monotonic() + 300
    while not (run / "writing").exists():
        assert time.monotonic() < t_end and r.proc.poll() is None, "\n".join(r.lines[-30:])
        time.sleep(0.05)
    r.send(signal.SIGTERM)
    rc, out = r.finish()
    assert rc == 143 and "Traceback" not in out, out[-3000:]
    ck = P.read_checkpoint(str(run / "checkpoint.pt"))
    assert (ck["iteration"], ck["reason"]) == (2, "signal") and not list(run.glob("*.tmp"))
    assert f"stopped by SIGTERM after iteration 2 of 50: checkpoint {run}/checkpoint.pt (iteration 2)" in out


def test_a_signal_during_the_benchmark_writes_nothing_and_says_so(tmp_path):
    out_dir = tmp_path / "bench"
    r = Run([ROOT / "yahmp_ppo.py", "--benchmark", "--benchmark-iterations", "50", "--run-dir", out_dir,
             *TINY], ROOT)
    r.wait_for(r"benchmark iteration 1/")
    r.send(signal.SIGINT)
    rc, out = r.finish(timeout=60)
    assert rc == 130 and "Traceback" not in out, out[-3000:]
    assert out.splitlines()[-1] == "SIGINT: --benchmark stopped: benchmark.json and benchmark.md are written at its " \
                                   "end (none written)"
    assert not (out_dir / "benchmark.json").exists()


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_benchmark_and_export_refuse_the_flags_they_do_not_read(mod, tmp_path, monkeypatch):
    """A flag the mode of the command line does not read is refused in one line naming it: --iterations, --save-every,
    --log-every and --resume with --benchmark (its own iterations, no checkpoint), any training flag with
    --export-onnx, a --benchmark-* flag without --benchmark; typed on the command line at its default value too."""
    ck = tmp_path / "ck.pt"
    ck.write_bytes(b"x")
    for kw, msg in [({"benchmark": True, "iterations": 5}, "--iterations 5: not used (--benchmark times"),
                    ({"benchmark": True, "save_every": 9}, "--save-every 9: not used (--benchmark"),
                    ({"benchmark": True, "log_every": 9}, "--log-every 9: not used (--benchmark"),
                    ({"benchmark": True, "resume": str(ck)}, f"--resume {ck}: not used (--benchmark"),
                    ({"export_onnx": str(ck), "num_envs": 4}, "--num-envs 4: not used (--export-onnx writes"),
                    ({"benchmark_iterations": 3}, "--benchmark-iterations 3: not used (it is a setting of --benchm")]:
        with pytest.raises(SystemExit, match="^error: " + re.escape(msg)):
            mod.validate(mod.Args(**({} if "export_onnx" in kw else {"motions": CLIP}), **kw))
    mod.validate(mod.Args(motions=CLIP, benchmark=True, benchmark_iterations=3, num_envs=4))
    mod.validate(mod.Args(export_onnx=str(ck), overwrite=True))
    monkeypatch.setattr(mod, "TYPED_FLAGS", frozenset({"benchmark", "iterations"}))  # `--benchmark --iterations 20000`
    with pytest.raises(SystemExit, match=f"^error: --iterations {mod.Args.iterations}: not used \\(--benchmark times"):
        mod.validate(mod.Args(motions=CLIP, benchmark=True))
    monkeypatch.setattr(mod, "TYPED_FLAGS", frozenset({"export_onnx", "overwrite", "sim", "device"}))
    mod.validate(mod.Args(export_onnx=str(ck), overwrite=True))


# ------------------------------------------------------------------------------------------------ resume a folder
def test_the_same_command_line_requeued_resumes_from_its_run_directory(tmp_path):
    """A cluster's recipe: one command line with --resume DIR. First attempt: DIR does not exist (a new folder), a
    fresh run there, preempted (SIGTERM) after its first iteration; the requeue (the same command) continues from
    DIR's checkpoint to the target."""
    def cmd(run):
        return [ROOT / "yahmp_ppo.py", *TINY, "--iterations", "4", "--resume", run]
    run = tmp_path / "job"
    r = Run(cmd(run), ROOT)
    r.wait_for(r"it +1/")
    r.send(signal.SIGTERM)
    rc, out = r.finish()
    assert rc == 143 and f"{run} holds no checkpoint yet: a fresh run there" in out, out[-3000:]
    j = load(run / "checkpoint.pt")["iteration"]
    assert f"continue with: python yahmp_ppo.py --resume {run}\n" in out + "\n"
    out = run_to_end(cmd(run), ROOT)
    assert f"resumed {run}/checkpoint.pt at iteration {j}" in out
    assert re.findall(r"^it +(\d+)/4", out, re.M) == [str(i) for i in range(j + 1, 5)]
    ck = load(run / "checkpoint.pt")
    assert (ck["iteration"], ck["reason"], ck["env_steps"]) == (4, "end", 4 * PER_ITERATION)
    assert ck["config"]["resume"] == str(run / "checkpoint.pt")


def test_teacher_student_stops_in_each_stage_and_resumes_from_its_folder(tmp_path):
    """--stage both with --resume DIR, three times the same command line: SIGTERM in the teacher stage (its
    checkpoint, 143), SIGINT in the student stage after the teacher finished (130), then to the end."""
    run = tmp_path / "ts"
    cmd = [ROOT / "yahmp_teacher_student.py", *TINY_TS, "--stage", "both", "--iterations", "3", "--resume", run]
    r = Run(cmd, ROOT)
    r.wait_for(r"\[teacher\] it +1/")
    r.send(signal.SIGTERM)
    rc, out = r.finish()
    assert rc == 143 and "Traceback" not in out and "[student]" not in out, out[-3000:]
    t = load(run / "teacher" / "checkpoint.pt")
    assert t["reason"] == "signal" and not (run / "student").exists()
    assert f"continue with: python yahmp_teacher_student.py --resume {run}" in out
    r = Run(cmd, ROOT)
    r.wait_for(r"\[student\] it +1/")
    r.send(signal.SIGINT)
    rc, out = r.finish()
    assert rc == 130 and "Traceback" not in out, out[-3000:]
    assert f"[teacher] resumed {run}/teacher/checkpoint.pt at iteration {t['iteration']}" in out
    t, s = load(run / "teacher" / "checkpoint.pt"), load(run / "student" / "checkpoint.pt")
    assert (t["iteration"], t["reason"], s["reason"]) == (3, "end", "signal")
    out = run_to_end(cmd, ROOT)
    assert f"[student] resumed {run}/student/checkpoint.pt at iteration {s['iteration']}" in out
    assert "[teacher]" not in out
    s = load(run / "student" / "checkpoint.pt")
    assert (s["iteration"], s["reason"], s["format"]) == (3, "end", "yahmp-1")
    lines = out.splitlines()[-3:]
    assert lines[0] == f"checkpoint: {run}/student/checkpoint.pt (iteration 3)"
    assert lines[1].startswith(f"evaluate:   python yahmp_eval.py --ckpt {run}/student/checkpoint.pt --motions {CLIP}")
    assert lines[2].startswith(f"curves:     python yahmp_eval.py --curves {run}/student")


def test_resume_target_of_a_folder(tmp_path):
    """--resume PATH: a file is a checkpoint, a folder its checkpoint(s) in stage order, an empty or missing folder
    a fresh run there; a missing *.pt and a fresh folder with another --run-dir are one-line errors."""
    args = P.Args(resume=str(tmp_path / "new"))
    assert not P.resume_target(args, ["checkpoint.pt"])
    assert (args.resume, args.run_dir, args.overwrite) == (None, str(tmp_path / "new"), True)
    with pytest.raises(SystemExit, match="holds no checkpoint yet, and --run-dir .* is another folder"):
        P.resume_target(P.Args(resume=str(tmp_path / "new"), run_dir=str(tmp_path / "b")), ["checkpoint.pt"])
    with pytest.raises(SystemExit, match=r"error: .*missing\.pt: cannot read checkpoint"):
        P.resume_config(P.Args(resume=str(tmp_path / "missing.pt")))
    for stage in ("teacher", "student"):
        (tmp_path / "ts" / stage).mkdir(parents=True)
        (tmp_path / "ts" / stage / "checkpoint.pt").write_bytes(b"x")
        args = TS.Args(resume=str(tmp_path / "ts"))
        assert TS.resume_target(args, [f"{st}/checkpoint.pt" for st in ("student", "teacher")])
        assert args.resume == str(tmp_path / "ts" / stage / "checkpoint.pt")  # the student's once it has one
    with pytest.raises(SystemExit, match="--stage student needs --teacher"):
        TS.resume_config(TS.Args(resume=str(tmp_path / "none"), stage="student"))


def test_a_checkpoint_without_reason_and_wall_time_still_resumes(tmp_path):
    """yahmp-1 checkpoints written before `reason` and `wall_time_s` existed resume as before."""
    run = tmp_path / "run"
    base = dict(sim="mujoco", device="cpu", motions=CLIP, num_envs=4, num_steps=8, num_minibatches=2, update_epochs=1,
                history=0)
    P.main(P.Args(iterations=1, run_dir=str(run), **base))
    old = load(run / "checkpoint.pt")
    del old["reason"], old["wall_time_s"]
    torch.save(old, run / "checkpoint.pt")
    P.main(P.Args(iterations=2, resume=str(run), **base))
    ck = load(run / "checkpoint.pt")
    assert (ck["iteration"], ck["reason"]) == (2, "end") and ck["wall_time_s"] > 0


def _other_value(cls, name: str):
    """A value of the field `name` other than its default (what a command line would set)."""
    import typing
    hint = typing.get_type_hints(cls)[name]
    default = getattr(cls, name)
    if typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is typing.Literal:
        return next(v for v in typing.get_args(hint) if v != default)
    if typing.get_origin(hint) is tuple:
        return (7,)
    if hint is bool:
        return not default
    if hint in (int, float):
        return hint(2 * (default or 1) + 1)
    assert hint is str, (name, hint)
    return (default or "x") + "-other"


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_a_resume_uses_refuses_or_names_every_flag(mod, tmp_path, capsys):
    """README "Stopping and resuming", the rule for every flag (all fields, so a new one is covered): a flag of
    RESUME_USES (where and how the run goes, how often it saves and logs) and a given --iterations are the command
    line's; any other flag given with another value than the checkpoint's is refused in one line naming it and the
    checkpoint's value; one left at its default where the checkpoint's differs is the checkpoint's and is named in
    one line, "kept from the checkpoint: ..."; the same command line again (the requeue) says nothing."""
    extra = {"stage": "teacher"} if mod is TS else {}
    config = mod.Args(motions=CLIP, num_envs=4, seed=3, learning_rate=5e-4, iterations=5, save_every=7, **extra)
    meta = mod.checkpoint_meta(config) if mod is P else TS.teacher_meta(config)
    ck = tmp_path / "run" / ("teacher" if mod is TS else "") / "checkpoint.pt"
    ck.parent.mkdir(parents=True)
    torch.save({"format": "yahmp-1" if mod is P else TS.TEACHER_FORMAT, "iteration": 1, "env_steps": 32,
                "config": dataclasses.asdict(config), "meta": meta}, ck)

    def resume(**given):
        args = mod.Args(resume=str(ck), **given)
        mod.resume_config(args)
        return args, capsys.readouterr().out
    args, out = resume()
    assert (args.motions, args.num_envs, args.seed, args.learning_rate, args.iterations) == (CLIP, 4, 3, 5e-4, 5)
    assert args.save_every == mod.Args.save_every  # the command line's (its default)
    kept = out.strip().splitlines()[-1]
    assert kept.startswith("kept from the checkpoint: ") and f"--motions {CLIP}" in kept and "--num-envs 4" in kept \
        and "--iterations 5" in kept and "--save-every" not in kept, kept
    args, out = resume(motions=CLIP, num_envs=4, seed=3, learning_rate=5e-4, iterations=5, **extra)  # the requeue
    assert "kept from the checkpoint" not in out
    args, _ = resume(iterations=9, save_every=2, device="cpu", sim="mujoco")
    assert (args.iterations, args.save_every, args.device, args.sim, args.num_envs) == (9, 2, "cpu", "mujoco", 4)
    for f in dataclasses.fields(mod.Args):
        if f.name in mod.RESUME_USES or f.name == "iterations":
            continue
        value = _other_value(mod.Args, f.name)
        if value == getattr(config, f.name):  # (the checkpoint's own value: nothing to refuse)
            continue
        with pytest.raises(SystemExit) as e:
            resume(**{f.name: value})
        msg = str(e.value)
        flag, theirs = f.name.replace("_", "-"), getattr(config, f.name)
        assert "\n" not in msg and msg.startswith(f"error: {ck}: --{flag} {value} differs from the checkpoint's "
                                                  f"{theirs}; a resumed run keeps"), msg



@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_a_flag_typed_with_its_default_value_is_given(mod, tmp_path, monkeypatch, capsys):
    """From the command line (TYPED_FLAGS, set by the script's entry point): `--num-envs 8192` typed on the resume of a
    4-env run is refused although 8192 is the default, and `--iterations` typed at its default is the new total;
    the words are read as tyro writes them (`--a-b V`, `--a-b=V`, `--no-flag`), others ignored."""
    assert mod.typed_fields(["--num-envs", "8192", "--history=20", "--no-residual", "--unknown", "x", "-h"]) == \
        {"num_envs", "history", "residual"}
    extra = {"stage": "teacher"} if mod is TS else {}
    config = mod.Args(motions=CLIP, num_envs=4, iterations=5, **extra)
    meta = mod.checkpoint_meta(config) if mod is P else TS.teacher_meta(config)
    ck = tmp_path / "run" / ("teacher" if mod is TS else "") / "checkpoint.pt"
    ck.parent.mkdir(parents=True)
    torch.save({"format": "yahmp-1" if mod is P else TS.TEACHER_FORMAT, "iteration": 1, "env_steps": 32,
                "config": dataclasses.asdict(config), "meta": meta}, ck)
    monkeypatch.setattr(mod, "TYPED_FLAGS", frozenset({"num_envs"}))
    with pytest.raises(SystemExit, match=f"--num-envs {mod.Args.num_envs} differs from the checkpoint's 4"):
        mod.resume_config(mod.Args(resume=str(ck)))
    monkeypatch.setattr(mod, "TYPED_FLAGS", frozenset({"iterations"}))
    args = mod.Args(resume=str(ck))
    mod.resume_config(args)
    assert args.iterations == mod.Args.iterations and args.num_envs == 4
    kept = capsys.readouterr().out.strip().splitlines()[-1]
    assert "--num-envs 4" in kept and "--iterations" not in kept, kept

# ------------------------------------------------------------------------------------------------ non-finite steps
def _batch(mod, n=64, seed=0):
    torch.manual_seed(seed)
    actor, critic = mod.Actor(157, 0), mod.Critic(157, 0)
    obs, cobs = torch.randn(n, 157), torch.randn(n, 157 + 132)
    with torch.no_grad():
        mu = actor(obs)
        sigma = actor.log_std.exp().expand_as(mu)
        actions = mu + sigma * torch.randn_like(mu)
        logp = torch.distributions.Normal(mu, sigma).log_prob(actions).sum(-1)
    batch = {"obs": obs, "critic_obs": cobs, "actions": actions, "logprobs": logp, "mu": mu, "sigma": sigma,
             "advantages": torch.randn(n), "returns": torch.randn(n), "values": critic(cobs).detach()}
    return actor, critic, batch


def _state(actor, critic, opt) -> dict:
    return {"actor": {k: v.clone() for k, v in actor.state_dict().items()},
            "critic": {k: v.clone() for k, v in critic.state_dict().items()},
            "moments": [{k: v.clone() for k, v in s.items() if k != "step"} for s in opt.state.values()]}


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_ppo_update_skips_a_non_finite_minibatch_and_counts_it(mod):
    """One NaN advantage: the one mini-batch per epoch that holds it is skipped (count = epochs), the others
    learn. Every sample non-finite (NaN advantages, an inf return): nothing changes (parameters, normalizers,
    Adam's moments, bit for bit), every mini-batch is counted. Adam's first step skipped leaves no moments."""
    args = mod.Args(update_epochs=3, num_minibatches=4, num_envs=4, desired_kl=1e9)
    actor, critic, batch = _batch(mod)
    learner = mod.PPOUpdate(actor, critic, args, torch.device("cpu"))
    opt = learner.optimizer
    nan_one = dict(batch, advantages=batch["advantages"].clone())
    nan_one["advantages"][5] = float("nan")
    before = _state(actor, critic, opt)
    stats = learner(mod.Batch.stack(nan_one))
    assert stats["loss/skipped_minibatches"] == 3
    after = _state(actor, critic, opt)
    assert all(torch.isfinite(v).all() for v in after["actor"].values())
    assert not torch.equal(before["actor"]["mlp.0.weight"], after["actor"]["mlp.0.weight"])
    for bad in (dict(batch, advantages=torch.full_like(batch["advantages"], float("nan"))),
                dict(batch, returns=batch["returns"].clone().index_fill_(0, torch.arange(64), float("inf")))):
        stats = learner(mod.Batch.stack(bad))
        assert stats["loss/skipped_minibatches"] == 12
        assert_same(_state(actor, critic, opt), after, "state after skipped steps")
    actor, critic, batch = _batch(mod, seed=1)  # a fresh optimizer: its first steps skipped
    learner = mod.PPOUpdate(actor, critic, args, torch.device("cpu"))
    opt = learner.optimizer
    learner(mod.Batch.stack(dict(batch, advantages=torch.full_like(batch["advantages"], float("nan")))))
    assert all(torch.count_nonzero(s["exp_avg"]) == 0 for s in opt.state.values())


def _forced_nan_loss(mod, monkeypatch, nan_at):
    """ppo_loss returns a NaN loss at the mini-batches (iteration, index) nan_at says (1 epoch x 2 per iteration)."""
    real, calls = mod.ppo_loss, [0]

    def loss(*a, **k):
        out = real(*a, **k)
        it, j = calls[0] // 2 + 1, calls[0] % 2
        calls[0] += 1
        return (out[0] * float("nan"), *out[1:]) if nan_at(it, j) else out
    monkeypatch.setattr(mod, "ppo_loss", loss)


@pytest.mark.parametrize("mod", [P, TS], ids=["ppo", "teacher_student"])
def test_a_persistent_non_finite_loss_stops_the_run_with_the_last_good_checkpoint(mod, monkeypatch, tmp_path, capsys):
    """In a real training loop (checkpoint every iteration): a NaN loss in one mini-batch of iteration 2 is skipped
    and counted, and that iteration's save waits for iteration 3; from iteration 4 every loss is NaN, and after
    NONFINITE_STOP (3) such iterations the run stops with a one-line error, checkpoint.pt still iteration 3's."""
    _forced_nan_loss(mod, monkeypatch, lambda it, j: (it == 2 and j == 0) or it >= 4)
    run = tmp_path / "run"
    extra = {"stage": "teacher", "teacher_future": 0} if mod is TS else {}
    args = mod.Args(sim="mujoco", device="cpu", motions=CLIP, num_envs=4, num_steps=8, num_minibatches=2,
                    update_epochs=1, history=0, iterations=20, save_every=1, run_dir=str(run), **extra)
    ckpt = run / "teacher" / "checkpoint.pt" if mod is TS else run / "checkpoint.pt"
    with pytest.raises(SystemExit, match=rf"error: the run diverged and stopped: 3 iterations in a row \(to 6\) had "
                                         rf"non-finite losses or gradients \(2 mini-batch steps skipped in the last\); "
                                         rf"{re.escape(str(ckpt))} \(iteration 3\) is the last good checkpoint"):
        mod.main(args)
    skips = [int(m) for m in re.findall(r"\bit +\d+/20 .* skip (\d+) \|", capsys.readouterr().out)]
    assert skips == [0, 1, 0, 2, 2, 2]
    ck = mod.read_checkpoint(str(ckpt))
    assert (ck["iteration"], ck["reason"]) == (3, "periodic")
    assert all(torch.isfinite(v).all() for part in ("actor", "critic") for v in ck[part].values())


def test_a_non_finite_normalizer_stops_the_run_at_once(monkeypatch, tmp_path):
    """A parameter or normalizer statistic that is not finite (here the actor's input normalizer at iteration 3)
    stops the run after that iteration; the checkpoint is iteration 2's."""
    real, n = P.behaviour_statistics, [0]

    def poisoned(actor, *a, **k):
        n[0] += 1
        if n[0] == 3:
            actor.normalizer.mean[0] = float("nan")
        return real(actor, *a, **k)
    monkeypatch.setattr(P, "behaviour_statistics", poisoned)
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match=r"a parameter or normalizer statistic is not finite after iteration 3; .* "
                                         r"\(iteration 2\) is the last good checkpoint"):
        P.main(P.Args(sim="mujoco", device="cpu", motions=CLIP, num_envs=4, num_steps=8, num_minibatches=2,
                      update_epochs=1, history=0, iterations=20, save_every=1, run_dir=str(run)))
    assert P.read_checkpoint(str(run / "checkpoint.pt"))["iteration"] == 2
