"""Every flag of every script: each `yahmp_*.py` at the top level, found by glob (a new script is walked
as soon as it lands), has its tyro dataclass (`Args`, or the subcommands of `COMMANDS`) and a `validate()` that
checks a command line before any work. For every numeric field the walk tries 0, -1, NaN and a huge value (1e30;
10^30 for an int); for every path field a missing path, a file where a folder is expected, a folder where a file
is expected and an unwritable place. Each trial goes through the script's own tyro parser, then validate(), and
must end in one of three ways:
  - refused by the parser (tyro's error box naming the flag, exit 2: an int given NaN or 1e30);
  - refused by validate() in ONE line, `error: --flag VALUE: problem` (the line the script's entry point prints);
  - accepted, where that value means what the help text says: listed below (ACCEPTED, PATH_KINDS) with what it
    means. An accepted value not listed fails (refuse it in validate(), or list it with its meaning), and so does a
    listed one that is refused (the list stays true). A field whose type the walk cannot classify fails until it is
    classified here (PATH_FIELDS, STRING_FIELDS).
Never a traceback: any other exception fails. Parse and validate only (the walk: 12 s on the 2-core machine while
others worked); test_accepted_extremes_train runs the trainer's accepted extremes in two small real runs (15 s)."""
import dataclasses
import typing
from pathlib import Path

import pytest
import tyro

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in ROOT.glob("yahmp_*.py"))
CLIP = str(ROOT / "assets" / "motions" / "stand_sway.npz")
UNWRITABLE = "/sys/yahmp_unwritable_test/x"  # not writable even for root (sysfs)
HUGE = {int: str(10**30), float: "1e30"}
TRIALS = {"zero": "0", "negative": "-1", "nan": "nan", "huge": None}  # huge: by type

# ------------------------------------------------------------------------------------------------ what is accepted
# field (or "script:field", "script.subcommand:field" where one script means another thing) -> {trial: what the
# value means, as the help says}
_WEIGHT = "a weight; a huge one makes its term dominate (an overflowing loss is skipped, and a run that keeps " \
          "overflowing stops with its one-line divergence error: test_stop_and_go)"
