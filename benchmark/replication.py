"""The pre-registered analysis of docs/replication.md, from the sweep's committed result files alone.

    python benchmark/replication.py docs/results/replication          # -> report.md, summary.csv, curves.png there

Reads every `*.json` that benchmark/results.py wrote (benchmark/run.sh --results), keeps those whose logged
arguments are the pre-registered setting of their arm (any other is listed with the reason and left out), and
computes on the primary metric (the mean raw return of the last 10 training episodes) and, separately, on the
secondary one (the final deterministic evaluation):

  - per arm: n, mean +- standard error, beside the paper's (table a2c_noise_result, LunarLanderContinuous);
  - DSA2C - DA2C: the difference of means with a 95 % percentile bootstrap interval (10,000 replicates, each arm
    resampled on its own, generator seed 0); Welch's t, its degrees of freedom and two-sided p; P(DSA2C > DA2C)
    (Mann-Whitney, ties one half) with its 95 % bootstrap interval (benchmark/stats.py);
  - the same against DA2C_scaled where that arm has runs;
  - the pre-registered decision (replicated / not replicated / inconclusive), only once both primary arms have all
    30 seeds: before that the page says "interim" and draws none;
  - beside it, labelled as not pre-registered, the same rule on the secondary metric: the score the authors' code
    logs is a deterministic evaluation, so it is the likelier reading of the paper's figures (docs/replication.md,
    "Which score the paper's 'last 10 episodes' most likely is"). The paper's numbers stand beside both tables.
"""

import argparse
import csv
import glob
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import stats  # noqa: E402

SEEDS = 30
STEPS = 2_000_000
PAPER = {"DA2C": (106.0, 20.0), "DSA2C": (179.0, 12.0)}  # mean, s.e. over 30 seeds (the paper's a2c_noise_result)
PAPER_DIFF = PAPER["DSA2C"][0] - PAPER["DA2C"][0]  # 73
# the pre-registered setting of each arm: the logged arguments a result must carry (as the scripts log them)
COMMON = {"env_id": "LunarLanderContinuous-v3", "reward_noise_std": "0.05", "total_timesteps": str(STEPS),
          "optimizer": "torch-rmsprop", "num_envs": "4", "num_steps": "8", "bins": "11", "actions": "discrete",
          "norm_adv": "False"}  # fmt: skip
ARMS = {"DA2C": {"alpha": "1.0", "beta": "0.0"}, "DSA2C": {"alpha": "0.5", "beta": "5.0"},
        "DA2C_scaled": {"alpha": "5.5", "beta": "0.0"}}  # fmt: skip
METRICS = [
    ("last10", "primary: mean raw return of the last 10 training episodes"),
    ("final_eval", "secondary: final deterministic evaluation (10 episodes)"),
]
# the header of the paper's column beside both metrics' tables: the pre-registration compares the primary metric with
# the paper, but the authors' logged score is a deterministic evaluation, the secondary metric (docs/replication.md)
PAPER_COLUMN = "paper (30 seeds; which score it is: see the page)"
REPS = 10_000
COLORS = {"DA2C": "C0", "DSA2C": "C1", "DA2C_scaled": "C2"}  # each arm's, in curves.png


def student_t_sf(t, df):
    """P(T > t) for Student's t with `df` degrees of freedom (df may be fractional): the regularised incomplete beta
    I_x(df/2, 1/2) / 2 at x = df / (df + t^2), by its continued fraction (Numerical Recipes' betacf, Lentz's method)."""
    if not math.isfinite(t):
        return 0.0 if t > 0 else 1.0
    if t == 0:
        return 0.5
    x = df / (df + t * t)
    a, b = df / 2.0, 0.5
    ln_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)

    def cf(a, b, x):
        tiny, c, d = 1e-300, 1.0, 1.0 - (a + b) * x / (a + 1.0)
        d = 1.0 / (d if abs(d) > tiny else tiny)
        h = d
        for m in range(1, 500):
            for num in (
                m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
            ):
                d = 1.0 + num * d
                d = 1.0 / (d if abs(d) > tiny else tiny)
                c = 1.0 + num / c
                c = c if abs(c) > tiny else tiny
                h *= d * c
            if abs(d * c - 1.0) < 1e-15:
                break
        return h

    # I_x(a, b) directly where its continued fraction converges fast, else through 1 - I_{1-x}(b, a)
    if x < (a + 1.0) / (a + b + 2.0):
        ibeta = math.exp(ln_front) * cf(a, b, x) / a
    else:
        ibeta = 1.0 - math.exp(ln_front) * cf(b, a, 1.0 - x) / b
    tail = 0.5 * ibeta  # P(|T| > |t|) / 2
    return tail if t > 0 else 1.0 - tail


