#!/bin/bash
# tools/gpu_check.sh [OUT]: one short run on a GPU machine that checks the install and measures every GPU figure of
# docs/performance.md: the GPU-only tests, the training benchmark (4,096 / 8,192 / 16,384 envs, each with and
# without CUDA graphs after check_cuda_graphs at that size, then one profiled iteration each), two short training runs
# at 8,192 envs (with and without CUDA graphs: their console's env steps/s beside the benchmark's), and the
# evaluation's speed over 41 and over 1,024 worlds. Each step runs under its own timeout (about 8 minutes in all on
# an H100); a step that fails or times out is recorded and the next one runs. Everything lands in OUT (default
# runs/gpu_check-<time>): steps.tsv (step, exit status, seconds), one log per step, summary.md (the tables).
#
#   MOTIONS=data/clips bash tools/gpu_check.sh runs/gpu_check     # the clips to train and evaluate on
#
# MOTIONS defaults to data/clips (docs/motion-data.md "Get motion data") where it exists, else the built-in assets/motions.
# SIZES, ITERATIONS, TRAIN_ENVS, TRAIN_ITERATIONS, EVAL_WORLDS and EVAL_SECONDS shrink the run (tests/test_gpu_check.py
# runs it so on the CPU);
# STEPS="tests benchmark" runs only those steps (into the same OUT: the summary takes what is there).
set -u
cd "$(dirname "$0")/.."
out=${1:-runs/gpu_check-$(date +%Y%m%d-%H%M%S)}
py=${PYTHON:-python}
motions=${MOTIONS:-$([ -d data/clips ] && echo data/clips || echo assets/motions)}
sizes=${SIZES:-4096 8192 16384}
iterations=${ITERATIONS:-5}
worlds=${EVAL_WORLDS:-1024}
seconds=${EVAL_SECONDS:-10}
train_envs=${TRAIN_ENVS:-8192}
train_iterations=${TRAIN_ITERATIONS:-40}
mkdir -p "$out"
[ -f "$out/steps.tsv" ] || printf 'step\texit\tseconds\n' > "$out/steps.tsv"

step() {  # step NAME TIMEOUT_S COMMAND...: the command's output in OUT/NAME.log, its status and time in steps.tsv
  local name=$1 limit=$2; shift 2
  case " ${STEPS:-$name} " in *" $name "*) ;; *) return 0 ;; esac
  echo "== $name (at most ${limit} s): $*"
  local t0=$SECONDS
  timeout -k 10 "$limit" "$@" > "$out/$name.log" 2>&1
  local rc=$?
  printf '%s\t%s\t%s\n' "$name" "$rc" "$((SECONDS - t0))" >> "$out/steps.tsv"
  if [ "$rc" != 0 ]; then echo "   $name: exit $rc (124: timed out), last lines:"; tail -n 3 "$out/$name.log"; fi
}

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.csv" 2>&1 || printf 'name\nno nvidia-smi\n' > "$out/gpu.csv"
step install 120 "$py" -c "import torch, warp, mujoco, mujoco_warp, tyro; print('torch', torch.__version__, 'cuda', \
torch.version.cuda, torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'no CUDA device'); print('warp', warp.__version__, 'mujoco', mujoco.__version__, \
'mujoco_warp', getattr(mujoco_warp, '__version__', '?'))"
# GPU-only tests: the CUDA graphs against the eager code, a short run of each trainer with every graph replayed
step tests 240 "$py" -m pytest -q -rA tests/test_device.py
# the training benchmark (nominal flags): eager and with CUDA graphs at three sizes, one profiled iteration each
# shellcheck disable=SC2086
step benchmark 480 "$py" yahmp_ppo.py --benchmark --benchmark-envs $sizes --benchmark-compare \
  --benchmark-profile --benchmark-iterations "$iterations" --motions "$motions" --run-dir "$out/benchmark" --overwrite
