#!/usr/bin/env bash
# Sweep driver: scripts x envs x seeds x (alpha, beta) x noise, each job in its own run directory under one
# sweep directory, with its own log. Locally (N jobs at once) or as a Slurm array.
#
#   benchmark/run.sh --preset cpu_smoke                            # a preset (benchmark/presets/*.sh)
#   benchmark/run.sh --preset atari_ppo --dry-run                  # the job list only
#   benchmark/run.sh --script sppo_atari --envs "Alien Pong" --seeds "1 2 3" \
#                    --methods "PPO=1:0 SPPO=0.5:1" --noise "0 0.1" -- --total-timesteps 1000000
#   benchmark/run.sh --preset atari_ppo --slurm --max-parallel 50 --partition cpu --time 24:00:00 --cpus 2
#   benchmark/run.sh --summary sweeps/atari_ppo                    # done / failed / pending of a sweep
#   benchmark/run.sh --preset rlhf_cpu                             # RLHF: PPO vs SPPO on the offline models
#   benchmark/run.sh --script sppo_rlhf_tldr --seeds "1 2" --methods "PPO=1:0 SPPO=0.5:0.2" --noise "0 0.2"
#
# RLHF scripts (sppo_rlhf_imdb, sppo_rlhf_tldr) have no environment: a preset lists them with `rlhf_job`, and a
# --script sweep of one takes no --envs (its --noise is TL;DR's --rm-label-noise; IMDB has none). A preset's
# `prepare` lines (the RLHF scripts' cached offline models: --prepare-only) run once, in order, before the jobs.
#
# Re-running the same sweep skips the jobs that completed and resumes (--resume) those that left a checkpoint.
# Flags after `--` go to every job. Each local job runs with OMP_NUM_THREADS=1. The run ends with a summary
# (done / failed / skipped, and the failed jobs' log tails) and exits non-zero if any job failed.
# Then: python benchmark/report.py SWEEP_DIR
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"
PYTHON="${PYTHON:-python}"

