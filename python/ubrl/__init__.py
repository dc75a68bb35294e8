"""ubrl: the T-junction unprotected-left-turn simulator, its lattice baseline and oracle, and ubrl's
stage checkpoints, from Python.

The Rust core (``ubrl._ubrl``) is the only implementation: an episode stepped here is the episode
``eval`` runs for the same key and actions, bit for bit (compare ``state_hash``).

- ``gymnasium.make("ubrl/TJunction-v0")``: open traffic; ``"ubrl/TJunctionCases-v0"``: the paper's
  1,320-case library at a decision every 0.5 s.
- ``VecTJunction(n, ...)``: n episodes per call, the GIL released, numpy in and out;
  ``TJunctionVectorEnv`` is the same as a ``gymnasium.vector.VectorEnv``.
- ``baseline(env)`` / ``oracle(env)``: the lattice planner's and the privileged oracle's action.
- ``load_stage(path)``: a stage checkpoint's ten heads, its count table and the UBRL rule.
"""

from __future__ import annotations

import json
import operator
import os
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _ubrl

__version__: str = _ubrl.__version__

__all__ = [
    "CASES_CONFIG",
    "Scenario",
    "TJunctionEnv",
    "VecTJunction",
    "TJunctionVectorEnv",
    "StageCheckpoint",
    "baseline",
    "oracle",
    "load_stage",
    "digest",
    "outcome_letter",
]

Scenario = _ubrl.Scenario
digest = _ubrl.digest
outcome_letter = _ubrl.outcome_letter

#: The paper's experiment (``deploy/scenario-cases.toml``): the authors' case library, a decision
#: every 0.5 s in 5 simulator steps.
CASES_CONFIG: Dict[str, Any] = {
    "scenario": {"kind": "cases", "library": "paper"},
    "sim": {"decision_dt": 0.5, "substeps": 5},
}

#: Outcomes that end an episode as `terminated`; the time limit (`timeout`) is `truncated`.
TERMINAL = ("success", "collision", "stuck")
#: The batched outcome codes: 0 = still running, then success, collision, stuck, timeout.
_OUTCOMES = (None, "success", "collision", "stuck", "timeout")

Config = Union[None, str, "os.PathLike[str]", Dict[str, Any], _ubrl.Scenario]


def _scenario(config: Config) -> _ubrl.Scenario:
    """A scenario from nothing (defaults), a TOML path, a dict of the same fields, or a Scenario."""
    if config is None:
        return _ubrl.Scenario()
    if isinstance(config, _ubrl.Scenario):
        return config
    if isinstance(config, (str, os.PathLike)):
        return _ubrl.Scenario(path=os.fspath(config))
    if isinstance(config, dict):
        return _ubrl.Scenario(json_text=json.dumps(config))
    raise TypeError(f"config must be a TOML path, a dict or None, not {type(config).__name__}")


def _action(a, what: str = "an action", negative: type = IndexError) -> int:
    """An index (an int or numpy integer, >= 0), never a float silently truncated."""
    try:
        i = operator.index(a)
    except TypeError:
        raise TypeError(f"{what} must be an integer, got {type(a).__name__} {a!r}") from None
    if i < 0:
        raise negative(f"{what} must be >= 0, got {i}")
    return i


def _f32(raw: bytes, *shape: int) -> np.ndarray:
    # A writable copy in native float32 (frombuffer alone is a read-only view of the bytes).
    return np.frombuffer(raw, dtype="<f4").reshape(shape).astype(np.float32)


