"""The two Atari environment backends are the same environment.

`--env-backend gymnasium` is SB3's pipeline as Python wrappers (the reference); `ale-vector` is ale-py's C++
vector env with episodic life, the full-game score and the frame-stack padding kept in `AleVectorEnv`. Driven
with one action sequence, the no-op starts pinned to none on both sides and the steps SB3's wrappers take
unseen by the agent (FIRE, 2 after a reset; NOOP, FIRE, 2 after a lost life) given to the C++ env explicitly,
they must agree frame for frame: observations, rewards, terminations, truncations, scores and lengths. The
one difference ALE itself makes is bounded: the last observation of a game over (never bootstrapped).
"""

import inspect

import gymnasium as gym
import numpy as np
import pytest

import sa2c_atari
import sppo_atari

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

ENV_ID = "BreakoutNoFrameskip-v4"


def lockstep(steps, seed=3):
    """Drive both backends with one random action sequence; yield per-step (python, ale) results."""
    py = gym.vector.SyncVectorEnv(
        [sppo_atari.make_env(ENV_ID, noop_max=0)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    ale = sppo_atari.AleVectorEnv(ENV_ID, 1, threads=1, noop_max=0, fire_reset=False)
    py_obs, _ = py.reset(seed=seed)
    ale.reset(seed=seed)
    for a in (1, 2):  # FireReset's FIRE, 2 after the first reset
        ale_obs, *_ = ale.step(np.array([a]))
    assert (py_obs[0, -1] == ale_obs[0, -1]).all()
    rng = np.random.default_rng(0)
    try:
        for t in range(steps):
            action = np.array([rng.integers(4)])
            p, a = py.step(action), ale.step(action)
            yield t, p, a
            if p[2][0] or p[3][0]:  # SB3's hidden steps, made explicit on the C++ side
                hidden = (1, 2) if "episode" in a[4].get("final_info", {}) else (0, 1, 2)
                for h in hidden:
                    ale_obs, *_ = ale.step(np.array([h]))
                assert (p[0][0, -1] == ale_obs[0, -1]).all(), f"step {t}: the first frame after the reset differs"
    finally:
        py.close()
        ale.close()


def test_backends_agree_frame_for_frame_except_a_game_over_last_frame():
    games, lives_lost, differing_last_frames = [], 0, 0
    last_reset = 0  # the first reset, like every reset, took explicit hidden steps on the C++ side
    for t, (po, pr, pte, ptr, pinf), (ao, ar, ate, atr, ainf) in lockstep(2500):
        assert (pr[0], pte[0], ptr[0]) == (ar[0], ate[0], atr[0]), f"step {t}"
        game_over = "episode" in pinf.get("final_info", {})
        if pte[0] or ptr[0]:
            p_last, a_last = pinf["final_obs"][0], (ainf["final_obs"][0] if game_over else ao[0])
            if game_over:
                ep, aep = pinf["final_info"]["episode"], ainf["final_info"]["episode"]
                assert (ep["r"][0], ep["l"][0]) == (aep["r"][0], aep["l"][0]), f"step {t}: score/length"
                games.append(ep["r"][0])
                # ALE ends the frame skip at the game over before grabbing its frames: only this one may differ
                differing_last_frames += int(not (p_last == a_last).all())
            else:
                lives_lost += 1
                # (the C++ side's observation is already the padded start of the next life)
                assert (p_last[-1] == a_last[-1]).all(), f"step {t}: the frame of a lost life differs"
            last_reset = t
        elif t - last_reset > 3:  # (within 3 steps of a reset the C++ stack holds the explicit hidden steps)
            assert (po == ao).all(), f"step {t}: observations differ"
    assert len(games) >= 5 and lives_lost >= 4 * len(games) and max(games) > 0
    assert differing_last_frames <= len(games)


def test_ale_vector_pads_the_stack_after_a_lost_life_and_logs_full_game_scores():
    envs = sppo_atari.make_vector_env(ENV_ID, 2, "ale-vector", threads=1)
    obs, _ = envs.reset(seed=1)
    assert obs.shape == (2, 4, 84, 84) and (obs[:, :3] == 0).all()  # a new game: zero-padded, as FrameStack
    rng = np.random.default_rng(0)
    raw, lost, games = np.zeros(2), 0, []
    for _ in range(3000):
        prev = obs
        obs, reward, term, trunc, infos = envs.step(rng.integers(4, size=2))
        raw += reward
        for i in range(2):
            if term[i] and "final_obs" not in infos:  # a lost life (no game over in this step)
                lost += 1
                assert (obs[i, :3] == 0).all() and obs[i, 3].any()
            elif not (term[i] or trunc[i]) and not (prev[i, :3] == 0).all():
                assert (obs[i, :3] == prev[i, 1:]).all()  # the stack shifts by one frame
        if "final_info" in infos:
            for i in np.flatnonzero(infos["final_info"]["_episode"]):
                games.append(infos["final_info"]["episode"]["r"][i])
                assert games[-1] == raw[i]  # all lives, unclipped
                raw[i] = 0
    envs.close()
    assert lost >= 4 and len(games) >= 2


def test_v5_ids_keep_sticky_actions_and_the_frame_limit():
    envs = sppo_atari.make_vector_env("ALE/Breakout-v5", 1, "ale-vector")
    assert envs.single_action_space.n == 4
    kwargs = gym.registry["ALE/Breakout-v5"].kwargs
    assert kwargs["repeat_action_probability"] == 0.25 and kwargs["max_num_frames_per_episode"] == 108_000
    envs.close()


@pytest.mark.parametrize(
    "name",
    [  # (the wrappers, their state and AleVectorEnv are one text, in symrl_utils/atari.py)
        "make_env",
        "make_vector_env",
        "layer_init",
        "Agent",
        "bootstrap_truncated",
        "bsc",
        "evaluate",
        "evaluate_checkpoint",
    ],
)
def test_the_atari_scripts_share_the_environment_and_network(name):
    assert inspect.getsource(getattr(sppo_atari, name)) == inspect.getsource(getattr(sa2c_atari, name))
