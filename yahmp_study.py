"""yahmp_study.py: the paper's study in one command: every variant x seed, on this machine or a SLURM cluster,
to the paper's tables (docs/study.md).

    python yahmp_study.py plan  --motions data/train.txt                 # the runs, their commands and states
    python yahmp_study.py run   --motions data/train.txt --workers 4     # N at a time here, one GPU each
    python yahmp_study.py slurm --motions data/train.txt                 # one sbatch array task per run
    python yahmp_study.py table --motions data/test.txt                  # evaluate, then the paper's tables

A study is a folder (--root) with one run directory per run, named <variant>-s<seed>. Every run is started as
`<trainer> ... --resume <its run dir>`: the trainers start fresh where the folder holds no checkpoint and continue
from it otherwise, and stop cleanly on SIGINT/SIGTERM (README "Stopping and resuming"), so running the same
command again after a crash, a reboot, Ctrl-C, a preemption or a time limit continues the unfinished runs and
skips the finished ones. Flags this script does not know are trainer flags, passed to every run
(e.g. `--num-envs 4096 --iterations 10000`); they, the variants and --motions go through the trainers' own
parsers before anything starts.
"""
import contextlib
import csv
import dataclasses
import datetime
import fcntl
import hashlib
import importlib
import io
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import numpy as np
import tyro

HERE = Path(__file__).resolve().parent


# ======================================================================================================
# ARGS: one dataclass per subcommand; the study's runs are the same for plan, run and slurm
# ======================================================================================================
@dataclass
class Study:
    variants: tuple[str, ...] = ("nominal", "pos-ref-only", "no-history", "history-20", "no-residual", "stiff",
                                 "hand-force", "teacher-student")
    """variants to train (default: the paper's eight); also `future` (the authors' newest variant) and custom
    ones, `name="--flag value ..."` (flags of yahmp_ppo.py, or `name="yahmp_teacher_student.py --flag ..."`)"""
    seeds: tuple[int, ...] = (1, 2)
    """training seeds: one run per variant and seed (--seed of the trainer)"""
    motions: str = "assets/motions"
    """training clips of every run (the trainers' --motions: a .npz, a folder, a .txt list or a glob)"""
    root: str = "runs/study"
    """the study's folder: one run directory per run (<variant>-s<seed>), slurm/ and results/"""


@dataclass
class Plan(Study):
    """The runs of the study, one line each: name, state, run directory, the exact command."""


@dataclass
class Run(Study):
    """Run the unfinished runs on this machine, --workers at a time (each on its own GPU, or on the CPU)."""

    workers: Optional[int] = None
    """runs at once (default: one per visible GPU, 1 without a GPU); worker k gets GPU k mod #GPUs through
    CUDA_VISIBLE_DEVICES"""


@dataclass
class Slurm(Study):
    """Write one sbatch array script (one task per unfinished run) from the template and submit it."""

    template: str = str(Path(os.path.relpath(HERE / "tools" / "study.sbatch")))
    """the sbatch template (copy it and edit partition, account, time and resources for your cluster)"""
    dry_run: bool = False
    """print the script instead of writing and submitting it"""


@dataclass
class Table:
    """Evaluate the finished runs (yahmp_eval.py) on the test clips; write the paper's tables into <root>/results."""

    motions: Optional[str] = None
    """test clips (e.g. data/test.txt of `yahmp_motions.py split`); refused where they overlap the training clips"""
    root: str = "runs/study"
    """the study's folder"""
    partial: bool = False
    """also evaluate the unfinished runs, at their latest checkpoint (the row says which iteration)"""
    onnx: tuple[str, ...] = ()
    """released YAHMP policies as extra rows (yahmp_eval.py --onnx, with the wrists' reference at 0 as the
    released g1_yahmp.onnx was trained)"""
    twist2: tuple[str, ...] = ()
    """TWIST2 low-level policies as extra rows (yahmp_eval.py --twist2, always --sim mujoco)"""
    sim: Optional[Literal["warp", "mujoco"]] = None
    """yahmp_eval.py --sim (default: warp on a GPU, else mujoco)"""


COMMANDS = {"plan": Plan, "run": Run, "slurm": Slurm, "table": Table}


def parse(argv: list[str]) -> tuple:
    """(the subcommand's dataclass, the flags it does not know: trainer flags, passed to every run)."""
    cli = Union[tuple(Annotated[c, tyro.conf.subcommand(n)] for n, c in COMMANDS.items())]
    return tyro.cli(cli, args=argv, return_unknown_args=True, description=__doc__)


def validate(cmd):
    """The study's own flags checked before any work, each refusal one line naming its flag (tests/test_flags.py);
    the trainer flags and the variants' commands go through the trainers' own parsers (study_runs)."""
    if isinstance(cmd, Table):
        if cmd.motions is None:
            fail("table needs --motions TEST (the test clips, e.g. data/test.txt of yahmp_motions.py split)")
        trainer_module(PPO).resolve_motion_paths(cmd.motions)
        if not Path(cmd.root).is_dir():
            fail(f"--root {cmd.root}: no such study folder")
        check_writable(Path(cmd.root) / "results", "--root")
        for flag, paths in (("--onnx", cmd.onnx), ("--twist2", cmd.twist2)):
            for p in paths:
                if not Path(p).is_file():
                    fail(f"{flag} {p}: no such policy file")
        return
    for seed in cmd.seeds:
        if not 0 <= seed <= 2**31 - 1:
            fail(f"--seeds {seed}: out of range [0, 2147483647] (the trainers' --seed)")
    if not cmd.seeds or len(set(cmd.seeds)) != len(cmd.seeds):
        fail(f"--seeds {' '.join(map(str, cmd.seeds))}: give distinct seeds")
    names = [parse_variant(v)[0] for v in cmd.variants]
    if not names or len(set(names)) != len(names):
        fail(f"--variants {' '.join(cmd.variants)}: give distinct variants")
    trainer_module(PPO).resolve_motion_paths(cmd.motions)  # one-line error where there are none
    check_writable(Path(cmd.root), "--root")
    if isinstance(cmd, Run) and cmd.workers is not None and cmd.workers < 1:
        fail(f"--workers {cmd.workers}: must be >= 1")
    if isinstance(cmd, Slurm) and not Path(cmd.template).is_file():
        fail(f"--template {cmd.template}: no such file (tools/study.sbatch, or your copy of it)")