class TJunctionEnv(gym.Env):
    """One episode at a time: 8 discrete actions (7 lattice trajectories and brake), observations
    in [0, 1], reward 1 on success and 0 otherwise; ``terminated`` on success, collision or stuck,
    ``truncated`` at the time limit.

    ``reset(seed=S)`` starts episode 0 of base seed S (``eval --seed S``'s first episode) and each
    later ``reset()`` the next one; ``options={"case": i}`` starts case i of the library.
    ``info`` holds the outcome (or None), the baseline's action at the new state, every
    candidate's planner cost and predicted collision, the decisions so far, the episode key and
    its state hash; with ``baseline_reference=True`` also the outcome and decision count of the
    baseline alone on the same episode (computed once per reset).
    """

    metadata = {"render_modes": ["svg"], "render_fps": 2}

    def __init__(self, config: Config = None, render_mode: Optional[str] = None, baseline_reference: bool = False):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.scenario = _scenario(config)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.scenario.obs_dim,), dtype=np.float32)
        self.action_space = spaces.Discrete(self.scenario.n_actions)
        self.render_mode = render_mode
        self.baseline_reference = baseline_reference
        self._env = _ubrl.Env(self.scenario)
        self._base: Optional[int] = None
        self._index = 0
        self._reference: Dict[str, Any] = {}

    def _obs(self, raw: bytes) -> np.ndarray:
        return _f32(raw, self.scenario.obs_dim)

    def _info(self, outcome: Optional[str]) -> Dict[str, Any]:
        e = self._env
        info: Dict[str, Any] = {"outcome": outcome, "steps": e.steps, "key": e.key, "state_hash": e.state_hash}
        if outcome is None:
            costs, collides = e.candidates()
            info["baseline_action"] = e.baseline_action()
            info["candidate_costs"] = np.asarray(costs, dtype=np.float64)
            info["candidate_collides"] = np.asarray(collides, dtype=bool)
        info.update(self._reference)
        return info

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        options = options or {}
        if "case" in options:
            n = self.scenario.n_cases
            if n == 0:
                raise ValueError("options['case'] needs the case library (ubrl/TJunctionCases-v0)")
            case = int(options["case"])
            if not 0 <= case < n:
                raise ValueError(f"case must be in 0..={n - 1}, got {case}")
            key = case
        else:
            if seed is not None:
                self._base, self._index = int(seed), 0
            elif self._base is None:
                self._base, self._index = int(self.np_random.integers(2**63)), 0
            else:
                self._index += 1
            key = self.scenario.episode_key(self._base, self._index)
        raw = self._env.reset(key)
        self._reference = {}
        if self.baseline_reference:
            outcome, steps = self._env.baseline_rollout()
            self._reference = {"baseline_outcome": outcome, "baseline_steps": steps}
        return self._obs(raw), self._info(None)

    def step(self, action):
        raw, reward, outcome = self._env.step(_action(action))
        terminated = outcome in TERMINAL
        truncated = outcome == "timeout"
        return self._obs(raw), float(reward), terminated, truncated, self._info(outcome)

    def render(self):
        if self.render_mode == "svg":
            return self._env.svg()
        return None

    def baseline_action(self) -> int:
        return self._env.baseline_action()

    def oracle_action(self) -> int:
        return self._env.oracle_action()


class VecTJunction:
    """n episodes stepped together in one call (the GIL released, slots in parallel on every core).

    Slot k runs the episodes ``episode_key(bases[k], 0), (bases[k], 1), ...``: a finished episode
    is replaced by the slot's next one in the same ``step`` (its last observation is in
    ``info["final_obs"]``, its outcome in ``info["outcome"]``).
    """

    def __init__(self, n: int, config: Config = None):
        self.scenario = _scenario(config)
        self.num_envs = int(n)
        self._v = _ubrl.VecEnv(self.scenario, self.num_envs)
        self.obs_dim = self.scenario.obs_dim
        self.n_actions = self.scenario.n_actions

    def reset(self, seeds: Union[None, int, Sequence[int]] = None) -> np.ndarray:
        """Start every slot; ``seeds``: one base per slot, or an int S (slot k gets S + k)."""
        if seeds is None:
            seeds = 0
        if isinstance(seeds, (int, np.integer)):
            bases = [int(seeds) + k for k in range(self.num_envs)]
        else:
            bases = [int(s) for s in seeds]
        return _f32(self._v.reset(bases), self.num_envs, self.obs_dim)

    def step(self, actions) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Dict[str, Any]]:
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {a.shape}")
        if a.dtype.kind not in "iu":
            # A float would be truncated (1.7 -> 1, NaN -> 0): a wrong action, not an error.
            raise TypeError(f"actions must be integers, got dtype {a.dtype}")
        if a.size and (a.min() < 0 or a.max() >= self.n_actions):
            raise IndexError(f"actions must lie in 0..{self.n_actions - 1}")
        obs, rew, codes, fin, steps, hashes, keys = self._v.step(a.astype(np.uint8).tobytes())
        code = np.frombuffer(codes, dtype=np.uint8)
        done = code > 0
        info = {
            "outcome": [_OUTCOMES[c] for c in codes],
            "final_obs": _f32(fin, self.num_envs, self.obs_dim),
            "_final_obs": done,
            "episode_steps": np.frombuffer(steps, dtype="<u4").astype(np.int64),
            "state_hash": np.frombuffer(hashes, dtype="<u8").copy(),
            "key": np.frombuffer(keys, dtype="<u8").copy(),
        }
        return (
            _f32(obs, self.num_envs, self.obs_dim),
            np.frombuffer(rew, dtype="<f4").copy(),
            done & (code <= 3),
            code == 4,
            info,
        )

    def baseline_actions(self) -> np.ndarray:
        return np.frombuffer(self._v.baseline_actions(), dtype=np.uint8).astype(np.int64)

    def oracle_actions(self) -> np.ndarray:
        return np.frombuffer(self._v.oracle_actions(), dtype=np.uint8).astype(np.int64)