die() { echo "run.sh: error: $*" >&2; exit 2; }
need() { [ $# -ge 2 ] || die "$1 needs a value (see --help)"; }

# ---- one job: line $2 of $1/jobs.tsv (name, script, flags...) -------------------------------------------
run_job() {
  local sweep="$1" index="$2" line name script results="${SYMRL_RESULTS:-}"
  line="$(sed -n "${index}p" "$sweep/jobs.tsv")"
  [ -n "$line" ] || die "no job $index in $sweep/jobs.tsv"
  IFS=$'\t' read -r -a fields <<<"$line"
  name="${fields[0]}"; script="${fields[1]}"
  local flags=("${fields[@]:2}")
  # the job's run directory is a function of the job alone: a rerun (after a kill, a preemption) finds it
  local dir="$sweep/jobs/$name" log="$sweep/logs/$name.log" status="$sweep/status/$name"
  mkdir -p "$dir" "$sweep/logs" "$sweep/status"
  # --results: a job with a result file is complete, wherever it ran (a sweep carried on from committed results)
  if [ -n "$results" ] && [ -f "$results/$name.json" ]; then echo skipped >"$status"; return 0; fi
  if [ -f "$dir/DONE" ]; then
    [ -z "$results" ] || export_result "$dir" "$results/$name.json" "$log"
    echo skipped >"$status"; return 0
  fi
  # a second task on the same job (a resubmitted sweep) leaves it to the first. It waits a few seconds first: a task
  # just killed (kill -9, scancel) holds the lock until its large Python process has finished exiting
  if command -v flock >/dev/null; then
    exec {jobfd}>"$dir/.job.lock"
    flock -w "${SYMRL_JOB_LOCK_WAIT:-5}" "$jobfd" || { echo "run.sh: job $name is running elsewhere; leaving it to that task" >&2; return 0; }
  fi
  local ckpt="" resume=()
  [ -f "$dir/checkpoint.pt" ] && ckpt="$dir/checkpoint.pt"
  # shellcheck disable=SC2012  # the newest by modification time, which find cannot sort by; run names are one word
  [ -z "$ckpt" ] && ckpt="$(ls -t "$dir"/*/checkpoint.pt 2>/dev/null | head -n 1 || true)"  # sweeps from before --run-name
  [ -n "$ckpt" ] && resume=(--resume "$ckpt")
  echo running >"$status"
  {
    echo "# $(date -u +%FT%TZ) $(hostname) job $index${SLURM_JOB_ID:+ (Slurm job $SLURM_JOB_ID)}: $script ${flags[*]} ${resume[*]}"
  } >>"$log"
  # the job runs in the background so that this shell can pass on a SIGTERM (Slurm's --signal=B:TERM@grace, a
  # preemption, Ctrl-C): a foreground child would hold bash's trap until it exited. The script checkpoints at the end
  # of its update and exits 130.
  OMP_NUM_THREADS="${OMP_NUM_THREADS_JOB:-1}" "$PYTHON" "$ROOT/$script.py" "${flags[@]}" --run-dir "$sweep/jobs" \
    --run-name "$name" "${resume[@]}" >>"$log" 2>&1 &
  local child=$! rc=0 signalled=0
  trap 'signalled=1; kill -TERM "$child" 2>/dev/null' TERM INT
  wait "$child" || rc=$?
  while kill -0 "$child" 2>/dev/null; do  # a trapped signal ends `wait` early: wait for the checkpoint
    rc=0; wait "$child" || rc=$?
  done
  trap - TERM INT
  # a signal that reached the job while it was still starting (before its handler: exit 143) stopped it all the same,
  # with the last checkpoint intact
  [ "$signalled" -eq 1 ] && [ "$rc" -eq 143 ] && rc=130
  if [ "$rc" -eq 0 ]; then
    if tail -n 3 "$log" | grep -q "^stopped after"; then  # --stop-after-updates: resumable, not finished
      echo "stopped (resumable)" >"$status"
    else
      touch "$dir/DONE"; echo "done${ckpt:+ (resumed)}" >"$status"
      [ -z "$results" ] || export_result "$dir" "$results/$name.json" "$log"
    fi
  elif [ "$rc" -eq 130 ]; then  # stopped by a signal (with a checkpoint, unless it came before the first): resumable
    requeue_or_stop "$sweep" "$name" "$status" "$log"
  else
    echo "failed (exit $rc)" >"$status"
  fi
  return 0
}

# ---- one process: line $2 of $1/batches.tsv (job numbers; see benchmark/seed_batches.py) ---------------------
# One job runs as run_job runs it. Several (one cell's consecutive seeds, --seed-batch) run as one process of
# --num-seeds, less every seed that is finished (a DONE file or a result file: never rerun) and every seed that
# holds a checkpoint of its own (a single run of it was interrupted: it resumes alone). What is left runs in
# consecutive stretches, each one process.
run_batch() {
  local sweep="$1" index="$2" line i name seed
  line="$(sed -n "${index}p" "$sweep/batches.tsv")"
  [ -n "$line" ] || die "no batch $index in $sweep/batches.tsv"
  read -r -a members <<<"$line"
  if [ "${#members[@]}" -eq 1 ]; then run_job "$sweep" "${members[0]}"; return 0; fi
  local stretch=() last=""
  for i in "${members[@]}"; do
    job_fields "$sweep" "$i"; name="${fields[0]}"; seed="$(seed_of "${fields[@]:2}")"
    if { [ -n "${SYMRL_RESULTS:-}" ] && [ -f "$SYMRL_RESULTS/$name.json" ]; } || [ -f "$sweep/jobs/$name/DONE" ] \
      || [ -f "$sweep/jobs/$name/checkpoint.pt" ]; then
      run_job "$sweep" "$i"  # skipped (its result exported if missing), or its own run resumed
      continue
    fi
    if [ -n "$last" ] && [ "$seed" -ne $((last + 1)) ]; then run_stretch "$sweep" "${stretch[@]}"; stretch=(); fi
    stretch+=("$i"); last="$seed"
  done
  [ "${#stretch[@]}" -eq 0 ] || run_stretch "$sweep" "${stretch[@]}"
}

job_fields() { IFS=$'\t' read -r -a fields <<<"$(sed -n "${2}p" "$1/jobs.tsv")"; }
seed_of() { local prev=""; for f in "$@"; do [ "$prev" = --seed ] && seed="$f"; prev="$f"; done; echo "$seed"; }

run_stretch() {
  local sweep="$1"; shift
  [ $# -gt 1 ] || { run_job "$sweep" "$1"; return 0; }
  local i names=() seeds=() name seed script
  for i in "$@"; do
    job_fields "$sweep" "$i"; names+=("${fields[0]}"); seeds+=("$(seed_of "${fields[@]:2}")")
  done
  job_fields "$sweep" "$1"; script="${fields[1]}"
  local flags=("${fields[@]:2}") cell="${names[0]%s"${seeds[0]}"}"
  # the seeds' run directories are named as their single runs' (the job names); the batch's own (its lock, its
  # checkpoint of every seed) is the cell's name with the seed range, as the script names it from {seed}
  local batch="${cell}s${seeds[0]}-${seeds[-1]}" n=$#
  local dir="$sweep/jobs/$batch" log="$sweep/logs/$batch.log"
  mkdir -p "$dir" "$sweep/logs" "$sweep/status"
  if command -v flock >/dev/null; then  # every seed's job lock: no other task runs one of these seeds meanwhile
    for name in "${names[@]}"; do
      mkdir -p "$sweep/jobs/$name"
      exec {jobfd}>"$sweep/jobs/$name/.job.lock"
      flock -w "${SYMRL_JOB_LOCK_WAIT:-5}" "$jobfd" || { echo "run.sh: job $name is running elsewhere; leaving batch $batch to that task" >&2; return 0; }
    done
  fi
  for name in "${names[@]}"; do  # each seed's log is the batch's (run.sh --summary reads a job's progress there)
    [ -e "$sweep/logs/$name.log" ] || ln -s "$batch.log" "$sweep/logs/$name.log"
    echo running >"$sweep/status/$name"
  done
  local resume=() ckpt=""
  [ -f "$dir/checkpoint.pt" ] && ckpt="$dir/checkpoint.pt" && resume=(--resume "$ckpt")
  echo "# $(date -u +%FT%TZ) $(hostname) batch $batch (jobs $*: ${names[*]})${SLURM_JOB_ID:+ (Slurm job $SLURM_JOB_ID)}: $script ${flags[*]} --num-seeds $n ${resume[*]}" >>"$log"
  OMP_NUM_THREADS="${OMP_NUM_THREADS_JOB:-1}" "$PYTHON" "$ROOT/$script.py" "${flags[@]}" --num-seeds "$n" \
    --run-dir "$sweep/jobs" --run-name "${cell}s{seed}" "${resume[@]}" >>"$log" 2>&1 &
  local child=$! rc=0 signalled=0
  trap 'signalled=1; kill -TERM "$child" 2>/dev/null' TERM INT
  wait "$child" || rc=$?
  while kill -0 "$child" 2>/dev/null; do rc=0; wait "$child" || rc=$?; done
  trap - TERM INT
  [ "$signalled" -eq 1 ] && [ "$rc" -eq 143 ] && rc=130
  local first="$sweep/status/${names[0]}"
  if [ "$rc" -eq 0 ] && tail -n 3 "$log" | grep -q "^stopped after"; then
    echo "stopped (resumable)" >"$first"
  elif [ "$rc" -eq 0 ]; then
    echo "done${ckpt:+ (resumed)}" >"$first"
  elif [ "$rc" -eq 130 ]; then
    requeue_or_stop "$sweep" "${names[0]}" "$first" "$log"
  else
    echo "failed (exit $rc)" >"$first"
  fi
  for name in "${names[@]}"; do  # every seed ends as the batch did
    [ "$name" = "${names[0]}" ] || cp "$first" "$sweep/status/$name"
    [ ! -f "$sweep/requeues/${names[0]}" ] || [ "$name" = "${names[0]}" ] || cp "$sweep/requeues/${names[0]}" "$sweep/requeues/$name"
    if [[ "$(cat "$first")" == done* ]]; then
      touch "$sweep/jobs/$name/DONE"
      [ -z "${SYMRL_RESULTS:-}" ] || export_result "$sweep/jobs/$name" "$SYMRL_RESULTS/$name.json" "$log"
    fi
  done
  return 0
}

# requeue_or_stop SWEEP NAME STATUS LOG: a job stopped by a signal (a time limit's grace signal, a preemption) goes
# back into the queue under Slurm while it has requeues left (--max-requeues); otherwise it stays stopped, resumable.
requeue_or_stop() {
  local sweep="$1" name="$2" status="$3" log="$4" count_file="$1/requeues/$2" n=0
  [ -f "$count_file" ] && n="$(cat "$count_file")"
  if [ -n "${SLURM_JOB_ID:-}" ] && [ "$n" -lt "${SYMRL_MAX_REQUEUES:-0}" ] && command -v scontrol >/dev/null; then
    mkdir -p "$sweep/requeues"; echo $((n + 1)) >"$count_file"
    echo "requeued ($((n + 1)) of ${SYMRL_MAX_REQUEUES})" >"$status"
    echo "# $(date -u +%FT%TZ) stopped by a signal, with a checkpoint: requeue $((n + 1)) of $SYMRL_MAX_REQUEUES" >>"$log"
    scontrol requeue "${SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}${SLURM_ARRAY_TASK_ID:+_$SLURM_ARRAY_TASK_ID}" >>"$log" 2>&1 \
      || { echo "stopped (requeue failed; resumable)" >"$status"; echo "# scontrol requeue failed" >>"$log"; }
  else
    echo "stopped (exit 130; resumable)" >"$status"
  fi
}

# export_result RUN_DIR OUT.json LOG: the finished run's small result file (benchmark/results.py), written atomically
export_result() {
  mkdir -p "$(dirname "$2")"
  "$PYTHON" "$HERE/results.py" "$1" "$2" >>"$3" 2>&1 || echo "run.sh: could not write the result file $2 (see $3)" >&2
}

# status_of SWEEP NAME: the job's status in this invocation; a job it has not reached yet that finished in an earlier
# one (its DONE file) is "skipped", as it will be when its turn comes
status_of() {
  if [ -f "$1/status/$2" ]; then cat "$1/status/$2"; elif [ -f "$1/jobs/$2/DONE" ]; then echo skipped; fi
}

# job_state SWEEP NAME: one job's state, from its status file, log, run directory and requeue count (reads only)
job_state() {
  local sweep="$1" name="$2" st log="$1/logs/$2.log" n=0 where
  st="$(status_of "$sweep" "$name")"
  [ -f "$sweep/requeues/$name" ] && n="$(cat "$sweep/requeues/$name")"
  local requeued=""; [ "$n" -gt 0 ] && requeued=", requeued ${n}x"
  # the update the last checkpoint holds (the script's own words), and the run's length from its progress lines
  where="$(grep -Eo "saved the state after update [0-9]+|continue with --resume" "$log" 2>/dev/null | tail -n 1 \
    | grep -Eo "[0-9]+$" || true)"
  local last total; last="$(grep -Eo "^update [0-9]+/[0-9]+" "$log" 2>/dev/null | tail -n 1 || true)"
  total="${last#*/}"; last="${last%/*}"; last="${last#update }"
  local at="${where:+ at update $where${total:+ of $total}}"
  case "$st" in
    done*) echo "$st${requeued}" ;;
    skipped) echo "done (already complete)${requeued}" ;;
    failed*) echo "failed (${st#failed (}: $(grep -v '^#' "$log" 2>/dev/null | grep -v '^\s*$' | tail -n 1 | cut -c1-200)${requeued}" ;;
    requeued*) echo "requeued, waiting to resume$at${requeued}" ;;
    stopped*) echo "stopped$at (${st#stopped (}${requeued}" ;;
    running) echo "running${last:+, update $last of $total}${requeued}" ;;  # its last progress line
    *) if [ -f "$sweep/jobs/$name/checkpoint.pt" ]; then echo "pending (has a checkpoint)${requeued}"; else echo "pending${requeued}"; fi ;;
  esac
}

