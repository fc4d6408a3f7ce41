"""Paper-style tables and curves from the tensorboard logs of a sweep (or any folder of runs of these scripts).

    python benchmark/report.py sweeps/cpu_smoke                     # -> sweeps/cpu_smoke/report/
    python benchmark/report.py sweeps/atari_ppo --baseline PPO --exclude-above 1000
    python benchmark/report.py sweeps/attribution --attribution   # SPPO - PPO_authors in three steps

Each run is identified from the arguments it logged (the `hyperparameters` text): the environment, the method
(`--exp-name`, which benchmark/run.sh sets to the preset's method name), the noise (`--bsc` or
`--reward-noise-std`) and the seed. Its final score is its last evaluation (`eval/episodic_return`, the
continuous scripts) or else the mean of its last 10 training episodes (`charts/episodic_return`); every table
says which.

RLHF runs (sppo_rlhf_imdb.py, sppo_rlhf_tldr.py) go into the same tables: their "environment" is the task and
the policy (`imdb:gpt2`, `tldr:Qwen2-0.5B`, `imdb:smollm2` offline), their noise the TL;DR reward model's
`--rm-label-noise` (0 for IMDB), their final score the last evaluation of the reward (`eval/reward`, IMDB) or
the reward-model score (`eval/rm_score`, TL;DR) on the validation prompts, against the update number. Each RLHF
environment also gets a table of every evaluation metric the script logs (reward, perplexities, win rates,
ROUGE-L, the test split's at the end; `RLHF_METRICS`) with the value before the first update, and the
probability of improvement over the baseline on each; its robust statistics are its own (one task), scores
divided by |the baseline's mean|. Writes, into `--out` (default `<sweep>/report`):

  report.md      per noise level: env x method, mean +- standard error across seeds (n); wins of each symmetric
                 method over its baseline ("16 / 22"); % improvement over `--baseline` per method (the mean
                 over envs of (method - baseline) / |baseline|; `--exclude-above P` leaves out improvements
                 above P %, as the paper does for PPO's failed runs; off by default); the robust statistics
                 below as a table; with --attribution, the gap SPPO - PPO_authors (DSPPO - DPPO) split into
                 advantage normalisation, actor-loss scale and the rest, as differences of IQM with intervals
  scores.csv     one row per (env, noise, method): n, mean, se, which score
  metrics.csv    RLHF runs: one row per (env, noise, method, metric): n, mean, se, the value at update 0
  robust.csv     per noise level and family (Atari, continuous): IQM, mean, optimality gap with 95 % stratified-
                 bootstrap intervals, and the probability of improvement over the baseline (benchmark/stats.py);
                 Atari scores human-normalised, the others divided by |the baseline's mean| on each env
  profile_<family>_<noise>.png   performance profiles (fraction of runs above each score), with bootstrap bands
  curves_<env>_<noise>.png       learning curves, mean +- s.e. across seeds (RLHF: also
                                 curves_<env>_<noise>_<metric>.png for each of its validation metrics)
  sign_change_<env>_<noise>.png  charts/adv_sign_change_rate, mean +- s.e. (the paper's Fig. 2)

Runs that cannot be read (no event file, no logged arguments, no finished episode, a corrupt file) are listed
in report.md with the reason, and skipped. Each (env, method, noise, seed) counts once: where a folder holds
several runs of one (a copied run, a rerun under another name), the newest is used and the others are named,
in a warning and in report.md.
"""

import argparse
import csv
import glob
import math
import os
import re
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import stats  # noqa: E402  (benchmark/stats.py: IQM, stratified bootstrap, probability of improvement)

