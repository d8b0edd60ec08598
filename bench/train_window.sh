#!/usr/bin/env bash
# One warm GPU window for the learned-policy route, driven from short device calls:
#   call 1-2: the payload parts of ../shared/device/README.md (staged in /tmp/payload)
#   call 3:   bash bench/train_window.sh start PART...   (carry .device/3 and .carry; returns after POLL_S)
#   then:     bash bench/train_window.sh poll            (again within the machine's idle release, until "chain done")
# Packs staged by earlier calls in /tmp/carry are unpacked too, so a lean call 3 need not carry them.
# `start` installs the payload, copies the tree to /tmp/repo (later calls re-sync the working tree under a
# running job), unpacks the scene packs and runs `bench/train_session.sh PART...` in its own process session,
# so it outlives the call; `poll` waits up to POLL_S (540) seconds for it, prints the log's tail and copies
# the records to $OUT each time, so a machine lost mid-chain still leaves what finished.
# The environment of `start` (DATA, SESSION_MINUTES, EVAL_TIME_BUDGET, ...) goes to train_session.sh;
# EFFVLA_COMMIT should name the commit that travelled (with TREE, the archived one).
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
  [ -n "${OUT:-}" ] && cp "$R"/*.jsonl "$R"/*.json "$R/chain.log" "$OUT/" 2>/dev/null
  ls -la "$R"
}
case "${1:-}" in
  start)
    shift
    # NO_PAYLOAD=1: the packages are already importable (the CPU rehearsal of this script).
    [ -n "${NO_PAYLOAD:-}" ] || { cp .device/3/* /tmp/payload/ && bash .device/3/install.sh; } || exit 1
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
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
    setsid nohup bash -c 'echo $$ > /tmp/chain.pid; bash bench/gpu_session.sh unpack; bash bench/train_session.sh "$@"; echo "=== chain exit $?"' \
      chain "$@" > "$R/chain.log" 2>&1 < /dev/null &
    sleep 5
    poll ;;
  poll) poll ;;
  *) echo "usage: bash bench/train_window.sh start PART... | poll" >&2; exit 2 ;;
esac
