#!/usr/bin/env bash
# GPU parts of issue 7 (training), each sized for one device call (<= 10 min); run them back to back on
# one warm machine (demos and runs live under $WORK, which survives only while the machine stays warm):
#   bash bench/train_session.sh bench:sim          (also bench:sim:others, bench:lll, bench:lll:big, bench:lll:A)
#   bash bench/train_session.sh demos:libero_spatial    (then demos:libero_object:0-3, :4-6, :7-9 one per call)
#   bash bench/train_session.sh train:effvla            # then train:effvla:resume (the 10-min budget
#   bash bench/train_session.sh train:effvla:resume     #  spans both calls), eval:effvla:libero_spatial ...
# Needs the payload install of ../shared/device/README.md (PYTHONPATH=/tmp/site:$PWD) for everything but
# bench:*, and the scene cache unpacked (bench/gpu_session.sh unpack) for demos:* and eval:*.
# Results: $RESULTS/train.jsonl (throughput / MFU / fits) and $RESULTS/policy_success.jsonl.
set -uo pipefail
RESULTS=${RESULTS:-${OUT:-/tmp/results}}
WORK=${WORK:-/tmp/effvla_train}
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
    bench:sim:others)
      for s in fast oft oft_tf_r4 effvla_r4 pi0 pi0_vlminit; do
        python train.py bench --substrate $s --scale sim --batches 64 --steps 5 --record "$RESULTS/train.jsonl"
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
      python train.py demos --suites "$suite" ${tasks:+--tasks "$tasks"} --episodes 50 --image-every 2 \
        --out "$WORK/demos/$name" --quiet
      du -sh "$WORK/demos/$name" ;;
    # 10-minute budget (compilation included) over two calls: pause at 8.5 min, then --resume.
    train:effvla|train:oft_tf)
      s=${part#train:}
      python train.py --substrate "$s" --scale sim --stage B --data "$(demo_dirs)" --out "$WORK/runs/${s}_sim" \
        --batch 64 --lr 3e-4 --minutes 10 --session-minutes 8.5 --ckpt-every 2000 --quiet ;;
    train:effvla:resume|train:oft_tf:resume)
      s=${part#train:}; s=${s%:resume}
      python train.py --out "$WORK/runs/${s}_sim" --resume --session-minutes 9 --quiet
      tail -n 2 "$WORK/runs/${s}_sim/log.jsonl"; cp "$WORK/runs/${s}_sim/log.jsonl" "$RESULTS/train_log_${s}_sim.jsonl" ;;
    # eval:SUBSTRATE:SUITE: 500 unperturbed episodes (10 tasks x 50 init states) of the trained checkpoint;
    # the record is appended when the summary holds all 500 (check "episodes" in its output line).
    eval:*)
      spec=${part#eval:}; s=${spec%%:*}; suite=${spec#*:}
      ck="$WORK/runs/${s}_sim/final"
      # Resumable: if it stops at --time-budget, run the same part again (finished cells are skipped).
      python eval.py --policy "ckpt:$ck" --grid libero --suite "$suite" --episodes 50 --quiet --time-budget 500 \
        --name "train_${s}_sim_${suite}" --out "$WORK/eval_${s}_${suite}.json"
      python train.py record-success --ckpt "$ck" --summary "$WORK/eval_${s}_${suite}.json" --suite "$suite" \
        --expect-episodes 500 --out "$RESULTS/policy_success.jsonl" ;;
    *) echo "unknown part $part" >&2; exit 2 ;;
  esac
done
echo "=== $(date +%T) done"
