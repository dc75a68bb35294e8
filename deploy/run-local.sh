#!/usr/bin/env bash
# Train and evaluate on one machine: replay service, learner and N actor processes, then `eval`
# over every stage checkpoint. Ctrl-C stops every child and leaves no shared memory behind.
#
#   deploy/run-local.sh [N] [--preset quick|paper|open] [--frames F] [--run NAME] [--episodes E]
#                       [--stage-every S] [--config FILE] [--scenario-config FILE]
#                       [--backend native|candle] [--device cpu|cuda:N]
#
# Presets (flags after them override): `quick` (default): the paper's case library at 0.5 s
# decisions, 20,000 decisions, run "local", every case evaluated at every stage. `paper`: the
# paper's protocol: the library, 300,000 decisions, a stage every 20,000, run "paper", plus the two
# held-out evaluations (jittered library, open traffic). `open`: open traffic at 10 Hz, 20,000
# frames, 300 evaluation episodes, run "open". N = 2 actors. `--backend candle --device cuda:0`
# trains on a GPU (the build then adds `--features learner/cuda`, which needs a CUDA toolkit).
# Ports: UBRL_REPLAY_PORT (50051), UBRL_LEARNER_PORT (50052); iceoryx2 service: UBRL_IPC_SERVICE;
# output under UBRL_RUNS_DIR (runs); UBRL_BIN_DIR runs prebuilt binaries instead of building.
# Watching: TensorBoard curves under RUN/tb (learner, actor-K, eval); Prometheus metrics of the
# replay service and the learner on free loopback ports (printed), UBRL_METRICS=off for none;
# UBRL_TB=off writes no curves. UBRL_TLS_DIR=DIR (from deploy/tls/make-certs.sh): every gRPC link
# over TLS with DIR's token, as across machines. Evaluation follows training: each stage is
# evaluated as it is written, on the CPU time training leaves idle; UBRL_EVAL_FOLLOW=off evaluates
# only once training is done. The replay service and the actors run at nice UBRL_HELPER_NICE (10,
# 0..19): they are ahead of the learner (the replay's rate limiter holds them), so they can wait for
# a core, while the learner's two workers, preempted mid-update, each hold up the other.
set -euo pipefail

cd "$(dirname "$0")/.."
N=2
PRESET=quick
if [[ $# -gt 0 && $1 =~ ^[0-9]+$ ]]; then N=$1; shift; fi
if [[ $# -gt 1 && $1 == --preset ]]; then PRESET=$2; shift 2; fi
HELD_OUT=0
case $PRESET in
  quick) FRAMES=20000; RUN=local; EPISODES=""; SCENARIO=(--scenario-config deploy/scenario-cases.toml) ;;
  paper) FRAMES=300000; RUN=paper; EPISODES=""; SCENARIO=(--scenario-config deploy/scenario-cases.toml); HELD_OUT=1 ;;
  open) FRAMES=20000; RUN=open; EPISODES=300; SCENARIO=() ;;
  *) echo "run-local.sh: unknown preset $PRESET (quick, paper or open)" >&2; exit 2 ;;
esac
HELPER_NICE=${UBRL_HELPER_NICE:-10}
if ! [[ $HELPER_NICE =~ ^[0-9]+$ ]] || (( HELPER_NICE > 19 )); then
  echo "run-local.sh: UBRL_HELPER_NICE must be 0..19, not '$HELPER_NICE'" >&2; exit 2
fi
STAGE_EVERY=""
CONFIG=()
PLACE=()
FEATURES=()
while [[ $# -gt 0 ]]; do
  case $1 in
    --preset) echo "run-local.sh: --preset must come first (after N)" >&2; exit 2 ;;
    --frames) FRAMES=$2; shift 2 ;;
    --run) RUN=$2; shift 2 ;;
    --episodes) EPISODES=$2; shift 2 ;;
    --stage-every) STAGE_EVERY=$2; shift 2 ;;
    --config) CONFIG=(--config "$2"); shift 2 ;;
    --scenario-config) SCENARIO=(--scenario-config "$2"); shift 2 ;;
    --backend) PLACE+=(--backend "$2"); shift 2 ;;
    --device) PLACE+=(--device "$2"); [[ $2 == cuda:* ]] && FEATURES=(--features learner/cuda); shift 2 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "run-local.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
if [[ -z $STAGE_EVERY ]]; then
  STAGE_EVERY=$(( FRAMES >= 200000 ? 20000 : (FRAMES / 4 > 0 ? FRAMES / 4 : FRAMES) ))