# baseline -> symmetric counterpart, by the preset's method names
PAIRS = [("PPO", "SPPO"), ("A2C", "SA2C"), ("DPPO", "DSPPO"), ("DA2C", "DSA2C")]
GRID = 100  # points of the common step grid for the curves
# --attribution: the arms that split symmetric - authors' baseline into three steps (benchmark/presets/attribution.sh).
# On the continuous tasks the authors' DPPO normalised its advantages as DSPPO does: that step is zero by construction.
ATTRIBUTION = [("PPO_authors", "PPO", "PPO_scaled", "SPPO"), (None, "DPPO", "DPPO_scaled", "DSPPO")]
STEPS = ["advantage normalisation", "actor-loss scale", "the rest (value/entropy balance, grad-norm clip)"]
# RLHF: task -> its final score's tag and every metric the report tables, as (tag, +1 higher is better / -1 lower /
# 0 neither). The tags are the ones sppo_rlhf_imdb.py and sppo_rlhf_tldr.py write (`eval/*`: validation prompts
# every --eval-every updates; `test/*`: the TL;DR test split, before the first update and after the last).
RLHF_METRICS = {
    "imdb": (
        "eval/reward",
        [
            ("eval/reward", +1),
            ("eval/review_perplexity", -1),
            ("eval/gen_perplexity_ref", 0),
            ("charts/kl", 0),
        ],
    ),
    "tldr": (
        "eval/rm_score",
        [
            ("eval/rm_score", +1),
            ("eval/rm_win_rate", +1),
            ("eval/rouge_l", +1),
            ("eval/ref_perplexity", -1),
            ("eval/gen_perplexity_ref", 0),
            ("eval/response_length", 0),
            ("test/rm_score", +1),
            ("test/rm_win_rate", +1),
            ("test/judge_win_rate", +1),
            ("test/rouge_l", +1),
            ("test/ref_perplexity", -1),
            ("charts/kl", 0),
        ],
    ),
}
ARROW = {+1: " ↑", -1: " ↓", 0: ""}
# the robust statistics of each method's score matrix (benchmark/stats.py), as robust.csv names them
ROBUST = {"IQM": stats.iqm, "mean": stats.mean, "optimality gap": stats.optimality_gap}
# the CSV files and their columns; the sections append their rows to rows[file] (metrics.csv: RLHF runs only)
CSV = {
    "scores.csv": ["env", "noise", "method", "n", "mean", "se", "score", "seeds"],
    "metrics.csv": ["env", "noise", "method", "metric", "n", "mean", "se", "initial", "seeds"],
    "robust.csv": ["noise", "method", "statistic", "point", "lo", "hi", "tasks", "runs", "scores"],
}


def open_run(path):
    """-> (params, series) of one run folder: its logged arguments as strings, and series(tag) -> (steps, values)
    arrays (empty where the tag was never written). Raises ValueError(reason) for what is not a readable run."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(path, size_guidance={"scalars": 0, "tensors": 0})
    try:
        acc.Reload()
    except Exception as e:  # a truncated or garbage event file
        raise ValueError(f"unreadable event file ({type(e).__name__}: {e})") from None
    tags = acc.Tags()
    if "hyperparameters/text_summary" not in tags.get("tensors", []):
        raise ValueError("no logged arguments (hyperparameters text): not a run of these scripts")
    text = acc.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    params = dict(re.findall(r"^\|([^|]+)\|([^|]*)\|$", text, flags=re.M))
    scalars = set(tags.get("scalars", []))

    def series(tag):
        events = acc.Scalars(tag) if tag in scalars else []
        return np.array([e.step for e in events], dtype=np.int64), np.array([e.value for e in events], dtype=np.float64)

    return params, series


def last10_curve(returns):
    """The training curve: the mean of the last 10 episodes at each (results.py and authors_arm.py keep it too)."""
    return np.array([returns[max(0, i - 9) : i + 1].mean() for i in range(len(returns))])


def noise_level(params):
    """A run's noise from its logged arguments: --bsc (the discrete scripts) or --reward-noise-std (the continuous)."""
    return float(params.get("bsc", 0) or 0) or float(params.get("reward_noise_std", 0) or 0)


def read_run(path):
    """-> dict(env, method, noise, seed, final, kind, curve, sign_change, path, written; an RLHF run's `rlhf` too) or
    raises ValueError(reason)."""
    params, series = open_run(path)
    written = max(os.path.getmtime(f) for f in glob.glob(os.path.join(path, "events.out.tfevents.*")))
    if "env_id" not in params and "reward_model" in params:  # an RLHF run: no environment, a policy and a reward model
        run = read_rlhf(params, series)
    else:
        steps, values = series("eval/episodic_return")
        if len(values):
            final, kind = float(values[-1]), "last evaluation"
        else:
            steps, values = series("charts/episodic_return")
            if len(values) == 0:
                raise ValueError("no finished training episode yet")
            final, kind = float(values[-10:].mean()), "mean of the last 10 training episodes"
            values = last10_curve(values)
        run = {"env": params.get("env_id", "?"), "noise": noise_level(params), "final": final, "kind": kind}
        run["curve"] = (steps, values)
    run.update(method=params.get("exp_name", "?"), seed=params.get("seed", "?"), path=path, written=written)
    run["sign_change"] = series("charts/adv_sign_change_rate")
    return run


