#!/usr/bin/env bash
# The learned-policy route (issue 19): demos -> train.py -> eval.py on one warm GPU machine, in parts that
# each fit one device call (<= 10 min); demos and runs live under $WORK, which survives only while the
# machine stays warm, so run the parts back to back (or all in one background chain, see the README):
#   bash bench/train_session.sh demos:libero_spatial       (demos:libero_object:0-3, :4-6, :7-9 one per call)
#   bash bench/train_session.sh train:effvla               # 10-min budget (TRAIN_MINUTES), paused at
#   bash bench/train_session.sh train:effvla:resume        #   SESSION_MINUTES (8.5; empty: one invocation)
#   bash bench/train_session.sh eval:effvla:libero_spatial # 500 episodes of RUN/final, policy_success.jsonl
#   bash bench/train_session.sh plus:effvla:libero_spatial # the LIBERO-Plus grid of RUN/final (needs the --axes all pack)
#   bash bench/train_session.sh refplus:effvla:libero_spatial # RUN/final on the reference's task list (--protocol libero-plus)
#   bash bench/train_session.sh backbone:oft:libero_goal   # a backbone for --backbone, in bf16 parts to fetch
#   bash bench/train_session.sh gpu:refplus:libero_spatial # any bench/gpu_session.sh part, in the same chain
#   bash bench/train_session.sh bench:sim      (also bench:sim:vocab, :others, bench:lll, bench:lll:big, bench:lll:A)
#   bash bench/train_session.sh trace:sim      # the device time of a sim training step, EffVLA vs OFT
#   bash bench/train_session.sh bench:sim:pair # two sim trainings on one GPU at once, against each alone
#   bash bench/train_session.sh bench:sim:feed # the step fed from the device, the host, the frame table
#   bash bench/train_session.sh bench:sim:members # 1, 2, 4 models stacked in one step (--members)
# On-the-fly data (no demos:* parts, nothing on disk): DATA=expert:libero_spatial,expert:libero_object makes
# train.py generate the expert demos in its own process (then the train part's time includes them).
# Knobs (environment): DATA (default: the demo directories under $WORK/demos), SCALE (sim), BATCH (64),
# LR (3e-4), TRAIN_MINUTES (10), SESSION_MINUTES (8.5; empty: no pause), TRAIN_FLAGS (extra train.py flags),
# DEMO_FLAGS (extra `train.py demos` flags), DEMO_EPISODES (50), EVAL_EPISODES (50 per task), EVAL_FLAGS,
# EXPECT_EPISODES (500), EVAL_TIME_BUDGET (500 s; the eval resumes when run again). The CPU rehearsal
# (tests/test_train_route.py) runs these same parts at SCALE=tiny.
# Needs the payload install of ../shared/device/README.md (PYTHONPATH=/tmp/site:$PWD) for everything but
# bench:*, and the scene cache unpacked (bench/gpu_session.sh unpack) for demos:* and eval:*.
# Results: $RESULTS/train.jsonl (throughput / MFU / fits), $RESULTS/policy_success.jsonl, train logs.
set -uo pipefail
RESULTS=${RESULTS:-${OUT:-/tmp/results}}
WORK=${WORK:-/tmp/effvla_train}
SCALE=${SCALE:-sim}
BATCH=${BATCH:-64}
LR=${LR:-3e-4}
TRAIN_MINUTES=${TRAIN_MINUTES:-10}
SESSION_MINUTES=${SESSION_MINUTES-8.5}
mkdir -p "$RESULTS" "$WORK/demos" "$WORK/runs"
export PYTHONUNBUFFERED=1
cd "$(dirname "$0")/.."
demo_dirs() { ls -d "$WORK"/demos/*/ 2>/dev/null | sed 's:/$::' | paste -sd, -; }
for part in "$@"; do
  echo "=== $(date +%T) $part"
  case "$part" in
    # Throughput + MFU at the sim scale: the batch sweep of EffVLA / OFT-TF (~5 min), then the other six (~5 min).
    bench:sim)
      python train.py bench --substrate effvla --scale sim --batches 64,128,256 --record "$RESULTS/train.jsonl"
      python train.py bench --substrate oft_tf --scale sim --batches 64,128,256 --record "$RESULTS/train.jsonl" ;;
    # The reduced vocabulary against the full Qwen2.5 one, same model otherwise (~2 min).
    bench:sim:vocab)
      python train.py bench --substrate effvla --scale sim --batches 64 --steps 20 --record "$RESULTS/train.jsonl"
      python train.py bench --substrate effvla --scale sim --batches 64 --steps 20 --full-vocab \
        --record "$RESULTS/train.jsonl" ;;
    bench:sim:others)
      for s in fast oft oft_tf_r4 effvla_r4 pi0 pi0_vlminit; do
        python train.py bench --substrate $s --scale sim --batches 64 --steps 5 --record "$RESULTS/train.jsonl"
      done ;;
    # Two sim trainings sharing the GPU (two processes, timed over the same seconds by --barrier) against each
    # alone: if the pair's summed samples/s beats one alone, two substrates can train side by side (~4 min, JAX only).
    bench:sim:pair)
      for s in effvla oft; do
        python train.py bench --substrate $s --scale sim --batches 64 --steps 200 --tag solo \
          --record "$RESULTS/train.jsonl" || exit 1
      done
      rm -rf /tmp/bench_pair
      for s in effvla oft; do
        XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 python train.py bench --substrate $s --scale sim --batches 64 --steps 200 \
          --tag pair --barrier /tmp/bench_pair:2 --record "$RESULTS/train.jsonl" &
      done
      wait ;;
    # K models of one config stacked in one step against one (JAX only, ~3 min): whether two seeds, or two
    # substrates of one architecture, train together faster than one after the other (train.py bench --members).
    bench:sim:members)
      python train.py bench --substrate "${FEED_SUBSTRATE:-effvla}" --scale sim --batches 64 --steps 100 --feed table \
        --frames 65536 --members 1,2,4 --tag members --record "$RESULTS/train.jsonl" || exit 1 ;;
    # The training loop's data paths against the step alone (JAX only, ~3 min): one batch kept on the device,
    # batches prepared and sent by the host (--data-on-device off), gathered from a frame table (on).
    bench:sim:feed)
      for f in device host table; do
        python train.py bench --substrate "${FEED_SUBSTRATE:-effvla}" --scale sim --batches 64 --steps 200 --feed $f \
          --frames 65536 --tag feed --record "$RESULTS/train.jsonl" || exit 1
      done ;;
    # Where a sim training step's time goes (bench/train_trace.py: device time per kernel kind and HLO op),
    # EffVLA against OFT, whose steps have the same FLOPs but not the same time (~2 min, JAX only).
    trace:sim)
      for s in effvla oft; do
        python bench/train_trace.py --substrate $s --scale sim --batch 64 --out "$RESULTS/train_trace.jsonl" || exit 1
      done ;;
    # EffVLA l/l/l full fine-tuning (stage B) on one card: which batch fits (OOM is recorded as fits=false);
    # stage A (V, L frozen) for contrast. One l/l/l compile is ~1-2 min: at most 3 sizes per call.
    bench:lll)
      python train.py bench --substrate effvla --scale l/l/l --scan-layers --batches 1,2,4 --steps 5 \
        --record "$RESULTS/train.jsonl" ;;
    bench:lll:big)
      python train.py bench --substrate effvla --scale l/l/l --scan-layers --batches 8,16 --steps 5 \
        --record "$RESULTS/train.jsonl" ;;
    bench:lll:A)
      python train.py bench --substrate effvla --scale l/l/l --scan-layers --stage A --batches 8,32 --steps 5 \
        --record "$RESULTS/train.jsonl" ;;
    # Demos: demos:SUITE[:TASKS] -> $WORK/demos/SUITE[_TASKS] (50 init states per task, images every 2 steps).
    demos:*)
      spec=${part#demos:}; suite=${spec%%:*}; tasks=""; name=$suite
      if [[ "$spec" == *:* ]]; then tasks=${spec#*:}; name="${suite}_${tasks}"; fi
      python train.py demos --suites "$suite" ${tasks:+--tasks "$tasks"} --episodes "${DEMO_EPISODES:-50}" \
        --image-every 2 --out "$WORK/demos/$name" --quiet ${DEMO_FLAGS:-} || exit 1
      du -sh "$WORK/demos/$name" ;;
    # backbone:SUBSTRATE:SUITE[,SUITE]: a policy trained on other suites' expert demos (BACKBONE_DATA overrides),
    # whose vision, projector and LM a later train:* can start from (TRAIN_FLAGS="--backbone $WORK/backbone";
    # VLM-init heads then copy its last LM layers: issue 24's VLM-init that means something). TRAIN_MINUTES cap,
    # BACKBONE_FLAGS (e.g. --steps 18700); then cast to bf16 into $WORK/backbone and split into 15 MiB parts in
    # $WORK/backbone_parts, which `bash bench/train_window.sh fetch` brings back a call's worth at a time.
    backbone:*)
      spec=${part#backbone:}; s=${spec%%:*}; suites=${spec#*:}; run="$WORK/runs/backbone_${s}_${SCALE}"
      data=${BACKBONE_DATA:-$(echo "$suites" | tr ',' '\n' | sed 's/^/expert:/' | paste -sd, -)}
      python train.py --substrate "$s" --scale "$SCALE" --stage B --data "$data" --out "$run" \
        --batch "$BATCH" --lr "$LR" --minutes "$TRAIN_MINUTES" --ckpt-every 2000 --quiet \
        --record "$RESULTS/train.jsonl" ${BACKBONE_FLAGS:-} || exit 1
      cp "$run/log.jsonl" "$RESULTS/train_log_backbone_${s}_${SCALE}.jsonl"
      python train.py cast-ckpt --ckpt "$run/final" --out "$WORK/backbone" || exit 1
      bash bench/parts.sh split "$WORK/backbone" "$WORK/backbone_parts" 15 || exit 1 ;;
    # TRAIN_MINUTES budget (compilation included); with SESSION_MINUTES it pauses there and :resume goes on.
    train:*:resume)
      s=${part#train:}; s=${s%:resume}; run="$WORK/runs/${s}_${SCALE}"
      python train.py --out "$run" --resume --data "${DATA:-$(demo_dirs)}" --session-minutes 9 --quiet \
        --record "$RESULTS/train.jsonl" || exit 1
      tail -n 2 "$run/log.jsonl"; cp "$run/log.jsonl" "$RESULTS/train_log_${s}_${SCALE}.jsonl" ;;
    train:*)
      s=${part#train:}; run="$WORK/runs/${s}_${SCALE}"
      python train.py --substrate "$s" --scale "$SCALE" --stage B --data "${DATA:-$(demo_dirs)}" --out "$run" \
        --batch "$BATCH" --lr "$LR" --minutes "$TRAIN_MINUTES" ${SESSION_MINUTES:+--session-minutes "$SESSION_MINUTES"} \
        --ckpt-every 2000 --quiet --record "$RESULTS/train.jsonl" ${TRAIN_FLAGS:-} || exit 1
      tail -n 2 "$run/log.jsonl"; cp "$run/log.jsonl" "$RESULTS/train_log_${s}_${SCALE}.jsonl" ;;
    # eval:SUBSTRATE:SUITE: 500 unperturbed episodes (10 tasks x 50 init states) of the trained checkpoint;
    # the record is appended when the summary holds all 500 (check "episodes" in its output line).
    eval:*)
      spec=${part#eval:}; s=${spec%%:*}; suite=${spec#*:}
      ck="$WORK/runs/${s}_${SCALE}/final"
      # Resumable: if it stops at --time-budget, run the same part again (finished cells are skipped).
      python eval.py --policy "ckpt:$ck" --grid libero --suite "$suite" --episodes "${EVAL_EPISODES:-50}" --quiet \
        --time-budget "${EVAL_TIME_BUDGET:-500}" --runs-dir "$WORK/evals" --name "train_${s}_${SCALE}_${suite}" \
        --out "$WORK/eval_${s}_${suite}.json" ${EVAL_FLAGS:-} || exit 1
      cp "$WORK/eval_${s}_${suite}.json" "$RESULTS/"
      python train.py record-success --ckpt "$ck" --summary "$WORK/eval_${s}_${suite}.json" --suite "$suite" \
        --expect-episodes "${EXPECT_EPISODES:-500}" --out "$RESULTS/policy_success.jsonl" || exit 1 ;;
    # plus:SUBSTRATE:SUITE: the trained checkpoint on the LIBERO-Plus grid of SUITE (PLUS_AXES x PLUS_LEVELS x
    # PLUS_EPISODES per cell; default all 7 axes x 5 levels x 70 = 2,450 episodes, PLUS_EXPECT); needs the suite's
    # pack built with --axes all. Resumable like eval:*; the axis table comes back beside the summary.
    plus:*)
      spec=${part#plus:}; s=${spec%%:*}; suite=${spec#*:}
      ck="$WORK/runs/${s}_${SCALE}/final"; name="plus_${s}_${SCALE}_${suite}"
      python eval.py --policy "ckpt:$ck" --suites "$suite" --axes "${PLUS_AXES:-all}" --levels "${PLUS_LEVELS:-1-5}" \
        --episodes-per-cell "${PLUS_EPISODES:-70}" --quiet --time-budget "${EVAL_TIME_BUDGET:-500}" --runs-dir "$WORK/evals" \
        --name "$name" --out "$WORK/$name.json" --bench-record "$RESULTS/eval_grid.jsonl" ${EVAL_FLAGS:-} || exit 1
      cp "$WORK/$name.json" "$RESULTS/" && cp "$WORK/evals/$name/table_axis.csv" "$RESULTS/${name}_axis.csv" || exit 1
      python train.py record-success --ckpt "$ck" --summary "$WORK/$name.json" --suite "plus:$suite" \
        --expect-episodes "${PLUS_EXPECT:-2450}" --out "$RESULTS/policy_success.jsonl" || exit 1 ;;
    # refplus:SUBSTRATE:SUITE: the trained checkpoint on the reference's own task list of SUITE (eval.py
    # --protocol libero-plus: every LIBERO-Plus task once, init state 0, the reference's instructions; the pack of
    # `python -m mjx_tasks.eval.carry pack --protocol libero-plus`), recorded as suite "libero-plus" once every
    # planned task ran (resumable like eval:*: REFPLUS_BUDGET s, default 500, then run it again); REFPLUS_FLAGS
    # adds flags (the CPU rehearsal: --table ... --max-tasks 1 --max-steps 8). The axis table comes back too.
    refplus:*)
      spec=${part#refplus:}; s=${spec%%:*}; suite=${spec#*:}
      ck="$WORK/runs/${s}_${SCALE}/final"; name="refplus_${s}_${SCALE}_${suite}"
      python eval.py --protocol libero-plus --policy "ckpt:$ck" --suites "$suite" --quiet \
        --time-budget "${REFPLUS_BUDGET:-500}" --runs-dir "$WORK/evals" --name "$name" --out "$WORK/$name.json" \
        --bench-record "$RESULTS/eval_grid.jsonl" ${REFPLUS_FLAGS:-} || exit 1
      cp "$WORK/$name.json" "$RESULTS/" && cp "$WORK/evals/$name/tables.md" "$RESULTS/${name}_tables.md" || exit 1
      python train.py record-success --ckpt "$ck" --summary "$WORK/$name.json" --suite libero-plus \
        --out "$RESULTS/policy_success.jsonl" || exit 1 ;;
    # gpu:PART: a part of bench/gpu_session.sh in the same chain (e.g. gpu:refplus:libero_spatial, gpu:latency:all),
    # so a window's spare minutes measure something else; its records land in $RESULTS too.
    gpu:*) RESULTS="$RESULTS" bash bench/gpu_session.sh "${part#gpu:}" || exit 1 ;;
    *) echo "unknown part $part" >&2; exit 2 ;;
  esac
done
echo "=== $(date +%T) done"
