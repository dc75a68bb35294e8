#!/usr/bin/env bash
# The Python package's tests: build the wheel, install it into a throwaway venv, run pytest there
# (against the Rust binaries in UBRL_BIN_DIR, default target/debug, for the cross-checks). .ci/run
# calls this after `cargo test --workspace`; it fails if the wheel does not build.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
python3 -m venv "$TMP/venv"
"$TMP/venv/bin/pip" install -q --disable-pip-version-check "maturin>=1.9,<2" "gymnasium>=1" numpy pytest
# The dev profile, as `cargo test --workspace` just built: the wheel reuses its compiled
# dependencies (a release build of them took 13 of CI's 49 minutes on a slow machine), as long as
# they resolve with the same features (python/Cargo.toml; tests/tests/tidy.rs checks).
"$TMP/venv/bin/maturin" build -q --profile dev -m "$ROOT/python/Cargo.toml" --out "$TMP/wheels"
"$TMP/venv/bin/pip" install -q --disable-pip-version-check "$TMP"/wheels/*.whl
# From another folder, so the installed package is imported, not python/ubrl without its module.
cd "$TMP"
UBRL_BIN_DIR=${UBRL_BIN_DIR:-$ROOT/target/debug} "$TMP/venv/bin/python" -m pytest -q "$ROOT/python/tests"
