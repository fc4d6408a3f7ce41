"""The pre-registered report of docs/replication.md's "The authors' code on the same cell", from committed files alone.

    python benchmark/replication_authors.py docs/results/replication     # -> authors/report.md, summary.csv, curves.png

Reads our two primary arms (DA2C, DSA2C: `*.json` beside, as benchmark/replication.py keeps them) and the authors'
(`authors/*.json`, written by benchmark/authors_arm.py; a file is kept only if it is their pre-registered command at
2M steps), and answers, with the page's statistics (benchmark/replication.py's `compare`: the difference of means with
a 95 % percentile bootstrap interval, Welch's t-test, P(X > Y)):

  - Q1, does the authors' code show the paper's gap: the page's decision rule on DSA2C_authors - DA2C_authors on their
    primary metric (`final_eval`: the final row of their progress.txt), once both arms have 30 runs (before that the
    report says "interim" and draws none); the same on `last10` beside it, outside the answer;
  - Q2, per arm and per metric, is our level theirs: ours - theirs, with its interval and Welch's p; an interval that
    holds 0 reads "no detectable difference in level", one that excludes 0 "the levels differ".
"""

import argparse
import csv
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import authors_arm  # noqa: E402
import replication  # noqa: E402  (the result files' reader, the statistics and the decision rule)
import stats  # noqa: E402

THEIRS = {"DA2C": "DA2C_authors", "DSA2C": "DSA2C_authors"}
METRICS = [
    ("final_eval", "final deterministic evaluation, 10 episodes (their primary)"),
    ("last10", "mean of the last 10 training episodes (their secondary; our primary)"),
]
COLORS = {"DA2C": "C0", "DSA2C": "C1", "DA2C_authors": "C2", "DSA2C_authors": "C3"}


def check(data):
    """None if the file is the authors' arm as pre-registered, else the reason it is left out."""
    arm = data.get("method")
    if arm not in authors_arm.ARMS:
        return f"not an arm of the authors' code ({arm})"
    alpha, beta = authors_arm.ARMS[arm]
    args = data.get("args", {})
    want = {"algo": "sa2c", "env": authors_arm.ENV_ID, "n_timesteps": str(authors_arm.STEPS), "alpha": str(alpha),
            "beta": str(beta), "noisy_type": "normal", "noisy_value": str(authors_arm.NOISE), "bins": "11",
            "rce_Z": "-1", "normalize_advantage": "False", "eval_episodes": "10"}  # fmt: skip
    for key, value in want.items():
        if str(args.get(key)) != value:
            return f"{key} is {args.get(key)!r}, not {value!r}"
    if data.get("authors", {}).get("commit") != authors_arm.AUTHORS_COMMIT:
        return f"their code at {data.get('authors', {}).get('commit')}, not {authors_arm.AUTHORS_COMMIT[:7]}"
    if data.get("final_eval_step") != authors_arm.STEPS:
        return f"unfinished (final evaluation at step {data.get('final_eval_step')})"
    if int(args.get("seed", -1)) not in authors_arm.SEEDS:
        return f"seed {args.get('seed')} is not one of the paper's 10000-10029"
    return None


def level_reading(diff) -> str:
    _, lo, hi = diff
    if lo <= 0 <= hi:
        return "no detectable difference in level"
    return f"the levels differ: ours is {'higher' if lo > 0 else 'lower'}"


def fmt(c):
    (d, lo, hi), (t, df, p), (pr, plo, phi) = c["diff"], c["welch"], c["prob"]
    return f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]", f"t {t:.2f}, df {df:.1f}, p {p:.3f}", f"{pr:.2f} [{plo:.2f}, {phi:.2f}]"


def sections(ours, theirs, skipped, reps):
    """The report's lines: the runs, the levels, Q1, Q2, the files left out. -> (lines, Q1's comparisons)."""
    arms = {**{a: ours[a] for a in THEIRS}, **theirs}
    full = all(len(theirs[a]) == len(authors_arm.SEEDS) for a in theirs)
    lines = ["# The authors' code on the replicated cell", ""]
    lines += [
        ("**Interim**: " if not full else "") + "DA2C and DSA2C on noisy LunarLanderContinuous, ours (30 seeds "
        "each, `9046c0c`) beside the authors' code (`shashacks/Symmetric_RL` at `9274694`, their "
        "`run_continuous_srl.sh` command, one evaluation at 2M steps), as pre-registered in "
        "[docs/replication.md](../../../replication.md#the-authors-code-on-the-same-cell).",
        "",
    ]
    lines += ["## The runs and their levels", "", "| arm | code | n | " + " | ".join(m for m, _ in METRICS) + " |",
              "|---|---|---|---|---|"]  # fmt: skip
    for arm, results in arms.items():
        cells = []
        for metric, _ in METRICS:
            v = replication.scores(results, metric)
            if len(v) > 1:
                cells.append("{:.1f} ± {:.1f}".format(*stats.mean_se(v)))
            else:
                cells.append(f"{v[0]:.1f}" if len(v) else "-")
        code = "theirs" if arm.endswith("_authors") else "ours"
        lines.append(f"| {arm.removesuffix('_authors')} | {code} | {len(results)} | " + " | ".join(cells) + " |")
    lines += ["", "Mean ± standard error over seeds. The paper (30 seeds): DA2C 106 ± 20, DSA2C 179 ± 12.", ""]
    q1, comparisons = q1_section(theirs, full, reps)
    lines += q1 + q2_section(ours, theirs, full, reps)
    lines += ["", "![curves](curves.png)", "", "## Files left out", ""]
    lines += [f"- `{name}`: {why}" for name, why in skipped] or ["None."]
    return lines + [""], comparisons


