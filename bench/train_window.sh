#!/usr/bin/env bash
# One warm GPU window for the learned-policy route, driven from short device calls:
#   call 1-2: the payload parts of ../shared/device/README.md (staged in /tmp/payload)
#   call 3:   bash bench/train_window.sh start PART...   (carry .device/3 and .carry; returns after POLL_S)
#   then:     bash bench/train_window.sh poll            (again within the machine's idle release, until "chain done")
# Packs staged by earlier calls in /tmp/carry are unpacked too, so a lean call 3 need not carry them.
# `start` installs the payload, copies the tree to /tmp/repo (later calls re-sync the working tree under a
# running job), unpacks the scene packs, checks that every part's scenes are there (`carry check`: one line
# naming the pack to carry if not), and runs `bench/train_session.sh PART...` in its own process session,
# so it outlives the call; `poll` waits up to POLL_S (540) seconds for it, prints the log's tail and copies
# the records to $OUT each time, so a machine lost mid-chain still leaves what finished.
# The environment of `start` (DATA, SESSION_MINUTES, EVAL_TIME_BUDGET, ...) goes to train_session.sh;
# EFFVLA_COMMIT names the commit that travelled (default with TREE: the COMMIT file bench/stage_tree.sh wrote
# beside it). Before the chain starts, a preflight imports what every part needs and loads the tokenizer, so a
# missing piece ends `start` in one line instead of failing minutes later inside train.py.
set -uo pipefail
R=/tmp/results
POLL_S=${POLL_S:-540}
poll() {
  for _ in $(seq $((POLL_S / 10))); do
    kill -0 "$(cat /tmp/chain.pid 2>/dev/null)" 2>/dev/null || break
    sleep 10
  done
  tail -c 6000 "$R/chain.log"
  kill -0 "$(cat /tmp/chain.pid 2>/dev/null)" 2>/dev/null && echo "=== chain running" || echo "=== chain done"
  [ -n "${OUT:-}" ] && cp "$R"/*.jsonl "$R"/*.json "$R"/*.csv "$R/chain.log" "$OUT/" 2>/dev/null
  ls -la "$R"
}
# `carry check` for the scenes the parts read (eval:/plus: parts, expert:SUITE data, demos:SUITE), each once.
check_scenes() {
  local part suite union specs=() seen=" "
  for part in "$@"; do
    case "$part" in
      eval:*) specs+=("${part##*:}|${EVAL_FLAGS:-}|") ;;
      plus:*) specs+=("${part##*:}|${EVAL_FLAGS:-}|${PLUS_AXES:-all}") ;;
      demos:*) suite=${part#demos:}; specs+=("${suite%%:*}|${DEMO_FLAGS:-}|") ;;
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
    # NO_PAYLOAD=1: the packages are already importable (the CPU rehearsal of this script).
    [ -n "${NO_PAYLOAD:-}" ] || { cp .device/3/* /tmp/payload/ && bash .device/3/install.sh; } || exit 1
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
    echo "preflight ok: commit ${EFFVLA_COMMIT:-(working tree)}"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
    setsid nohup bash -c 'echo $$ > /tmp/chain.pid; bash bench/train_session.sh "$@"; echo "=== chain exit $?"' \
      chain "$@" > "$R/chain.log" 2>&1 < /dev/null &
    sleep 5
    poll ;;
  poll) poll ;;
  *) echo "usage: bash bench/train_window.sh start PART... | poll" >&2; exit 2 ;;
esac