# summary SWEEP [all|failed]: totals, and the failed jobs' log tails (all: every job's state; failed: only the jobs
# that need a person: failed, or stopped with no requeue left). Exit 0 only when every job is done.
summary() {
  local sweep="$1" mode="${2:-brief}" total done=0 resumed=0 skipped=0 failed=0 pending=0 stopped=0 running=0 name
  local requeues=0 state
  total=$(wc -l <"$sweep/jobs.tsv")
  local failures=()
  while IFS=$'\t' read -r name _; do
    state="$(job_state "$sweep" "$name")"
    [ -f "$sweep/requeues/$name" ] && requeues=$((requeues + $(cat "$sweep/requeues/$name")))
    case "$(status_of "$sweep" "$name")" in
      "done (resumed)") done=$((done + 1)); resumed=$((resumed + 1)) ;;
      done*) done=$((done + 1)) ;;
      skipped) skipped=$((skipped + 1)) ;;
      failed*) failed=$((failed + 1)); failures+=("$name") ;;
      stopped*) stopped=$((stopped + 1)); pending=$((pending + 1)); failures+=("$name") ;;
      running|requeued*) running=$((running + 1)); pending=$((pending + 1)) ;;
      *) pending=$((pending + 1)) ;;
    esac
    if [ "$mode" = all ] || { [ "$mode" = failed ] && [[ "$state" == failed* || "$state" == stopped* ]]; }; then
      echo "$name: $state"
    fi
  done <"$sweep/jobs.tsv"
  echo "== $sweep: $total jobs: $done done ($resumed resumed), $skipped skipped (already complete), $failed failed," \
    "$pending pending or stopped ($stopped stopped, $running running or requeued); $requeues requeues"
  if [ "$mode" = brief ]; then
    for name in "${failures[@]}"; do
      [[ "$(cat "$sweep/status/$name")" == failed* ]] || continue
      echo "-- failed: $name ($(cat "$sweep/status/$name")); last lines of $sweep/logs/$name.log:"
      tail -n 8 "$sweep/logs/$name.log" | sed 's/^/   /'
    done
  fi
  [ "$failed" -eq 0 ] && [ "$pending" -eq 0 ]
}