def welch(x, y):
    """Welch's unequal-variance t-test of mean(x) - mean(y): (t, Welch-Satterthwaite df, two-sided p)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    if vx + vy == 0:  # two constant samples: no test
        return float("nan"), float("nan"), float("nan")
    t = (x.mean() - y.mean()) / math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    return float(t), float(df), float(min(1.0, 2.0 * student_t_sf(abs(t), df)))


def compare(x, y, reps=REPS, seed=0):
    """The pre-registered statistics of x against y (1-D score arrays)."""
    x, y = np.asarray(x, dtype=np.float64)[:, None], np.asarray(y, dtype=np.float64)[:, None]
    diff = stats.interval(lambda a, b: stats.mean(a) - stats.mean(b), x, y, reps=reps, seed=seed)
    prob = stats.interval(stats.probability_of_improvement, x, y, reps=reps, seed=seed)
    t, df, p = welch(x[:, 0], y[:, 0])
    return {"diff": diff, "welch": (t, df, p), "prob": prob}


def decide(comparison):
    """The pre-registered decision rule on the primary comparison DSA2C - DA2C."""
    _, lo, hi = comparison["diff"]
    p = comparison["welch"][2]
    if lo > 0 and p < 0.05:
        size = "the paper's difference of 73 lies in the interval"
        if not lo <= PAPER_DIFF <= hi:
            size = "an effect of another size: the paper's 73 lies outside the interval"
        return "replicated", f"the interval lies above 0 and Welch's p < 0.05; {size}"
    if hi < PAPER_DIFF:  # the decision rule's rows are read in order: this comes before "inconclusive"
        why = "it does not lie above 0" if lo <= 0 else "it lies above 0 but Welch's p is not below 0.05"
        return "not replicated", f"the interval's upper end is below the paper's 73, and {why}"
    if lo > 0:
        return "inconclusive", "the interval lies above 0 but Welch's p is not below 0.05"
    return "inconclusive", "the interval holds both 0 and the paper's 73"


def check(data):
    """None if the result is the pre-registered setting of its arm, else the reason it is not."""
    arm = data.get("method")
    if arm not in ARMS:
        return f"not a pre-registered arm ({arm})"
    args = data.get("args", {})
    for key, want in {**COMMON, **ARMS[arm]}.items():
        if str(args.get(key)) != want:
            return f"{key} is {args.get(key)!r}, not {want!r}"
    if data.get("last_step", 0) < STEPS - 32:
        return f"unfinished (step {data.get('last_step')})"
    return None


def load(folder, arms=ARMS, check=check):
    """-> ({arm: {seed: result}}, [(file, reason)]): the results in `folder` of each of `arms` that pass `check` (it
    returns None, or the reason a result is left out), one per seed, and the files left out. The default is our arms;
    benchmark/replication_authors.py reads the authors' with their own check."""
    arms, skipped = {arm: {} for arm in arms}, []
    for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            skipped.append((os.path.basename(path), f"unreadable ({e})"))
            continue
        reason = check(data)
        if reason is None and data["seed"] in arms[data["method"]]:
            reason = f"a second result for seed {data['seed']}"
        if reason:
            skipped.append((os.path.basename(path), reason))
        else:
            arms[data["method"]][data["seed"]] = data
    return arms, skipped


def scores(arm_results, metric):
    return np.array([r[metric] for _, r in sorted(arm_results.items()) if r[metric] is not None], dtype=np.float64)