_UNTIL_STOPPED = "that many: the run (or phase) goes on until stopped, as the help says"
ACCEPTED = {
    # trainers
    "iterations": {"huge": _UNTIL_STOPPED},
    "update_epochs": {"huge": _UNTIL_STOPPED},
    "save_every": {"huge": "no periodic save: the end and a stop still write checkpoint.pt"},
    "log_every": {"huge": "the console line and scalars of the last iteration only"},
    "video_every": {"huge": "no periodic video: the end of the run still records one (with --capture-video)"},
    "benchmark_iterations": {"huge": _UNTIL_STOPPED},
    "history": {"zero": "the No-history variant"},
    "future": {"zero": "no future commands (nominal)"},
    "teacher_future": {"zero": "no future commands for the teacher"},
    "ppo:seed": {"zero": "seed 0"}, "teacher_student:seed": {"zero": "seed 0"},
    "gamma": {"zero": "a return of r_t alone"},
    "gae_lambda": {"zero": "one-step TD advantages"},
    "lr_min": {"zero": "no floor: the adaptive rule may take the rate to 0"},
    "lr_max": {"huge": "no ceiling on the adaptive learning rate"},
    "desired_kl": {"huge": "the rate grows up to --lr-max"},
    "student_desired_kl": {"huge": "the rate grows up to --lr-max"},
    "clip_coef": {"huge": "no clipping (plain policy gradient)"},
    "max_grad_norm": {"huge": "no gradient clipping"},
    "vf_coef": {"zero": "the critic does not learn", "huge": _WEIGHT},
    "ent_coef": {"zero": "no entropy bonus", "huge": _WEIGHT},
    "kl_coef_start": {"zero": "no KL term at the start", "huge": _WEIGHT},
    "kl_coef_end": {"zero": "the KL term annealed to 0 (the authors' code)", "huge": _WEIGHT},
    "action_coef_start": {"zero": "no action matching at the start", "huge": _WEIGHT},
    "action_coef_end": {"zero": "action matching annealed to 0 (the default)", "huge": _WEIGHT},
    "kl_coef_iterations": {"huge": "the anneal is longer than the run: lambda moves that little"},
    "action_coef_iterations": {"huge": "the anneal is longer than the run: beta moves that little"},
    # yahmp_eval.py
    "max_seconds": {"zero": "no cap", "huge": "no cap (longer than any clip)"},
    "windows": {"zero": "whole clips", "huge": "one window: the whole clip"},
    "num_procs": {"zero": "all cores"},
    "max_worlds": {"huge": "all clips in one batch"},
    "box_points": {"zero": "no points drawn", "huge": "every clip drawn"},
    "eval:seed": {"zero": "seed 0", "huge": "any non-negative seed (numpy's default_rng)"},
    # yahmp_deploy.py
    "end_hold_s": {"zero": "damping as soon as the motion list ends", "huge": "hold until Ctrl-C or the e-stop"},
    "duration": {"zero": "stop as soon as the policy starts", "huge": "no time limit"},
    "sim_duration": {"zero": "exit at once", "huge": "until SIGINT/SIGTERM"},
    "sim_band_release_s": {"zero": "release at the first LowCmd", "negative": "never release (the help)",
                           "huge": "never release"},
    "pre_damping_s": {"zero": "no damping before the approach", "huge": "stay in damping"},
    "exit_damping_s": {"zero": "exit without damping commands", "huge": "damp until killed"},
    "blend_s": {"zero": "clips follow each other without a blend"},
    "approach_s": {"huge": "the approach never ends (the robot stays put)"},
    "wait_timeout_s": {"huge": "wait forever"},
    "limit_margin": {"zero": "damping as soon as a target leaves the joint range",
                     "huge": "targets are clipped, never damping for them"},
    "bad_crc_limit": {"zero": "no CRC check (the help)", "huge": "never damping for wrong CRCs"},
    "rt_priority": {"zero": "the scheduler left alone (the help)"},
    "cpus": {"zero": "pinned to CPU 0"},
    # yahmp_motions.py
    "trim_window": {"zero": "nothing may be dropped", "huge": "any glitch frame of the clip"},
    "limit_tol": {"zero": "any violation reported", "huge": "no joint-limit report"},
    "floor_tol": {"zero": "any foot below the floor reported", "huge": "no floor report"},
    "motions.split:seed": {"zero": "seed 0", "huge": "any non-negative seed (numpy's default_rng)"},
    "speed": {"huge": "the viewer shows the clip's frames as fast as it can"},
    "seconds": {"huge": "the whole clip"},
    "distance": {"huge": "the camera that far away"},
    "azimuth": {"zero": "an azimuth of 0 degrees", "negative": "an azimuth of -1 degree"},
    "elevation": {"zero": "level", "negative": "1 degree from above"},
    # yahmp_study.py
    "study:seeds": {"zero": "seed 0 (the trainers' --seed 0)"},
    "study.run:workers": {"huge": "every run at once"},
}

# ------------------------------------------------------------------------------------------------ paths
# kind -> {trial: what it means where accepted}; trials a kind does not list must be refused. "folder": an empty
# folder, "file": a file of junk, "missing": a path that does not exist, "unwritable": one under /sys
PATH_KINDS = {
    "input file": {"file": "a file: read (and refused in one line if it is not one) when the run starts"},
    "input folder": {"folder": "a folder: read (and refused in one line if it is not a run's) when the run starts"},
    "input clips": {},  # a .npz, a folder, a .txt list or a glob; none of the trials holds a clip
    "output folder": {"missing": "made", "folder": "written into"},
    "output file": {"missing": "written", "file": "replaced (written atomically)"},
    "resume": {"missing": "a fresh run there (README: the requeue of one command line)", "folder": "the same",
               "file": "a checkpoint: read (and refused in one line if it is not one) by resume_config"},
    "eval out": {"missing": "made", "folder": "written into (it is empty)"},
}
PATH_FIELDS = {  # field (or "script:field") -> kind
    "motions": "input clips", "motion": "input clips", "src": "input clips", "path": "input clips",
    "run_dir": "output folder", "resume": "resume", "export_onnx": "input file", "teacher": "input file",
    "ckpt": "input file", "onnx": "input file", "twist2": "input file", "scene": "input file", "model": "input file",
    "categories": "input file", "curves": "input folder", "clip": "input file",
    "eval:out": "eval out", "motions:out": "output folder", "motions.render:out": "output file",
    "log": "output file", "sim_log": "output file",
    "study:root": "output folder", "study.table:root": "input folder", "template": "input file",
}
STRING_FIELDS = {  # str fields that are not paths -> why the walk leaves them to their own tests
    "device": "a device name: resolve_device refuses others in one line (test_device)",
    "hand_force_stages": "a stage list: parse_hand_force_stages (test_future_distill_stages)",
    "names": "display names: their count is checked against the policies (test_eval)",
    "wrist_ref": "recorded/zero per policy: wrist_modes (test_eval)",
    "video": "clip names to render; an unknown one is reported and skipped",
    "video_size": "WIDTHxHEIGHT: validate() refuses others (test_video_size_and_nan_specs)",
    "trace_clip": "a clip name (the first valid clip when absent)",
    "trace_joint": "a joint name: validate() refuses others (test_eval)",
    "start": "remote buttons: parse_combo refuses unknown ones (test_deploy)",
    "estop": "remote buttons: parse_combo refuses unknown ones (test_deploy)",
    "lowstate_topic": "a ROS 2 topic name", "lowcmd_topic": "a ROS 2 topic name",
    "sim_remote": "BUTTONS@T presses of the simulated remote (test_deploy_ros)",
    "wandb_project_name": "a W&B name: validate_watch refuses an empty, overlong or /\\#?%: one (test_watch)",
    "wandb_entity": "a W&B name: validate_watch refuses an empty, overlong or /\\#?%: one (test_watch)",
    "sim_bad_crc": "T0-T1 windows of wrong CRCs (test_deploy_ros)",
    "variants": "variant names or name=flags: parse_variant and the trainers' parsers refuse others (test_study)",
}

