#!/usr/bin/env bash
# Assemble the build context of ubrl's container image: the four binaries, the shared libraries
# they link (as ldd lists them, the dynamic loader included), the scenario configs, one font for
# the report's plots, and the empty folders the services write into. Nothing else: the image is
# FROM scratch, so it builds with no base image and no network.
#
#   deploy/container/assemble.sh [BIN_DIR] [CONTEXT]     (defaults: target/release, target/container)
#   docker build -t ubrl:latest -f deploy/container/Containerfile target/container
#
# `deploy/container/build.sh` does both (building the release binaries first).
set -euo pipefail
cd "$(dirname "$0")/../.."
BIN=${1:-target/release}
CTX=${2:-target/container}
BINARIES=(replay learner actor eval)

for b in "${BINARIES[@]}"; do
  [[ -x $BIN/$b ]] || { echo "assemble.sh: $BIN/$b is missing (cargo build --release first)" >&2; exit 1; }
done
rm -rf "$CTX"
ROOT=$CTX/rootfs
mkdir -p "$ROOT/bin" "$ROOT/etc/ubrl" "$ROOT/tmp" "$ROOT/work/runs" "$ROOT/run/secrets"
chmod 1777 "$ROOT/tmp"

libs=()
for b in "${BINARIES[@]}"; do
  cp "$BIN/$b" "$ROOT/bin/$b"
  # ldd prints "name => /path (addr)" for libraries and "/path (addr)" for the loader; a static
  # binary prints "not a dynamic executable" (nothing to copy).
  while read -r lib; do libs+=("$lib"); done < <(ldd "$BIN/$b" 2>/dev/null | awk '
    $2 == "=>" && $3 ~ /^\// { print $3 }
    $1 ~ /^\// { print $1 }')
done
for lib in $(printf '%s\n' "${libs[@]}" | sort -u); do
  mkdir -p "$ROOT$(dirname "$lib")"
  cp -L "$lib" "$ROOT$lib"
done
# Strip the debug info the release profile keeps for profiling: the image is for running.
if command -v strip >/dev/null; then strip --strip-debug "$ROOT"/bin/* 2>/dev/null || true; fi

cp deploy/*.toml "$ROOT/etc/ubrl/"
# Name lookups from glibc inside the container: /etc/hosts, then the DNS the engine configures.
printf 'hosts: files dns\n' >"$ROOT/etc/nsswitch.conf"
# The report's plots need one TrueType font (eval looks here first).
for f in /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf /usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf; do
  if [[ -f $f ]]; then
    mkdir -p "$ROOT/usr/share/fonts/truetype/dejavu"
    cp -L "$f" "$ROOT/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"
    break
  fi
done
cp deploy/container/Containerfile "$CTX/Containerfile"
echo "assembled $CTX: ${#BINARIES[@]} binaries, $(printf '%s\n' "${libs[@]}" | sort -u | wc -l) shared libraries, $(du -sh "$ROOT" | cut -f1)"