def plot_finals(ax, arms, colors, paper=True):
    """Every run's two final scores per arm (last 10: o, evaluation: s; jittered), each one's mean in black, and with
    `paper` the paper's mean dotted. -> the arms drawn, in order (benchmark/replication_authors.py's panel too)."""
    rng = np.random.default_rng(0)  # the jitter only
    names = [arm for arm, results in arms.items() if results]
    for k, arm in enumerate(names):
        for off, metric, marker in ((-0.17, "last10", "o"), (0.17, "final_eval", "s")):
            v = scores(arms[arm], metric)
            if not len(v):  # no run of this arm has the metric: nothing to draw
                continue
            x = k + off + rng.uniform(-0.07, 0.07, len(v))
            ax.scatter(x, v, s=10, marker=marker, color=colors[arm], alpha=0.6, lw=0)
            ax.hlines(v.mean(), k + off - 0.12, k + off + 0.12, color="k", lw=1.5)
        if paper and arm in PAPER:
            ax.hlines(PAPER[arm][0], k - 0.35, k + 0.35, color=colors[arm], ls=":", lw=1)
    return names


def plot_curves(arms, path):
    """Three panels: the training curve (the primary metric's running mean), the deterministic evaluations (the
    secondary metric's, every 200k steps), and every run's two final scores beside the paper's means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (train, evals, finals) = plt.subplots(1, 3, figsize=(15, 4.2), gridspec_kw={"width_ratios": [3, 3, 2]})
    grid = np.linspace(0, STEPS, 101)
    for arm, results in arms.items():
        if not results:
            continue
        c, label = COLORS[arm], f"{arm} ({len(results)} seeds)"
        m, se = stats.mean_band(grid, [(r["curve"]["step"], r["curve"]["return_last10"]) for r in results.values()])
        train.plot(grid, m, color=c, label=label)
        train.fill_between(grid, m - se, m + se, color=c, alpha=0.25)
        steps = sorted({s for r in results.values() for s in r["eval"]["step"]})
        m, se = stats.mean_band(np.asarray(steps), [(r["eval"]["step"], r["eval"]["return"]) for r in results.values()])
        evals.errorbar(steps, m, yerr=se, color=c, marker="o", ms=3, capsize=2, label=label)
    for ax in (train, evals):
        for arm, (value, _) in PAPER.items():
            ax.axhline(value, ls=":", lw=1, color=COLORS[arm])  # a level at 2M steps, drawn across
        ax.set_xlabel("environment steps")
        ax.legend(fontsize=8)
    train.set_ylabel("raw return")
    train.set_title("training: running mean of the last 10 episodes (primary)", fontsize=9)
    evals.set_title("deterministic evaluation, 10 episodes (secondary)", fontsize=9)
    names = plot_finals(finals, arms, COLORS)
    finals.set_xticks(range(len(names)), names, fontsize=8)
    finals.set_title("each run's final scores: last 10 (o), evaluation (s);\nblack: our means", fontsize=9)
    fig.suptitle("LunarLanderContinuous-v3, N(0, 0.05²) reward noise: mean ± 1 s.e. over seeds (dotted: the paper's "
                 "means at 2M steps)", fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fmt_interval(point, lo, hi, digits=1):
    return f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def metric_section(arms, metric, label, reps):
    """One metric's section: each arm's n and mean ± s.e. beside the paper's, then the pre-registered statistics of
    each pair with two runs or more. -> (markdown lines, summary.csv rows, the comparison DSA2C - DA2C or None)."""
    title = label[0].upper() + label[1:]
    lines = [f"## {title}", "", f"| arm | n | mean ± s.e. (ours) | {PAPER_COLUMN} |", "|---|---|---|---|"]
    rows = []
    for arm, results in arms.items():
        v = scores(results, metric)
        if len(v) == 0:
            continue
        m, se = stats.mean_se(v)
        paper = f"{PAPER[arm][0]:.0f} ± {PAPER[arm][1]:.0f}" if arm in PAPER else "–"
        ours = f"{m:.1f} ± {se:.1f}" if len(v) > 1 else f"{m:.1f}"
        lines.append(f"| {arm} | {len(v)} | {ours} | {paper} |")
        seeds = " ".join(str(s) for s in sorted(results))
        rows.append({"metric": metric, "arm": arm, "n": len(v), "mean": m, "se": se, "seeds": seeds})
    lines.append("")
    table, primary = [], None
    for a, b in [("DSA2C", "DA2C"), ("DA2C_scaled", "DA2C"), ("DSA2C", "DA2C_scaled")]:
        x, y = scores(arms[a], metric), scores(arms[b], metric)
        if len(x) < 2 or len(y) < 2:
            continue
        c = compare(x, y, reps=reps)
        t, df, p = c["welch"]
        diff, prob = fmt_interval(*c["diff"]), fmt_interval(*c["prob"], digits=2)
        table.append(f"| {a} − {b} | {len(x)} / {len(y)} | {diff} | t {t:.2f}, df {df:.1f}, p {p:.3g} | {prob} |")
        if (a, b) == ("DSA2C", "DA2C"):
            primary = c
    if table:
        lines += [
            "| comparison | n | difference of means [95 % bootstrap] | Welch's t-test (two-sided) | P(first > second) [95 % bootstrap] |",
            "|---|---|---|---|---|",
            *table,
            "",
        ]
    return lines, rows, primary


def decision_section(verdicts):
    """The rule's outcome on the primary metric, and beside it, not pre-registered, on the secondary."""
    lines = ["## Decision (pre-registered rule, primary metric, DSA2C − DA2C)", ""]
    if "last10" not in verdicts:
        return lines + ["None yet: not every primary run has a result.", ""]
    lines += ["**{}**: {}.".format(*verdicts["last10"]), ""]
    if "final_eval" in verdicts:
        outcome, why = verdicts["final_eval"]
        lines += [
            "Not pre-registered: the same rule on the secondary metric, the score the authors' code logs "
            f"(see the replication page): **{outcome}**: {why}.",
            "",
        ]
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="the folder of result files (docs/results/replication)")
    parser.add_argument("--out", help="where to write report.md, summary.csv and curves.png (default: the folder)")
    parser.add_argument("--reps", type=int, default=REPS, help="bootstrap replicates (pre-registered: 10000)")
    parser.add_argument("--no-plots", action="store_true", help="skip curves.png")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.folder):
        print(f"replication.py: error: no folder {args.folder}", file=sys.stderr)
        return 2
    out = args.out or args.folder
    os.makedirs(out, exist_ok=True)
    arms, skipped = load(args.folder)
    done = {arm: len(r) for arm, r in arms.items()}
    complete = done["DA2C"] >= SEEDS and done["DSA2C"] >= SEEDS
    lines = [
        "# Replication: DA2C vs DSA2C, LunarLanderContinuous-v3, N(0, 0.05²) reward noise",
        "",
        f"Written by `python benchmark/replication.py {args.folder}` from the committed result files; the "
        "pre-registration is [docs/replication.md](../../replication.md).",
        "",
        "Runs with a result: " + ", ".join(f"{arm} {n} / {SEEDS}" for arm, n in done.items()) + ".",
        "",
    ]
    if not complete:
        lines += [
            "**Interim: no verdict until both primary arms have all 30 seeds.** The numbers below are the runs "
            "done so far; the sweep runs to 30 seeds per arm whatever they say.",
            "",
        ]
    rows, verdicts = [], {}  # verdicts: metric -> the rule's (outcome, reason), once both primary arms are complete
    for metric, label in METRICS:
        metric_lines, metric_rows, primary = metric_section(arms, metric, label, args.reps)
        lines += metric_lines
        rows += metric_rows
        if primary and complete:
            verdicts[metric] = decide(primary)
    lines += decision_section(verdicts)
    if not args.no_plots and any(arms.values()):
        plot_curves(arms, os.path.join(out, "curves.png"))
        lines += ["![learning curves](curves.png)", ""]
    lines += ["## Result files left out", ""] + ([f"- `{name}`: {why}" for name, why in skipped] or ["None."]) + [""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))
    with open(os.path.join(out, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["metric", "arm", "n", "mean", "se", "seeds"])
        w.writeheader()
        w.writerows(rows)
    verdict = verdicts.get("last10")
    print(
        f"replication: {', '.join(f'{a} {n}/{SEEDS}' for a, n in done.items())}; "
        f"decision: {verdict[0] if verdict else 'none yet (interim)'}; wrote {os.path.join(out, 'report.md')}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