# a valid command line of each script (field -> value), the trial replaces one field
BASE = {
    "yahmp_ppo": {"motions": CLIP}, "yahmp_teacher_student": {"motions": CLIP},
    "yahmp_eval": {"ckpt": "{tmp}/policy.pt", "motions": CLIP, "out": "{tmp}/eval"},
    "yahmp_deploy": {"ckpt": "{file}", "motion": CLIP},
    "yahmp_motions.convert": {"src": CLIP, "out": "{tmp}/converted"}, "yahmp_motions.info": {"path": CLIP},
    "yahmp_motions.split": {"path": str(ROOT / "assets" / "motions")}, "yahmp_motions.synth": {"out": "{tmp}/synth"},
    "yahmp_motions.view": {"clip": CLIP}, "yahmp_motions.render": {"clip": CLIP, "out": "{tmp}/video.mp4"},
    **{f"yahmp_study.{sub}": {"motions": CLIP, "root": "{tmp}/study"} for sub in ("plan", "run", "slurm")},
    "yahmp_study.table": {"motions": CLIP, "root": "{tmp}"},
}


# ------------------------------------------------------------------------------------------------ the walk
def mode_base(field: str, base: dict) -> dict:
    """The base command line of a field's trials in the mode that reads it (the trainers refuse a flag their mode
    does not: check_mode_flags): --export-onnx alone, a --benchmark-* flag with --benchmark."""
    if field == "export_onnx":
        return {}
    return {**base, "benchmark": True} if field.startswith("benchmark_") else base


def commands(mod) -> dict:
    """{subcommand: dataclass}: the script's COMMANDS, or {"": Args}."""
    if hasattr(mod, "COMMANDS"):
        return dict(mod.COMMANDS)
    assert hasattr(mod, "Args"), f"{mod.__name__}: no Args dataclass and no COMMANDS: where are its flags?"
    return {"": mod.Args}


def base_type(hint):
    """(the scalar type, is_tuple) of a field's annotation: Optional, Positional, tuple[X, ...], list[X] unwrapped."""
    many = False
    while True:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is typing.Annotated:
            hint = args[0]
        elif origin is typing.Union:
            hint = next(a for a in args if a is not type(None))
        elif origin in (tuple, list):
            hint, many = args[0], True
        else:
            return hint, many


def lookup(table: dict, script: str, sub: str, field: str):
    short = script.removeprefix("yahmp_")
    for key in (f"{short}.{sub}:{field}", f"{short}:{field}", field):
        if key in table:
            return table[key]
    return None


def argv_of(cls, values: dict) -> list[str]:
    """A command line from {field: value or [values]}: positional fields first, then --flags."""
    hints = typing.get_type_hints(cls, include_extras=True)
    pos, flags = [], []
    for name, v in values.items():
        vals = [str(x) for x in (v if isinstance(v, (list, tuple)) else [v])]
        if isinstance(v, bool):  # a switch: --name / --no-name
            flags.append(f"--{'' if v else 'no-'}{name.replace('_', '-')}")
        elif "Positional" in str(hints[name]):
            pos += vals
        else:
            flags += [f"--{name.replace('_', '-')}", *vals]
    return pos + flags


