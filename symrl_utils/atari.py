"""The Atari scripts' environment, as Python wrappers and as ale-py's C++ vector env: SB3's AtariWrapper pipeline
written out (what SB3's `atari_wrappers` are to CleanRL's ppo_atari.py). Each script composes it in its `make_env`
and `make_vector_env`, where the order of the wrappers and the reward noise are visible.

Guarantees (tests/test_atari_backends.py, tests/test_sppo_atari_run.py): every wrapper's state can be checkpointed
and restored exactly (`get_env_state` / `set_env_state`: the emulator, its RNG and each wrapper's `state_keys`), so a
resume on the `gymnasium` backend continues frame for frame; `AleVectorEnv` is the same environment as the wrappers,
step for step, except where its docstring says it cannot be.
"""

import copy

import ale_py
import cv2
import gymnasium as gym
import numpy as np
from ale_py.vector_env import AtariVectorEnv


class Stateful:
    """Mixin: the attributes named in `state_keys` are what a checkpoint needs to continue this wrapper."""

    state_keys: tuple = ()

    def get_state(self):
        return {k: copy.deepcopy(getattr(self, k)) for k in self.state_keys}

    def set_state(self, state):
        for k, v in state.items():
            setattr(self, k, copy.deepcopy(v))


class EpisodeScore(Stateful, gym.Wrapper):
    """Innermost: sums the raw, unclipped, noise-free reward over a whole game (all lives).

    On game over (or the 108k-frame truncation) it puts {"r": score, "l": frames} in info["episode"];
    the length is in emulator frames (4 per agent step), as in CleanRL.
    """

    state_keys = ("score", "frames")

    def reset(self, **kwargs):
        self.score, self.frames = 0.0, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.score += float(reward)
        self.frames += 1
        if terminated or truncated:
            info["episode"] = {"r": self.score, "l": self.frames}
        return obs, reward, terminated, truncated, info


class NoopReset(gym.Wrapper):
    """After a real reset, take U{1..noop_max} no-ops (drawn from the game's own seeded RNG)."""

    def __init__(self, env, noop_max=30):
        super().__init__(env)
        self.noop_max = noop_max
        assert env.unwrapped.get_action_meanings()[0] == "NOOP"

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        for _ in range(self.unwrapped.np_random.integers(1, self.noop_max + 1)):
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:
                obs, info = self.env.reset()
        return obs, info


class MaxAndSkip(Stateful, gym.Wrapper):
    """Repeat the action `skip` frames, sum the rewards, max-pool the last two frames (flicker)."""

    state_keys = ("frames",)  # an early game over pools with the previous step's frame

    def __init__(self, env, skip=4):
        super().__init__(env)
        self.skip = skip
        self.frames = np.zeros((2, *env.observation_space.shape), dtype=np.uint8)

    def step(self, action):
        total, terminated, truncated, info = 0.0, False, False, {}
        for i in range(self.skip):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if i >= self.skip - 2:
                self.frames[i - (self.skip - 2)] = obs
            total += float(reward)
            if terminated or truncated:
                break
        # on an early stop the last frame is paired with a stale one, as in SB3/baselines
        return self.frames.max(axis=0), total, terminated, truncated, info


class EpisodicLife(Stateful, gym.Wrapper):
    """A lost life ends the *training* episode (terminated, no bootstrap); the game resets only at game over."""

    state_keys = ("lives", "game_over")

    def __init__(self, env):
        super().__init__(env)
        self.lives, self.game_over = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        lives = self.unwrapped.ale.lives()
        if 0 < lives < self.lives:
            terminated = True
        self.lives = lives
        return obs, reward, terminated, truncated, info

    def reset(self, **kwargs):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
        else:  # continue the same game from the state after the lost life
            obs, _, terminated, truncated, info = self.env.step(0)
            if terminated or truncated:  # rare: the no-op itself ended the game (its score is not logged)
                obs, info = self.env.reset(**kwargs)
        self.game_over = False
        self.lives = self.unwrapped.ale.lives()
        return obs, info


class FireReset(gym.Wrapper):
    """Press FIRE after every reset (real or life loss) in games that need it to start."""

    def __init__(self, env):
        super().__init__(env)
        assert env.unwrapped.get_action_meanings()[1] == "FIRE" and env.action_space.n >= 3

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        for action in (1, 2):  # FIRE, then another action, as in SB3/baselines
            obs, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        return obs, info


class GreyResize(gym.ObservationWrapper):
    def __init__(self, env, size=84):
        super().__init__(env)
        self.size = size
        self.observation_space = gym.spaces.Box(0, 255, (size, size), np.uint8)

    def observation(self, obs):
        return cv2.resize(obs, (self.size, self.size), interpolation=cv2.INTER_AREA)


class FrameStack(Stateful, gym.Wrapper):
    """Last `k` frames, channel-first; zero-padded after a reset, like SB3's VecFrameStack."""

    state_keys = ("stack",)

    def __init__(self, env, k=4):
        super().__init__(env)
        self.stack = np.zeros((k, *env.observation_space.shape), dtype=np.uint8)
        self.observation_space = gym.spaces.Box(0, 255, self.stack.shape, np.uint8)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.stack[:] = 0
        self.stack[-1] = obs
        return self.stack.copy(), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.stack[:-1] = self.stack[1:]
        self.stack[-1] = obs
        return self.stack.copy(), reward, terminated, truncated, info