fi
# Empty: eval's default (every case once in the case world, 1000 episodes in open traffic).
EP=()
[[ -n $EPISODES ]] && EP=(--episodes "$EPISODES")
PROTO=(); [[ $HELD_OUT == 1 ]] && PROTO=(--held-out)
REPLAY_PORT=${UBRL_REPLAY_PORT:-50051}
LEARNER_PORT=${UBRL_LEARNER_PORT:-50052}
IPC=${UBRL_IPC_SERVICE:-ubrl/replay/transitions/v1}
RUNS_DIR=${UBRL_RUNS_DIR:-runs}
METRICS=()
[[ ${UBRL_METRICS:-on} != off ]] && METRICS=(--metrics 127.0.0.1:0)
TLS_SERVER=(); TLS_CLIENT=(); HOST=127.0.0.1
if [[ -n ${UBRL_TLS_DIR:-} ]]; then
  TLS_SERVER=(--tls-cert "$UBRL_TLS_DIR/server.pem" --tls-key "$UBRL_TLS_DIR/server.key")
  TLS_CLIENT=(--tls-ca "$UBRL_TLS_DIR/ca.pem")
  export UBRL_TOKEN_FILE=$UBRL_TLS_DIR/token
  HOST=localhost # the certificate's name
fi
LEARNER_TB=(); ACTOR_TB=1
[[ ${UBRL_TB:-on} == off ]] && LEARNER_TB=(--tb-every 0) && ACTOR_TB=0
RUN_DIR=$RUNS_DIR/$RUN
LOGS=$RUN_DIR/logs

if [[ -n ${UBRL_BIN_DIR:-} ]]; then
  BIN=$UBRL_BIN_DIR
else
  echo "building (release)..."
  cargo build --release -q -p replay -p learner -p actor -p eval "${FEATURES[@]}"
  BIN=target/release
fi
mkdir -p "$LOGS"

PIDS=()
cleanup() {
  local code=$?
  trap - INT TERM EXIT
  for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  # An actor stopped by a signal keeps trying to deliver what it holds for up to 15 s
  # (actor::SIGNAL_GRACE); killed before that, it leaves its iceoryx2 segments in /dev/shm.
  for i in $(seq 200); do
    local alive=0
    for p in "${PIDS[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
    [[ $alive == 0 ]] && break
    (( i == 20 )) && echo "run-local.sh: waiting for the actors to stop (up to 15 s)" >&2
    sleep 0.1
  done
  for p in "${PIDS[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
  exit "$code"
}
trap cleanup INT TERM EXIT

wait_for() { # file pattern seconds pid errlog: give up at once if the process has exited
  for _ in $(seq $(( $3 * 10 ))); do
    grep -q "$2" "$1" 2>/dev/null && return 0
    if ! kill -0 "$4" 2>/dev/null; then
      echo "run-local.sh: $(basename "$1" .log) exited before '$2':" >&2; tail -n 20 "$5" >&2; return 1
    fi
    sleep 0.1
  done
  echo "run-local.sh: timed out waiting for '$2' in $1:" >&2; tail -n 20 "$5" >&2; return 1
}

# A run that already holds a stage at the frame budget is not trained again (the learner would
# refuse); its stages are evaluated again instead.
done_frames=$("$BIN/learner" stages --dir "$RUN_DIR" | tail -n 1)
done_frames=${done_frames:-0}

T0=$(date +%s)
if (( done_frames >= FRAMES )); then
  echo "$RUN_DIR already holds a stage at $done_frames frames (budget $FRAMES): not training again, evaluating its stages (for a fresh run use --run NAME or remove $RUN_DIR)"
  T1=$T0