# what training prints at TRAIN_ENVS, with and without CUDA graphs: its console's env steps/s against the benchmark's
step train_graphs 150 "$py" yahmp_ppo.py --num-envs "$train_envs" --iterations "$train_iterations" --motions "$motions" \
  --run-dir "$out/train_graphs" --overwrite --save-every 100000
step train_eager 150 "$py" yahmp_ppo.py --num-envs "$train_envs" --iterations "$train_iterations" --motions "$motions" \
  --run-dir "$out/train_eager" --overwrite --save-every 100000 --no-cuda-graphs
# the evaluation's speed (--full-length: every step of the longest clip is timed, whether or not the worlds are
# alive): a checkpoint of a few iterations, every clip of MOTIONS (the 41 developer clips), then EVAL_WORLDS clips of
# EVAL_SECONDS (links, under their own names, to the built-in clips at least that long)
step eval_policy 90 "$py" yahmp_ppo.py --num-envs 64 --num-steps 8 --iterations 2 --motions "$motions" \
  --run-dir "$out/policy" --overwrite
step eval_clips 150 "$py" yahmp_eval.py --ckpt "$out/policy/checkpoint.pt" --motions "$motions" --sim warp \
  --full-length --no-plots --out "$out/eval_clips" --overwrite
step eval_split 150 "$py" yahmp_eval.py --ckpt "$out/policy/checkpoint.pt" --motions "$motions" --sim warp \
  --full-length --verbose --no-plots --out "$out/eval_split" --overwrite  # where the time goes (synchronized)
mkdir -p "$out/clips_many"
long=()
for f in assets/motions/*.npz; do  # the built-in clips of at least EVAL_SECONDS (50 Hz)
  "$py" -c "import numpy as np, sys; sys.exit(len(np.load(sys.argv[1])['joint_pos']) <= 50 * float(sys.argv[2]))" \
    "$f" "$seconds" && long+=("$(realpath "$f")")
done
for i in $(seq 0 $((worlds - 1))); do ln -sf "${long[$((i % ${#long[@]}))]}" "$out/clips_many/c$(printf %04d "$i").npz"; done
step eval_many 200 "$py" yahmp_eval.py --ckpt "$out/policy/checkpoint.pt" --motions "$out/clips_many" --sim warp \
  --max-seconds "$seconds" --full-length --no-plots --out "$out/eval_many" --overwrite

{
  echo "# GPU check, $(head -n 2 "$out/gpu.csv" | tail -n 1), motions: $motions"
  echo; echo '```'; cat "$out/steps.tsv"; echo '```'
  echo; cat "$out/benchmark/benchmark.md" 2>/dev/null || echo "(no benchmark table)"
  echo; echo "## Training's console at $train_envs envs (median env steps/s of iterations 6-$train_iterations)"
  for t in train_graphs train_eager; do
    echo "- $t: $(awk -F'|' '/^it / {split($1, a, " "); split(a[2], b, "/"); if (b[1] > 5) {gsub(/ sps/, "", $3); print $3}}' \
      "$out/$t.log" 2>/dev/null | sort -n | awk '{v[NR] = $1} END {print NR ? v[int((NR + 1) / 2)] : "none"}')"
  done
  echo; echo "## Evaluation speed (--sim warp; summary.json warp_timing)"
  for e in eval_clips eval_split eval_many; do
    [ -f "$out/$e/summary.json" ] && "$py" -c "import json, sys; s = json.load(open(sys.argv[1])); o = s['warp_timing']['overall']
print(f\"- {sys.argv[2]}: {o['worlds']} worlds x {o['control_steps']} control steps: {o['ms_per_control_step']:.2f} ms per \"
      f\"control step, {o['clip_seconds_per_second']:.0f} clip-seconds per second, whole script {s['script_seconds']:.0f} s; \"
      f\"phases (ms per step) {o.get('phases_ms_per_control_step', {})}\")" "$out/$e/summary.json" "$e"
  done
  echo; echo "step seconds of eval_many (1,024 x 10 s, imports included): $(awk '$1 == "eval_many" {print $3}' "$out/steps.tsv")"
} > "$out/summary.md"
cat "$out/summary.md"
