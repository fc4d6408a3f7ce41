#!/usr/bin/env bash
#SBATCH --job-name=symrl_gpu_smoke
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=4
#SBATCH --time=00:45:00
# A prepared GPU smoke test: a few updates of each of the six scripts with --cuda (and --bf16 where a script has it:
# the Atari scripts; the RLHF scripts turn bf16 autocast on by themselves where the GPU supports it; the continuous
# scripts have neither), on the offline defaults (no hub, no download). For each script it checks that the run exits
# 0, that it ran on CUDA (the device in the script's first line), and that every losses/* scalar it logged is finite
# (losses/explained_variance may be nan: it is nan by definition on constant returns); then prints one line with
# its speed: charts/SPS (environment steps/s) for the control scripts, charts/update_tokens_per_s and
# charts/generated_tokens_per_s for the RLHF ones, each the mean over the run's updates.
#
#   bash benchmark/gpu_smoke.sh                 # all six; about 5-10 min on one GPU the first time (below)
#   bash benchmark/gpu_smoke.sh --only sppo_atari,sppo_rlhf_imdb --out /tmp/smoke
#   sbatch --partition gpu benchmark/gpu_smoke.sh --require-gpu   # on Slurm, from the checkout: one GPU, 45 min
#
# Without a CUDA GPU (torch.cuda.is_available() false) it prints one line saying it skipped and why and exits 0
# (exit 3 instead with --require-gpu). Exit 1: a script failed one of the checks (its log's last lines are
# printed), or torch could not be imported to ask; 2: a bad flag.
# The RLHF scripts build their cached offline models on first use under --cache-dir (default ~/.cache/symmetric_rl;
# reused afterwards): here a small IMDB reward model (--rm-train-size 256: the real one is `--prepare-only`'s
# 4,000-review model) and a 10-step TL;DR warm start (the TL;DR reward model is the real one, trained on the CPU:
# a few minutes the first time), so that the smoke test measures the GPU paths, not a 20-minute build.
# GPU_SMOKE_CPU=1 runs the same checks on the CPU, without --cuda/--bf16 and expecting the cpu device: how its
# checks were tested on a machine with no GPU (tests/test_rlhf_sweep.py).
# Status: written and tested without a GPU (the skip path; the checks under GPU_SMOKE_CPU=1); not yet run on a GPU.
set -uo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
# under sbatch the script runs from Slurm's spool copy: the checkout is the folder it was submitted from
[ -f "$HERE/run.sh" ] || HERE="${SLURM_SUBMIT_DIR:-$PWD}/benchmark"
ROOT="$(dirname "$HERE")"
PYTHON="${PYTHON:-python}"
ALL="sppo_atari sa2c_atari sppo_continuous_discrete sa2c_continuous_discrete sppo_rlhf_imdb sppo_rlhf_tldr"

usage() {
  cat <<'EOF'
usage: benchmark/gpu_smoke.sh [--only S1,S2] [--out DIR] [--cache-dir DIR] [--require-gpu]
  --only S1,S2      the scripts to run (default: all six: sppo_atari, sa2c_atari, sppo_continuous_discrete,
                    sa2c_continuous_discrete, sppo_rlhf_imdb, sppo_rlhf_tldr)
  --out DIR         where the runs and their logs go (default: a new temporary folder, kept and named at the end)
  --cache-dir DIR   the RLHF scripts' cache of offline models (default: theirs, ~/.cache/symmetric_rl)
  --require-gpu     exit 3 (not 0) when there is no CUDA GPU
  -h, --help        this list
Exit: 0 all passed (or skipped: no GPU), 1 a script failed a check (or torch could not be asked), 2 a bad flag,
3 skipped under --require-gpu.
EOF
}
die() { echo "gpu_smoke.sh: error: $*" >&2; exit 2; }

ONLY="$ALL" OUT="" CACHE=() REQUIRE=0
while [ $# -gt 0 ]; do
  case "$1" in
    --only) [ $# -ge 2 ] || die "--only needs a value"; ONLY="${2//,/ }"; shift 2 ;;
    --out) [ $# -ge 2 ] || die "--out needs a value"; OUT="$2"; shift 2 ;;
    --cache-dir) [ $# -ge 2 ] || die "--cache-dir needs a value"; CACHE=(--cache-dir "$2"); shift 2 ;;
    --require-gpu) REQUIRE=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done
for s in $ONLY; do [[ " $ALL " == *" $s "* ]] || die "--only: no script $s (have: $ALL)"; done

DEVICE=cuda CUDA_FLAGS=(--cuda) rc=0
if [ "${GPU_SMOKE_CPU:-0}" = 1 ]; then
  DEVICE=cpu CUDA_FLAGS=()
  echo "gpu_smoke.sh: GPU_SMOKE_CPU=1: on the CPU (a test of the checks, not of a GPU)"
else
  why="$("$PYTHON" -c '
import torch
if torch.cuda.is_available():
    print(torch.cuda.get_device_name(0))
else:
    print("torch", torch.__version__, "(CUDA build:", torch.version.cuda or "none", end=") sees no CUDA device\n")
    raise SystemExit(10)