usage() {
  cat <<'EOF'
usage: benchmark/run.sh (--preset NAME | --script SCRIPT --envs "E1 E2") [options] [-- flags for every job]
  --preset NAME        a job list from benchmark/presets/NAME.sh (e.g. cpu_smoke, atari_ppo, continuous_ppo)
  --script SCRIPT      build the job list from one script (sppo_atari, sa2c_atari, sppo/sa2c_continuous_discrete,
                       sppo_rlhf_imdb, sppo_rlhf_tldr)
  --envs "E1 E2"       environments of a --script sweep (required with --script; none for an RLHF script)
  --seeds "1 2 3"      seeds of a --script sweep (default: 1)
  --methods "N=A:B"    NAME=ALPHA:BETA entries of a --script sweep; NAME becomes --exp-name (default: a1_b0=1:0)
  --noise "0 0.1"      noise levels of a --script sweep: BSC p (Atari), reward-noise sigma (continuous) or the
                       reward model's --rm-label-noise (sppo_rlhf_tldr) (default: 0)
  --sweep-dir DIR      where the sweep lives (default: sweeps/PRESET or sweeps/SCRIPT)
  --workers N          local jobs at a time (default: the number of cores)
  --seed-batch N       run each cell's consecutive seeds (the same script, env, noise and flags) as processes of
                       up to N seeds (--num-seeds: each seed bit for bit its single run, in its own run directory,
                       with its own result file; continuous scripts only, others run one a process). A finished
                       seed is never rerun; a batch stopped part-way resumes as it was, whatever N is now.
                       --workers and --slurm then count processes (default: 1, one a seed)
  --dry-run            print the job list (and the preset's prepare steps) and exit
  --slurm              submit the jobs as one Slurm array instead of running them here
  --max-parallel N     with --slurm: at most N array tasks at once (default: no limit)
  --partition NAME     with --slurm: the partition to submit to
  --time HH:MM:SS      with --slurm: each task's time limit
  --cpus N             with --slurm: CPUs per task, also each job's OMP_NUM_THREADS (default: 1)
  --gpus N             with --slurm: N GPUs per task, as --gres=gpu:N (any Slurm version, one task per array
                       element; --gpus-per-task needs select/cons_tres and task binding: pass it by --sbatch-arg)
  --mem SIZE           with --slurm: memory per task (sbatch --mem, e.g. 8G)
  --grace SECONDS      with --slurm: SIGTERM SECONDS before the time limit (--signal=B:TERM@SECONDS), passed to the
                       job, which checkpoints at the end of its update and exits 130 (default: none)
  --max-requeues K     with --slurm: a task stopped by a signal with a checkpoint on disk (a time limit's grace
                       signal, a preemption) requeues itself (scontrol requeue) up to K times and resumes exactly;
                       a task that failed (exit 2, 3, 74, a traceback) is never requeued (default: 0, no requeue)
  --sbatch-arg "ARG"   with --slurm: one more #SBATCH line, verbatim (repeatable: --account, --qos, --constraint ...)
  --results DIR        write each finished job's result file DIR/<job>.json (scores, a thinned curve, the code's
                       commit: benchmark/results.py), and skip every job that already has one (a sweep carried on
                       from committed results on another machine)
  --summary DIR [--failed]
                       every job's state (done, running, requeued, stopped at update u of U, failed with its last
                       line, pending), its requeue count, and the totals; --failed: only the jobs that need a person.
                       Reads the sweep, never writes; exit 0 only when every job is done
  --run-job DIR I      (internal) run job I of the sweep in DIR
  --run-batch DIR B    (internal) run process B of the sweep in DIR (batches.tsv): what the pool and Slurm tasks call
  -h, --help           this list
