"""Shared fixtures: the Rust binaries `cargo test --workspace` built (for the cross-checks against
`eval` and `learner`), and a tiny stage checkpoint trained once per session."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def binary(name: str) -> Path:
    """A workspace binary: UBRL_BIN_DIR (what CI sets) or target/debug. Missing is a failure when
    UBRL_BIN_DIR is set, a skip otherwise."""
    d = os.environ.get("UBRL_BIN_DIR")
    p = Path(d or ROOT / "target" / "debug") / name
    if not p.is_file():
        if d:
            pytest.fail(f"{p} is missing (UBRL_BIN_DIR={d})")
        pytest.skip(f"{p} not built (run cargo build, or set UBRL_BIN_DIR)")
    return p


def run(*args, **kw) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, **kw)
    assert r.returncode == 0, f"{args}: {r.stderr}"
    return r


def tiny_stage(tmp_path_factory, *extra) -> Path:
    """The stage of a 600-frame run (small network) trained by `learner train` with `extra` flags."""
    runs = tmp_path_factory.mktemp("runs")
    cfg = runs / "run.toml"
    cfg.write_text("learning_starts = 200\ncapacity = 5000\nbatch_size = 32\nhidden = 32\n")
    run(binary("learner"), "train", "--run", "tiny", "--runs-dir", runs, "--frames", "600",
        "--stage-every", "600", "--config", cfg, "--tb-every", "0", *extra)
    stages = sorted((runs / "tiny" / "stages").iterdir())
    assert stages, "no stage written"
    return stages[-1]


@pytest.fixture(scope="session")
def stage_dir(tmp_path_factory) -> Path:
    """A stage checkpoint of a 600-frame run on the native backend."""
    return tiny_stage(tmp_path_factory)


@pytest.fixture(scope="session")
def candle_stage_dir(tmp_path_factory) -> Path:
    """The same run trained on the candle backend."""
    return tiny_stage(tmp_path_factory, "--backend", "candle")