else
  # The replay service holds the run's buffer; its capacity, alpha and samples-per-insert limit come
  # from the run config (so actors cannot outrun the learner).
  RCFG=$LOGS/replay.toml
  "$BIN/learner" replay-config --run "$RUN" --runs-dir "$RUNS_DIR" --frames "$FRAMES" "${CONFIG[@]}" "${SCENARIO[@]}" >"$RCFG"
  nice -n "$HELPER_NICE" "$BIN/replay" serve --config "$RCFG" --grpc-addr "127.0.0.1:$REPLAY_PORT" --ipc-service "$IPC" \
    "${METRICS[@]}" "${TLS_SERVER[@]}" >"$LOGS/replay.log" 2>&1 &
  PIDS+=($!)
  wait_for "$LOGS/replay.log" "replay ready" 30 "${PIDS[0]}" "$LOGS/replay.log"

  "$BIN/learner" serve --run "$RUN" --runs-dir "$RUNS_DIR" --frames "$FRAMES" --stage-every "$STAGE_EVERY" \
    --replay "$HOST:$REPLAY_PORT" --listen "127.0.0.1:$LEARNER_PORT" "${METRICS[@]}" "${LEARNER_TB[@]}" \
    "${TLS_SERVER[@]}" "${TLS_CLIENT[@]}" "${CONFIG[@]}" "${SCENARIO[@]}" "${PLACE[@]}" >"$LOGS/learner.log" 2>"$LOGS/learner.err" &
  LEARNER=$!
  PIDS+=($LEARNER)
  wait_for "$LOGS/learner.log" "learner listening" 60 "$LEARNER" "$LOGS/learner.err"

  ACTORS=()
  for i in $(seq 0 $(( N - 1 ))); do
    TB=(); [[ $ACTOR_TB == 1 ]] && TB=(--tb-dir "$RUN_DIR/tb/actor-$i")
    nice -n "$HELPER_NICE" "$BIN/actor" --id "$i" --learner "$HOST:$LEARNER_PORT" --ipc-service "$IPC" "${TB[@]}" "${TLS_CLIENT[@]}" \
      >"$LOGS/actor-$i.log" 2>&1 &
    ACTORS+=($!)
  done
  PIDS+=("${ACTORS[@]}")
  # The evaluation starts now: `--follow` evaluates each stage as the learner writes it, on worker
  # threads at the lowest CPU priority (SCHED_IDLE), so it runs only on what training leaves idle;
  # once the last stage is in it runs the protocol, whose stage steps find those episodes done.
  # UBRL_EVAL_FOLLOW=off evaluates only after training, as before.
  EVAL=""
  if [[ ${UBRL_EVAL_FOLLOW:-on} != off ]]; then
    "$BIN/eval" protocol --follow --run "$RUN_DIR" "${EP[@]}" "${PROTO[@]}" >"$LOGS/eval.log" 2>&1 &
    EVAL=$!
    PIDS+=($EVAL)
  fi
  echo "training $RUN (preset $PRESET): $N actors, $FRAMES frames, a stage every $STAGE_EVERY (logs in $LOGS)"
  echo "curves: tensorboard --logdir $RUN_DIR/tb"
  grep -h "metrics on" "$LOGS/replay.log" "$LOGS/learner.log" || true

  # One progress line: the learner writes it (frames, frames/s, updates/s, version lag, success).
  last=""
  while kill -0 "$LEARNER" 2>/dev/null; do
    line=$(grep '^frames' "$LOGS/learner.err" | tail -n1 || true)
    if [[ -n $line && $line != "$last" ]]; then
      if [[ -t 1 ]]; then printf '\r\033[2K%s' "$line"; else echo "$line"; fi
      last=$line
    fi
    sleep 1
  done
  echo
  if ! wait "$LEARNER"; then
    echo "run-local.sh: the learner failed:" >&2; tail -n 20 "$LOGS/learner.err" >&2; exit 1
  fi
  # Actors stop on the learner's budget message; then the replay service (its stats go to its log).
  for p in "${ACTORS[@]}"; do wait "$p" || echo "run-local.sh: an actor exited with an error (see $LOGS)" >&2; done
  kill -TERM "${PIDS[0]}" 2>/dev/null || true
  wait "${PIDS[0]}" || true
  PIDS=(); [[ -n $EVAL ]] && PIDS=($EVAL)
  T1=$(date +%s)
  grep -h "replay stopped" "$LOGS/replay.log" || true
  echo "training took $(( T1 - T0 )) s"
fi

# The paper's evaluation (`eval protocol`: every stage on the same seeds, both threshold sweeps at
# the last stage, Q calibration and the value of one deviation, the uncertainty of example cases,
# one rendered episode, and REPORT.md with the claims checked); the paper preset adds the held-out
# worlds (every vehicle moved, and open traffic).
# Everything here runs in the background and is waited for: bash runs a trap only once its
# foreground command has ended, so a TERM sent during a foreground `tail -f` or evaluation would
# wait for the whole evaluation (tests/tests/run_local.rs).
if [[ -n ${EVAL:-} ]]; then
  # What the follower printed while training ran, then the rest as it comes.
  tail -n +1 -f --pid="$EVAL" "$LOGS/eval.log" &
  PIDS+=($!)
  wait $! || true
  SEE="see $LOGS/eval.log"
else
  "$BIN/eval" protocol --run "$RUN_DIR" "${EP[@]}" "${PROTO[@]}" &
  EVAL=$!
  PIDS+=($EVAL)
  SEE="its output is above"
fi
if ! wait "$EVAL"; then
  echo "run-local.sh: the evaluation failed ($SEE)" >&2; exit 1
fi
T2=$(date +%s)
echo "evaluation took $(( T2 - T1 )) s; total $(( T2 - T0 )) s"
echo "report: $RUN_DIR/REPORT.md (tables and plots beside it in $RUN_DIR)"