EOF
}

# ---- internal entry points (used by the local pool and by Slurm array tasks) ---------------------------
if [ "${1:-}" = "--run-job" ]; then run_job "$2" "$3"; exit 0; fi
if [ "${1:-}" = "--run-batch" ]; then run_batch "$2" "$3"; exit 0; fi
if [ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ]; then usage; exit 0; fi
if [ "${1:-}" = "--summary" ]; then
  [ -f "${2:-}/jobs.tsv" ] || die "no sweep at ${2:-}"
  case "${3:-}" in "") mode=all ;; --failed) mode=failed ;; *) die "--summary DIR takes only --failed after it (got $3)" ;; esac
  summary "$2" "$mode"; exit $?
fi

# ---- the sweep's job list -------------------------------------------------------------------------------
JOBS=()
# job METHOD SCRIPT ENV SEED NOISE [flags...]: one run. The method name is the run's --exp-name, which
# benchmark/report.py groups by; NOISE is BSC's p for Atari scripts, sigma for the continuous ones.
job() {
  local method="$1" script="$2" env="$3" seed="$4" noise="$5"; shift 5
  local noise_flag=--bsc
  [[ "$script" == *continuous* ]] && noise_flag=--reward-noise-std
  local name="${method}__${env}__n${noise}__s${seed}"
  local line="$name"$'\t'"$script"$'\t'--exp-name$'\t'"$method"$'\t'--env-id$'\t'"$env"$'\t'--seed$'\t'"$seed"
  line+=$'\t'"$noise_flag"$'\t'"$noise"
  local f
  for f in "$@" "${PASS[@]}"; do line+=$'\t'"$f"; done
  JOBS+=("$line")
}
# rlhf_job METHOD SCRIPT TASK SEED [flags...]: one run of an RLHF script (no environment, no noise flag of its own).
# TASK only names the job (METHOD__TASK__sSEED); benchmark/report.py reads the task and the policy from the run.
rlhf_job() {
  local method="$1" script="$2" task="$3" seed="$4"; shift 4
  [[ "$script" == sppo_rlhf_* ]] || die "rlhf_job: $script is not an RLHF script (use job)"
  local line="${method}__${task}__s${seed}"$'\t'"$script"$'\t'--exp-name$'\t'"$method"$'\t'--seed$'\t'"$seed"
  local f
  for f in "$@" "${PASS[@]}"; do line+=$'\t'"$f"; done
  JOBS+=("$line")
}
# prepare SCRIPT [flags...]: `SCRIPT.py flags --prepare-only` once before the jobs (builds the cached offline models
# the jobs share, which parallel jobs would otherwise each build). Give it the flags the cache depends on.
PREPARES=()
prepare() {
  local line="$1" f; shift
  for f in "$@" "${PASS[@]}"; do line+=$'\t'"$f"; done
  PREPARES+=("$line")
}

