#!/usr/bin/env bash
# One warm GPU window for the learned-policy route, driven from short device calls:
#   call 1-2: the payload parts of ../shared/device/README.md (staged in /tmp/payload)
#   call 3:   bash bench/train_window.sh start PART...   (carry .device/3 and .carry; returns after POLL_S;
#             or stage .device/3 in /tmp/payload with more packs in call 3, and start in call 4)
#   then:     bash bench/train_window.sh poll            (again within the machine's idle release, until "chain done")
#   and:      bash bench/train_window.sh fetch [DIR]     (the next files of DIR, default the backbone: part's parts,
#                                                         at most 8 files / 60 MiB per call; again until "all fetched")
# BACKBONE_PARTS=DIR (parts carried in, e.g. /tmp/carry/backbone) makes `start` join them into
# /tmp/effvla_train/backbone first, for TRAIN_FLAGS="--backbone /tmp/effvla_train/backbone".
# Packs staged by earlier calls in /tmp/carry are unpacked too, so a lean call 3 need not carry them.
# `start` installs the payload, copies the tree to /tmp/repo (later calls re-sync the working tree under a
# running job), unpacks the scene packs, checks that every part's scenes are there (`carry check`: one line
# naming the pack to carry if not), and runs `bench/train_session.sh PART...` in its own process session,
# so it outlives the call; `poll` waits for it until POLL_S (540) seconds after the script started (the same
# POLL_S suits `start`, whose install and preflight come first), prints the log's tail and copies
# the records to $OUT each time, so a machine lost mid-chain still leaves what finished: the record files
# (policy_success / train / eval_grid .jsonl) and chain.log as they are, everything else (train logs, eval
# summaries, axis tables, the GPU monitor) in results.tar.gz, since at most 8 files come back per call.
# While the chain runs, gpu_monitor.csv gets a line every MONITOR_S (10) seconds: utilisation, memory,
# SM clock, power, temperature, throttle reasons and the host's load average (host.txt: kernel, cores), to
# tell a device-bound training from a host-bound one after the fact.
# The environment of `start` (DATA, SESSION_MINUTES, EVAL_TIME_BUDGET, ...) goes to train_session.sh;
# EFFVLA_COMMIT names the commit that travelled (default with TREE: the COMMIT file bench/stage_tree.sh wrote
# beside it). Before the chain starts, a preflight imports what every part needs and loads the tokenizer, so a
# missing piece ends `start` in one line instead of failing minutes later inside train.py.
set -uo pipefail
R=${WINDOW_RESULTS:-/tmp/results}
PID=${WINDOW_PID:-/tmp/chain.pid}
POLL_S=${POLL_S:-540}
running() { kill -0 "$(cat "$PID" 2>/dev/null)" 2>/dev/null; }
START_S=$(date +%s)
poll() {
  # POLL_S counts from the script's start, so `start` (install, preflight: a minute or more) returns in time too
  while [ $(( $(date +%s) - START_S + 10 )) -le "$POLL_S" ]; do
    running || break
    sleep 10
  done
  tail -c 6000 "$R/chain.log" 2>/dev/null
  running && echo "=== chain running" || echo "=== chain done"
  if [ -n "${OUT:-}" ]; then
    local f
    for f in chain.log policy_success.jsonl train.jsonl eval_grid.jsonl; do
      [ -f "$R/$f" ] && cp "$R/$f" "$OUT/"
    done
    tar -czf "$OUT/results.tar.gz" -C "$R" .
  fi
  ls -la "$R"
}
# One line per MONITOR_S seconds while the chain runs (started with it, in its own process session).
monitor() {
  echo "# time, load1, load5, utilization.gpu %, utilization.memory %, memory.used MiB, clocks.sm MHz, power.draw W, temperature.gpu C, clocks_throttle_reasons.active"
  while running; do
    read -r l1 l5 _ < /proc/loadavg
    echo "$(date +%T), $l1, $l5, $(nvidia-smi --query-gpu=utilization.gpu,utilization.memory,memory.used,clocks.sm,power.draw,temperature.gpu,clocks_throttle_reasons.active --format=csv,noheader,nounits 2>/dev/null | head -1)"
    sleep "${MONITOR_S:-10}"
  done
}
# The next not yet fetched files of DIR into $OUT: at most 8 files and 60 MiB per call (the limits on what
# comes back); DIR/.fetched remembers what went.
fetch() {
  local dir=${1:-/tmp/effvla_train/backbone_parts} n=0 bytes=0 f size left=0
  [ -d "$dir" ] || { echo "fetch: $dir: no such directory" >&2; return 1; }
  [ -n "${OUT:-}" ] || { echo "fetch: OUT is not set" >&2; return 1; }
  touch "$dir/.fetched"
  for f in $(ls "$dir" | sort); do
    grep -qxF "$f" "$dir/.fetched" && continue
    size=$(stat -c %s "$dir/$f")
    if [ $n -lt 8 ] && [ $((bytes + size)) -le $((60 * 1024 * 1024)) ]; then
      cp "$dir/$f" "$OUT/" && echo "$f" >> "$dir/.fetched" && n=$((n + 1)) && bytes=$((bytes + size))
    else
      left=$((left + 1))
    fi
  done
  echo "fetch: $n file(s), $((bytes / 1024 / 1024)) MiB from $dir; $( [ $left -eq 0 ] && echo "all fetched" || echo "$left left: fetch again")"
}
# `carry check` for the scenes the parts read (eval:/plus: parts, expert:SUITE data, demos:SUITE), each once.
check_scenes() {
  local part suite union specs=() seen=" "
  for part in "$@"; do
    case "$part" in
      eval:*) specs+=("${part##*:}|${EVAL_FLAGS:-}|") ;;
      plus:*) specs+=("${part##*:}|${EVAL_FLAGS:-}|${PLUS_AXES:-all}") ;;
      demos:*) suite=${part#demos:}; specs+=("${suite%%:*}|${DEMO_FLAGS:-}|") ;;
      backbone:*) [ -n "${BACKBONE_DATA:-}" ] || for suite in $(echo "${part#backbone:*:}" | tr ',' ' '); do
          specs+=("$suite|${BACKBONE_FLAGS:-}|"); done ;;
    esac
  done
  local data=${DATA:-}
  for suite in ${data//,/ }; do
    [[ "$suite" == expert:* ]] && suite=${suite#expert:} && specs+=("${suite%%:*}|${TRAIN_FLAGS:-}|")
  done
  for spec in ${specs[@]+"${specs[@]}"}; do
    IFS='|' read -r suite flags axes <<< "$spec"
    union=""; [[ " $flags " == *" --union-scenes "* ]] && union=--union
    [[ "$seen" == *" $suite$union$axes "* ]] && continue
    seen+="$suite$union$axes "
    python -m mjx_tasks.eval.carry check --suites "$suite" $union ${axes:+--axes "$axes"} || return 1
  done
}
case "${1:-}" in
  start)
    shift
    # NO_PAYLOAD=1: the packages are already importable (the CPU rehearsal of this script). The payload's third
    # part comes with this call (.device/3) or was staged in $PAYLOAD by an earlier one, so a fourth call can
    # carry more packs and start.
    if [ -z "${NO_PAYLOAD:-}" ]; then
      PAYLOAD=${PAYLOAD:-/tmp/payload}
      if [ -d .device/3 ]; then cp .device/3/* "$PAYLOAD/" || exit 1; fi
      [ -f "$PAYLOAD/install.sh" ] || { echo "train_window: the payload's part 3 is neither in this call" \
        "(.device/3) nor staged in $PAYLOAD (cp .device/3/* there)" >&2; exit 1; }
      bash "$PAYLOAD/install.sh" || exit 1
    fi
    # The tokenizer package bench/stage_tree.sh staged beside the tree (the GPU image has none).
    STAGED=$(dirname "${TREE:-/tmp/stage/tree.tar.xz}")
    if [ -f "$STAGED/qwen.tar.xz" ]; then mkdir -p /tmp/site && tar -xJf "$STAGED/qwen.tar.xz" -C /tmp/site || exit 1; fi
    if [ -n "${TREE:-}" ] && [ -z "${EFFVLA_COMMIT:-}" ] && [ -f "$STAGED/COMMIT" ]; then
      export EFFVLA_COMMIT=$(cat "$STAGED/COMMIT")
    fi
    # TREE=.carry/tree.tar.xz (git archive of a commit): run exactly that commit, not the working tree that
    # travelled (which may hold someone's uncommitted edits); the packs still come from this tree's .carry.
    rm -rf /tmp/repo && mkdir -p /tmp/repo "$R" || exit 1
    if [ -n "${TREE:-}" ]; then
      tar -xJf "$TREE" -C /tmp/repo && { [ ! -d .carry ] || cp -r .carry /tmp/repo/; } || exit 1
    else
      cp -r "$PWD/." /tmp/repo || exit 1
    fi
    cd /tmp/repo
    export PYTHONPATH=/tmp/site:/tmp/repo RESULTS=$R
    python -c "import mujoco, warp, mujoco.mjx, train, eval; from effvla_jax.tokenizer import QwenTokenizer; QwenTokenizer.load()" \
      || { echo "train_window: preflight failed (above); nothing started" >&2; exit 1; }
    # The packs, then what each part reads: a bundle missing here would stop the chain minutes in.
    bash bench/gpu_session.sh unpack > "$R/unpack.log" 2>&1 || { cat "$R/unpack.log"; exit 1; }
    check_scenes "$@" || { echo "train_window: preflight failed (above); nothing started" >&2; exit 1; }
    if [ -n "${BACKBONE_PARTS:-}" ]; then
      bash bench/parts.sh join "$BACKBONE_PARTS" /tmp/effvla_train/backbone || exit 1
    fi
    echo "preflight ok: commit ${EFFVLA_COMMIT:-(working tree)}"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
    { uname -r; nproc; cat /proc/loadavg; } > "$R/host.txt" 2>/dev/null
    setsid nohup bash -c 'echo $$ > "$0"; bash bench/train_session.sh "$@"; echo "=== chain exit $?"' \
      "$PID" "$@" > "$R/chain.log" 2>&1 < /dev/null &
    sleep 5
    export -f monitor running; export PID
    setsid nohup bash -c monitor > "$R/gpu_monitor.csv" 2>/dev/null < /dev/null &
    poll ;;
  poll) poll ;;
  fetch) shift; fetch "$@" ;;
  *) echo "usage: bash bench/train_window.sh start PART... | poll | fetch [DIR]" >&2; exit 2 ;;
esac