def q1_section(theirs, full, reps):
    """DSA2C_authors - DA2C_authors on both metrics, and once both arms are full the rule's answer on their primary
    metric. -> (lines, {metric: comparison})."""
    lines = ["## Q1: does the authors' code show the paper's gap (DSA2C − DA2C = +73)?", ""]
    lines += ["| metric | DSA2C − DA2C [95 % CI] | Welch | P(DSA2C > DA2C) [95 % CI] |", "|---|---|---|---|"]
    comparisons = {}
    for metric, label in METRICS:
        x, y = (replication.scores(theirs[a], metric) for a in ("DSA2C_authors", "DA2C_authors"))
        if len(x) > 1 and len(y) > 1:
            comparisons[metric] = replication.compare(x, y, reps=reps)
            lines.append(f"| {label} | " + " | ".join(fmt(comparisons[metric])) + " |")
    lines.append("")
    if not full:
        n = {a: len(r) for a, r in theirs.items()}
        lines += [
            f"No answer yet: the rule is applied once both arms have 30 runs (now {n['DA2C_authors']} and "
            f"{n['DSA2C_authors']}). The numbers above are interim, and nothing is concluded from them.",
            "",
        ]
    elif "final_eval" in comparisons:
        outcome, why = replication.decide(comparisons["final_eval"])
        reading = {"replicated": "their code shows the gap", "not replicated": "their code does not show a gap as "
                   "large as the paper's", "inconclusive": "inconclusive"}[outcome]  # fmt: skip
        lines += [
            f"**Answer (pre-registered, on their primary metric): {reading}** (the rule's outcome: {outcome}; {why}).",
            "",
        ]
        if "last10" in comparisons:
            outcome2, _ = replication.decide(comparisons["last10"])
            lines += [f"The same rule on the last 10 training episodes, outside the answer: {outcome2}.", ""]
    return lines, comparisons


def q2_section(ours, theirs, full, reps):
    """Per arm and metric, ours - theirs, read as a difference in level once both arms are full."""
    lines = ["## Q2: per arm, is our level the authors' level? (ours − theirs)", ""]
    lines += ["| arm | metric | ours − theirs [95 % CI] | Welch | reading |", "|---|---|---|---|---|"]
    for ours_arm, their_arm in THEIRS.items():
        for metric, label in METRICS:
            x, y = replication.scores(ours[ours_arm], metric), replication.scores(theirs[their_arm], metric)
            if len(x) > 1 and len(y) > 1:
                c = replication.compare(x, y, reps=reps)
                diff, welch, _ = fmt(c)
                reading = level_reading(c["diff"]) if full else "interim: none before 30 runs each"
                lines.append(f"| {ours_arm} | {label} | {diff} | {welch} | {reading} |")
    return lines


def plot(arms, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (train, finals) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    grid = np.linspace(0, replication.STEPS, 101)
    for arm, results in arms.items():
        if not results:
            continue
        m, se = stats.mean_band(grid, [(r["curve"]["step"], r["curve"]["return_last10"]) for r in results.values()])
        ls = "--" if arm.endswith("_authors") else "-"
        train.plot(grid, m, color=COLORS[arm], ls=ls, label=f"{arm} ({len(results)} seeds)")
        train.fill_between(grid, m - se, m + se, color=COLORS[arm], alpha=0.2)
    train.set(xlabel="environment steps", ylabel="raw return", title="training: running mean of the last 10 episodes")
    train.legend(fontsize=8)
    names = replication.plot_finals(finals, arms, COLORS, paper=False)
    finals.set_xticks(range(len(names)), [n.replace("_authors", "\n(theirs)") for n in names], fontsize=8)
    finals.set_title("each run's final scores: last 10 (o), evaluation (s); black: means", fontsize=9)
    fig.suptitle("LunarLanderContinuous, N(0, 0.05²) reward noise: ours (v3, solid) and the authors' code (v2, dashed)",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", help="docs/results/replication: our arms' result files, and the authors' in authors/")
    p.add_argument("--reps", type=int, default=replication.REPS, help="bootstrap replicates (default: %(default)s)")
    p.add_argument("--no-plots", action="store_true", help="write the report and summary only")
    a = p.parse_args(argv)
    theirs_dir = os.path.join(a.folder, "authors")
    if not os.path.isdir(theirs_dir):
        p.error(f"{a.folder!r} has no authors/ folder: pass the folder that holds both arms' result files")
    ours, _ = replication.load(a.folder)
    theirs, skipped = replication.load(theirs_dir, authors_arm.ARMS, check)
    lines, _ = sections(ours, theirs, skipped, a.reps)
    with open(os.path.join(theirs_dir, "report.md"), "w") as f:
        f.write("\n".join(lines))
    arms = {**{k: ours[k] for k in THEIRS}, **theirs}
    with open(os.path.join(theirs_dir, "summary.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["arm", "code", "seed", "final_eval", "last10"])
        for arm, results in arms.items():
            for seed, r in sorted(results.items()):
                w.writerow([arm.removesuffix("_authors"), "theirs" if arm.endswith("_authors") else "ours", seed,
                            r["final_eval"], r["last10"]])  # fmt: skip
    if not a.no_plots:
        plot(arms, os.path.join(theirs_dir, "curves.png"))
    print(f"report: {os.path.join(theirs_dir, 'report.md')} ({sum(map(len, theirs.values()))} of the authors' runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