class TJunctionVectorEnv(gym.vector.VectorEnv):
    """``VecTJunction`` as a ``gymnasium.vector.VectorEnv`` (same-step autoreset)."""

    metadata = {"autoreset_mode": getattr(getattr(gym.vector, "AutoresetMode", None), "SAME_STEP", "same-step")}

    def __init__(self, num_envs: int, config: Config = None):
        self._vec = VecTJunction(num_envs, config)
        self.num_envs = num_envs
        self.single_observation_space = spaces.Box(0.0, 1.0, shape=(self._vec.obs_dim,), dtype=np.float32)
        self.single_action_space = spaces.Discrete(self._vec.n_actions)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed: Union[None, int, Sequence[int]] = None, options: Optional[Dict[str, Any]] = None):
        if seed is None:
            seed = int(np.random.default_rng().integers(2**62))
        return self._vec.reset(seed), {}

    def step(self, actions):
        obs, rew, term, trunc, info = self._vec.step(actions)
        return obs, rew, term, trunc, info

    def baseline_actions(self) -> np.ndarray:
        return self._vec.baseline_actions()


def baseline(env) -> Callable[..., Any]:
    """The lattice baseline as a policy: ``policy(obs)`` ignores ``obs`` and returns the planner's
    action at the env's current state (an int, or one per slot for a vectorised env)."""
    vec = getattr(env, "_vec", env)
    if isinstance(vec, VecTJunction):
        return lambda obs=None: vec.baseline_actions()
    inner = env.unwrapped
    return lambda obs=None: inner.baseline_action()


def oracle(env) -> Callable[..., Any]:
    """The privileged oracle as a policy (checks candidates against the true future)."""
    vec = getattr(env, "_vec", env)
    if isinstance(vec, VecTJunction):
        return lambda obs=None: vec.oracle_actions()
    inner = env.unwrapped
    return lambda obs=None: inner.oracle_action()


class StageCheckpoint:
    """A stage folder (``runs/NAME/stages/<frames>``): every file checked as the Rust tools check it."""

    def __init__(self, path: Union[str, "os.PathLike[str]"]):
        self.path = os.fspath(path)
        self._s = _ubrl.Stage(self.path)
        self.heads: int = self._s.heads
        self.n_actions: int = self._s.n_actions
        self.obs_dim: int = self._s.obs_dim
        self.frames: int = self._s.frames
        self.updates: int = self._s.updates

    def _rows(self, obs) -> np.ndarray:
        raw = np.asarray(obs)
        if raw.dtype.kind not in "fiu":
            raise TypeError(f"observations must be real numbers, got dtype {raw.dtype}")
        x = raw.astype(np.float32)
        if x.ndim not in (1, 2):
            raise ValueError(f"observations must be one row or a 2-D batch of rows, got shape {x.shape}")
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"observations of {x.shape[-1]} numbers; this stage takes {self.obs_dim}")
        return x

    def q(self, obs) -> np.ndarray:
        """Q-values of the ten heads: shape (E, A) for one observation, (n, E, A) for n."""
        x = self._rows(obs)
        rows = x.reshape(-1, self.obs_dim)
        out = _f32(self._s.q(rows.astype("<f4").tobytes()), rows.shape[0], self.heads, self.n_actions)
        return out[0] if x.ndim == 1 else out

    def n_t(self, obs, action: int) -> int:
        """The training count N_t(s, a)."""
        return self._s.n_t(self._rows(obs).astype("<f4").tobytes(), _action(action))

    def ubrl_decision(self, obs, baseline_action: int, p_thres: Optional[float] = None,
                      n_thres: Optional[int] = None):
        """(action, used the RL action, why not) by the Rust UBRL rule; absent thresholds are the
        Rust rule's defaults (``UbrlParams::default``)."""
        x = self._rows(obs).astype("<f4").tobytes()
        p = None if p_thres is None else float(p_thres)
        n = None if n_thres is None else _action(n_thres, "n_thres", ValueError)
        return self._s.ubrl_action(x, _action(baseline_action), p, n)

    def ubrl_action(self, obs, baseline_action: int, p_thres: Optional[float] = None,
                    n_thres: Optional[int] = None) -> int:
        """UBRL's action: the RL action only where vote, mean Q and both counts allow it."""
        return self.ubrl_decision(obs, baseline_action, p_thres, n_thres)[0]

    def scenario_config(self) -> Dict[str, Any]:
        """The scenario the stage was trained in (pass it as ``config`` to an env)."""
        return json.loads(self._s.scenario_json())


def load_stage(path: Union[str, "os.PathLike[str]"]) -> StageCheckpoint:
    """Load a stage checkpoint; a truncated or corrupt file is refused with the Rust message."""
    return StageCheckpoint(path)


def _register() -> None:
    for env_id, kwargs in (
        ("ubrl/TJunction-v0", {}),
        ("ubrl/TJunctionCases-v0", {"config": CASES_CONFIG}),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="ubrl:TJunctionEnv", kwargs=kwargs)


_register()