def attempt(mod, sub: str, cls, values: dict, capsys):
    """Parse `values` with the script's tyro parser, then validate(). Returns ("parser", output) when tyro refuses,
    ("refused", the one error line) when validate() does, ("accepted", None) otherwise."""
    argv = argv_of(cls, values)
    try:
        if sub:
            args = tyro.extras.subcommand_cli_from_dict(mod.COMMANDS, args=[sub, *argv])
        else:
            args = tyro.cli(cls, args=argv)
    except SystemExit as e:
        out = capsys.readouterr()
        assert e.code == 2, (argv, e.code, out.err[-2000:])
        return "parser", out.out + out.err
    capsys.readouterr()
    try:
        mod.validate(args)
    except SystemExit as e:  # the trainers, yahmp_deploy.py
        return "refused", str(e.code)
    except Exception as e:  # noqa: BLE001  (the scripts' own one-line errors; anything else fails below)
        if type(e).__name__ == "EvalError":  # yahmp_eval.py prints `error: <message>`
            return "refused", f"error: {e}"
        if type(e).__name__ == "ClipError":  # yahmp_motions.py prints `error: <path>: <problem>`
            return "refused", f"error: {e.path}: {e.problem}"
        raise AssertionError(f"{mod.__name__} {' '.join(argv)}: a traceback ({type(e).__name__}: {e})") from e
    return "accepted", None


def check_refusal(how: str, out: str, flag: str, value: str, where: str):
    """A refusal names the flag (a positional argument: its value) in one line, with no traceback."""
    assert "Traceback" not in out, f"{where}: {out}"
    if how == "parser":
        assert f"Error parsing {flag}" in out or f"{flag}" in out, f"{where}: tyro's error does not name {flag}: {out}"
        return
    assert "\n" not in out.strip() and out.startswith("error: "), f"{where}: not one line `error: ...`: {out!r}"
    assert flag in out or value in out, f"{where}: the error does not name {flag} (or {value}): {out!r}"


@pytest.fixture
def places(tmp_path):
    """The values a path trial uses, and the BASE placeholders."""
    (tmp_path / "junk.bin").write_bytes(b"not what any flag reads")
    (tmp_path / "empty").mkdir()
    (tmp_path / "policy.pt").write_bytes(b"a policy (validate() reads no file)")
    return {"missing": str(tmp_path / "missing" / "x.npz"), "file": str(tmp_path / "junk.bin"),
            "folder": str(tmp_path / "empty"), "unwritable": UNWRITABLE, "{file}": str(tmp_path / "junk.bin"),
            "{tmp}": str(tmp_path)}


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_flag_refuses_a_bad_value_in_one_line(script, places, capsys):
    """The walk (module docstring), over every field of every dataclass of the script."""
    mod = __import__(script)
    assert callable(getattr(mod, "validate", None)), f"{script}: no validate(args) the walk can call"
    problems, tried = [], 0
    for sub, cls in commands(mod).items():
        where0 = f"{script}{' ' + sub if sub else ''}"
        base = {k: v.replace("{file}", places["{file}"]).replace("{tmp}", places["{tmp}"]) if isinstance(v, str) else v
                for k, v in BASE.get(f"{script}.{sub}" if sub else script, {}).items()}
        how, out = attempt(mod, sub, cls, base, capsys)
        assert how == "accepted", f"{where0}: the BASE command line {base} is refused ({out}): give it one in BASE"
        hints = typing.get_type_hints(cls, include_extras=True)
        for f in dataclasses.fields(cls):
            typ, many = base_type(hints[f.name])
            flag, where = f"--{f.name.replace('_', '-')}", f"{where0} --{f.name.replace('_', '-')}"
            if typ is bool or typing.get_origin(typ) is typing.Literal:
                continue  # a switch or a choice: tyro takes nothing else
            if typ in (int, float):
                trials = {t: (HUGE[typ] if v is None else v) for t, v in TRIALS.items()}
                meaning = lookup(ACCEPTED, script, sub, f.name) or {}
            elif typ is Path or (typ is str and lookup(PATH_FIELDS, script, sub, f.name)):
                kind = lookup(PATH_FIELDS, script, sub, f.name)
                assert kind in PATH_KINDS, f"{where}: a path field of no known kind: add it to PATH_FIELDS"
                trials, meaning = {t: places[t] for t in ("missing", "file", "folder", "unwritable")}, PATH_KINDS[kind]
            elif typ is str:
                assert lookup(STRING_FIELDS, script, sub, f.name), \
                    f"{where}: a str field the walk cannot classify: add it to PATH_FIELDS or STRING_FIELDS"
                continue
            else:
                raise AssertionError(f"{where}: a field of type {typ} the walk cannot classify: teach it here")
            for trial, value in trials.items():
                tried += 1
                values = {**mode_base(f.name, base), f.name: [value] if many else value}
                how, out = attempt(mod, sub, cls, values, capsys)
                if how == "accepted" and trial not in meaning:
                    problems.append(f"{where} {value}: accepted; refuse it in validate(), or list what it means")
                elif how != "accepted" and trial in meaning:
                    problems.append(f"{where} {value}: refused ({out.strip().splitlines()[-1][:120]}), but listed as "
                                    f"meaning {meaning[trial]!r}")
                elif how != "accepted":
                    try:
                        check_refusal(how, out, flag, value, f"{where} {value}")
                    except AssertionError as e:
                        problems.append(str(e))
    assert not problems, "\n".join(problems)
    assert tried > 0


