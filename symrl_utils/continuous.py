"""The continuous-control scripts' environment helpers that are not the algorithm: the paper's environment ids and
`--env-id`'s check, VecNormalize's observation and return normaliser (as SB3's VecNormalize and gymnasium's
NormalizeObservation / NormalizeReward), a wrapper that drops the env's info dict, and MuJoCo's warnings routed to
Python's. Each script composes its pipeline in its own `make_env` and `make_vector_env`, and normalises and adds the
reward noise in its training loop, where it is visible.

Guarantees (tests/test_continuous_discrete_math.py): `Normalizer` has VecNormalize's semantics; `RunningMeanStd`'s
update is Chan et al.'s on numpy's own batch mean and var, to the bit; a `Normalizer`'s `state_dict` (plain dicts
and arrays, no class of this module) restores it exactly, so a resume continues with the same statistics.
"""

import difflib
import warnings

import gymnasium as gym
import mujoco
import numpy as np

# the paper's environments: short name -> the id it used (-v5 MuJoCo ids and other full ids are accepted too)
PAPER_ENVS = {
    "Ant": "Ant-v4",
    "HalfCheetah": "HalfCheetah-v4",
    "Hopper": "Hopper-v4",
    "HumanoidStandup": "HumanoidStandup-v4",
    "InvertedDoublePendulum": "InvertedDoublePendulum-v4",
    "Swimmer": "Swimmer-v4",
    "Walker2d": "Walker2d-v4",
    "BipedalWalker": "BipedalWalker-v3",
    "LunarLanderContinuous": "LunarLanderContinuous-v3",
}


def resolve_env_id(name: str) -> str:
    """`Hopper`/`hopper` -> Hopper-v4 (the paper's ids); a registered id with a bounded Box action space passes."""
    short = {k.lower(): v for k, v in PAPER_ENVS.items()}
    env_id = short.get(name.replace("_", "").replace("-", "").lower(), name)
    if env_id not in gym.registry:
        close = difflib.get_close_matches(name, list(PAPER_ENVS) + list(PAPER_ENVS.values()), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ValueError(f"unknown environment {name!r}{hint}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            env = gym.make(env_id)
        except Exception as e:  # e.g. MuJoCo or Box2D not installed
            raise ValueError(f"cannot make {env_id!r}: {type(e).__name__}: {e}") from None
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise ValueError(f"{env_id!r} has action space {space}, not a bounded Box")
    return env_id


class DropInfo(gym.Wrapper):
    """Steps without the env's info dict (MuJoCo's positions and reward terms): nothing here reads it, and the
    vector env would stack every key of it into arrays at every step."""

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated, {}


def mujoco_warning(message):
    """mujoco 4 writes its warnings to MUJOCO_LOG.TXT in the current directory. The one the paper's -v4 models raise
    (their `settotalmass` attribute is deprecated) is gymnasium's to fix, not the user's: dropped. Any other goes to
    Python's warnings, on stderr. Nothing is written outside the run directory."""
    if "settotalmass" not in message:
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


mujoco.set_mju_user_warning(mujoco_warning)


class RunningMeanStd:
    """Running mean and variance over batches (Chan et al.'s parallel update), as in SB3's VecNormalize. The batch
    is axis `axis` of what `update` gets; a statistics `shape` with as many axes as it (a seed axis first, the batch
    axis kept as 1) keeps one statistic per seed."""

    def __init__(self, shape=(), axis=0):
        self.mean, self.var, self.count = np.zeros(shape, np.float64), np.ones(shape, np.float64), 1e-4
        self.axis = axis

    def update(self, x):
        # x.mean(0) and x.var(0) as numpy computes them (the same bits), sharing the sum: numpy's own mean and var
        # cost more than the arithmetic on a few envs' observations. New arrays, never in place: a snapshot shares them.
        n, keep = x.shape[self.axis], self.mean.ndim == x.ndim
        batch_mean = x.sum(axis=self.axis, keepdims=keep) / n
        centred = x - batch_mean
        batch_var = (centred * centred).sum(axis=self.axis, keepdims=keep) / n
        delta, total = batch_mean - self.mean, self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total


class Normalizer:
    """VecNormalize's semantics: obs <- clip((obs - mean) / sqrt(var + 1e-8)); reward <- clip(r / sqrt(var_R + 1e-8))
    with var_R the running variance of the discounted return R <- gamma R + r (reset at episode ends). Statistics
    are updated only from the training envs' clean rewards and observations; evaluation uses them frozen.

    One set of statistics per seed: observations are (seeds, envs, obs_dim), rewards and dones (seeds, envs)."""

    def __init__(self, num_seeds, obs_dim, num_envs, args):
        self.obs_rms = RunningMeanStd((num_seeds, 1, obs_dim), axis=-2)
        self.ret_rms = RunningMeanStd((num_seeds, 1), axis=-1)
        self.returns = np.zeros((num_seeds, num_envs))
        self.gamma, self.norm_obs, self.norm_reward = args.gamma, args.norm_obs, args.norm_reward
        self.clip_obs, self.clip_reward = args.clip_obs, args.clip_reward

    def obs(self, obs, update=False):
        if not self.norm_obs:
            return obs.astype(np.float32)
        if update:
            self.obs_rms.update(obs)
        return (
            ((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8))
            .clip(-self.clip_obs, self.clip_obs)
            .astype(np.float32)
        )

    def reward(self, reward, dones):
        """Update the return statistics with this step's clean rewards, then scale them."""
        self.returns = self.returns * self.gamma + reward
        self.ret_rms.update(self.returns)
        self.returns[dones] = 0.0
        if not self.norm_reward:
            return reward
        return (reward / np.sqrt(self.ret_rms.var + 1e-8)).clip(-self.clip_reward, self.clip_reward)

    def state_dict(self):
        return {
            "obs_rms": vars(self.obs_rms).copy(),
            "ret_rms": vars(self.ret_rms).copy(),
            "returns": self.returns.copy(),
        }

    def load_state_dict(self, state):
        vars(self.obs_rms).update(state["obs_rms"])
        vars(self.ret_rms).update(state["ret_rms"])
        self.returns = state["returns"].copy()
