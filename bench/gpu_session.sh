#!/usr/bin/env bash
# The GPU measurements of a device session, in parts that each fit one device call (<= 10 min):
#   bash bench/gpu_session.sh unpack profile:4096 env:4096 expert:libero_spatial plus:libero_spatial latency:all cache
#   bash bench/gpu_session.sh latency:layouts latency:trace     # JAX only: needs no payload
#   bash bench/gpu_session.sh unpack refplus:libero_spatial      # the reference's task list (--protocol libero-plus)
# Results are appended as JSON lines under $RESULTS (default $OUT, else /tmp/results); run directories go
# under $RUNS (default /tmp/runs, which outlives a call while the machine stays warm).
# Needs the payload install of ../shared/device/README.md (PYTHONPATH=/tmp/site:$PWD) and the .carry packs.
set -uo pipefail
RESULTS=${RESULTS:-${OUT:-/tmp/results}}
RUNS=${RUNS:-/tmp/runs}
mkdir -p "$RESULTS"
export PYTHONUNBUFFERED=1
cd "$(dirname "$0")/.."
for part in "$@"; do
  echo "=== $(date +%T) $part"
  case "$part" in
    # stage: keep the packs a call carried (under .carry/) in /tmp/carry, which outlives the call while the
    # machine stays warm, so packs can travel over several calls (each carries at most 64 MiB).
    stage) mkdir -p /tmp/carry && cp .carry/*.tar.xz /tmp/carry/ 2>/dev/null; ls /tmp/carry ;;
    unpack) for p in .carry/*.tar.xz /tmp/carry/*.tar.xz; do [ -f "$p" ] && python -m mjx_tasks.assets.carry unpack "$p"; done
            nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader ;;
    env:*) python bench/env_throughput.py --worlds "${part#env:}" --out "$RESULTS/env_throughput.jsonl" ${ENV_FLAGS:-} ;;
    eval) python eval.py --grid libero --suites libero_spatial --policy zero --quiet --out "$RESULTS/eval_default.json" ;;
    profile:*) python bench/env_profile.py --worlds "${part#profile:}" --out "$RESULTS/env_profile.jsonl" ${PROFILE_FLAGS:-} --parts \
                 "${PROFILE_PARTS:-mjx_shared,mjx_shared:graph=WARP_STAGED,mjx_shared:graph=JAX,mjx_shared:graph=NONE,mjx_shared:solver=CG,env}" ;;
    # trace:N: per-function time of one mujoco_warp substep at N worlds, for each of TRACE_VARIANTS; TRACE_FLAGS
    # adds flags (--expert-inits 0-7: the expert's states along its episodes instead of the settled one).
    trace:*) python bench/warp_trace.py --worlds "${part#trace:}" --out "$RESULTS/warp_trace.jsonl" ${TRACE_FLAGS:-} --variants \
               "${TRACE_VARIANTS:-base,opt.broadphase=SAP_TILE,nconmax=128;njmax=384,opt.solver=CG,opt.cone=PYRAMIDAL,opt.disableflags=CONTACT}" ;;
    # TASKS (e.g. TASKS=0-3) restricts expert / plus parts to the tasks whose packs this machine has; for plus
    # set EPISODES=7*ntasks so every task gets the 7 episodes per cell of the full grid (bench/plus_records.py
    # pools the runs of one suite).
    expert:*) python eval.py --grid libero --policy expert --suites "${part#expert:}" ${TASKS:+--tasks $TASKS} --quiet --runs-dir /tmp/runs \
                --record "$RESULTS/expert.jsonl" --bench-record "$RESULTS/eval_grid.jsonl" --time-budget 420 ;;
    plus:*) python eval.py --policy expert --suites "${part#plus:}" ${TASKS:+--tasks $TASKS} --axes all --levels 1-5 --episodes-per-cell "${EPISODES:-70}" \
              --quiet --runs-dir /tmp/runs --name "plus-expert-${part#plus:}${TASKS:+-$TASKS}" --bench-record "$RESULTS/eval_grid.jsonl" \
              --time-budget 420
            cp -r "/tmp/runs/plus-expert-${part#plus:}${TASKS:+-$TASKS}" "$RESULTS/" ;;
    # refplus:SUITE: the expert on the reference's own task list of SUITE (every LIBERO-Plus task once, init state
    # 0; docs/perturbations.md "Two protocols"), from the packs of `python -m mjx_tasks.eval.carry pack --protocol
    # libero-plus` (table + bundles). Resumable: it starts no new scene after REFPLUS_BUDGET s (default 400), and
    # the same part again skips finished scenes; the record in eval_grid.jsonl is complete when its tasks ==
    # tasks_planned. TASKS restricts to those base tasks (their own run directory and record); REFPLUS_FLAGS adds
    # flags (the CPU rehearsal: --max-tasks 1 --max-steps 8 --table ...). Per-task results come back as
    # refplus-expert-SUITE_cells.jsonl and the axis table as refplus-expert-SUITE_tables.md.
    refplus:*) s=${part#refplus:}; name="refplus-expert-${s}${TASKS:+-${TASKS//,/_}}"
               python eval.py --protocol libero-plus --policy expert --suites "$s" ${TASKS:+--tasks $TASKS} --quiet \
                 --runs-dir "$RUNS" --name "$name" --bench-record "$RESULTS/eval_grid.jsonl" \
                 --time-budget "${REFPLUS_BUDGET:-400}" ${REFPLUS_FLAGS:-} || exit 1
               cp "$RUNS/$name/cells.jsonl" "$RESULTS/${name}_cells.jsonl" &&
                 cp "$RUNS/$name/tables.md" "$RESULTS/${name}_tables.md" ;;
    # fidelity:SUITE: the expert recorded in MJX (TASKS, default 0-9; INIT, default 2) for a CPU replay here
    # (python eval.py fidelity replay $RESULTS/fid_SUITE.npz on the machine with LIBERO installed).
    fidelity:*) python eval.py fidelity record --suite "${part#fidelity:}" --tasks "${TASKS:-0-9}" --init "${INIT:-2}" \
                  --out "$RESULTS/fid_${part#fidelity:}.npz" ;;
    latency:effvla) python eval.py latency --substrate effvla --scale l/l/l --dtype bf16 --prefix \
                      --out "$RESULTS/latency.jsonl" ;;
    latency:torch) python bench/latency_torch.py --out "$RESULTS/latency.jsonl" ;;
    # Per-chunk time and chunks/s at evaluation batch sizes (issue 23 item 4), until memory runs out.
    latency:batches) for s in sim l/l/l; do
                       python eval.py latency --substrate effvla --scale $s --dtype bf16 --fuse-projections \
                         --batches 1,8,64,256,1024,4096 --runs 20 --warmup 3 --out "$RESULTS/latency.jsonl"
                     done ;;
    latency:all) python eval.py latency --all --dtype bf16 --fuse-projections --runs 30 --warmup 3 \
                   --out "$RESULTS/latency.jsonl" ;;
    latency:layouts) python bench/latency_variants.py --only layouts,dsf --runs 30 --warmup 3 --timeout 280 \
                       --out "$RESULTS/latency.jsonl" ;;
    latency:trace) python bench/latency_trace.py --layout packed --calls 3 --trace-dir "$RESULTS/traces" \
                     --out "$RESULTS/latency_trace.jsonl" ;;
    cache) tar -cJf "$RESULTS/warp_cache.tar.xz" -C ~/.cache warp ;;
    *) echo "unknown part $part" >&2; exit 2 ;;
  esac
done
echo "=== $(date +%T) done"