def read_rlhf(params, series):
    """An RLHF run's environment (the task and the policy), noise (the TL;DR reward model's label noise), final score
    and curve (its task's primary metric), and in `rlhf` every metric of RLHF_METRICS it logged: the last value, the
    value at update 0 (nan if not logged there) and the curve."""
    task = "tldr" if "sft_steps" in params else "imdb"
    primary, metrics = RLHF_METRICS[task]
    steps, values = series(primary)
    if len(values) == 0:
        raise ValueError(f"no evaluation yet ({primary})")
    table = {}
    for tag, _ in metrics:
        s, v = series(tag)
        if len(v):
            table[tag] = {"final": float(v[-1]), "initial": float(v[0]) if s[0] == 0 else float("nan"), "curve": (s, v)}
    policy = str(params.get("policy", "?")).rstrip("/")
    setting = {k: params.get(k, "?") for k in ("policy", "dataset", "reward_model")}
    return {
        "env": f"{task}:{os.path.basename(policy) or policy}",
        "noise": float(params.get("rm_label_noise", 0) or 0),
        "final": float(values[-1]),
        "kind": f"last evaluation ({primary})",
        "curve": (steps, values),
        "rlhf": {"task": task, "metrics": table, "setting": setting},
    }


def one_per_seed(runs):
    """One run per (env, method, noise, seed): the most recently written. Returns (kept, [(dropped, kept), ...])."""
    newest, dropped = {}, []
    for r in sorted(runs, key=lambda r: r["written"]):
        key = (r["env"], r["method"], r["noise"], r["seed"])
        if key in newest:
            dropped.append((newest[key], key))
        newest[key] = r
    return list(newest.values()), [(d, newest[key]) for d, key in dropped]


def read_sweep(sweep, out):
    """-> (runs, unreadable [(path, reason)], duplicates [(dropped, kept)]): every run below `sweep` but not in `out`,
    one per (env, method, noise, seed), each other one named in a warning."""
    runs, unreadable = [], []
    events = glob.glob(os.path.join(sweep, "**", "events.out.tfevents.*"), recursive=True)
    for path in sorted({os.path.dirname(p) for p in events}):  # the folders holding event files
        if os.path.abspath(path).startswith(os.path.abspath(out)):
            continue
        try:
            runs.append(read_run(path))
        except ValueError as e:
            unreadable.append((path, str(e)))
    # a run folder with no event file at all (a job that died before logging) is a failure to report too
    seen = [os.path.abspath(p) for p in [r["path"] for r in runs] + [p for p, _ in unreadable]]
    for job in sorted(glob.glob(os.path.join(sweep, "jobs", "*"))):
        # a seed batch's own directory (symrl_utils/run.py's BATCH_FILE): its seeds log in their own directories
        if os.path.exists(os.path.join(job, "seed_batch.tsv")):
            continue
        job = os.path.abspath(job)
        if os.path.isdir(job) and not any(p == job or p.startswith(job + os.sep) for p in seen):
            unreadable.append((job, "no event file (the job did not start logging)"))
    # a seed counts once, however many runs of it a folder holds (a copied run, a rerun under another name)
    runs, duplicates = one_per_seed(runs)
    for d, kept in duplicates:
        print(
            f"report.py: warning: {d['path']} is another run of {d['env']} {d['method']} noise {d['noise']:g} seed "
            f"{d['seed']}; using the newer {kept['path']}",
            file=sys.stderr,
        )
    return runs, unreadable, duplicates


def reference(methods, baseline):
    """The method a group's scores are set against: `baseline` (--baseline) where it has runs, else the first
    baseline of PAIRS that has, else the first method."""
    return baseline if baseline in methods else next((b for b, _ in PAIRS if b in methods), methods[0])