def get_env_state(env) -> dict:
    """Everything needed to continue one environment exactly: emulator + its RNG, and each wrapper's state. The
    emulator's state as its serialized bytes: a checkpoint holds data only (run.py), never a pickled ALEState."""
    state = {
        "ale": env.unwrapped.clone_state(include_rng=True).serialize(),
        "np_random": env.unwrapped.np_random.bit_generator.state,
    }
    while isinstance(env, gym.Wrapper):
        if isinstance(env, Stateful):
            state[type(env).__name__] = env.get_state()
        env = env.env
    return state


def set_env_state(env, state: dict):
    env.unwrapped.restore_state(ale_py.ALEState(state["ale"]))
    env.unwrapped.np_random.bit_generator.state = state["np_random"]
    while isinstance(env, gym.Wrapper):
        if isinstance(env, Stateful):
            env.set_state(state[type(env).__name__])
        env = env.env


class AleVectorEnv:
    """`--env-backend ale-vector`: the pipeline above, stepped by ale-py's C++ vector env (a thread pool that
    emulates, skips 4 with max-pool, converts to grey, resizes 84x84 with OpenCV's INTER_AREA and stacks 4 frames).

    Its step returns what SyncVectorEnv returns over the wrappers (SAME_STEP autoreset, `final_obs`, the raw
    score in `final_info["episode"]`). What the C++ env does not do the way SB3's wrappers do is kept here:
    - episodic life: ALE's own `episodic_life` resets the whole *game* on a life loss; SB3's ends the training
      episode and plays on. So it runs with `episodic_life=False`, and a lost life is marked as a termination
      here, with the frame stack zero-padded after it as FrameStack's reset does.
    - the full-game raw score (all lives) and length: `reward_clipping=False`, summed here.
    What cannot be matched, and docs/usage.md lists: ALE presses FIRE for one frame *before* U{0..28} no-op frames
    on a real reset (SB3: U{1..30} no-ops, then FIRE and action 2 as two skipped steps), and after a lost life
    it does not press anything (SB3: NOOP, FIRE, 2, unseen by the agent): the agent presses FIRE itself. Its
    108k-frame limit counts from after the reset's no-ops, and the emulator state cannot be saved (a resume
    restarts the games).
    """

    def __init__(self, env_id, num_envs, threads=0, noop_max=30, fire_reset=True):  # (the test pins the no-ops)
        spec = gym.registry[env_id].kwargs  # the id's game, sticky actions, action set and frame limit
        self.envs = AtariVectorEnv(
            spec["game"],
            num_envs,
            num_threads=threads,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
            repeat_action_probability=spec["repeat_action_probability"],
            full_action_space=spec["full_action_space"],
            max_num_frames_per_episode=spec["max_num_frames_per_episode"],
            frameskip=4,
            maxpool=True,
            grayscale=True,
            img_height=84,
            img_width=84,
            stack_num=4,
            noop_max=noop_max,
            use_fire_reset=fire_reset,
            episodic_life=False,
            reward_clipping=False,
        )
        self.num_envs = num_envs
        self.single_observation_space = self.envs.single_observation_space
        self.single_action_space = self.envs.single_action_space
        self.score = np.zeros(num_envs)
        self.lives = np.zeros(num_envs, dtype=np.int32)
        self.start = np.zeros(num_envs, dtype=np.int64)  # emulator frame at which each game began
        self.fresh = np.zeros(num_envs, dtype=np.int64)  # frames in the stack since the training episode began

    def _new_games(self, info, mask):
        self.score[mask] = 0.0
        self.start[mask] = (info["frame_number"] - info["episode_frame_number"])[mask]
        self.fresh[mask] = 1

    def reset(self, seed=None):
        obs, info = self.envs.reset(seed=seed)
        self.lives = info["lives"].copy()
        self._new_games(info, np.ones(self.num_envs, dtype=bool))
        return obs, {}

    def step(self, actions):
        obs, reward, game_over, truncated, info = self.envs.step(actions)
        self.score += reward
        lives = info["lives"]  # after a game over: the new game's
        done = game_over | truncated
        lost_life = ~done & (0 < lives) & (lives < self.lives)
        self.lives = lives.copy()
        self.fresh += 1
        infos = {}
        if done.any():
            start = info["frame_number"] - info["episode_frame_number"]
            infos["final_obs"] = np.array(
                [info["final_obs"][i] if d else None for i, d in enumerate(done)], dtype=object
            )
            infos["final_info"] = {"episode": {"r": self.score.copy(), "l": start - self.start}, "_episode": done}
            self._new_games(info, done)
        self.fresh[lost_life] = 1
        pad = self.fresh < 4
        if pad.any():  # frames from before a lost life are zeros, as after FrameStack's reset
            obs[pad] *= (np.arange(4) >= 4 - self.fresh[pad, None])[:, :, None, None].astype(np.uint8)
        return obs, reward.astype(np.float64), game_over | lost_life, truncated, infos

    def close(self):
        self.envs.close()
