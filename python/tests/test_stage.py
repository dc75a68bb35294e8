"""Stage checkpoints from Python: the heads' Q-values equal the Rust values, the UBRL rule, and
corrupt files refused."""

import json
import shutil

import numpy as np
import pytest

import ubrl
from conftest import binary, run


def observations(n=64):
    env = ubrl.TJunctionEnv()
    obs, info = env.reset(seed=1)
    out = [obs]
    while len(out) < n:
        obs, _, term, trunc, info = env.step(ubrl.baseline(env)())
        out.append(obs)
        if term or trunc:
            obs, info = env.reset()
    return np.stack(out)


def eval_q(stage_dir, row, tmp_path):
    """`eval q`'s answer at one observation: the heads' Q-values and N_t(s, ·)."""
    out = tmp_path / "q.json"
    obs = ",".join(repr(float(v)) for v in row)
    run(binary("eval"), "q", "--run", stage_dir.parent.parent, "--stage", stage_dir.name,
        "--obs", obs, "--json", out)
    got = json.loads(out.read_text())
    return np.asarray(got["heads"], dtype=np.float32), got["n_t"]


def test_q_values_equal_the_rust_values(stage_dir, tmp_path):
    st = ubrl.load_stage(stage_dir)
    assert (st.heads, st.n_actions, st.obs_dim) == (10, 8, 19)
    x = observations(16)
    q = st.q(x)
    assert q.shape == (16, 10, 8) and q.dtype == np.float32
    assert np.array_equal(q[3], st.q(x[3])), "batched rows equal single rows"
    worst = 0.0
    for row in x[:4]:
        rust, n_t = eval_q(stage_dir, row, tmp_path)
        worst = max(worst, float(np.abs(rust - st.q(row)).max()))
        assert [st.n_t(row, a) for a in range(8)] == n_t
    assert worst == 0.0, f"max |Q_python - Q_rust| = {worst}"


def test_a_candle_trained_stage_reads_as_eval_reads_it(candle_stage_dir, stage_dir, tmp_path):
    """A stage the candle backend wrote: Python's Q-values are eval's, to the bit; the run records
    its backend; and it is another network than the native run's (its arithmetic differs)."""
    meta = json.loads((candle_stage_dir / "meta.json").read_text())
    assert meta["run"]["backend"] == "candle" and meta["run"]["device"] == "cpu"
    st = ubrl.load_stage(candle_stage_dir)
    x = observations(8)
    for row in x[:3]:
        rust, _ = eval_q(candle_stage_dir, row, tmp_path)
        assert np.array_equal(rust, st.q(row)), "Python and eval read the candle stage alike"
    native = ubrl.load_stage(stage_dir)
    assert native.q(x).shape == st.q(x).shape
    assert not np.array_equal(native.q(x), st.q(x)), "600 frames of training moved the two apart"


def test_p_thres_one_is_always_the_baseline_action(stage_dir):
    st = ubrl.load_stage(stage_dir)
    env = ubrl.TJunctionEnv()
    obs, info = env.reset(seed=4)
    for _ in range(200):
        a_rb = info.get("baseline_action", 7)
        assert st.ubrl_action(obs, a_rb, p_thres=1.0, n_thres=0) == a_rb
        obs, _, term, trunc, info = env.step(st.ubrl_action(obs, a_rb, p_thres=0.0, n_thres=0))
        if term or trunc:
            obs, info = env.reset()
    with pytest.raises(ValueError, match="p_thres"):
        st.ubrl_action(obs, 0, p_thres=1.5)


@pytest.mark.parametrize("name", ["ensemble.safetensors", "counts.bin", "meta.json"])
def test_corrupt_checkpoints_are_refused(stage_dir, tmp_path, name):
    bad = tmp_path / "stage"
    shutil.copytree(stage_dir, bad)
    data = (bad / name).read_bytes()
    (bad / name).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError):
        ubrl.load_stage(bad)


def test_a_stage_knows_its_scenario(stage_dir):
    st = ubrl.load_stage(stage_dir)
    env = ubrl.TJunctionEnv(config=st.scenario_config())
    assert env.observation_space.shape == (st.obs_dim,)