PRESET="" SCRIPT="" ENVS="" SEEDS="1" METHODS="" NOISE="0" SWEEP="" WORKERS="$(nproc 2>/dev/null || echo 2)"
DRY=0 SLURM=0 MAXPAR=0 SEED_BATCH=1 PARTITION="" TIME="" CPUS=1 PASS=() RESULTS="" GPUS="" MEM="" GRACE="" REQUEUES=0 SBATCH_ARGS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --preset) need "$@"; PRESET="$2"; shift 2 ;;
    --script) need "$@"; SCRIPT="${2%.py}"; shift 2 ;;
    --envs) need "$@"; ENVS="$2"; shift 2 ;;
    --seeds) need "$@"; SEEDS="$2"; shift 2 ;;
    --methods) need "$@"; METHODS="$2"; shift 2 ;;
    --noise) need "$@"; NOISE="$2"; shift 2 ;;
    --sweep-dir) need "$@"; SWEEP="$2"; shift 2 ;;
    --results) need "$@"; RESULTS="$2"; shift 2 ;;
    --workers) need "$@"; WORKERS="$2"; shift 2 ;;
    --seed-batch) need "$@"; SEED_BATCH="$2"; shift 2 ;;
    --dry-run) DRY=1; shift ;;
    --slurm) SLURM=1; shift ;;
    --max-parallel) need "$@"; MAXPAR="$2"; shift 2 ;;
    --partition) need "$@"; PARTITION="$2"; shift 2 ;;
    --time) need "$@"; TIME="$2"; shift 2 ;;
    --cpus) need "$@"; CPUS="$2"; shift 2 ;;
    --gpus) need "$@"; GPUS="$2"; shift 2 ;;
    --mem) need "$@"; MEM="$2"; shift 2 ;;
    --grace) need "$@"; GRACE="$2"; shift 2 ;;
    --max-requeues) need "$@"; REQUEUES="$2"; shift 2 ;;
    --sbatch-arg) need "$@"; SBATCH_ARGS+=("$2"); shift 2 ;;
    --) shift; PASS=("$@"); break ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done
[[ "$WORKERS" =~ ^[1-9][0-9]*$ ]] || die "--workers must be a positive integer (got $WORKERS)"
[[ "$SEED_BATCH" =~ ^[1-9][0-9]*$ ]] || die "--seed-batch must be a positive integer (got $SEED_BATCH)"
[[ "$MAXPAR" =~ ^[0-9]+$ ]] || die "--max-parallel must be a non-negative integer (got $MAXPAR)"
[[ "$CPUS" =~ ^[1-9][0-9]*$ ]] || die "--cpus must be a positive integer (got $CPUS)"
[ -z "$GPUS" ] || [[ "$GPUS" =~ ^[0-9]+$ ]] || die "--gpus must be a non-negative integer (got $GPUS)"
[[ "$REQUEUES" =~ ^[0-9]+$ ]] || die "--max-requeues must be a non-negative integer (got $REQUEUES)"
[ -z "$GRACE" ] || [[ "$GRACE" =~ ^[1-9][0-9]*$ ]] || die "--grace must be a positive number of seconds (got $GRACE)"
[ -z "$MEM" ] || [[ "$MEM" =~ ^[0-9]+[KMGT]?$ ]] || die "--mem takes sbatch's form, e.g. 8G or 8000 (got $MEM)"
if [ "$SLURM" -eq 0 ]; then
  for opt in "GPUS:--gpus:" "MEM:--mem:" "GRACE:--grace:" "REQUEUES:--max-requeues:0"; do
    IFS=: read -r var flag unset <<<"$opt"
    [ "${!var}" = "$unset" ] || die "$flag needs --slurm (it sets the array's sbatch options)"
  done
  [ "${#SBATCH_ARGS[@]}" -eq 0 ] || die "--sbatch-arg needs --slurm"
