#!/usr/bin/env bash
# The chaos run as long as you like: one distributed run (replay service, learner, an iceoryx2
# actor and a gRPC actor, all on loopback) under seeded random faults (SIGKILL, SIGTERM or a few
# seconds of SIGSTOP to a random process, which is restarted), then the audit: nothing lost, no
# transition stored twice, each actor's own account kept, updates due = done + a bounded
# shortfall, every stage loadable, `eval stages` runs, no process or shared memory left.
#
#   deploy/chaos.sh SEED [SECONDS]
#
# SECONDS (default 120) sets the frame budget at CHAOS_FRAMES_PER_S (default 300: what a run
# under faults collects per second with release binaries on 2 cores); one fault per 1,000
# frames, at least 10. The faults print as they happen; the table follows; the last line on
# stdout is one JSON object: seed, faults, received, inserted, lost, duplicates (copies refused
# as already held), updates_due, updates_done, shortfall, and the rest of the audit. Exit status 0
# only if every promise held. UBRL_BIN_DIR runs prebuilt binaries instead of building.
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ $# -lt 1 || $# -gt 2 || ! $1 =~ ^[0-9]+$ ]]; then
  echo "usage: deploy/chaos.sh SEED [SECONDS]  (SEED and SECONDS whole numbers)" >&2
  exit 2
fi
SEED=$1
SECONDS_WANTED=${2:-120}
if [[ ! $SECONDS_WANTED =~ ^[0-9]+$ || $SECONDS_WANTED -lt 20 || $SECONDS_WANTED -gt 86400 ]]; then
  echo "chaos.sh: SECONDS must be a whole number in 20..86400, got $SECONDS_WANTED" >&2
  exit 2
fi
RATE=${CHAOS_FRAMES_PER_S:-300}
if [[ ! $RATE =~ ^[0-9]+$ || $RATE -lt 1 ]]; then
  echo "chaos.sh: CHAOS_FRAMES_PER_S must be a positive whole number, got $RATE" >&2
  exit 2
fi
FRAMES=$(( SECONDS_WANTED * RATE ))
(( FRAMES < 4000 )) && FRAMES=4000

if [[ -n ${UBRL_BIN_DIR:-} ]]; then
  BIN=$UBRL_BIN_DIR
else
  echo "== building release binaries" >&2
  cargo build --release --workspace --bins -q
  BIN=target/release
fi
for b in chaos replay learner actor eval; do
  [[ -x $BIN/$b ]] || { echo "chaos.sh: $BIN/$b is missing" >&2; exit 1; }
done
echo "== chaos run: seed $SEED, $FRAMES frames (about $SECONDS_WANTED s)" >&2
exec "$BIN/chaos" --seed "$SEED" --frames "$FRAMES"
