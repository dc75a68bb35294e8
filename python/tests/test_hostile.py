"""Hostile callers of the Python API: NaN and infinite observations, wrong shapes and dtypes,
out-of-range actions and thresholds, a stage folder swapped while loaded. Each gets a clear
exception (never a crash, a hang or a wrong answer), and the object keeps answering afterwards."""

import shutil

import numpy as np
import pytest

import ubrl


@pytest.fixture(scope="module")
def stage(stage_dir):
    return ubrl.load_stage(stage_dir)


def row(st):
    return np.full(st.obs_dim, 0.5, dtype=np.float32)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_observations_are_refused(stage, bad):
    x = row(stage)
    x[3] = bad
    for call in (lambda: stage.q(x), lambda: stage.n_t(x, 0), lambda: stage.ubrl_action(x, 0)):
        with pytest.raises(ValueError, match="must be finite"):
            call()
    batch = np.stack([row(stage), x])
    with pytest.raises(ValueError, match="observation value 22 is"):
        stage.q(batch)
    assert np.isfinite(stage.q(row(stage))).all(), "still answers afterwards"


@pytest.mark.parametrize("shape", [(0,), (18,), (20,), (2, 3, 19), ()])
def test_wrong_shapes_are_refused(stage, shape):
    with pytest.raises(ValueError):
        stage.q(np.zeros(shape, dtype=np.float32))


@pytest.mark.parametrize("obs", [
    np.array(["a"] * 19),
    np.zeros(19, dtype=complex),
    np.zeros(19, dtype=bool),
    np.array([object()] * 19),
])
def test_wrong_dtypes_are_refused(stage, obs):
    with pytest.raises(TypeError, match="real numbers"):
        stage.q(obs)


def test_integer_and_float64_observations_mean_the_same_numbers(stage):
    x = row(stage)
    assert np.array_equal(stage.q(x.astype(np.float64)), stage.q(x))
    assert np.array_equal(stage.q(np.zeros(19, dtype=np.int64)), stage.q(np.zeros(19, dtype=np.float32)))


@pytest.mark.parametrize("action,err", [(8, IndexError), (-1, IndexError), (2**40, IndexError),
                                        (1.5, TypeError), (np.nan, TypeError), ("3", TypeError)])
def test_out_of_range_or_non_integer_actions_are_refused(stage, action, err):
    x = row(stage)
    with pytest.raises((err, OverflowError) if action == 2**40 else err):
        stage.n_t(x, action)
    with pytest.raises((err, OverflowError) if action == 2**40 else err):
        stage.ubrl_action(x, action)


@pytest.mark.parametrize("p", [np.nan, np.inf, -0.1, 1.01])
def test_bad_p_thres_is_refused(stage, p):
    with pytest.raises(ValueError, match="p_thres"):
        stage.ubrl_action(row(stage), 0, p_thres=p)


@pytest.mark.parametrize("n,err", [(-1, ValueError), (1.5, TypeError), (2**40, OverflowError)])
def test_bad_n_thres_is_refused(stage, n, err):
    with pytest.raises(err):
        stage.ubrl_action(row(stage), 0, n_thres=n)


def test_vec_step_refuses_wrong_lengths_dtypes_and_ranges():
    v = ubrl.VecTJunction(4)
    v.reset(7)
    for bad, err in [(np.zeros(3, dtype=np.int64), ValueError), (np.zeros(5, dtype=np.int64), ValueError),
                     (np.zeros((4, 1), dtype=np.int64), ValueError), (np.full(4, 1.7), TypeError),
                     (np.full(4, np.nan), TypeError), (np.array([0, 1, 2, 8]), IndexError),
                     (np.array([0, -1, 2, 3]), IndexError), (["a", "b", "c", "d"], TypeError)]:
        with pytest.raises(err):
            v.step(bad)
    # Nothing moved: after the refused calls, one valid step lands where a fresh copy's first does.
    fresh = ubrl.VecTJunction(4)
    fresh.reset(7)
    assert np.array_equal(v.step(v.baseline_actions())[0], fresh.step(fresh.baseline_actions())[0])


def test_env_step_refuses_non_integer_actions():
    env = ubrl.TJunctionEnv()
    env.reset(seed=3)
    for bad, err in [(1.5, TypeError), (np.nan, TypeError), (-1, IndexError), (8, IndexError)]:
        with pytest.raises(err):
            env.step(bad)
    env.step(np.int64(env.baseline_action()))


def test_a_stage_folder_swapped_while_loaded_changes_nothing_already_loaded(stage_dir, tmp_path):
    copy = tmp_path / "stage"
    shutil.copytree(stage_dir, copy)
    st = ubrl.load_stage(copy)
    x = row(st)
    q0, n0 = st.q(x), [st.n_t(x, a) for a in range(st.n_actions)]
    # Replace every file under it with garbage, then remove the folder altogether.
    for f in copy.iterdir():
        f.write_bytes(b"\x00garbage")
    assert np.array_equal(st.q(x), q0) and [st.n_t(x, a) for a in range(st.n_actions)] == n0
    shutil.rmtree(copy)
    assert np.array_equal(st.q(x), q0), "the loaded stage is in memory: it answers as loaded"
    with pytest.raises((ValueError, FileNotFoundError)):
        ubrl.load_stage(copy)