def score_matrices(cells, noise, methods, reference):
    """-> (matrices {method: runs x tasks}, tasks, runs, how the scores were normalised) for the robust statistics.

    Tasks: the environments where every method has runs; runs: the smallest seed count among them (the lowest
    seeds). Atari scores are human-normalised; others are divided by |the reference method's mean| on the env."""
    tasks = sorted(set.intersection(*({e for n, e, m in cells if n == noise and m == method} for method in methods)))
    if not tasks:
        return {}, [], 0, ""
    runs = min(len(cells[(noise, e, m)]) for e in tasks for m in methods)
    atari = all(stats.atari_game(e) for e in tasks)
    matrices = {}
    for m in methods:
        columns = []
        for e in tasks:
            finals = [r["final"] for r in sorted(cells[(noise, e, m)], key=lambda r: str(r["seed"]))[:runs]]
            if atari:
                columns.append(stats.human_normalized(finals, stats.atari_game(e)))
            else:
                scale = abs(np.mean([r["final"] for r in cells.get((noise, e, reference), [])] or [np.nan]))
                columns.append(np.asarray(finals) / scale)
        matrices[m] = np.stack(columns, axis=1)
    how = (
        "human-normalised ((score − random) / (human − random))"
        if atari
        else f"divided by |mean of {reference}| per env"
    )
    return matrices, tasks, runs, how


def ci(point, lo, hi):
    return f"{point:.3f} [{lo:.3f}, {hi:.3f}]"


def fmt(mean, se, n, digits=1):
    return f"{mean:.{digits}f} ± {se:.{digits}f} ({n})" if not math.isnan(se) else f"{mean:.{digits}f} ({n})"


def score_table(cells, noise, envs, methods, rlhf_envs, rows):
    """A noise level's heading and its table env x method, mean ± s.e. across seeds (n), and which score each env's
    runs give. -> (markdown lines, {(env, method): mean})."""
    lines = [
        f"## Noise {noise:g}",
        "",
        "Final score of each run as the last column says; mean ± standard error across seeds (number of seeds).",
        "",
        "| env | " + " | ".join(methods) + " | final score |",
        "|---|" + "---|" * (len(methods) + 1),
    ]
    means = {}
    for env in envs:
        row = [env]
        for m in methods:
            rs = cells.get((noise, env, m), [])
            if not rs:
                row.append("–")
                continue
            mean, se = stats.mean_se([r["final"] for r in rs])
            means[(env, m)] = mean
            row.append(fmt(mean, se, len(rs), digits=3 if env in rlhf_envs else 1))
            score = rs[0]["kind"] if len({r["kind"] for r in rs}) == 1 else "mixed"
            seeds = " ".join(sorted(str(r["seed"]) for r in rs))
            rows["scores.csv"].append(dict(env=env, noise=noise, method=m, n=len(rs), mean=mean, se=se, score=score,
                                           seeds=seeds))  # fmt: skip
        kinds = {r["kind"] for m in methods for r in cells.get((noise, env, m), [])}
        lines.append("| " + " | ".join(row) + " | " + " / ".join(sorted(kinds)) + " |")
    return lines + [""], means


def improvement_section(means, envs, methods, baseline, exclude_above):
    """The wins of each symmetric method over its baseline, and the % improvement of every method over `baseline`
    (None: over each baseline of PAIRS present), improvements above `exclude_above` % left out of the mean."""
    lines = []
    for base, sym in ((b, s) for b, s in PAIRS if b in methods and s in methods):
        both = [e for e in envs if (e, base) in means and (e, sym) in means]
        wins = sum(means[(e, sym)] > means[(e, base)] for e in both)
        lines.append(f"- {sym} beats {base} on **{wins} / {len(both)}** environments")
    rule = f"; improvements above {exclude_above:g} % left out" if exclude_above is not None else ""
    for base in (b for b in ([baseline] if baseline else [b for b, _ in PAIRS]) if b in methods):
        table = []
        for m in methods:
            gains = [
                100.0 * (means[(e, m)] - means[(e, base)]) / abs(means[(e, base)])
                for e in envs
                if (e, m) in means and (e, base) in means and means[(e, base)] != 0
            ]
            if m == base or not gains:  # no environment in common with the baseline
                continue
            kept = [g for g in gains if exclude_above is None or g <= exclude_above]
            value = f"{np.mean(kept):+.2f} %" if kept else "n/a"
            table.append(f"| {m} | {value} | {len(kept)} of {len(gains)} |")
        if table:
            lines += [
                "",
                f"% improvement over {base} (mean over environments of (method − {base}) / |{base}|{rule}):",
                "",
                "| method | improvement | environments used |",
                "|---|---|---|",
                *table,
            ]
    return lines + [""]


