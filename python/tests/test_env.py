"""The gymnasium environments: spaces, seeding, the batched API against single envs, configs, and
episodes identical to the Rust `eval`'s."""

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ubrl
from conftest import binary, run

ENVS = ["ubrl/TJunction-v0", "ubrl/TJunctionCases-v0"]


@pytest.mark.parametrize("env_id", ENVS)
def test_check_env_passes(env_id):
    check_env(gym.make(env_id).unwrapped)


@pytest.mark.parametrize("env_id", ENVS)
def test_spaces_dtypes_and_info(env_id):
    env = gym.make(env_id).unwrapped
    assert env.action_space == gym.spaces.Discrete(8)
    assert env.observation_space.dtype == np.float32 and env.observation_space.shape == (19,)
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert 0 <= info["baseline_action"] < 8
    assert info["candidate_costs"].shape == (8,) and info["candidate_collides"].dtype == bool
    assert info["outcome"] is None and info["steps"] == 0
    obs, r, term, trunc, info = env.step(info["baseline_action"])
    assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    assert info["steps"] == 1


def test_seeding_is_deterministic_and_reset_walks_the_eval_sequence():
    env = ubrl.TJunctionEnv()
    traj = []
    for _ in range(2):
        obs, info = env.reset(seed=11)
        seq = [obs]
        for _ in range(30):
            obs, *_ = env.step(info["baseline_action"] if "baseline_action" in info else 7)
            seq.append(obs)
        traj.append(np.stack(seq))
    assert np.array_equal(traj[0], traj[1])
    env.reset(seed=11)
    _, info = env.reset()
    assert info["key"] == env.scenario.episode_key(11, 1)


def test_a_case_can_be_chosen_and_a_bad_case_is_refused():
    env = gym.make("ubrl/TJunctionCases-v0").unwrapped
    assert env.scenario.n_cases == 1320
    _, info = env.reset(options={"case": 17})
    assert info["key"] == 17
    with pytest.raises(ValueError, match="case must be in"):
        env.reset(options={"case": 1320})
    with pytest.raises(ValueError, match="case library"):
        ubrl.TJunctionEnv().reset(options={"case": 0})


def test_actions_out_of_range_and_steps_after_the_end_are_refused():
    env = ubrl.TJunctionEnv()
    env.reset(seed=0)
    with pytest.raises(IndexError):
        env.step(8)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(7)
        done = term or trunc
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(0)


def test_batched_equals_single():
    n, seeds = 4, [20, 21, 22, 23]
    vec = ubrl.VecTJunction(n)
    singles = [ubrl.TJunctionEnv() for _ in range(n)]
    obs = vec.reset(seeds)
    sobs = [e.reset(seed=s)[0] for e, s in zip(singles, seeds)]
    assert np.array_equal(obs, np.stack(sobs))
    ended = 0
    for _ in range(400):
        a = vec.baseline_actions()
        assert list(a) == [e.baseline_action() for e in singles]
        obs, rew, term, trunc, info = vec.step(a)
        for k, e in enumerate(singles):
            o, r, t, tr, i = e.step(int(a[k]))
            assert (r, t, tr) == (rew[k], term[k], trunc[k])
            if t or tr:
                ended += 1
                assert np.array_equal(info["final_obs"][k], o)
                assert info["state_hash"][k] == i["state_hash"] and info["outcome"][k] == i["outcome"]
                o, _ = e.reset()
            assert np.array_equal(obs[k], o)
    assert ended > 0


def test_the_gymnasium_vector_adapter_steps():
    venv = ubrl.TJunctionVectorEnv(3)
    obs, _ = venv.reset(seed=5)
    assert venv.observation_space.contains(obs)
    obs, rew, term, trunc, info = venv.step(ubrl.baseline(venv)())
    assert obs.shape == (3, 19) and rew.dtype == np.float32 and term.shape == (3,)


def test_bad_configs_are_refused_with_the_rust_message(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[sim]\ndecision_dt = -1.0\n")
    with pytest.raises(ValueError) as from_file:
        ubrl.TJunctionEnv(config=p)
    with pytest.raises(ValueError) as from_dict:
        ubrl.TJunctionEnv(config={"sim": {"decision_dt": -1.0}})
    assert "decision_dt" in str(from_dict.value)
    assert str(from_dict.value) in str(from_file.value)
    # The eval binary refuses the same file with the same words.
    r = __import__("subprocess").run([str(binary("eval")), "--config", str(p), "bench", "--seconds", "0.1"],
                                     capture_output=True, text=True)
    assert r.returncode != 0 and str(from_dict.value) in r.stderr, r.stderr
    with pytest.raises(ValueError, match="unknown field"):
        ubrl.TJunctionEnv(config={"sim": {"no_such_field": 1}})


def test_render_gives_an_svg_of_the_scene():
    env = ubrl.TJunctionEnv(render_mode="svg")
    env.reset(seed=2)
    svg = env.render()
    assert svg.startswith("<svg") and "polygon" in svg


@pytest.mark.parametrize("config,base", [(None, 7), (ubrl.CASES_CONFIG, 0)])
def test_baseline_episodes_equal_eval_baseline(tmp_path, config, base):
    n = 40
    args = [binary("eval")]
    if config is not None:
        cfg = tmp_path / "cases.toml"
        cfg.write_text('[scenario]\nkind = "cases"\nlibrary = "paper"\n[sim]\ndecision_dt = 0.5\nsubsteps = 5\n')
        args += ["--config", cfg]
    out = tmp_path / "b.json"
    run(*args, "baseline", "--episodes", n, "--seed", base, "--json", out)
    rust = json.loads(out.read_text())
    env = ubrl.TJunctionEnv(config=config)
    policy = ubrl.baseline(env)
    letters, hashes = [], []
    for i in range(n):
        obs, info = env.reset(seed=base) if i == 0 else env.reset()
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(policy(obs))
            done = term or trunc
        letters.append(ubrl.outcome_letter(info["outcome"]))
        hashes.append(info["state_hash"])
    assert "".join(letters) == rust["outcomes"]
    assert ubrl.digest(hashes) == rust["hash_digest"]