fi
if [ "$REQUEUES" -gt 0 ] && [ -z "$GRACE" ]; then
  echo "run.sh: note: --max-requeues without --grace: only a preemption's or an scancel's SIGTERM leaves a" \
    "checkpoint to requeue from; a time limit's SIGTERM comes KillWait (often 30 s) before SIGKILL" >&2
fi

if [ -n "$PRESET" ]; then
  if [ ! -f "$HERE/presets/$PRESET.sh" ]; then
    have=("$HERE"/presets/*.sh); have=("${have[@]##*/}")
    die "no preset $PRESET (have: ${have[*]%.sh} )"
  fi
  # shellcheck source=/dev/null
  source "$HERE/presets/$PRESET.sh"
  SWEEP="${SWEEP:-sweeps/$PRESET}"
elif [ -n "$SCRIPT" ]; then
  [ -f "$ROOT/$SCRIPT.py" ] || die "no script $SCRIPT.py"
  METHODS="${METHODS:-a1_b0=1:0}"
  if [[ "$SCRIPT" == sppo_rlhf_* ]]; then
    [ -z "$ENVS" ] || die "--envs: an RLHF script has no environments"
    task="${SCRIPT#sppo_rlhf_}"
    for seed in $SEEDS; do for noise in $NOISE; do for m in $METHODS; do
      [[ "$m" == *=*:* ]] || die "--methods takes NAME=ALPHA:BETA entries (got $m)"
      ab="${m#*=}"
      if [ "$task" = imdb ]; then
        [ "$noise" = 0 ] || die "--noise: sppo_rlhf_imdb has no noise setting (got $noise)"
        rlhf_job "${m%%=*}" "$SCRIPT" imdb "$seed" --alpha "${ab%%:*}" --beta "${ab#*:}"
      else
        rlhf_job "${m%%=*}" "$SCRIPT" "${task}__n${noise}" "$seed" --rm-label-noise "$noise" --alpha "${ab%%:*}" \
          --beta "${ab#*:}"
      fi
    done; done; done
  else
    [ -n "$ENVS" ] || die "--envs is required with --script"
    for env in $ENVS; do for seed in $SEEDS; do for noise in $NOISE; do for m in $METHODS; do
      [[ "$m" == *=*:* ]] || die "--methods takes NAME=ALPHA:BETA entries (got $m)"
      ab="${m#*=}"
      job "${m%%=*}" "$SCRIPT" "$env" "$seed" "$noise" --alpha "${ab%%:*}" --beta "${ab#*:}"
    done; done; done; done
  fi
  SWEEP="${SWEEP:-sweeps/$SCRIPT}"
else
  die "give --preset NAME or --script SCRIPT (see --help)"
fi
[ "${#JOBS[@]}" -gt 0 ] || die "the sweep has no jobs"

if [ "$DRY" -eq 1 ]; then
  for line in "${PREPARES[@]}"; do
    IFS=$'\t' read -r -a f <<<"$line"
    echo "prepare: python ${f[0]}.py ${f[*]:1} --prepare-only"
  done
  for line in "${JOBS[@]}"; do
    IFS=$'\t' read -r -a f <<<"$line"
    echo "${f[0]}: python ${f[1]}.py ${f[*]:2}"
  done
  if [ "$SEED_BATCH" -gt 1 ]; then  # the processes: each batch's jobs, listed
    plan="$(mktemp)"; printf '%s\n' "${JOBS[@]}" >"$plan.jobs"
    "$PYTHON" "$HERE/seed_batches.py" "$plan.jobs" "$SEED_BATCH" "$ROOT" >"$plan" || die "could not plan the seed batches"
    b=0
    while read -r -a members; do
      b=$((b + 1)); names=()
      for i in "${members[@]}"; do names+=("$(sed -n "${i}p" "$plan.jobs" | cut -f1)"); done
      if [ "${#members[@]}" -eq 1 ]; then echo "process $b: ${names[0]}"; else
        echo "process $b: ${#members[@]} seeds, --num-seeds ${#members[@]}: ${names[0]} .. ${names[-1]}"; fi
    done <"$plan"
    echo "${#JOBS[@]} jobs in $b processes (--seed-batch $SEED_BATCH) -> $SWEEP"
    rm -f "$plan" "$plan.jobs"
    exit 0
  fi
  echo "${#JOBS[@]} jobs -> $SWEEP"
  exit 0
fi

if [ -n "$RESULTS" ]; then  # the jobs (local, or Slurm tasks on other nodes) find it by absolute path
  mkdir -p "$RESULTS" || die "--results: cannot create $RESULTS"
  SYMRL_RESULTS="$(cd "$RESULTS" && pwd)"
  export SYMRL_RESULTS
fi
mkdir -p "$SWEEP/logs" "$SWEEP/status" "$SWEEP/jobs"
SWEEP="$(cd "$SWEEP" && pwd)"
printf '%s\n' "${JOBS[@]}" >"$SWEEP/jobs.tsv.new"
if [ -f "$SWEEP/jobs.tsv" ] && ! cmp -s "$SWEEP/jobs.tsv" "$SWEEP/jobs.tsv.new"; then
  echo "run.sh: note: the job list of $SWEEP changed; jobs with the same name keep their runs" >&2
