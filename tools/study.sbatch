#!/bin/bash
# The YAHMP study as one SLURM array: one task per run, one GPU per task. `python yahmp_study.py slurm` fills the
# {{...}} fields and submits it (--dry-run prints it). Copy this file, edit the lines marked EDIT for your cluster,
# and pass the copy with --template. Everything below the #SBATCH lines is what makes a task survive preemption and
# time limits: keep it.
#SBATCH --job-name={{JOB_NAME}}
#SBATCH --array={{ARRAY}}
#SBATCH --output={{LOG_DIR}}/%A_%a.out
#SBATCH --open-mode=append
##SBATCH --partition=gpu
##SBATCH --account=my_account
#SBATCH --time=24:00:00
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --mem=64G
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
# EDIT above: --partition and --account (remove one '#' to use them), --time (a task that reaches it checkpoints,
# requeues itself and resumes: a study of 20,000-iteration runs needs no 25-hour slot), the resources of one GPU.
# --requeue: a preempted or failed node's task is requeued; --signal=B:USR1@120: 120 s before the time limit this
# script gets USR1, stops the trainer cleanly (SIGTERM: it finishes its iteration and checkpoints) and requeues
# the task. A preemption, `scancel` or `scontrol requeue` sends SIGTERM, forwarded the same way.
set -u
cd {{WORKDIR}}
case "$SLURM_ARRAY_TASK_ID" in
{{RUNS}}
  *) echo "no run for array task $SLURM_ARRAY_TASK_ID"; exit 2 ;;
esac
mkdir -p "$RUN_DIR"
exec 9>>"$RUN_DIR/.study.lock"  # the run's lock (yahmp_study.py's too): one trainer per run directory
if ! flock -n 9; then
  echo "$RUN_DIR: another process holds its .study.lock (the run is running elsewhere)"; exit 1
fi
rm -f "$RUN_DIR/exit_status"
echo "==== yahmp_study.py sbatch $(date -Iseconds) on $(hostname) (job ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}," \
  "restart ${SLURM_RESTART_COUNT:-0}, CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-unset}): ${CMD[*]}" >> "$RUN_DIR/train.log"
requeue=0
trap 'kill -TERM "$pid" 2>/dev/null' TERM
trap 'requeue=1; kill -TERM "$pid" 2>/dev/null' USR1
"${CMD[@]}" >> "$RUN_DIR/train.log" 2>&1 &  # --resume RUN_DIR: a fresh run, or the continuation of its checkpoint
pid=$!
while :; do  # a trapped signal interrupts `wait`: wait again until the trainer has exited
  wait "$pid"; rc=$?
  kill -0 "$pid" 2>/dev/null || break
done
echo "$rc" > "$RUN_DIR/.exit_status.tmp" && mv "$RUN_DIR/.exit_status.tmp" "$RUN_DIR/exit_status"
if [ "$requeue" = 1 ]; then
  # this task alone, by its array id: one task's $SLURM_JOB_ID can be the array's own id, which names every task
  task="${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
  echo "time limit near: $RUN_DIR checkpointed (exit $rc), requeueing $task"
  scontrol requeue "$task"
fi
exit "$rc"
