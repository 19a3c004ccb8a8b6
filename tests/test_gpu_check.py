"""tools/gpu_check.sh, the one command that measures a GPU machine, run on the CPU at tiny sizes: every step runs
and exits 0 (the GPU-only tests skip), and the files it promises are there with the figures docs/performance.md
reads from them."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not os.environ.get("YAHMP_SLOW"), reason="slow (about 2.5 min on 2 CPU cores; CI runs it): YAHMP_SLOW=1")
def test_gpu_check_runs_every_step_at_tiny_sizes(tmp_path):
    clips = tmp_path / "clips"  # two short clips: the whole-clip eval steps stay short on Warp's CPU device
    clips.mkdir()
    for name in ("stand_quiet", "squat_slow"):
        with np.load(ROOT / "assets" / "motions" / f"{name}.npz") as z:
            frames = len(z["joint_pos"])  # the first 15 frames of every per-frame array
            np.savez(clips / f"{name}.npz", **{k: z[k][:15] if z[k].ndim and len(z[k]) == frames else z[k]
                                               for k in z.files})
    out = tmp_path / "check"
    env = dict(os.environ, PYTHON=sys.executable, MOTIONS=str(clips), SIZES="2 4", ITERATIONS="1", EVAL_WORLDS="3", TRAIN_ENVS="2", TRAIN_ITERATIONS="7",
               EVAL_SECONDS="0.2")
    r = subprocess.run(["bash", str(ROOT / "tools" / "gpu_check.sh"), str(out)], env=env, capture_output=True,
                       text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    steps = [ln.split("\t") for ln in (out / "steps.tsv").read_text().splitlines()[1:]]
    assert [s[0] for s in steps] == ["install", "tests", "benchmark", "train_graphs", "train_eager", "eval_policy",
                                     "eval_clips", "eval_split", "eval_many"], steps
    assert all(s[1] == "0" for s in steps), (steps, r.stdout[-3000:])
    rows = json.loads((out / "benchmark" / "benchmark.json").read_text())["rows"]
    assert [row["envs"] for row in rows] == [2, 4] and not any("graph_check" in row for row in rows)  # CUDA only
    assert (out / "benchmark" / "profile_2_eager.txt").exists()
    many = json.loads((out / "eval_many" / "summary.json").read_text())["warp_timing"]["overall"]
    assert many["worlds"] == 3 and many["control_steps"] > 0 and many["ms_per_control_step"] > 0
    summary = (out / "summary.md").read_text()
    assert "- train_graphs: none" not in summary and "- train_eager: none" not in summary, summary  # 2 iterations read
    for key in ["| envs | CUDA graphs |", "Training's console at 2 envs", "eval_clips:", "eval_split:", "eval_many:",
                "ms per control step"]:
        assert key in summary, summary