fi
mv "$SWEEP/jobs.tsv.new" "$SWEEP/jobs.tsv"
N=${#JOBS[@]}
# the processes: one a job, or one a seed batch (--seed-batch) of the seeds not yet finished
"$PYTHON" "$HERE/seed_batches.py" "$SWEEP/jobs.tsv" "$SEED_BATCH" "$ROOT" "${SYMRL_RESULTS:-}" >"$SWEEP/batches.tsv" \
  || die "could not plan the seed batches"
NB=$(wc -l <"$SWEEP/batches.tsv")
rm -f "$SWEEP"/status/* "$SWEEP"/requeues/*  # this invocation's statuses and requeue counts only

if [ "$SLURM" -eq 1 ]; then
  command -v sbatch >/dev/null || die "--slurm: sbatch not found"
  for line in "${PREPARES[@]}"; do  # not run here (a login node): the first jobs would each build the same cache
    IFS=$'\t' read -r -a f <<<"$line"
    echo "run.sh: note: run this once on a compute node before the array starts (or let each job build its cache):" \
      "python ${f[0]}.py ${f[*]:1} --prepare-only" >&2
  done
  array="1-$NB"; [ "$MAXPAR" -gt 0 ] && array+="%$MAXPAR"
  GPUS="${GPUS:-${PRESET_GPUS:-0}}"  # a GPU preset (the RLHF ones) asks for its GPU unless told otherwise
  {
    echo "#!/usr/bin/env bash"
    echo "#SBATCH --job-name=symrl_$(basename "$SWEEP")"
    echo "#SBATCH --array=$array"
    echo "#SBATCH --cpus-per-task=$CPUS"
    echo "#SBATCH --output=$SWEEP/logs/slurm_%A_%a.out"
    [ -n "$PARTITION" ] && echo "#SBATCH --partition=$PARTITION"
    [ -n "$TIME" ] && echo "#SBATCH --time=$TIME"
    [ "$GPUS" -gt 0 ] && echo "#SBATCH --gres=gpu:$GPUS"
    [ -n "$MEM" ] && echo "#SBATCH --mem=$MEM"
    [ -n "$GRACE" ] && echo "#SBATCH --signal=B:TERM@$GRACE"  # B: the batch shell (run.sh after exec) passes it on
    [ "$REQUEUES" -gt 0 ] && printf '%s\n' "#SBATCH --requeue" "#SBATCH --open-mode=append"
    for a in "${SBATCH_ARGS[@]}"; do echo "#SBATCH $a"; done
    echo "export PYTHON=\"$(command -v "$PYTHON")\" OMP_NUM_THREADS_JOB=$CPUS SYMRL_MAX_REQUEUES=$REQUEUES"
    [ -n "${SYMRL_RESULTS:-}" ] && echo "export SYMRL_RESULTS=\"$SYMRL_RESULTS\""
    echo "exec bash \"$HERE/run.sh\" --run-batch \"$SWEEP\" \"\$SLURM_ARRAY_TASK_ID\""
  } >"$SWEEP/sbatch.sh"
  id="$(sbatch --parsable "$SWEEP/sbatch.sh")" || die "sbatch failed"
  echo "submitted array job $id ($NB tasks for $N jobs) from $SWEEP/sbatch.sh; progress: benchmark/run.sh --summary $SWEEP"
  exit 0
fi

i=0
for line in "${PREPARES[@]}"; do  # the shared caches, once, with every core (nothing else runs yet)
  i=$((i + 1))
  IFS=$'\t' read -r -a f <<<"$line"
  log="$SWEEP/logs/prepare_$i.log"
  echo "prepare $i/${#PREPARES[@]}: python ${f[0]}.py ${f[*]:1} --prepare-only (log: $log)"
  if ! OMP_NUM_THREADS="${OMP_NUM_THREADS_PREPARE:-$WORKERS}" "$PYTHON" "$ROOT/${f[0]}.py" "${f[@]:1}" --prepare-only \
      >>"$log" 2>&1; then
    echo "run.sh: prepare step $i failed; last lines of $log:" >&2
    tail -n 8 "$log" | sed 's/^/   /' >&2
    exit 1
  fi
done
procs=""; [ "$NB" -ne "$N" ] && procs=" in $NB process$([ "$NB" -eq 1 ] || echo es) (--seed-batch $SEED_BATCH)"
echo "$N jobs$procs, $WORKERS at a time -> $SWEEP (logs in $SWEEP/logs)"
seq 1 "$NB" | xargs -P "$WORKERS" -I{} bash "$HERE/run.sh" --run-batch "$SWEEP" {}
summary "$SWEEP"
