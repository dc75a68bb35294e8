#!/usr/bin/env bash
# Build ubrl's container image from this checkout: release binaries, the context
# (assemble.sh), then `docker build` (no base image, no network).
#
#   deploy/container/build.sh [TAG]        (default ubrl:latest; UBRL_BIN_DIR: prebuilt binaries)
set -euo pipefail
cd "$(dirname "$0")/../.."
TAG=${1:-ubrl:latest}
if [[ -z ${UBRL_BIN_DIR:-} ]]; then
  cargo build --release -q -p replay -p learner -p actor -p eval
fi
CTX=$(mktemp -d "${TMPDIR:-/tmp}/ubrl-image.XXXXXX")
trap 'rm -rf "$CTX"' EXIT
deploy/container/assemble.sh "${UBRL_BIN_DIR:-target/release}" "$CTX"
docker build -q -t "$TAG" -f "$CTX/Containerfile" "$CTX" >/dev/null
echo "built $TAG ($(docker image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}'))"