def logged(runs, tag, key="final"):
    """The `key` (final, initial, curve) of the RLHF metric `tag` in each of `runs` that logged it."""
    return [r["rlhf"]["metrics"][tag][key] for r in runs if tag in r["rlhf"]["metrics"]]


def rlhf_section(cells, noise, env, methods, baseline, reps, rows):
    """An RLHF environment's table of every metric its runs logged (the last value of each, mean ± s.e. across seeds,
    and the value at update 0, before any training) and the probability of improvement over `baseline` on each
    (lower is better for a perplexity: P(method < baseline) there), with 95 % stratified-bootstrap intervals.
    -> markdown lines."""
    runs = {m: cells[(noise, env, m)] for m in methods if (noise, env, m) in cells}
    every = [r for rs in runs.values() for r in rs]  # every method's runs
    task = every[0]["rlhf"]["task"]
    tags = [(t, d) for t, d in RLHF_METRICS[task][1] if any(t in r["rlhf"]["metrics"] for r in every)]
    setting = ", ".join(
        f"{k} `{'`/`'.join(sorted({str(r['rlhf']['setting'][k]) for r in every}))}`"
        for k in ("policy", "dataset", "reward_model")
    )
    lines = [
        f"### {env}: RLHF metrics",
        "",
        f"{setting}. The last value of each metric (`eval/*`: validation prompts; `test/*`: the test split after the "
        "last update), mean ± standard error across seeds (number of seeds); ↑ higher is better, ↓ lower. "
        '"update 0" is the evaluation before the first update (the starting policy), averaged over all runs.',
        "",
        "| method | " + " | ".join(f"{t}{ARROW[d]}" for t, d in tags) + " |",
        "|---|" + "---|" * len(tags),
    ]
    start = []
    for t, _ in tags:
        v = [x for x in logged(every, t, "initial") if np.isfinite(x)]
        start.append(f"{np.mean(v):.3f}" if v else "–")
    lines.append("| update 0 | " + " | ".join(start) + " |")
    for m, rs in runs.items():
        cols = []
        for t, _ in tags:
            finals, initial = logged(rs, t), logged(rs, t, "initial")
            if not finals:
                cols.append("–")
                continue
            mean, se = stats.mean_se(finals)
            cols.append(fmt(mean, se, len(finals), digits=3))
            initial = float(np.nanmean(initial)) if np.isfinite(initial).any() else float("nan")
            seeds = " ".join(sorted(str(r["seed"]) for r in rs if t in r["rlhf"]["metrics"]))
            rows["metrics.csv"].append(dict(env=env, noise=noise, method=m, metric=t, n=len(finals), mean=mean, se=se,
                                            initial=initial, seeds=seeds))  # fmt: skip
        lines.append(f"| {m} | " + " | ".join(cols) + " |")
    directed = [(t, d) for t, d in tags if d != 0]
    if len(runs) > 1 and directed:  # the baseline is one of them (reference() picks it from `methods`)
        lines += ["", *rlhf_improvement(runs, baseline, directed, reps)]
    return lines + [""]


def rlhf_improvement(runs, baseline, directed, reps):
    """The probability of improvement of each method over `baseline` on each metric with a direction."""
    lines = [
        f"Probability of improvement over {baseline} per metric (P(method > {baseline}) over seed pairs, ties ½; "
        f"for a ↓ metric P(method < {baseline})), 95 % intervals from {reps} bootstrap replicates:",
        "",
        "| method | " + " | ".join(f"{t}{ARROW[d]}" for t, d in directed) + " |",
        "|---|" + "---|" * len(directed),
    ]
    for i, m in enumerate(m for m in runs if m != baseline):
        cols = []
        for t, d in directed:
            x, y = [d * v for v in logged(runs[m], t)], [d * v for v in logged(runs[baseline], t)]
            if not x or not y:
                cols.append("–")
                continue
            poi = stats.interval(
                stats.probability_of_improvement, np.asarray(x)[:, None], np.asarray(y)[:, None], reps=reps, seed=i
            )
            cols.append(ci(*poi))
        lines.append(f"| {m} | " + " | ".join(cols) + " |")
    return lines