def check_writable(folder: Path, flag: str):
    """A file can be made in `folder` (existing or to be made): a probe in its nearest existing ancestor."""
    base = folder.absolute()
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        fail(f"{flag} {folder}: {base} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".yahmp-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        fail(f"{flag} {folder}: cannot write there ({e.strerror or e})")


# ======================================================================================================
# VARIANTS (paper's design-choice table): one design axis changed at a time from the nominal configuration
# ======================================================================================================
PPO, TS = "yahmp_ppo.py", "yahmp_teacher_student.py"
VARIANTS = {  # name -> (the paper's name, trainer, flags)
    "nominal": ("Nominal", PPO, []),
    "pos-ref-only": ("Pos-ref-only", PPO, ["--no-ref-vel"]),
    "no-history": ("No history", PPO, ["--history", "0"]),
    "history-20": ("History-20", PPO, ["--history", "20"]),
    "no-residual": ("No residual", PPO, ["--no-residual"]),
    "stiff": ("Stiffer fixed-scale", PPO, ["--actuation", "stiff"]),
    "hand-force": ("Hand-force rand.", PPO, ["--hand-force"]),
    "teacher-student": ("Teacher-student", TS, []),
    "future": ("YAHMP-Future", PPO, ["--future", "12"]),
}
DESIGN_FLAGS = ("ref_vel", "history", "residual", "actuation", "hand_force", "future")  # the trainers' design axes
# flags the study sets itself (or that are no training run): refused among the pass-through and custom flags
RESERVED = {"--seed": "use --seeds", "--motions": "the study's --motions", "--resume": "set per run",
            "--run-dir": "set per run (--root)", "--overwrite": "a study never overwrites a run",
            "--stage": "teacher-student runs both stages", "--teacher": "teacher-student runs both stages",
            "--export-onnx": "no training run", "--benchmark": "no training run", "--help": "no training run"}
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def fail(msg: str):
    """The one-line error of every bad input (never a traceback)."""
    raise SystemExit(f"error: {msg}")


def tyro_message(text: str) -> str:
    """The one line that matters of a tyro error box (its title, then the message)."""
    lines = [ln.strip(" │|") for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not set(ln) <= set("-─━╭╮╰╯═ ")]
    return lines[1] if len(lines) > 1 else (lines[0] if lines else "refused")


def trainer_module(script: str):
    """The trainer script as a module: its own parser (Args, validate) and motion-path rules."""
    return importlib.import_module(script[:-3])


def parse_trainer_args(script: str, argv: list[str], what: str):
    """argv through the trainer's own tyro parser and its validate(); a refusal is one line naming `what`."""
    mod = trainer_module(script)
    buf, columns = io.StringIO(), os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "400"  # one tyro message per line
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            args = tyro.cli(mod.Args, args=argv)
            mod.validate(args)
    except SystemExit as e:
        msg = e.code if isinstance(e.code, str) else tyro_message(buf.getvalue())
        fail(f"{what}: {script} refuses `{shlex.join(argv)}`: {msg.removeprefix('error: ')}")
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    return args


def check_flags(words: list[str], what: str, design_ok: bool):
    """Refuse the flags the study sets itself, and (pass-through flags) the design axes, which belong to a variant."""
    for w in words:
        flag = w.split("=", 1)[0]
        if flag in RESERVED or flag.startswith("--benchmark"):
            fail(f"{what}: {flag} is not for a study run ({RESERVED.get(flag, 'no training run')})")
        axis = flag.removeprefix("--").removeprefix("no-").replace("-", "_")
        if not design_ok and flag.startswith("--") and axis in DESIGN_FLAGS:
            fail(f"{what}: {flag} is a design axis: it belongs to a variant (--variants nominal 'mine={flag} ...')")


def parse_variant(spec: str) -> tuple[str, str, str, list[str]]:
    """A built-in variant name, or a custom `name=flags` (flags may start with the trainer script).
    Returns (name, label, script, flags)."""
    if "=" not in spec:
        if spec not in VARIANTS:
            fail(f"--variants: unknown variant {spec!r} (known: {', '.join(VARIANTS)}; or a custom one, "
                 "name=\"--flag value ...\")")
        label, script, flags = VARIANTS[spec]
        return spec, label, script, list(flags)
    name, flags_text = spec.split("=", 1)
    if not NAME_RE.match(name) or name in VARIANTS or name in ("results", "slurm"):
        fail(f"--variants: {spec!r}: a custom variant needs a new name of letters, digits and . _ + - "
             f"(not a built-in one, nor results/slurm)")
    try:
        words = shlex.split(flags_text)
    except ValueError as e:
        fail(f"--variants: {spec!r}: {e}")
    script = PPO
    if words and words[0] in (PPO, TS):
        script, words = words[0], words[1:]
    check_flags(words, f"--variants {name}", design_ok=True)
    return name, name, script, words


# ======================================================================================================
# RUNS: the study's runs, their commands, and what their run directories say
# ======================================================================================================
@dataclass
class StudyRun:
    name: str  # <variant>-s<seed>
    variant: str
    label: str  # the table's row name
    seed: int
    script: str  # yahmp_ppo.py or yahmp_teacher_student.py
    args: list[str]  # the trainer's arguments, without --resume
    run_dir: Path
    motions: str
    iterations: int  # the target (each stage's, for the teacher-student)
    design: dict  # the design axes as the trainer parsed them

    def argv(self) -> list[str]:
        return [*self.args, "--resume", str(self.run_dir)]

    def command(self) -> list[str]:
        return [python_command(), os.path.relpath(HERE / self.script), *self.argv()]

    def checkpoints(self) -> list[tuple[str, Path]]:
        """(stage, checkpoint) from the latest stage back: the student's is the policy of a teacher-student run."""
        if self.script == TS:
            return [("student", self.run_dir / "student" / "checkpoint.pt"),
                    ("teacher", self.run_dir / "teacher" / "checkpoint.pt")]
        return [("", self.run_dir / "checkpoint.pt")]

    def record(self) -> dict:
        """study_run.json: what this run is (the study checks it before touching the folder again)."""
        return {"format": "yahmp-study-1", "name": self.name, "variant": self.variant, "label": self.label,
                "seed": self.seed, "script": self.script, "args": self.args, "motions": self.motions,
                "iterations": self.iterations, "design": self.design, "command": shlex.join(self.command())}


def python_command() -> str:
    """This interpreter, relative to the working folder where it is inside it (e.g. .venv/bin/python)."""
    exe = Path(sys.executable)
    try:
        return str(exe.absolute().relative_to(Path.cwd()))
    except ValueError:
        return str(exe)


def study_runs(study: Study, extra: list[str]) -> list[StudyRun]:
    """Every variant x seed, each exact command (with its --resume) checked by its trainer's parser and validate();
    each run directory checked to be this study's or empty."""
    check_flags(extra, "trainer flags", design_ok=False)
    root = Path(study.root)
    runs = []
    for name, label, script, flags in (parse_variant(v) for v in study.variants):
        for seed in study.seeds:
            args, run_dir = [*flags, "--seed", str(seed), "--motions", study.motions, *extra], root / f"{name}-s{seed}"
            parsed = parse_trainer_args(script, [*args, "--resume", str(run_dir)], f"variant {name}")
            runs.append(StudyRun(f"{name}-s{seed}", name, label, seed, script, args, run_dir, study.motions,
                                 parsed.iterations, {k: getattr(parsed, k) for k in DESIGN_FLAGS}))
    for r in runs:
        check_run_dir(r)
    return runs


def identity(record: dict) -> tuple:
    """What makes two runs the same run: the trainer and the configuration its parser makes of the arguments, less
    what a resume takes from the command line (the trainer's RESUME_USES, and --iterations: a study may go longer,
    or continue on another device or with --track)."""
    mod = trainer_module(record["script"])
    args = dataclasses.asdict(parse_trainer_args(record["script"], record["args"], f"run {record['name']}"))
    return record["script"], {k: v for k, v in args.items() if k not in (*mod.RESUME_USES, "iterations")}


def read_record(run_dir: Path) -> Optional[dict]:
    p = run_dir / "study_run.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        fail(f"{p}: cannot read ({e})")


def check_run_dir(run: StudyRun):
    """A run directory is this study's run or empty: another run's folder is never touched."""
    d = run.run_dir
    if d.exists() and not d.is_dir():
        fail(f"{d}: is a file, not a run directory")
    rec = read_record(d)
    if rec is None:
        if d.is_dir() and any(d.iterdir()):
            fail(f"{d} holds files that yahmp_study.py did not start (no study_run.json): use another --root, "
                 "or move that folder")
        return
    try:
        same = identity(rec) == identity(run.record())
    except SystemExit as e:  # a record whose arguments the trainer no longer takes
        same = str(e.code)
    if same is not True:
        why = "" if same is False else f" ({same.removeprefix('error: ')})"
        fail(f"{d} holds another study's run (`{rec.get('command', rec.get('args'))}`){why}; this study's is "
             f"`{shlex.join(run.command())}`: use another --root, or move that folder")


def write_atomic(path: Path, text: str):
    """Written to a temporary file beside it, then renamed: a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def checkpoint_iteration(path: Path) -> int:
    """The iteration a checkpoint holds (memory-mapped: the tensors are not read)."""
    import torch
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        return int(ck["iteration"])
    except Exception as e:  # noqa: BLE001
        fail(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})")


def lock_run(run_dir: Path) -> Optional[int]:
    """The run's lock (flock on .study.lock, held by whoever trains it, inherited by the trainer): its fd, or None
    where another process holds it."""
    fd = os.open(run_dir / ".study.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def is_running(run_dir: Path) -> bool:
    if not (run_dir / ".study.lock").exists():
        return False
    fd = lock_run(run_dir)
    if fd is None:
        return True
    os.close(fd)
    return False


@dataclass
class State:
    kind: Literal["not started", "running", "stopped", "done", "failed"]
    iteration: int  # of the latest stage that has a checkpoint (0: none)
    stage: str  # teacher / student for a teacher-student run, else ""
    text: str


def run_state(run: StudyRun) -> State:
    """Read from the run directory: the checkpoints' iterations, the last attempt's exit status, the lock."""
    n = run.iterations
    stage, it = "", 0
    for st, ck in run.checkpoints():
        if ck.is_file():
            stage, it = st, checkpoint_iteration(ck)
            break
    where = f"{stage} " if stage else ""
    done = it >= n and stage in ("", "student")
    status = run.run_dir / "exit_status"
    try:
        code = int(status.read_text().split()[0]) if status.is_file() else None
    except (ValueError, IndexError):
        code = None  # an unreadable status says nothing
    if done:
        return State("done", it, stage, f"done ({where}{it} of {n})")
    if is_running(run.run_dir):
        return State("running", it, stage, f"running, {where}iteration {it} of {n}")
    if code not in (None, 0, 130, 143):
        return State("failed", it, stage, f"failed (exit {code}) at {where}iteration {it} of {n}")
    if it == 0 and stage in ("", "teacher") and not (run.run_dir / "train.log").exists():
        return State("not started", 0, stage, "not started")
    return State("stopped", it, stage, f"{where}iteration {it} of {n}" if it else f"no checkpoint yet (of {n})")


def print_plan(runs: list[StudyRun]):
    states = [run_state(r) for r in runs]
    w = max(len(r.name) for r in runs)
    ws = max(len(s.text) for s in states)
    wd = max(len(str(r.run_dir)) for r in runs)
    for r, s in zip(runs, states):
        print(f"{r.name:<{w}}  {s.text:<{ws}}  {str(r.run_dir):<{wd}}  {shlex.join(r.command())}")
    kinds = [s.kind for s in states]
    print(f"{len(runs)} runs: " + ", ".join(f"{kinds.count(k)} {k}" for k in dict.fromkeys(kinds)))


# ======================================================================================================
# RUN ON THIS MACHINE: a pool of workers, one log per run, one live line per run
# ======================================================================================================
PROGRESS = re.compile(r"(?:\[(teacher|student)\] )?it\s+(\d+)/(\d+) \| steps \S+ \|\s*(\d+) sps .*ETA\s+([\d.]+) min")
LOG_TAIL = 15  # lines of a failed run's log shown at the end


@dataclass
class Worker:
    run: StudyRun
    proc: subprocess.Popen
    lock: int
    gpu: Optional[str]
    log: Path
    offset: int  # bytes of the log read so far
    line: str = "starting"
    t_start: float = 0.0
    signalled: bool = False  # the study's stop was forwarded to it


def visible_gpus() -> list[str]:
    """The GPUs this process may use: CUDA_VISIBLE_DEVICES where set, else every GPU torch sees."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g for g in env.split(",") if g.strip()]
    import torch
    return [str(i) for i in range(torch.cuda.device_count())]


def start_run(run: StudyRun, gpu: Optional[str]) -> Optional[Worker]:
    """Take the run's lock, record it (study_run.json), and start its trainer with its output appended to
    train.log; None where another process holds the lock."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock_run(run.run_dir)
    if lock is None:
        return None
    write_atomic(run.run_dir / "study_run.json", json.dumps(run.record(), indent=2))
    (run.run_dir / "exit_status").unlink(missing_ok=True)
    log = run.run_dir / "train.log"
    env = dict(os.environ)
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
    with open(log, "ab") as fh:
        offset = fh.tell()
        fh.write(f"==== yahmp_study.py {datetime.datetime.now().isoformat(timespec='seconds')} on "
                 f"{socket.gethostname()} (CUDA_VISIBLE_DEVICES={gpu if gpu is not None else 'unset'}): "
                 f"{shlex.join(run.command())}\n".encode())
        fh.flush()
        # own session: a Ctrl-C reaches the study only, which forwards it once (a second one stops at once)
        proc = subprocess.Popen(run.command(), stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True, pass_fds=(lock,))
    return Worker(run, proc, lock, gpu, log, offset, t_start=time.time())


def follow_log(w: Worker):
    """The worker's live line from the new lines of its log: stage, iteration, env steps/s, ETA."""
    with open(w.log, "rb") as fh:
        fh.seek(w.offset)
        data = fh.read()
    end = data.rfind(b"\n") + 1  # whole lines only
    w.offset += end
    for line in data[:end].decode(errors="replace").splitlines():
        m = PROGRESS.search(line)
        if m:
            stage, it, n, sps, eta = m.groups()
            w.line = f"{stage + ' ' if stage else ''}it {it}/{n} | {int(sps):,} env steps/s | ETA {float(eta):.1f} min"
        elif "resumed" in line and "at iteration" in line:
            w.line = "resumed at iteration " + line.rsplit("at iteration", 1)[1].strip()


def finish_run(w: Worker) -> int:
    """The run's exit status, recorded in exit_status (atomically); the lock released."""
    code = w.proc.returncode
    code = 128 - code if code < 0 else code  # killed by a signal
    write_atomic(w.run.run_dir / "exit_status", f"{code}\n")
    os.close(w.lock)
    return code


class Console:
    """One line per active run: redrawn in place on a terminal; elsewhere printed when it changes (at most every
    30 s per run), so a log file stays short."""

    def __init__(self):
        self.tty, self.drawn, self.printed = sys.stdout.isatty(), 0, {}

    def say(self, text: str):
        self.clear()
        print(text, flush=True)

    def clear(self):
        if self.tty and self.drawn:
            sys.stdout.write(f"\x1b[{self.drawn}F\x1b[J")
            self.drawn = 0

    def show(self, workers: list[Worker]):
        now = time.time()
        lines = {w.run.name: f"  {w.run.name}: {w.line} | {(now - w.t_start) / 60:.1f} min" for w in workers}
        if self.tty:
            self.clear()
            sys.stdout.write("".join(f"{ln}\n" for ln in lines.values()))
            sys.stdout.flush()
            self.drawn = len(lines)
            return
        for name, ln in lines.items():
            last = self.printed.get(name)
            if last is None or (last[1] != ln and now - last[0] >= 30):
                print(ln, flush=True)
                self.printed[name] = (now, ln)


def run_local(cmd: Run, runs: list[StudyRun], argv: list[str]) -> int:
    """The unfinished runs, --workers at a time; Ctrl-C / SIGTERM stops them all cleanly (they checkpoint)."""
    states = {r.name: run_state(r) for r in runs}
    todo = [r for r in runs if states[r.name].kind not in ("done", "running")]
    for r in runs:
        if states[r.name].kind in ("done", "running"):
            print(f"{r.name}: {states[r.name].text}, skipped")
    gpus = visible_gpus()
    workers = cmd.workers if cmd.workers is not None else max(len(gpus), 1)
    print(f"{len(todo)} of {len(runs)} runs to train, {workers} at a time "
          f"({'on GPUs ' + ','.join(gpus) if gpus else 'on the CPU'}); logs: <run dir>/train.log", flush=True)
    stop = {"signum": 0}

    def forward(w: Worker, signum: int):  # each trainer finishes its iteration and checkpoints (a second: at once)
        w.signalled = True
        with contextlib.suppress(ProcessLookupError):
            os.kill(w.proc.pid, signal.SIGINT if signum == signal.SIGINT else signal.SIGTERM)

    def on_signal(signum, _frame):
        stop["signum"] = signum
        for w in active:
            forward(w, signum)

    active: list[Worker] = []
    results: dict[str, int] = {}
    console = Console()
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        while todo or active:
            while todo and len(active) < workers and not stop["signum"]:
                used = [w.gpu for w in active]
                gpu = next((g for g in gpus if g not in used), gpus[len(active) % len(gpus)]) if gpus else None
                run = todo.pop(0)
                w = start_run(run, gpu)
                if w is None:
                    console.say(f"{run.name}: another process holds {run.run_dir / '.study.lock'}, skipped")
                    continue
                active.append(w)
                console.say(f"{run.name}: started{f' on GPU {gpu}' if gpu is not None else ''}, log {w.log}")
            time.sleep(1.0)
            for w in list(active):
                follow_log(w)
                if w.proc.poll() is not None:
                    follow_log(w)
                    active.remove(w)
                    results[w.run.name] = code = finish_run(w)
                    console.say(f"{w.run.name}: {run_state(w.run).text} (exit {code}, "
                                f"{(time.time() - w.t_start) / 60:.1f} min)")
            console.show(active)
            if stop["signum"]:
                todo = []
                for w in active:  # one started as the signal came
                    if not w.signalled:
                        forward(w, stop["signum"])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return report_local(runs, results, stop["signum"], argv)


def report_local(runs: list[StudyRun], results: dict, signum: int, argv: list[str]) -> int:
    """What failed, with the tail of its log; after a stop, how to continue. Returns the exit status."""
    failed = [r for r in runs if results.get(r.name) not in (None, 0, 130, 143)]
    for r in failed:
        tail = (r.run_dir / "train.log").read_text(errors="replace").splitlines()[-LOG_TAIL:]
        print(f"\n{r.name} FAILED (exit {results[r.name]}), the last lines of {r.run_dir / 'train.log'}:")
        print("\n".join("    " + ln for ln in tail))
    states = [run_state(r) for r in runs]
    done = sum(s.kind == "done" for s in states)
    print(f"\n{done} of {len(runs)} runs done" + (f", {len(failed)} failed" if failed else ""))
    again = shlex.join([python_command(), os.path.relpath(__file__), *argv])
    if signum:
        print(f"stopped (signal {signum}): every run checkpointed; continue with: {again}")
        return 128 + signum
    if failed:
        print(f"run it again to retry the failed runs: {again}")
        return 1
    return 0


# ======================================================================================================
# SLURM: one array task per run, from the template (tools/study.sbatch)
# ======================================================================================================
def sbatch_script(cmd: Slurm, runs: list[StudyRun], job_name: str, log_dir: Path) -> str:
    """The template with its {{...}} fields filled: the array, the job name, the log folder, the working folder and
    one case per task (the run directory and the command)."""
    try:
        template = Path(cmd.template).read_text()
    except OSError as e:
        fail(f"--template {cmd.template}: cannot read ({e.strerror})")
    fields = ("{{JOB_NAME}}", "{{ARRAY}}", "{{LOG_DIR}}", "{{WORKDIR}}", "{{RUNS}}")
    missing = [f for f in fields if f not in template]
    if missing:
        fail(f"--template {cmd.template}: lacks the field(s) {' '.join(missing)}")
    cases = []
    for i, r in enumerate(runs):
        cases.append(f"  {i}) RUN_DIR={shlex.quote(str(r.run_dir))}  # {r.name}\n"
                     f"     CMD=({shlex.join(r.command())}) ;;")
    values = {"{{JOB_NAME}}": job_name, "{{ARRAY}}": f"0-{len(runs) - 1}", "{{LOG_DIR}}": str(log_dir),
              "{{WORKDIR}}": shlex.quote(str(Path.cwd())), "{{RUNS}}": "\n".join(cases)}
    for k, v in values.items():
        template = template.replace(k, v)
    return template


def run_slurm(cmd: Slurm, runs: list[StudyRun]) -> int:
    states = {r.name: run_state(r) for r in runs}
    todo = [r for r in runs if states[r.name].kind not in ("done", "running")]
    for r in runs:
        if r not in todo:
            print(f"{r.name}: {states[r.name].text}, not submitted")
    if not todo:
        print("nothing to submit: every run is done or running")
        return 0
    root = Path(cmd.root)
    log_dir = (root / "slurm").absolute()
    job_name = f"yahmp-{root.absolute().name}"
    script = sbatch_script(cmd, todo, job_name, log_dir)
    if cmd.dry_run:
        print(script)
        return 0
    if shutil.which("sbatch") is None:
        fail("sbatch not found: this is no SLURM submit host (--dry-run prints the script)")
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"{job_name}-{time.strftime('%Y%m%d-%H%M%S')}.sbatch"
    write_atomic(path, script)
    for r in todo:
        r.run_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(r.run_dir / "study_run.json", json.dumps(r.record(), indent=2))
    out = subprocess.run(["sbatch", "--parsable", str(path)], capture_output=True, text=True)
    if out.returncode != 0:
        fail(f"sbatch {path} failed: {(out.stderr or out.stdout).strip().splitlines()[-1:]}")
    job = out.stdout.strip().split(";")[0]
    print(f"submitted {path} as job {job} ({len(todo)} tasks); task logs {log_dir}/{job}_<task>.out, each run's "
          "output in <run dir>/train.log; the states: this command with `plan` instead of `slurm`")
    return 0


# ======================================================================================================
# TABLE: yahmp_eval.py per policy (reused when the checkpoint and clips are the same), then the paper's tables
# ======================================================================================================
ERROR_METRICS = ["e_base_p", "e_base_R", "e_bodies_p", "e_bodies_R", "e_q", "e_qd"]  # as yahmp_eval.py names them
TORQUE_METRICS = [f"tau_{s}_{g}" for g in ("all", "upper", "lower") for s in ("mean", "max")]
HEADERS = {"e_base_p": "e_base^p [m]", "e_base_R": "e_base^R [rad]", "e_bodies_p": "e_bodies^p [m]",
           "e_bodies_R": "e_bodies^R [rad]", "e_q": "e_q [rad]", "e_qd": "e_qd [rad/s]",
           "tau_mean_all": "mean all", "tau_max_all": "max all", "tau_mean_upper": "mean upper",
           "tau_max_upper": "max upper", "tau_mean_lower": "mean lower", "tau_max_lower": "max lower"}
LATEX = {"e_base_p": r"$e^{p}_{\mathrm{base}}$ [m]", "e_base_R": r"$e^{R}_{\mathrm{base}}$ [rad]",
         "e_bodies_p": r"$e^{p}_{\mathrm{bodies}}$ [m]", "e_bodies_R": r"$e^{R}_{\mathrm{bodies}}$ [rad]",
         "e_q": r"$e_{q}$ [rad]", "e_qd": r"$e_{\dot q}$ [rad/s]",
         **{k: HEADERS[k].capitalize() for k in TORQUE_METRICS}}


@dataclass
class Row:
    """A row of the tables: a variant (its seeds' evaluations) or a released policy."""
    key: str
    label: str
    per_seed: dict  # seed (0 for a released policy) -> {clip: per_clip.csv row}
    actuation: str = "mechanics"

    def values(self, metric: str, seed: Optional[int] = None) -> dict:
        """clip -> the metric (valid, not unstable), averaged over the seeds (or of one seed)."""
        acc: dict = {}
        for s, clips in self.per_seed.items():
            if seed is not None and s != seed:
                continue
            for c, r in clips.items():
                if r["valid"] == "True" and r["flag"] != "unstable" and np.isfinite(float(r[metric])):
                    acc.setdefault(c, []).append(float(r[metric]))
        return {c: float(np.mean(v)) for c, v in acc.items()}

    def success(self, seed: Optional[int] = None) -> float:
        rates = [np.mean([r["success"] == "True" for r in clips.values() if r["valid"] == "True"] or [np.nan])
                 for s, clips in self.per_seed.items() if seed is None or s == seed]
        return float(np.mean(rates))


def file_digest(paths: list[Path], names: bool = True) -> str:
    """sha256 of the files' bytes (and names: a clip's name is its key in the tables)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode() if names else b"")
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def check_overlap(test: list[Path], train: dict[str, list[Path]], spec: str):
    """Refuse test clips that are training clips (the same file, or the same bytes elsewhere), naming them."""
    train_files = {p.resolve(): run for run, files in train.items() for p in files}
    sizes = {p.stat().st_size for p in train_files}
    test_sizes = {t.stat().st_size for t in test}
    digests = {file_digest([p], names=False): p for p in train_files if p.stat().st_size in test_sizes}
    same = []
    for t in test:
        hit = train_files.get(t.resolve())
        if hit is None and t.stat().st_size in sizes:
            twin = digests.get(file_digest([t], names=False))
            hit = train_files.get(twin) if twin is not None else None
        if hit is not None:
            same.append((t, hit))
    if same:
        names = ", ".join(str(t) for t, _ in same[:5]) + (f" and {len(same) - 5} more" if len(same) > 5 else "")
        fail(f"--motions {spec}: {len(same)} test clip(s) are training clips of {same[0][1]}: {names} (split the "
             "library first: yahmp_motions.py split)")


def evaluate(name: str, kind: str, policy: Path, test: list[Path], clips_key: str, cmd: Table, out: Path) -> Path:
    """yahmp_eval.py on one policy into out/evals/<name>, unless the same policy was evaluated on the same clips
    with the same --sim (study_eval_key.json); its console output in out/evals/<name>.log."""
    sim = "mujoco" if kind == "twist2" else cmd.sim
    key = {"policy": str(policy), "sha256": file_digest([policy]), "clips_sha256": clips_key, "sim": sim}
    folder, evals = out / "evals" / name, out / "evals"
    key_file = folder / "study_eval_key.json"
    if key_file.is_file() and json.loads(key_file.read_text()) == key and (folder / "per_clip.csv").is_file():
        print(f"{name}: evaluation reused ({folder})", flush=True)
        return folder
    evals.mkdir(parents=True, exist_ok=True)
    clip_list = evals / f"{name}.clips.txt"
    write_atomic(clip_list, "".join(f"{p.resolve()}\n" for p in test))
    wrist = {"ckpt": "recorded", "onnx": "zero", "twist2": "recorded"}[kind]
    argv = [python_command(), os.path.relpath(HERE / "yahmp_eval.py"), f"--{kind}", str(policy), "--names", name,
            "--motions", str(clip_list), "--wrist-ref", wrist, "--out", str(folder), "--overwrite", "--no-plots",
            *(["--sim", sim] if sim else [])]
    print(f"{name}: evaluating {policy} on {len(test)} clips: {shlex.join(argv)}", flush=True)
    t0 = time.time()
    with open(evals / f"{name}.log", "w") as log:
        code = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT).returncode
    if code != 0:
        tail = (evals / f"{name}.log").read_text(errors="replace").strip().splitlines()[-1:]
        fail(f"yahmp_eval.py failed on {policy} (exit {code}; {evals / f'{name}.log'}): {' '.join(tail)}")
    write_atomic(key_file, json.dumps(key, indent=1))
    print(f"{name}: evaluated in {time.time() - t0:.0f} s", flush=True)
    return folder


def read_per_clip(folder: Path) -> dict:
    with open(folder / "per_clip.csv", newline="") as fh:
        return {r["clip"]: r for r in csv.DictReader(fh)}


def table_rows(cmd: Table) -> tuple[list[Row], list[str]]:
    """The rows to tabulate (finished runs by variant, nominal first, then the released policies), each evaluated."""
    root = Path(cmd.root)
    records = sorted((r for d in (sorted(root.iterdir()) if root.is_dir() else []) if (r := read_record(d))),
                     key=lambda r: (list(VARIANTS).index(r["variant"]) if r["variant"] in VARIANTS else len(VARIANTS),
                                    r["variant"], r["seed"]))  # the paper's order, then the custom variants
    runs = [StudyRun(r["name"], r["variant"], r["label"], r["seed"], r["script"], r["args"], root / r["name"],
                     r["motions"], r["iterations"], r["design"]) for r in records]
    resolve = trainer_module(PPO).resolve_motion_paths
    test = resolve(cmd.motions)
    check_overlap(test, {r.name: resolve(r.motions) for r in runs}, cmd.motions)
    chosen, notes = [], []
    for r in runs:
        s = run_state(r)
        ck = next(((st, p) for st, p in r.checkpoints() if p.is_file() and st in ("", "student")), None)
        if s.kind == "done" or (cmd.partial and ck is not None):
            chosen.append((r, s, ck[1]))
        else:
            notes.append(f"{r.name}: {s.text}, not in the tables")
    if not chosen:
        fail(f"no finished run in {root} ({len(runs)} runs of a study found; --partial evaluates the latest "
             "checkpoints of unfinished ones)")
    clips_key = file_digest(test)
    out = root / "results"
    rows: dict[str, Row] = {}
    for r, s, ck in chosen:
        folder = evaluate(r.name, "ckpt", ck, test, clips_key, cmd, out)
        label = r.label + ("" if s.kind == "done" else f" ({s.stage + ' ' if s.stage else ''}it {s.iteration}/"
                                                        f"{r.iterations})")
        row = rows.setdefault(r.variant, Row(r.variant, label, {}, r.design["actuation"]))
        if s.kind != "done" and "(it" not in row.label:
            row.label = label
        row.per_seed[r.seed] = read_per_clip(folder)
    for kind, paths in (("onnx", cmd.onnx), ("twist2", cmd.twist2)):
        for p in paths:
            name = f"{kind}-{Path(p).stem}"
            rows[name] = Row(name, Path(p).stem, {0: read_per_clip(evaluate(name, kind, Path(p), test, clips_key,
                                                                                cmd, out))})
    if "nominal" not in rows:
        notes.append(f"no nominal run is in the tables: changes are relative to {next(iter(rows.values())).label}")
    return list(rows.values()), notes


def cell(mean: float, std: float, rel: Optional[float], bold: bool, latex: bool, prec: int) -> str:
    if not np.isfinite(mean):
        return "-"
    pm = r" $\pm$ " if latex else " ± "
    s = f"{mean:.{prec}f}{pm}{std:.{prec}f}"
    s = (r"\textbf{" + s + "}" if latex else f"**{s}**") if bold else s
    if rel is not None and np.isfinite(rel):
        s += (r" {\scriptsize(" + f"{100 * rel:+.0f}" + r"\%)}") if latex else f" ({100 * rel:+.0f}%)"
    return s


def metric_table(rows: list[Row], metrics: list[str], seed: Optional[int] = None) -> list[dict]:
    """Per row and metric: mean and std over motions, change relative to the first row, bold lowest mean."""
    out = [{"row": r, "success": r.success(seed)} for r in rows]
    for k in metrics:
        vals = [np.array(list(r.values(k, seed).values())) for r in rows]
        means = [float(v.mean()) if len(v) else np.nan for v in vals]
        best = np.nanmin(means) if np.any(np.isfinite(means)) else None
        for i, (o, v) in enumerate(zip(out, vals)):
            rel = (means[i] - means[0]) / abs(means[0]) if i > 0 and means[0] else None
            o[k] = {"mean": means[i], "std": float(v.std()) if len(v) else np.nan, "rel": rel, "n": len(v),
                    "bold": best is not None and len(rows) > 1 and means[i] == best}
    return out


def render_table(table: list[dict], metrics: list[str], latex: bool, prec=lambda k: 3) -> list[str]:
    head = ["variant", "success", *[(LATEX if latex else HEADERS)[k] for k in metrics]]
    lines = []
    for t in table:
        label = t["row"].label.replace("_", r"\_") if latex else t["row"].label
        cells = [label, f"{100 * t['success']:.1f}" + (r"\%" if latex else "%"),
                 *[cell(t[k]["mean"], t[k]["std"], t[k]["rel"], t[k]["bold"], latex, prec(k)) for k in metrics]]
        lines.append(" & ".join(cells) + r" \\" if latex else "| " + " | ".join(cells) + " |")
    if latex:
        return [r"\begin{tabular}{l" + "c" * (len(head) - 1) + "}", r"\toprule", " & ".join(head) + r" \\",
                r"\midrule", *lines, r"\bottomrule", r"\end{tabular}"]
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *lines]


def wilcoxon_tests(rows: list[Row]) -> list[dict]:
    """Paired Wilcoxon signed-rank tests of every row against the first (motions measured for both; seed-averaged
    per motion), Holm-corrected over all tests."""
    from scipy.stats import wilcoxon
    tests = []
    for r in rows[1:]:
        for k in ERROR_METRICS + TORQUE_METRICS:
            ref, val = rows[0].values(k), r.values(k)
            common = sorted(set(ref) & set(val))
            diff = np.array([val[c] - ref[c] for c in common])
            p = float(wilcoxon(diff).pvalue) if len(diff) >= 2 and np.any(diff != 0) else float("nan")
            tests.append({"variant": r.label, "metric": k, "n": len(common), "p": p,
                          "median_diff": float(np.median(diff)) if len(diff) else float("nan")})
    finite = [t for t in tests if np.isfinite(t["p"])]
    for t, p in zip(finite, holm([t["p"] for t in finite])):
        t["p_holm"] = p
    for t in tests:
        t.setdefault("p_holm", float("nan"))
    return tests


def holm(pvals: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (yahmp_eval.py's)."""
    p = np.asarray(pvals, float)
    adj, running = np.empty_like(p), 0.0
    for rank, i in enumerate(np.argsort(p)):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        adj[i] = running
    return adj.tolist()


def trends(rows: list[Row], seeds: list[int]) -> list[dict]:
    """The paper's "trends consistent" check: per variant and metric, the change relative to the reference in
    each seed (against the reference of the same seed), and whether its sign is the same in every seed."""
    out = []
    for r in rows[1:]:
        common = [s for s in seeds if s in r.per_seed and s in rows[0].per_seed]
        if len(common) < 2:
            continue
        t = {"variant": r.label, "seeds": common}
        for k in ERROR_METRICS:
            rels = []
            for s in common:
                ref, val = list(rows[0].values(k, s).values()), list(r.values(k, s).values())
                rels.append((np.mean(val) - np.mean(ref)) / abs(np.mean(ref)) if ref and val else np.nan)
            signs = {np.sign(x) for x in rels}
            t[k] = {"rel": [float(x) for x in rels], "consistent": len(signs) == 1 and np.isfinite(rels).all()}
        out.append(t)
    return out


def write_box_plots(out: Path, rows: list[Row], seed: int = 0, max_points: int = 50):
    """The paper's figure: one panel per error metric, median, IQR, 1.5-IQR whiskers, outliers hidden, a dotted line
    at the reference median, translucent points for a random subset of motions (seed-averaged per motion)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(1, len(ERROR_METRICS), figsize=(3.0 * len(ERROR_METRICS), 3.8))
    for ax, k in zip(axes, ERROR_METRICS):
        data = [np.array(list(r.values(k).values())) for r in rows]
        ax.boxplot([d if len(d) else [np.nan] for d in data], showfliers=False, widths=0.6)
        for i, d in enumerate(data):
            if len(d):
                q1, q3 = np.percentile(d, [25, 75])
                d = d[(d >= q1 - 1.5 * (q3 - q1)) & (d <= q3 + 1.5 * (q3 - q1))]
                sel = rng.choice(len(d), min(max_points, len(d)), replace=False)
                ax.scatter(i + 1 + rng.uniform(-0.15, 0.15, len(sel)), d[sel], s=8, alpha=0.3, color="C0", lw=0)
        if len(data[0]):
            ax.axhline(np.median(data[0]), ls=":", color="k", lw=1)
        ax.set_xticks(range(1, len(rows) + 1), [r.label for r in rows], rotation=40, ha="right", fontsize=7)
        ax.set_title(HEADERS[k], fontsize=9)
    fig.tight_layout()
    for ext in ("png", "pdf"):
        tmp = out / f".box_plots.{os.getpid()}.{ext}"
        fig.savefig(tmp, dpi=120, format=ext)
        os.replace(tmp, out / f"box_plots.{ext}")
    plt.close(fig)


def run_table(cmd: Table) -> int:
    rows, notes = table_rows(cmd)
    out = Path(cmd.root) / "results"
    seeds = sorted({s for r in rows for s in r.per_seed if s})
    ref = rows[0].label
    n_clips = max(len(r.values("e_q")) for r in rows)
    intro = (f"Tracking errors over the test clips ({cmd.motions}): mean ± std across motions of each motion's time "
             f"average; with several seeds a motion's value is the mean over the seeds. Parentheses: the change of "
             f"the mean relative to {ref} (positive = larger error). Bold: the lowest mean per metric. Success: "
             f"rollouts that completed their clip without the torso touching the floor (mean over seeds).")
    md = ["# Ablation (paper's tab:ablation_results)", "", intro, "", *render_table(metric_table(rows, ERROR_METRICS),
                                                                                  ERROR_METRICS, False)]
    if len(seeds) > 1:
        for s in seeds:
            sub = [r for r in rows if s in r.per_seed]
            md += ["", f"## Seed {s} only", "",
                   *render_table(metric_table(sub, ERROR_METRICS, s), ERROR_METRICS, False)]
    tests = wilcoxon_tests(rows)
    md += ["", f"## Paired Wilcoxon signed-rank tests against {ref} (Holm-corrected p, over motions)", "",
           "| variant | " + " | ".join(HEADERS[k] for k in ERROR_METRICS) + " |", "|---|" + "---|" * len(ERROR_METRICS)]
    for r in rows[1:]:
        p = {t["metric"]: t["p_holm"] for t in tests if t["variant"] == r.label}
        md.append(f"| {r.label} | " + " | ".join(f"{p[k]:.2g}" if np.isfinite(p[k]) else "-" for k in ERROR_METRICS)
                  + " |")
    md += ["", *[f"- {n}" for n in notes]] if notes else []
    main_table = metric_table(rows, ERROR_METRICS)
    write_atomic(out / "ablation.md", "\n".join(md) + "\n")
    write_atomic(out / "ablation.tex", "% " + intro + "\n" + "\n".join(render_table(main_table, ERROR_METRICS, True))
                 + "\n")
    with io.StringIO() as buf:
        w = csv.writer(buf)
        w.writerow(["variant", "seeds", "success_rate", *[f"{k}_{s}" for k in ERROR_METRICS + TORQUE_METRICS
                                                          for s in ("mean", "std", "rel", "n")]])
        for t in metric_table(rows, ERROR_METRICS + TORQUE_METRICS):
            w.writerow([t["row"].label, " ".join(map(str, sorted(t["row"].per_seed))), t["success"],
                        *[t[k][s] for k in ERROR_METRICS + TORQUE_METRICS for s in ("mean", "std", "rel", "n")]])
        write_atomic(out / "ablation.csv", buf.getvalue())
    written = ["ablation.md", "ablation.tex", "ablation.csv"]
    torque_rows = [r for r in rows[:1] + [r for r in rows[1:] if r.actuation != rows[0].actuation]]
    if len(torque_rows) > 1:  # the paper's tab:actuation_torque
        tt = metric_table(torque_rows, TORQUE_METRICS)
        prec = lambda k: 1 if "max" in k else 2  # noqa: E731
        write_atomic(out / "torque.md", "# Torques of the actuation profiles (paper's tab:actuation_torque), |tau| "
                     "in N m: mean over steps and joints, max over the rollout; mean ± std across motions\n\n"
                     + "\n".join(render_table(tt, TORQUE_METRICS, False, prec)) + "\n")
        write_atomic(out / "torque.tex", "\n".join(render_table(tt, TORQUE_METRICS, True, prec)) + "\n")
        written += ["torque.md", "torque.tex"]
    tr = trends(rows, seeds)
    if tr:
        lines = [f"# Trends across seeds: the change relative to {ref} per seed ({', '.join(map(str, seeds))}); "
                 "same sign in every seed: yes", "", "| variant | " + " | ".join(HEADERS[k] for k in ERROR_METRICS)
                 + " | consistent |", "|---|" + "---|" * (len(ERROR_METRICS) + 1)]
        for t in tr:
            cells = [" / ".join(f"{100 * x:+.0f}%" for x in t[k]["rel"]) + (" yes" if t[k]["consistent"] else " no")
                     for k in ERROR_METRICS]
            lines.append(f"| {t['variant']} | " + " | ".join(cells) +
                         f" | {sum(t[k]['consistent'] for k in ERROR_METRICS)} of {len(ERROR_METRICS)} |")
        write_atomic(out / "trends.md", "\n".join(lines) + "\n")
        written.append("trends.md")
    write_box_plots(out, rows)
    with io.StringIO() as buf:
        w = csv.DictWriter(buf, fieldnames=["variant", "metric", "n", "median_diff", "p", "p_holm"])
        w.writeheader()
        w.writerows(tests)
        write_atomic(out / "wilcoxon.csv", buf.getvalue())
    every = ERROR_METRICS + TORQUE_METRICS
    summary = {"test_clips": cmd.motions, "reference": ref, "seeds": seeds, "notes": notes, "wilcoxon": tests,
               "trends": tr, "rows": [{"label": t["row"].label, "key": t["row"].key, "seeds": sorted(t["row"].per_seed),
                                       "success_rate": t["success"], **{k: t[k] for k in every}}
                                      for t in metric_table(rows, every)]}
    write_atomic(out / "summary.json", json.dumps(summary, indent=1, default=float))
    written += ["box_plots.png", "box_plots.pdf", "wilcoxon.csv", "summary.json"]
    print("\n" + "\n".join(render_table(main_table, ERROR_METRICS, False)))
    for n in notes:
        print(n)
    print(f"\n{len(rows)} rows over {n_clips} test clips; wrote {', '.join(str(out / w) for w in written)}")
    return 0


# ======================================================================================================
# MAIN
# ======================================================================================================
def main(argv: Optional[list[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    cmd, extra = parse(argv)
    validate(cmd)
    if isinstance(cmd, Table):
        if extra:
            fail(f"table: unknown flag(s) {' '.join(extra)}")
        return run_table(cmd)
    runs = study_runs(cmd, extra)
    if isinstance(cmd, Plan):
        print_plan(runs)
        return 0
    if isinstance(cmd, Run):
        return run_local(cmd, runs, argv)
    return run_slurm(cmd, runs)


if __name__ == "__main__":
    sys.exit(main())
