#!/usr/bin/env bash
# `docker compose up` to the end: build the image if it is missing, make the CA, certificate and
# token if deploy/secrets lacks them, start everything, follow the learner's progress, wait for
# eval to write the report, then take the containers, networks and the iceoryx2 volume down
# (runs/ stays).
#
#   deploy/compose.sh [--frames F] [--run NAME] [--episodes E]   (the settings of compose.yaml
#                                                               also apply: UBRL_IMAGE, ...)
set -euo pipefail
cd "$(dirname "$0")"
while [[ $# -gt 0 ]]; do
  case $1 in
    --frames) export UBRL_FRAMES=$2; UBRL_STAGE_EVERY=${UBRL_STAGE_EVERY:-$(( $2 / 4 > 0 ? $2 / 4 : $2 ))}; export UBRL_STAGE_EVERY; shift 2 ;;
    --run) export UBRL_RUN=$2; shift 2 ;;
    --episodes) export UBRL_EVAL_EPISODES=$2; shift 2 ;;
    -h|--help) sed -n '2,8p' "$0"; exit 0 ;;
    *) echo "compose.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
if docker compose version >/dev/null 2>&1; then DC=(docker compose); else DC=(docker-compose); fi
export COMPOSE_PROJECT_NAME=${COMPOSE_PROJECT_NAME:-ubrl}
IMAGE=${UBRL_IMAGE:-ubrl:latest}
docker image inspect "$IMAGE" >/dev/null 2>&1 || container/build.sh "$IMAGE"
SECRETS=${UBRL_SECRETS:-./secrets}
[[ -s $SECRETS/server.pem && -s $SECRETS/token ]] || tls/make-certs.sh "$SECRETS"
RUN=${UBRL_RUN:-compose}
RUNS=${UBRL_RUNS:-../runs}
mkdir -p "$RUNS"

down() { "${DC[@]}" -f compose.yaml down -v --remove-orphans >/dev/null 2>&1 || true; } # -v: the iceoryx2 tmpfs (runs/ is a bind mount)
trap down EXIT
T0=$(date +%s)
"${DC[@]}" -f compose.yaml up -d --no-color >/dev/null 2>&1 &
UP=$!
# The learner's progress line, then the evaluation's, until eval exits.
cid() { "${DC[@]}" -f compose.yaml ps -q "$1" 2>/dev/null; }
last=""
while :; do
  e=$(cid eval)
  if [[ -n $e && $(docker inspect -f '{{.State.Status}}' "$e") == exited ]]; then break; fi
  l=$(cid learner)
  if [[ -n $l ]]; then
    line=$(docker logs "$l" 2>&1 | grep '^frames' | tail -n1 || true)
    [[ -n $line && $line != "$last" ]] && { echo "$line"; last=$line; }
  fi
  if ! kill -0 "$UP" 2>/dev/null && [[ -z $(cid eval) ]]; then
    wait "$UP" || { echo "compose.sh: docker compose up failed:" >&2; "${DC[@]}" -f compose.yaml logs --tail 20 >&2; exit 1; }
  fi
  sleep 2
done
code=$(docker inspect -f '{{.State.ExitCode}}' "$(cid eval)")
docker logs "$(cid eval)" 2>&1 | tail -n 3
docker stop -t 60 "$(cid replay)" >/dev/null
docker logs "$(cid replay)" 2>&1 | grep "replay stopped" || true
echo "compose run took $(( $(date +%s) - T0 )) s; report: $RUNS/$RUN/REPORT.md (eval exit $code)"
exit "$code"