def robust_sections(cells, noise, envs, rlhf_envs, args, out, rows):
    """The robust statistics per family of environments (Atari scores are human-normalised; the others are not
    comparable with them), over the environments where every method of the family has runs; with --attribution,
    each family's attribution. -> markdown lines."""
    lines = []
    for family, family_envs in (
        ("Atari", [e for e in envs if stats.atari_game(e)]),
        ("continuous", [e for e in envs if not stats.atari_game(e) and e not in rlhf_envs]),
        *((e, [e]) for e in rlhf_envs),  # an RLHF task is its own family: a reward is not comparable across tasks
    ):
        sub = {k: v for k, v in cells.items() if k[0] == noise and k[1] in family_envs}
        methods = sorted({k[2] for k in sub})
        if not methods:
            continue
        lines += [f"### {family}: robust statistics", ""]
        baseline, plots = reference(methods, args.baseline), None if args.no_plots else family
        lines += robust_section(sub, noise, methods, baseline, args.reps, out, plots, rows["robust.csv"])
        if args.attribution:
            lines += attribution_section(sub, noise, methods, args.reps)
    return lines


def robust_section(cells, noise, methods, baseline, reps, out, family, rows):
    """Markdown lines (and rows of robust.csv): IQM, mean, optimality gap with 95 % stratified-bootstrap intervals,
    and the probability of improvement over `baseline`; a performance-profile PNG (`family` names it; None: none)."""
    matrices, tasks, runs, how = score_matrices(cells, noise, methods, baseline)
    if not tasks or any(not np.isfinite(x).all() for x in matrices.values()):
        return [
            f"Robust statistics: no environment where all of {', '.join(methods)} have runs with a usable "
            f"reference ({baseline}).",
            "",
        ]
    lines = [
        f"Robust statistics over {len(tasks)} environments × {runs} runs, scores {how}; 95 % percentile "
        f"intervals from {reps} stratified bootstrap replicates (Agarwal et al., 2021):",
        "",
        f"| method | {' | '.join(ROBUST)} | P(method > {baseline}) |",  # the columns of `cols` below, in order
        "|---|---|---|---|---|",
    ]
    size = {"tasks": len(tasks), "runs": runs, "scores": how}
    poi = f"P(> {baseline})"  # robust.csv's name of the probability of improvement (none for the baseline itself)
    for i, m in enumerate(methods):
        cols = {k: stats.interval(func, matrices[m], reps=reps, seed=i) for k, func in ROBUST.items()}
        if m != baseline:
            cols[poi] = stats.interval(
                stats.probability_of_improvement, matrices[m], matrices[baseline], reps=reps, seed=i
            )
        shown = [ci(*v) for v in cols.values()] + (["–"] if m == baseline else [])
        lines.append(f"| {m} | {' | '.join(shown)} |")
        rows += [
            dict(noise=noise, method=m, statistic=k, point=p, lo=lo, hi=hi, **size) for k, (p, lo, hi) in cols.items()
        ]
    lines.append("")
    if family:
        name = re.sub(r"[^\w.-]+", "_", f"profile_{family}_{noise:g}") + ".png"
        top = max(float(np.max(x)) for x in matrices.values())
        taus = np.linspace(min(0.0, min(float(np.min(x)) for x in matrices.values())), max(top, 1e-9), 101)
        bands = {m: stats.performance_profile(matrices[m], taus, reps=reps) for m in methods}
        title = f"performance profile, {family}, noise {noise:g}"
        xlabel = f"score τ ({how.split(' (')[0]})"
        plot_bands(taus, bands, 0.2, xlabel, "fraction of runs with score > τ", title, os.path.join(out, name))
        lines += [f"Performance profile: `{name}`.", ""]
    return lines