' 2>&1)"
  rc=$?
fi
if [ "$DEVICE" = cpu ]; then
  :
elif [ "$rc" -eq 10 ]; then
  echo "gpu_smoke.sh: skipped: no GPU: torch.cuda.is_available() is False ($(echo "$why" | tail -n 1))"
  [ "$REQUIRE" -eq 1 ] && exit 3
  exit 0
elif [ "$rc" -ne 0 ]; then
  echo "gpu_smoke.sh: error: cannot ask torch for a GPU: $(echo "$why" | tail -n 1)" >&2
  exit 1
else
  echo "gpu_smoke.sh: on $why"
fi

[ -n "$OUT" ] || OUT="$(mktemp -d "${TMPDIR:-/tmp}/gpu_smoke.XXXXXX")"
mkdir -p "$OUT" || die "cannot create $OUT"
OUT="$(cd "$OUT" && pwd)"

flags() {  # a few updates of each
  case "$1" in
    sppo_atari) echo --env-id Breakout --total-timesteps 4096 ;;                   # 4 updates of 8 x 128
    sa2c_atari) echo --env-id Breakout --total-timesteps 1600 ;;                   # 20 updates of 16 x 5
    sppo_continuous_discrete) echo --env-id Hopper --total-timesteps 6144 --eval-every 0 --eval-episodes 2 ;;  # 3 x 2048
    sa2c_continuous_discrete) echo --env-id Hopper --total-timesteps 1280 --eval-every 0 --eval-episodes 2 ;;  # 40 x 4 x 8
    sppo_rlhf_imdb) echo --num-updates 3 --trajectories-per-update 32 --minibatch-size 16 --update-epochs 2 \
      --eval-every 0 --eval-prompts 32 --eval-ppl-reviews 32 --eval-batch-size 32 --rm-train-size 256 --rm-eval-size 64 \
      --checkpoint-every 0 ;;
    sppo_rlhf_tldr) echo --num-updates 3 --trajectories-per-update 32 --minibatch-size 16 --update-epochs 2 \
      --sft-steps 10 --eval-every 0 --eval-prompts 32 --test-prompts 32 --eval-batch-size 32 --checkpoint-every 0 ;;
  esac
}

failed=0
for s in $ONLY; do
  extra=()
  [[ "$s" == sppo_rlhf_* ]] && extra=("${CACHE[@]}")
  [[ "$s" == *_atari && "$DEVICE" == cuda ]] && extra=(--bf16)
  log="$OUT/$s.log"
  start=$(date +%s)
  # shellcheck disable=SC2046
  HF_HUB_OFFLINE=1 TOKENIZERS_PARALLELISM=false "$PYTHON" "$ROOT/$s.py" $(flags "$s") "${extra[@]}" "${CUDA_FLAGS[@]}" \
    --exp-name gpu_smoke --run-dir "$OUT/runs" --run-name "$s" >"$log" 2>&1
  rc=$?
  secs=$(($(date +%s) - start))
  line="$("$PYTHON" - "$OUT/runs/$s" "$rc" "$log" "$DEVICE" <<'EOF'
import math, os, re, sys
run, rc, log, device = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
problems = []
if rc != 0:
    problems.append(f"exit {rc}")
text = open(log, errors="replace").read()
header = next((l for l in text.splitlines() if l.startswith(run) or re.search(r"\d+ updates? x|minibatch", l)), "")
if not re.search(rf"\b{device}\b", header):
    problems.append(f"not on {device} (its first line: {header.strip()[:160]!r})")
speed = "?"
if os.path.isdir(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    losses = [t for t in tags if t.startswith("losses/") and t != "losses/explained_variance"]
    if not losses:
        problems.append("no losses/* scalars")
    bad = [t for t in losses if not all(math.isfinite(e.value) for e in acc.Scalars(t))]
    if bad:
        problems.append("non-finite " + ", ".join(bad))
    mean = lambda t: sum(e.value for e in acc.Scalars(t)) / max(len(acc.Scalars(t)), 1)
    if "charts/SPS" in tags:
        speed = f"{mean('charts/SPS'):,.0f} steps/s"
    elif "charts/update_tokens_per_s" in tags:
        speed = (f"{mean('charts/update_tokens_per_s'):,.0f} update tokens/s, "
                 f"{mean('charts/generated_tokens_per_s'):,.0f} generated tokens/s")
    n = max((len(acc.Scalars(t)) for t in losses), default=0)
    speed += f"; {len(losses)} losses, each logged {n}x, all finite" if not bad else ""
else:
    problems.append(f"no run folder {run}")
print(("FAIL " + "; ".join(problems)) if problems else f"ok   {speed}")
EOF
)"
  printf '%-26s %s (%ss; log %s)\n' "$s" "$line" "$secs" "$log"
  if [[ "$line" != ok* ]]; then
    failed=1
    tail -n 8 "$log" | sed 's/^/    /'
  fi
done
echo "gpu_smoke.sh: $( [ $failed -eq 0 ] && echo "all passed" || echo "FAILED" ); runs and logs in $OUT"
exit $failed