def test_the_lists_name_no_field_that_does_not_exist():
    """Every ACCEPTED, PATH_FIELDS and STRING_FIELDS key is a field of some script (a renamed flag's entry goes)."""
    fields = set()
    for script in SCRIPTS:
        mod = __import__(script)
        for sub, cls in commands(mod).items():
            for f in dataclasses.fields(cls):
                short = script.removeprefix("yahmp_")
                fields |= {f.name, f"{short}:{f.name}", f"{short}.{sub}:{f.name}"}
    for table in (ACCEPTED, PATH_FIELDS, STRING_FIELDS):
        assert set(table) <= fields, set(table) - fields


def test_video_size_and_nan_specs(tmp_path):
    """String flags that hold numbers: yahmp_eval.py --video-size, yahmp_ppo.py --hand-force-stages."""
    import yahmp_eval as E
    import yahmp_ppo as P
    (tmp_path / "p.pt").write_bytes(b"x")
    for size in ("0x480", "-1x480", "nanx480", "640x1e30", "640", "640x480x3"):
        with pytest.raises(E.EvalError, match="--video-size"):
            E.validate(E.Args(ckpt=[str(tmp_path / "p.pt")], motions=CLIP, out=str(tmp_path / "o"), video_size=size))
    for spec in ("0:0.0,nan", "0:-1,0.5", "0:0.0,1e30", "nan:0.0,0.5"):
        with pytest.raises(SystemExit, match="--hand-force-stages"):
            P.validate(P.Args(motions=CLIP, hand_force=True, hand_force_stages=spec))


def test_accepted_extremes_train(tmp_path, capsys):
    """The trainer's accepted extremes in two small real runs (CPU, 4 envs, 3 iterations): every zero and
    no-ceiling value at once trains to its end and writes its checkpoint; huge loss weights overflow the loss, and the
    run stops with the one-line divergence error (no traceback, no checkpoint of a diverged state)."""
    import yahmp_ppo as P
    base = dict(sim="mujoco", device="cpu", motions=CLIP, num_envs=4, num_steps=8, num_minibatches=2, update_epochs=1,
                history=0, iterations=3)
    P.main(P.Args(**base, run_dir=str(tmp_path / "zeros"), gamma=0.0, gae_lambda=0.0, vf_coef=0.0, ent_coef=0.0,
                  lr_min=0.0, clip_coef=1e30, max_grad_norm=1e30, lr_max=1e30, desired_kl=1e30, max_episode_s=0.02,
                  save_every=10**30, log_every=10**30))
    assert P.read_checkpoint(str(tmp_path / "zeros" / "checkpoint.pt"))["iteration"] == 3
    with pytest.raises(SystemExit, match=r"^error: the run diverged and stopped: .*; no checkpoint was written$"):
        P.main(P.Args(**base, run_dir=str(tmp_path / "huge"), vf_coef=1e30, ent_coef=1e30))
    assert "Traceback" not in capsys.readouterr().out