def attribution_section(cells, noise, methods, reps):
    """The gap symmetric − authors' baseline as three steps of IQM, each with its interval, from one bootstrap."""
    lines = []
    for authors, normalised, scaled, symmetric in ATTRIBUTION:
        arms = [a for a in (authors, normalised, scaled, symmetric) if a is not None]
        if not any(a in methods for a in arms):
            continue
        missing = [a for a in arms if a not in methods]
        if missing:
            lines += [f"Attribution ({symmetric}): arms missing at this noise level: {', '.join(missing)}.", ""]
            continue
        matrices, tasks, runs, how = score_matrices(cells, noise, arms, normalised)
        if not tasks:
            lines += [f"Attribution ({symmetric}): no environment where all of {', '.join(arms)} have runs.", ""]
            continue
        first = authors or normalised
        order = [first, normalised, scaled, symmetric]

        def step(a, b, arms=arms):  # IQM(b) - IQM(a), over the same bootstrap replicate of every arm
            i, j = arms.index(a), arms.index(b)
            return lambda *m: stats.iqm(m[j]) - stats.iqm(m[i])

        mats = [matrices[a] for a in arms]
        lines += [
            f"Attribution of {symmetric} − {first} over {len(tasks)} environments × {runs} runs (difference of "
            f"IQM, scores {how}; 95 % intervals, {reps} stratified bootstrap replicates):",
            "",
            "| step | arms | Δ IQM |",
            "|---|---|---|",
        ]
        for name, (a, b) in zip(STEPS, zip(order, order[1:])):
            if a == b:
                lines.append(
                    f"| {name} | zero by construction (the authors' {normalised} normalised its advantages) | 0 |"
                )
            else:
                lines.append(f"| {name} | {b} − {a} | {ci(*stats.interval(step(a, b), *mats, reps=reps, seed=7))} |")
        lines += [
            f"| total | {symmetric} − {first} | {ci(*stats.interval(step(first, symmetric), *mats, reps=reps, seed=7))} |",
            "",
            "The three steps add up to the total in every bootstrap replicate.",
            "",
        ]
    return lines


def plot_bands(x, bands, alpha, xlabel, ylabel, title, path):
    """One PNG: a line per label with its band around it (bands: {label: (y, lo, hi)}, drawn in that order)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (y, lo, hi) in bands.items():
        ax.plot(x, y, label=label)
        ax.fill_between(x, lo, hi, alpha=alpha)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot(groups, ylabel, title, path, xlabel="environment steps"):
    """Curves {method: [(steps, values) per seed]} on a common grid: mean ± s.e. across seeds, one line per method."""
    top = max((c[0][-1] for runs in groups.values() for c in runs if len(c[0])), default=1)
    grid = np.linspace(0, top, GRID)
    bands = {}
    for method, curves in sorted(groups.items()):
        mean, se = stats.mean_band(grid, curves)
        bands[f"{method} ({len(curves)} seeds)"] = (mean, mean - se, mean + se)
    plot_bands(grid, bands, 0.25, xlabel, ylabel, title, path)


def plot_curves(cells, noise, envs, methods, rlhf_envs, out):
    """A noise level's PNGs per environment: the learning curves and the advantage sign changes (an RLHF
    environment's against the update, and a curve per validation metric beside its primary one)."""
    for env in envs:
        groups = {m: cells[(noise, env, m)] for m in methods if (noise, env, m) in cells}
        kinds = {r["kind"] for rs in groups.values() for r in rs}
        title, safe = f"{env}, noise {noise:g}", re.sub(r"[^\w.-]+", "_", f"{env}_{noise:g}")
        label = "evaluation return" if kinds == {"last evaluation"} else "training return (mean of last 10)"
        xlabel = "environment steps"
        if env in rlhf_envs:
            label, xlabel = next(iter(kinds)).split("(")[-1].rstrip(")"), "update"
            primary, metrics = RLHF_METRICS[next(iter(groups.values()))[0]["rlhf"]["task"]]
            for tag in (t for t, _ in metrics if t.startswith("eval/") and t != primary):
                tagged = {m: c for m, rs in groups.items() if (c := logged(rs, tag, "curve"))}
                if tagged:
                    name = re.sub(r"[^\w.-]+", "_", f"curves_{env}_{noise:g}_{tag.split('/')[-1]}") + ".png"
                    plot(tagged, tag, title, os.path.join(out, name), xlabel="update")
        curves = {m: [r["curve"] for r in rs] for m, rs in groups.items()}
        plot(curves, label, title, os.path.join(out, f"curves_{safe}.png"), xlabel=xlabel)
        signs = {m: [r["sign_change"] for r in rs] for m, rs in groups.items()}
        plot(signs, "advantage sign change (%)", title, os.path.join(out, f"sign_change_{safe}.png"), xlabel=xlabel)


