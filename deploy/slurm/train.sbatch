#!/usr/bin/env bash
# ubrl on Slurm: node 0 (where this script runs) starts the replay service, the learner and K
# local actors (iceoryx2 shared memory); every other node of the allocation runs R remote actors
# over gRPC (srun), actor ids from SLURM_PROCID; then node 0 runs `eval protocol` and REPORT.md.
# Every cross-node link is TLS with a bearer token (a CA and certificate for node 0 are made in
# the run folder on first start). Preempted or near its time limit, the job is requeued and
# resumes from its last stage (the replay service from its snapshot).
#
#   sbatch deploy/slurm/train.sbatch                       # 1 node: replay, learner, 2 actors
#   sbatch --nodes 3 deploy/slurm/train.sbatch             # + 2 remote actors on each other node
#
# Environment (export before sbatch, or --export): UBRL_BIN_DIR (target/release of this checkout),
# UBRL_RUNS_DIR (runs; on a shared filesystem), UBRL_RUN (slurm-$SLURM_JOB_ID's name: slurm),
# UBRL_FRAMES (20000), UBRL_STAGE_EVERY (frames / 4), UBRL_LOCAL_ACTORS (2),
# UBRL_REMOTE_ACTORS (per other node, 2), UBRL_EVAL_EPISODES (all), UBRL_REPLAY_PORT (50051),
# UBRL_LEARNER_PORT (50052), UBRL_RUN_CONFIG (deploy/run.toml).
#SBATCH --job-name=ubrl
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
#SBATCH --open-mode=append
#SBATCH --output=ubrl-%j.out
set -euo pipefail

ROOT=${SLURM_SUBMIT_DIR:-$(cd "$(dirname "$0")/../.." && pwd)}
cd "$ROOT"
BIN=${UBRL_BIN_DIR:-$ROOT/target/release}
RUNS=${UBRL_RUNS_DIR:-$ROOT/runs}
RUN=${UBRL_RUN:-slurm}
FRAMES=${UBRL_FRAMES:-20000}
STAGE_EVERY=${UBRL_STAGE_EVERY:-$(( FRAMES / 4 > 0 ? FRAMES / 4 : FRAMES ))}
LOCAL=${UBRL_LOCAL_ACTORS:-2}
REMOTE=${UBRL_REMOTE_ACTORS:-2}
RP=${UBRL_REPLAY_PORT:-50051}
LP=${UBRL_LEARNER_PORT:-50052}
RUN_CONFIG=${UBRL_RUN_CONFIG:-$ROOT/deploy/run.toml}
SCENARIO=$ROOT/deploy/scenario-cases.toml
IPC=ubrl/slurm/${SLURM_JOB_ID:-0}/transitions
DIR=$RUNS/$RUN
LOGS=$DIR/logs/${SLURM_JOB_ID:-0}-${SLURM_RESTART_COUNT:-0}
HOST=$(hostname)
mkdir -p "$LOGS"
for b in replay learner actor eval; do
  [[ -x $BIN/$b ]] || { echo "train.sbatch: $BIN/$b is missing (cargo build --release, or set UBRL_BIN_DIR)" >&2; exit 1; }
done

# TLS for node 0's name, made once per run (the run folder is shared, so every node trusts it).
TLS=$DIR/tls
[[ -s $TLS/server.pem ]] || "$ROOT/deploy/tls/make-certs.sh" "$TLS" "$HOST" localhost 127.0.0.1 >/dev/null
export UBRL_TOKEN_FILE=$TLS/token UBRL_TLS_CA=$TLS/ca.pem
SERVER_TLS=(--tls-cert "$TLS/server.pem" --tls-key "$TLS/server.key")

