"""Robust aggregate statistics for benchmark/report.py, after Agarwal et al., "Deep Reinforcement Learning at the
Edge of the Statistical Precipice" (NeurIPS 2021): interquartile mean, stratified-bootstrap confidence intervals,
probability of improvement, optimality gap, performance profiles; and human-normalised Atari scores.

The definitions are rliable's (google-research/rliable 1.2.0, `rliable/metrics.py` and `rliable/library.py`),
written out in numpy because rliable 1.2.0 does not import beside this project's stack: it needs arch < 8, and
arch 7.2.0 fails at import with pandas 3.1.2 (`deprecate_kwarg() missing ... 'new_arg_name'`), which the RLHF
stack installs. tests/test_stats.py checks each definition on scores where the answer is known.

A score matrix is (runs x tasks): scores[n, m] is run n's final score on task m.
"""

import csv
import math
import os
import warnings

import numpy as np

# Random-agent and human reference scores per Atari game (atari_scores.csv beside this file): the table of Mnih et
# al. (2015), "Human-level control through deep reinforcement learning", Nature 518, as used by Dopamine, by Badia et
# al. (2020, Agent57) and by Agarwal et al. (2021) for human-normalised scores: (score - random) / (human - random).
with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "atari_scores.csv"), newline="") as f:
    ATARI_SCORES = list(csv.DictReader(f))
ATARI_RANDOM = {row["game"]: float(row["random"]) for row in ATARI_SCORES}
ATARI_HUMAN = {row["game"]: float(row["human"]) for row in ATARI_SCORES}


def atari_game(env_id: str):
    """`BreakoutNoFrameskip-v4` / `ALE/Breakout-v5` / `Breakout` -> `Breakout`; None for a non-Atari id."""
    name = env_id.split("/")[-1].split("-")[0].replace("NoFrameskip", "")
    return name if name in ATARI_HUMAN else None


def human_normalized(score, game: str):
    return (np.asarray(score, dtype=np.float64) - ATARI_RANDOM[game]) / (ATARI_HUMAN[game] - ATARI_RANDOM[game])


# ---- aggregate metrics, each over a batch of score matrices: x has shape (..., runs, tasks) ----------------------
def iqm(x):
    """Interquartile mean over all runs and tasks: the mean of the middle 50 % of the scores (scipy's trim_mean with
    proportiontocut 0.25, as rliable's aggregate_iqm)."""
    x = np.asarray(x, dtype=np.float64)
    flat = np.sort(x.reshape(x.shape[:-2] + (-1,)), axis=-1)
    cut = int(0.25 * flat.shape[-1])
    return flat[..., cut : flat.shape[-1] - cut].mean(axis=-1)


def mean(x):
    return np.asarray(x, dtype=np.float64).mean(axis=(-2, -1))


def optimality_gap(x, gamma=1.0):
    """How far the scores fall short of `gamma` (1: human level), scores above it counting as `gamma`."""
    return gamma - np.minimum(np.asarray(x, dtype=np.float64), gamma).mean(axis=(-2, -1))


def probability_of_improvement(x, y):
    """P(X > Y) averaged over tasks, ties counting one half: per task the Mann-Whitney U statistic of X's runs
    against Y's divided by (runs of X) * (runs of Y), as rliable's probability_of_improvement."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    a, b = x[..., :, None, :], y[..., None, :, :]
    per_task = ((a > b) + 0.5 * (a == b)).mean(axis=(-3, -2))
    return per_task.mean(axis=-1)


# ---- stratified bootstrap ------------------------------------------------------------------------------------------
def resample(x, reps, rng):
    """`reps` stratified bootstrap copies of a (runs x tasks) matrix: each task's runs drawn with replacement from
    that task's own runs (rliable's StratifiedBootstrap without task resampling). -> (reps, runs, tasks)."""
    x = np.asarray(x, dtype=np.float64)
    idx = rng.integers(0, x.shape[0], size=(reps,) + x.shape)
    return np.take_along_axis(np.broadcast_to(x, (reps,) + x.shape), idx, axis=1)


def interval(func, *matrices, reps=2000, size=0.95, seed=0):
    """(point estimate, lower, upper): `func(*matrices)` and its percentile confidence interval over `reps`
    stratified bootstrap replicates, every matrix resampled independently (different methods' runs are
    independent), all of them in the same replicate (so differences and sums of several are consistent)."""
    rng = np.random.default_rng(seed)
    point = float(func(*matrices))
    boot = func(*(resample(m, reps, rng) for m in matrices))
    lo, hi = np.percentile(boot, [50 * (1 - size), 50 * (1 + size)])
    return point, float(lo), float(hi)


def performance_profile(x, taus, reps=2000, size=0.95, seed=0):
    """Fraction of runs (over all tasks) scoring above each tau, with percentile bootstrap bands: (profile, lo, hi)."""
    rng = np.random.default_rng(seed)
    taus = np.asarray(taus, dtype=np.float64)
    frac = lambda m: (np.asarray(m)[..., None] > taus).mean(axis=(-3, -2))  # noqa: E731
    boot = frac(resample(x, reps, rng))
    lo, hi = np.percentile(boot, [50 * (1 - size), 50 * (1 + size)], axis=0)
    return frac(x), lo, hi


# ---- across seeds: a mean with its standard error, of scores and of curves ------------------------------------------
def mean_se(values):
    """(mean, standard error of the mean); the error is nan for a single value."""
    values = np.asarray(values, dtype=np.float64)
    se = values.std(ddof=1) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return float(values.mean()), float(se)


def mean_band(grid, curves):
    """Mean and standard error over runs of step-function curves [(steps, values)] read at `grid` (each the last
    value at or before a grid point; NaN before a run's first point, and for a run with no point at all)."""
    y = np.full((len(curves), len(grid)), np.nan)
    for i, (steps, values) in enumerate(curves):
        if len(steps):
            idx = np.searchsorted(steps, grid, side="right") - 1
            y[i] = np.where(idx >= 0, np.asarray(values, dtype=np.float64)[np.clip(idx, 0, None)], np.nan)
    n = np.sum(~np.isnan(y), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # grid points before a run's first episode, or one run
        mean = np.nanmean(y, axis=0)
        se = np.where(n > 1, np.nanstd(y, axis=0, ddof=1) / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, se