def noise_section(cells, noise, args, out, rows):
    """A noise level's part of report.md (the score table, the wins and improvements, each RLHF environment's metrics,
    the robust statistics), its rows of the CSV files and its PNGs. -> markdown lines."""
    envs = sorted({k[1] for k in cells if k[0] == noise})
    methods = sorted({k[2] for k in cells if k[0] == noise})
    rlhf_envs = [e for e in envs if any("rlhf" in r for m in methods for r in cells.get((noise, e, m), []))]
    lines, means = score_table(cells, noise, envs, methods, rlhf_envs, rows)
    lines += improvement_section(means, envs, methods, args.baseline, args.exclude_above)
    for env in rlhf_envs:
        env_methods = [m for m in methods if (noise, env, m) in cells]
        lines += rlhf_section(cells, noise, env, env_methods, reference(env_methods, args.baseline), args.reps, rows)
    lines += robust_sections(cells, noise, envs, rlhf_envs, args, out, rows)
    if not args.no_plots:
        plot_curves(cells, noise, envs, methods, rlhf_envs, out)
    return lines


def left_out_section(duplicates, unreadable):
    """The runs left out: duplicates of a seed, and what could not be read, with the reason."""
    lines = []
    if duplicates:
        lines += ["## Runs left out as duplicates", "", "Each (env, method, noise, seed) counts once, its newest run:"]
        lines += [""] + [f"- `{d['path']}`: same as `{kept['path']}`" for d, kept in duplicates] + [""]
    if unreadable:
        lines += ["## Runs that could not be read", ""] + [f"- `{p}`: {why}" for p, why in unreadable] + [""]
    return lines


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", help="a sweep directory (or any folder holding runs)")
    parser.add_argument("--out", help="output folder (default: <sweep>/report)")
    parser.add_argument(
        "--baseline",
        help="method the %% improvements are computed against (default: each of PPO, A2C, DPPO, DA2C present)",
    )
    parser.add_argument(
        "--exclude-above",
        type=float,
        help="leave improvements above this many %% out of the averages (the paper's outlier rule)",
    )
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument(
        "--attribution",
        action="store_true",
        help="split symmetric − authors' baseline into advantage normalisation, actor-loss scale and "
        "the rest (the arms of benchmark/presets/attribution.sh)",
    )
    parser.add_argument(
        "--reps", type=int, default=2000, help="bootstrap replicates of the robust statistics (default 2000)"
    )
    args = parser.parse_args(argv)
    if not os.path.isdir(args.sweep):
        parser.error(f"{args.sweep!r} is not a directory")
    if args.exclude_above is not None and not math.isfinite(args.exclude_above):
        parser.error(f"--exclude-above must be a finite number (got {args.exclude_above})")
    if args.reps < 100:
        parser.error(f"--reps must be >= 100 (got {args.reps})")
    return args


def main(argv=None):
    args = parse_args(argv)
    out = args.out or os.path.join(args.sweep, "report")
    os.makedirs(out, exist_ok=True)
    runs, unreadable, duplicates = read_sweep(args.sweep, out)
    cells = defaultdict(list)  # (noise, env, method) -> runs
    for r in runs:
        cells[(r["noise"], r["env"], r["method"])].append(r)
    lines = [f"# Report: {args.sweep}", "", f"{len(runs)} runs read, {len(unreadable)} could not be read.", ""]
    rows = {name: [] for name in CSV}
    for noise in sorted({k[0] for k in cells}):
        lines += noise_section(cells, noise, args, out, rows)
    lines += left_out_section(duplicates, unreadable)

    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))
    for name, fields in CSV.items():
        if rows[name] or name != "metrics.csv":
            with open(os.path.join(out, name), "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields)
                writer.writeheader()
                writer.writerows(rows[name])
    print("\n".join(lines))
    written = ", metrics.csv" if rows["metrics.csv"] else ""
    print(f"written to {out}/ (report.md, scores.csv, robust.csv{written}{', PNGs' if not args.no_plots else ''})")
    return 0 if runs else 1


if __name__ == "__main__":
    sys.exit(main())