PIDS=()
stop_all() { # SIGTERM: a stage or snapshot in progress completes, then each exits 0
  for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${PIDS[@]}"; do wait "$p" 2>/dev/null || true; done
  PIDS=()
}
requeue() {
  echo "train.sbatch: SIGTERM (time limit or preemption): stopping, then requeueing ${SLURM_JOB_ID:-}"
  stop_all
  [[ -n ${SLURM_JOB_ID:-} ]] && scontrol requeue "$SLURM_JOB_ID"
  exit 0
}
trap requeue TERM
trap stop_all EXIT

wait_line() { # file pattern seconds
  for _ in $(seq $(( $3 * 10 ))); do grep -q "$2" "$1" 2>/dev/null && return 0; sleep 0.1; done
  echo "train.sbatch: no '$2' in $1:" >&2; tail -n 20 "$1" >&2; return 1
}

done_frames=$("$BIN/learner" stages --dir "$DIR" | tail -n 1)
if (( ${done_frames:-0} < FRAMES )); then
  "$BIN/learner" replay-config --run "$RUN" --runs-dir "$RUNS" --frames "$FRAMES" --config "$RUN_CONFIG" \
    --scenario-config "$SCENARIO" --out "$DIR/replay.toml" >/dev/null
  "$BIN/replay" serve --config "$DIR/replay.toml" --grpc-addr "0.0.0.0:$RP" --ipc-service "$IPC" \
    --snapshot "$DIR/replay.snapshot" --restore "${SERVER_TLS[@]}" >"$LOGS/replay.log" 2>&1 &
  PIDS+=($!)
  wait_line "$LOGS/replay.log" "replay ready" 60
  "$BIN/learner" serve --run "$RUN" --runs-dir "$RUNS" --frames "$FRAMES" --stage-every "$STAGE_EVERY" \
    --config "$RUN_CONFIG" --scenario-config "$SCENARIO" --replay "localhost:$RP" --listen "0.0.0.0:$LP" \
    "${SERVER_TLS[@]}" >"$LOGS/learner.log" 2>"$LOGS/learner.err" &
  LEARNER=$!
  PIDS+=($LEARNER)
  wait_line "$LOGS/learner.log" "learner listening" 120
  for i in $(seq 0 $(( LOCAL - 1 ))); do
    "$BIN/actor" --id "$i" --learner "localhost:$LP" --ipc-service "$IPC" --tb-dir "$DIR/tb/actor-$i" \
      >"$LOGS/actor-$i.log" 2>&1 &
    PIDS+=($!)
  done
  NODES=${SLURM_JOB_NUM_NODES:-1}
  if (( NODES > 1 && REMOTE > 0 )); then
    # One task per remote actor on every node but this one; SLURM_PROCID numbers them from 0.
    srun --nodes=$(( NODES - 1 )) --ntasks=$(( (NODES - 1) * REMOTE )) --exclude="$HOST" --kill-on-bad-exit=0 \
      "$BIN/actor" --id-from-env SLURM_PROCID --id-offset "$LOCAL" --learner "$HOST:$LP" \
      --replay-grpc "$HOST:$RP" --connect-timeout 600 --replay-timeout 120 >"$LOGS/remote-actors.log" 2>&1 &
    PIDS+=($!)
  fi
  echo "training $RUN on $HOST: $LOCAL local actors, $(( (NODES - 1) * REMOTE )) remote, $FRAMES frames (logs in $LOGS)"
  # `wait` returns early when the TERM trap runs, so the trap can requeue at once.
  wait "$LEARNER"
  for p in "${PIDS[@]:2}"; do wait "$p" || echo "train.sbatch: an actor exited with an error (see $LOGS)" >&2; done
  kill -TERM "${PIDS[0]}"; wait "${PIDS[0]}" || true
  PIDS=()
  grep -h "replay stopped" "$LOGS/replay.log" || true
fi
EP=()
[[ -n ${UBRL_EVAL_EPISODES:-} ]] && EP=(--episodes "$UBRL_EVAL_EPISODES")
"$BIN/eval" protocol --run "$DIR" "${EP[@]}" >"$LOGS/eval.log" 2>&1
tail -n 1 "$LOGS/eval.log"
