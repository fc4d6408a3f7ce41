"""A replication cell's pre-registered report, from its spec and its committed result files alone.

    python benchmark/replication.py docs/results/replication        # the A2C cell (docs/replication.md)
    python benchmark/replication.py docs/results/replication_ppo    # the SPPO cell (docs/replication_ppo.md)

A cell is data: FOLDER/cell.toml restates its page's pre-registration for this program (the arms and the logged
arguments a result must carry, the paper's numbers, the metrics, the first of them primary, the comparisons, the pair
whose gain is under test, and the questions beyond it), and FOLDER holds the result files benchmark/results.py wrote
(benchmark/run.sh --results). The program is the same for every cell. It keeps the results whose logged arguments are
their arm's setting (any other is listed with the reason and left out) and writes FOLDER/report.md, summary.csv and
curves.png:

  - per metric, per arm: n, mean +- standard error, beside the paper's; for each registered pair the difference of
    means with a 95 % percentile bootstrap interval (10,000 replicates, each arm resampled on its own, generator
    seed 0), Welch's t, its degrees of freedom and two-sided p, and P(X > Y) (Mann-Whitney, ties one half) with its
    95 % bootstrap interval (benchmark/stats.py);
  - the pre-registered decision (replicated / not replicated / inconclusive) on the primary metric's gain against the
    paper's, only once the arms the spec names `complete` have every seed: before that the page says "interim";
  - where the spec has them: the same rule on the secondary metric, labelled as not pre-registered (`secondary`); Q2,
    two arms told apart or not, with the paired difference over seeds where they start as one run (`[q2]`); Q3, each
    arm's level against the paper's mean +- s.e. (`[q3]`).

Where the spec has an `[authors]` table and FOLDER an authors/ folder (benchmark/authors_arm.py's result files), it also
writes the authors' code's report in FOLDER/authors/: their gap under the same rule on their primary metric (Q1), and
per arm whether our level is theirs (Q2).
"""

import argparse
import csv
import glob
import json
import math
import os
import sys
import tomllib
from dataclasses import dataclass, field

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import stats  # noqa: E402

REPS = 10_000  # bootstrap replicates, as both pages register


# ------------------------------------------------------------------------------------------------------------------
# The cell: its spec, read and checked
# ------------------------------------------------------------------------------------------------------------------
@dataclass
class Arms:
    """A code's arms: each one's logged arguments (beyond `setting`), the paper's (mean, s.e.) where it has one, and
    its colour in the figures."""

    setting: dict
    args: dict
    paper: dict = field(default_factory=dict)
    colors: dict = field(default_factory=dict)


@dataclass
class Cell:
    """A cell as its spec gives it (cell.toml's keys, `arms` gathered into an Arms), and the folder it sits in."""

    folder: str
    title: str
    page: str
    seeds: int  # how many: seed_range's
    steps: int
    finished_at: int
    complete: list
    interim: str
    paper_column: str
    figure_title: str
    comparisons: list
    arms: Arms
    metrics: list  # [(key, label)], the primary first
    pair: tuple  # the decision's (X, Y): X - Y against the paper's
    gain: float  # the paper's X - Y
    seed_range: tuple = (1, 30)  # the registered seeds, first and last
    commit: str | None = None  # the code under the sweep: a result must record it (a prefix), clean
    diverged: dict = field(default_factory=dict)  # arm -> seeds the non-finite guard stopped: no score, not replaced
    secondary: str | None = None
    q2: dict | None = None
    q3: dict | None = None
    authors: dict | None = None


class SpecError(ValueError):
    pass


def read_cell(folder) -> Cell:
    """FOLDER/cell.toml -> a Cell; SpecError in one line if it is missing or names what it does not define."""
    path = os.path.join(folder, "cell.toml")
    try:
        with open(path, "rb") as f:
            spec = tomllib.load(f)
    except FileNotFoundError:
        raise SpecError(
            f"{folder} has no cell.toml: the cell's spec (see docs/results/replication/cell.toml)"
        ) from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: {e}") from None
    try:
        arms = spec["arms"]
        x, y = spec["decision"]["pair"]
        cell = Cell(
            folder=folder,
            title=spec["title"],
            page=spec["page"],
            seeds=int(spec["seed_range"][1]) - int(spec["seed_range"][0]) + 1,
            steps=int(spec["steps"]),
            finished_at=int(spec["finished_at"]),
            complete=list(spec["complete"]),
            interim=spec["interim"],
            paper_column=spec["paper_column"],
            figure_title=spec["figure_title"],
            comparisons=[tuple(p) for p in spec["comparisons"]],
            arms=Arms(
                setting=spec["setting"],
                args={a: v["args"] for a, v in arms.items()},
                paper={a: tuple(v["paper"]) for a, v in arms.items() if "paper" in v},
                colors={a: v["color"] for a, v in arms.items()},
            ),
            metrics=[(m["key"], m["label"]) for m in spec["metrics"]],
            pair=(x, y),
            gain=float(arms[x]["paper"][0] - arms[y]["paper"][0]),
            seed_range=tuple(spec["seed_range"]),
            commit=spec.get("commit"),
            diverged={a: list(v) for a, v in spec.get("diverged", {}).items()},
            secondary=spec["decision"].get("secondary"),
            q2=spec.get("q2"),
            q3=spec.get("q3"),
            authors=spec.get("authors"),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise SpecError(f"{path}: missing or malformed {e}") from None
    named = set(cell.complete) | {a for p in cell.comparisons for a in p} | set(cell.pair)
    named |= set((cell.q2 or {}).get("pair", [])) | set((cell.q3 or {}).get("arms", []))
    named |= set(cell.diverged) | {v["ours"] for v in (cell.authors or {}).get("arms", {}).values()}
    unknown = sorted(named - set(cell.arms.args))
    if unknown:
        raise SpecError(f"{path}: names arms it does not define: {', '.join(unknown)}")
    unpublished = [a for a in (cell.q3 or {}).get("arms", []) if a not in cell.arms.paper]
    if unpublished:
        raise SpecError(f"{path}: [q3] compares arms with no paper numbers: {', '.join(unpublished)}")
    if sorted(k for k, _ in cell.metrics) != ["final_eval", "last10"]:  # what results.py writes, and the figures draw
        raise SpecError(f"{path}: metrics must be final_eval and last10 (in the order primary, secondary)")
    if any(len(p) != 2 for p in cell.arms.paper.values()) or len(cell.seed_range) != 2:
        raise SpecError(f"{path}: an arm's paper is [mean, standard error], seed_range is [first, last]")
    settings = [cell.arms.setting, *cell.arms.args.values(), *((cell.authors or {}).get("setting") or {},)]
    if any(not isinstance(v, str) for d in settings for v in d.values()):
        raise SpecError(f"{path}: logged arguments are strings, as the result files hold them")
    return cell


def authors_arms(cell) -> Arms:
    """The authors' arms of the cell's `[authors]` table, in the same form as ours."""
    a = cell.authors
    return Arms(
        setting=a["setting"],
        args={arm: v["args"] for arm, v in a["arms"].items()},
        colors={arm: v["color"] for arm, v in a["arms"].items()},
    )


# ------------------------------------------------------------------------------------------------------------------
# The statistics (docs/replication.md#tests) and the decision rule
# ------------------------------------------------------------------------------------------------------------------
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


def decide(comparison, gain):
    """The pre-registered decision rule on the primary comparison X - Y, against the paper's difference `gain`."""
    _, lo, hi = comparison["diff"]
    p = comparison["welch"][2]
    paper = f"the paper's {gain:g}"
    if lo > 0 and p < 0.05:
        size = f"{paper} lies in the interval"
        if not lo <= gain <= hi:
            size = f"an effect of another size: {paper} lies outside the interval"
        return "replicated", f"the interval lies above 0 and Welch's p < 0.05; {size}"
    if hi < gain:  # the decision rule's rows are read in order: this comes before "inconclusive"
        why = "it does not lie above 0" if lo <= 0 else "it lies above 0 but Welch's p is not below 0.05"
        return "not replicated", f"the interval's upper end is below {paper}, and {why}"
    if lo > 0:
        return "inconclusive", "the interval lies above 0 but Welch's p is not below 0.05"
    return "inconclusive", f"the interval holds both 0 and {paper}"


def paired(x, y, reps=REPS, seed=0):
    """Scores of two arms keyed by seed, on the seeds both have: the mean of x_k - y_k with its 95 % percentile
    bootstrap interval over seeds, and the number of seeds whose two scores are equal. -> ((mean, lo, hi), equal, n)."""
    common = sorted(set(x) & set(y))
    d = np.array([x[k] - y[k] for k in common], dtype=np.float64)[:, None]
    return stats.interval(stats.mean, d, reps=reps, seed=seed), int((d == 0).sum()), len(common)


def against_paper(values, paper):
    """Ours (1-D scores) against the paper's (mean, s.e.): the difference with its normal-approximation 95 % interval
    (m - p) +- 1.96 sqrt(s^2 + s_p^2), and the two-sided p of z = (m - p) / sqrt(s^2 + s_p^2)."""
    m, s = stats.mean_se(values)
    se = math.hypot(s, paper[1])
    z = (m - paper[0]) / se
    return (m - paper[0], m - paper[0] - 1.96 * se, m - paper[0] + 1.96 * se), z, math.erfc(abs(z) / math.sqrt(2))


def level_reading(diff) -> str:
    _, lo, hi = diff
    if lo <= 0 <= hi:
        return "no detectable difference in level"
    return f"the levels differ: ours is {'higher' if lo > 0 else 'lower'}"


# ------------------------------------------------------------------------------------------------------------------
# The result files
# ------------------------------------------------------------------------------------------------------------------
def differs(args, want):
    """The first logged argument that is not the registered one, as the reason a result is left out; else None."""
    for key, value in want.items():
        if str(args.get(key)) != value:
            return f"{key} is {args.get(key)!r}, not {value!r}"
    return None


def seed_of(data):
    try:
        return int(data.get("seed"))
    except (TypeError, ValueError):
        return None


def check(data, cell):
    """None if the result is the pre-registered setting of its arm, else the reason it is not."""
    arm = data.get("method")
    if arm not in cell.arms.args:
        return f"not a pre-registered arm ({arm})"
    reason = differs(data.get("args", {}), {**cell.arms.setting, **cell.arms.args[arm]})
    if reason:
        return reason
    first, last = cell.seed_range
    if seed_of(data) is None or not first <= seed_of(data) <= last:
        return f"seed {data.get('seed')} is not one of the registered {first}-{last}"
    code = data.get("code") or {}
    if cell.commit and (not str(code.get("commit", "")).startswith(cell.commit) or code.get("dirty") is not False):
        return f"code {str(code.get('commit'))[:7]} (dirty: {code.get('dirty')}), not the sweep's {cell.commit}"
    if (data.get("last_step") or 0) < cell.finished_at:
        return f"unfinished (step {data.get('last_step')})"
    return None


def check_authors(data, cell):
    """None if the file is the authors' arm as pre-registered (their command at the commit, finished), else why not."""
    spec, theirs = cell.authors, authors_arms(cell)
    arm = data.get("method")
    if arm not in theirs.args:
        return f"not an arm of the authors' code ({arm})"
    args = data.get("args", {})
    reason = differs(args, {**theirs.setting, **theirs.args[arm]})
    if reason:
        return reason
    if data.get("authors", {}).get("commit") != spec["commit"]:
        return f"their code at {data.get('authors', {}).get('commit')}, not {spec['commit'][:7]}"
    if data.get("final_eval_step") != spec["final_eval_step"]:
        return f"unfinished (final evaluation at step {data.get('final_eval_step')})"
    first, last = spec["seeds"]
    if seed_of(args) is None or not first <= seed_of(args) <= last:
        return f"seed {args.get('seed')} is not one of the paper's {first}-{last}"
    return None


def load(folder, arms, check):
    """-> ({arm: {seed: result}}, [(file, reason)]): the results in `folder` of each of `arms` that pass `check` (it
    returns None, or the reason a result is left out), one per seed, and the files left out."""
    kept, skipped = {arm: {} for arm in arms}, []
    for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
        try:
            with open(path) as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            skipped.append((os.path.basename(path), f"unreadable ({e})"))
            continue
        reason = check(data) if isinstance(data, dict) else "not a result file (no fields)"
        if reason is None and data["seed"] in kept[data["method"]]:
            reason = f"a second result for seed {data['seed']}"
        if reason:
            skipped.append((os.path.basename(path), reason))
        else:
            kept[data["method"]][data["seed"]] = data
    return kept, skipped


def load_ours(cell):
    return load(cell.folder, cell.arms.args, lambda data: check(data, cell))


def scores(arm_results, metric):
    return np.array([r[metric] for _, r in sorted(arm_results.items()) if r[metric] is not None], dtype=np.float64)


def by_seed(arm_results, metric):
    return {k: float(r[metric]) for k, r in arm_results.items() if r[metric] is not None}


# ------------------------------------------------------------------------------------------------------------------
# The figures
# ------------------------------------------------------------------------------------------------------------------
def plot_finals(ax, arms, colors, paper=None):
    """Every run's two final scores per arm (last 10: o, evaluation: s; jittered), each one's mean in black, and the
    `paper`'s mean dotted where it has the arm. -> the arms drawn, in order."""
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
        if paper and arm in paper:
            ax.hlines(paper[arm][0], k - 0.35, k + 0.35, color=colors[arm], ls=":", lw=1)
    return names


def plot_curves(cell, arms, path):
    """Three panels: the training curve (the running mean of the last 10 episodes), the deterministic evaluations
    (every 200k steps), and every run's two final scores beside the paper's means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    role = {key: label.partition(":")[0] for key, label in cell.metrics}  # "primary" / "secondary"
    fig, (train, evals, finals) = plt.subplots(1, 3, figsize=(15, 4.2), gridspec_kw={"width_ratios": [3, 3, 2]})
    grid = np.linspace(0, cell.steps, 101)
    for arm, results in arms.items():
        if not results:
            continue
        c, label = cell.arms.colors[arm], f"{arm} ({len(results)} seeds)"
        m, se = stats.mean_band(grid, [(r["curve"]["step"], r["curve"]["return_last10"]) for r in results.values()])
        train.plot(grid, m, color=c, label=label)
        train.fill_between(grid, m - se, m + se, color=c, alpha=0.25)
        steps = sorted({s for r in results.values() for s in r["eval"]["step"]})
        m, se = stats.mean_band(np.asarray(steps), [(r["eval"]["step"], r["eval"]["return"]) for r in results.values()])
        evals.errorbar(steps, m, yerr=se, color=c, marker="o", ms=3, capsize=2, label=label)
    for ax in (train, evals):
        for arm, (value, _) in cell.arms.paper.items():
            ax.axhline(value, ls=":", lw=1, color=cell.arms.colors[arm])  # a level at 2M steps, drawn across
        ax.set_xlabel("environment steps")
        ax.legend(fontsize=8)
    train.set_ylabel("raw return")
    train.set_title(f"training: running mean of the last 10 episodes ({role['last10']})", fontsize=9)
    evals.set_title(f"deterministic evaluation, 10 episodes ({role['final_eval']})", fontsize=9)
    names = plot_finals(finals, arms, cell.arms.colors, cell.arms.paper)
    finals.set_xticks(range(len(names)), names, fontsize=8)
    finals.set_title("each run's final scores: last 10 (o), evaluation (s);\nblack: our means", fontsize=9)
    fig.suptitle(cell.figure_title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_authors(cell, arms, path):
    """The training curves of ours and theirs (dashed), and every run's two final scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {**cell.arms.colors, **authors_arms(cell).colors}
    fig, (train, finals) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    grid = np.linspace(0, cell.steps, 101)
    for arm, results in arms.items():
        if not results:
            continue
        m, se = stats.mean_band(grid, [(r["curve"]["step"], r["curve"]["return_last10"]) for r in results.values()])
        ls = "--" if arm in cell.authors["arms"] else "-"
        train.plot(grid, m, color=colors[arm], ls=ls, label=f"{arm} ({len(results)} seeds)")
        train.fill_between(grid, m - se, m + se, color=colors[arm], alpha=0.2)
    train.set(xlabel="environment steps", ylabel="raw return", title="training: running mean of the last 10 episodes")
    train.legend(fontsize=8)
    names = plot_finals(finals, arms, colors)
    finals.set_xticks(range(len(names)), [n.replace("_authors", "\n(theirs)") for n in names], fontsize=8)
    finals.set_title("each run's final scores: last 10 (o), evaluation (s); black: means", fontsize=9)
    fig.suptitle(cell.authors["figure_title"], fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------------------
# Our arms' report
# ------------------------------------------------------------------------------------------------------------------
def paper_text(paper):
    """The paper's (mean, s.e.) as it prints them: 106 ± 20, 57 ± 3.6."""
    return f"{paper[0]:g} ± {paper[1]:g}"


def fmt_interval(point, lo, hi, digits=1):
    return f"{point:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def metric_section(cell, arms, metric, label, reps):
    """One metric's section: each arm's n and mean ± s.e. beside the paper's, then the pre-registered statistics of
    each pair with two runs or more. -> (markdown lines, summary.csv rows, the decision pair's comparison or None)."""
    title = label[0].upper() + label[1:]
    lines = [f"## {title}", "", f"| arm | n | mean ± s.e. (ours) | {cell.paper_column} |", "|---|---|---|---|"]
    rows = []
    for arm, results in arms.items():
        v = scores(results, metric)
        if len(v) == 0:
            continue
        m, se = stats.mean_se(v)
        paper = paper_text(cell.arms.paper[arm]) if arm in cell.arms.paper else "–"
        ours = f"{m:.1f} ± {se:.1f}" if len(v) > 1 else f"{m:.1f}"
        lines.append(f"| {arm} | {len(v)} | {ours} | {paper} |")
        seeds = " ".join(str(s) for s in sorted(results))
        rows.append({"metric": metric, "arm": arm, "n": len(v), "mean": m, "se": se, "seeds": seeds})
    lines.append("")
    table, primary = [], None
    for a, b in cell.comparisons:
        x, y = scores(arms[a], metric), scores(arms[b], metric)
        if len(x) < 2 or len(y) < 2:
            continue
        c = compare(x, y, reps=reps)
        t, df, p = c["welch"]
        diff, prob = fmt_interval(*c["diff"]), fmt_interval(*c["prob"], digits=2)
        table.append(f"| {a} − {b} | {len(x)} / {len(y)} | {diff} | t {t:.2f}, df {df:.1f}, p {p:.3g} | {prob} |")
        if (a, b) == cell.pair:
            primary = c
    if table:
        lines += [
            "| comparison | n | difference of means [95 % bootstrap] | Welch's t-test (two-sided) | P(first > second) [95 % bootstrap] |",
            "|---|---|---|---|---|",
            *table,
            "",
        ]
    return lines, rows, primary


def decision_section(cell, verdicts):
    """The rule's outcome on the primary metric, and beside it, where the spec asks, on the secondary."""
    (primary, _), (secondary, _) = cell.metrics[0], cell.metrics[1]
    lines = [f"## Decision (pre-registered rule, primary metric, {cell.pair[0]} − {cell.pair[1]})", ""]
    if primary not in verdicts:
        return lines + [
            f"None yet: the rule is applied once {' and '.join(cell.complete)} have all {cell.seeds} seeds.",
            "",
        ]
    lines += ["**{}**: {}.".format(*verdicts[primary]), ""]
    if cell.secondary and secondary in verdicts:
        outcome, why = verdicts[secondary]
        lines += [f"{cell.secondary}: **{outcome}**: {why}.", ""]
    return lines


def q2_section(cell, arms, complete, reps):
    """Q2: are two arms distinguishable? The difference of means on each metric with its statistics, the paired
    difference over seeds where the spec says they start as one run, and on the primary metric, once every arm is
    complete, the reading the page registers."""
    a, b = cell.q2["pair"]
    lines = [f"## Q2: is {a} distinguishable from {b}?", ""]
    head = f"| metric | n | {a} − {b} [95 % bootstrap] | Welch's t-test (two-sided) |"
    rule = "|---|---|---|---|"
    if cell.q2.get("paired"):
        head += " paired by seed: mean difference [95 % bootstrap over seeds] | seeds with equal scores |"
        rule += "---|---|"
    table, reading = [head, rule], None
    for k, (metric, label) in enumerate(cell.metrics):
        x, y = scores(arms[a], metric), scores(arms[b], metric)
        if len(x) < 2 or len(y) < 2:
            continue
        c = compare(x, y, reps=reps)
        t, df, p = c["welch"]
        row = f"| {label} | {len(x)} / {len(y)} | {fmt_interval(*c['diff'])} | t {t:.2f}, df {df:.1f}, p {p:.3g} |"
        if cell.q2.get("paired"):
            x_k, y_k = by_seed(arms[a], metric), by_seed(arms[b], metric)
            if set(x_k) & set(y_k):
                diff, equal, n = paired(x_k, y_k, reps=reps)
                row += f" {fmt_interval(*diff, digits=2)} ({n} seeds) | {equal} of {n} |"
            else:
                row += " – (no seed has both) | – |"
        table.append(row)
        if k == 0:
            reading = c["diff"]
    lines += (table if len(table) > 2 else ["No metric has two runs of each arm yet."]) + [""]
    if not complete or reading is None:
        return lines + ["No answer yet: Q2 is read once every arm has all its seeds.", ""]
    _, lo, hi = reading
    if lo <= 0 <= hi:
        answer = "**not distinguishable** (the interval holds 0), as the identity predicts"
        if -cell.gain < lo and hi < cell.gain:
            answer += (
                f"; the interval lies inside (−{cell.gain:g}, +{cell.gain:g}), so any difference between the two arms "
                "is smaller than the gain under test"
            )
    else:
        answer = (
            f"**distinguishable**: {a} − {b} = {fmt_interval(*reading)}, {a} {'higher' if lo > 0 else 'lower'}; "
            "the identity does not predict this"
        )
    return lines + [f"Answer (pre-registered, primary metric): {answer}.", ""]


def q3_section(cell, arms, complete):
    """Q3: each named arm's level against the paper's mean ± s.e., on each metric; read on the primary one once
    every arm is complete."""
    lines = ["## Q3: are our levels the paper's? (ours − the paper's mean)", ""]
    lines += ["| arm | metric | ours | the paper | ours − paper [95 %, normal approximation] | z, two-sided p | reading |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for arm in cell.q3["arms"]:
        paper = cell.arms.paper[arm]
        for k, (metric, label) in enumerate(cell.metrics):
            v = scores(arms[arm], metric)
            if len(v) < 2:
                continue
            diff, z, p = against_paper(v, paper)
            reading = (
                level_reading(diff) if complete and k == 0 else ("interim" if k == 0 else "beside, answers nothing")
            )
            ours = "{:.1f} ± {:.1f}".format(*stats.mean_se(v))
            lines.append(f"| {arm} | {label} | {ours} | {paper_text(paper)} | "
                         f"{fmt_interval(*diff)} | z {z:.2f}, p {p:.3g} | {reading} |")  # fmt: skip
    return lines + [""]


def page_link(cell):
    """The page, linked from the report: a cell's folder is docs/results/<cell>/, the page's path is the repository's."""
    return os.path.relpath(cell.page, os.path.join("docs", "results", "cell"))


def our_report(cell, shown, reps, plots):
    """report.md and summary.csv (and curves.png) of our arms. -> the line printed."""
    arms, skipped = load_ours(cell)
    done = {arm: len(r) for arm, r in arms.items()}
    lost = {arm: len(cell.diverged.get(arm, [])) for arm in arms}  # a diverged run is not replaced: it counts as run
    complete = all(done[arm] + lost[arm] >= cell.seeds for arm in cell.complete)
    runs = [f"{arm} {n} / {cell.seeds}" + (f" (and {lost[arm]} diverged: no score)" if lost[arm] else "")
            for arm, n in done.items()]  # fmt: skip
    lines = [
        f"# {cell.title}",
        "",
        f"Written by `python benchmark/replication.py {shown}` from the committed result files; the "
        f"pre-registration is [{cell.page}]({page_link(cell)}).",
        "",
        "Runs with a result: " + ", ".join(runs) + ".",
        "",
    ]
    if not complete:
        lines += [cell.interim, ""]
    rows, verdicts = [], {}  # verdicts: metric -> the rule's (outcome, reason), once the arms are complete
    for metric, label in cell.metrics:
        metric_lines, metric_rows, primary = metric_section(cell, arms, metric, label, reps)
        lines += metric_lines
        rows += metric_rows
        if primary and complete:
            verdicts[metric] = decide(primary, cell.gain)
    lines += decision_section(cell, verdicts)
    if cell.q2:
        lines += q2_section(cell, arms, complete, reps)
    if cell.q3:
        lines += q3_section(cell, arms, complete)
    if plots and any(arms.values()):
        plot_curves(cell, arms, os.path.join(cell.folder, "curves.png"))
        lines += ["![learning curves](curves.png)", ""]
    left_out = [f"- {arm} seed {k}: diverged (stopped by the non-finite guard): no score, not replaced"
                for arm, seeds in cell.diverged.items() for k in seeds]  # fmt: skip
    left_out += [f"- `{name}`: {why}" for name, why in skipped]
    lines += ["## Result files left out", ""] + (left_out or ["None."]) + [""]
    with open(os.path.join(cell.folder, "report.md"), "w") as f:
        f.write("\n".join(lines))
    with open(os.path.join(cell.folder, "summary.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["metric", "arm", "n", "mean", "se", "seeds"])
        w.writeheader()
        w.writerows(rows)
    verdict = verdicts.get(cell.metrics[0][0])
    return (
        f"replication: {', '.join(f'{a} {n}/{cell.seeds}' for a, n in done.items())}; "
        f"decision: {verdict[0] if verdict else 'none yet (interim)'}; wrote {os.path.join(cell.folder, 'report.md')}"
    )


# ------------------------------------------------------------------------------------------------------------------
# The authors' arms' report
# ------------------------------------------------------------------------------------------------------------------
def fmt(c):
    """The authors' report's cells: signed differences, p to 3 decimals (its committed A2C report's format)."""
    (d, lo, hi), (t, df, p), (pr, plo, phi) = c["diff"], c["welch"], c["prob"]
    return f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]", f"t {t:.2f}, df {df:.1f}, p {p:.3f}", f"{pr:.2f} [{plo:.2f}, {phi:.2f}]"


def authors_sections(cell, ours, theirs, skipped, reps):
    """The authors' report's lines: the runs, the levels, Q1, Q2, the files left out."""
    spec = cell.authors
    ours_of = {arm: v["ours"] for arm, v in spec["arms"].items()}  # their arm -> our arm
    metrics = [(m["key"], m["label"]) for m in spec["metrics"]]
    arms = {**{ours_of[a]: ours[ours_of[a]] for a in spec["arms"]}, **theirs}
    full = all(len(r) == spec["seeds"][1] - spec["seeds"][0] + 1 for r in theirs.values())
    lines = [f"# {spec['title']}", "", ("**Interim**: " if not full else "") + spec["intro"], ""]
    lines += ["## The runs and their levels", "", "| arm | code | n | " + " | ".join(m for m, _ in metrics) + " |",
              "|---|---|---|---|---|"]  # fmt: skip
    for arm, results in arms.items():
        cells = []
        for metric, _ in metrics:
            v = scores(results, metric)
            if len(v) > 1:
                cells.append("{:.1f} ± {:.1f}".format(*stats.mean_se(v)))
            else:
                cells.append(f"{v[0]:.1f}" if len(v) else "-")
        code, name = ("theirs", ours_of[arm]) if arm in ours_of else ("ours", arm)
        lines.append(f"| {name} | {code} | {len(results)} | " + " | ".join(cells) + " |")
    paper = ", ".join(f"{arm} {paper_text(p)}" for arm, p in cell.arms.paper.items())
    lines += ["", f"Mean ± standard error over seeds. The paper ({cell.seeds} seeds): {paper}.", ""]
    lines += authors_q1(cell, theirs, metrics, full, reps) + authors_q2(cell, ours, theirs, metrics, full, reps)
    lines += ["", "![curves](curves.png)", "", "## Files left out", ""]
    lines += [f"- `{name}`: {why}" for name, why in skipped] or ["None."]
    return lines + [""]


def authors_q1(cell, theirs, metrics, full, reps):
    """Their X - Y on both metrics, and once both arms are full the rule's answer on their primary metric."""
    a, b = cell.pair
    theirs_of = {v["ours"]: arm for arm, v in cell.authors["arms"].items()}  # our arm -> their arm
    lines = [f"## Q1: does the authors' code show the paper's gap ({a} − {b} = +{cell.gain:g})?", ""]
    lines += [f"| metric | {a} − {b} [95 % CI] | Welch | P({a} > {b}) [95 % CI] |", "|---|---|---|---|"]
    comparisons = {}
    for metric, label in metrics:
        x, y = scores(theirs[theirs_of[a]], metric), scores(theirs[theirs_of[b]], metric)
        if len(x) > 1 and len(y) > 1:
            comparisons[metric] = compare(x, y, reps=reps)
            lines.append(f"| {label} | " + " | ".join(fmt(comparisons[metric])) + " |")
    lines.append("")
    primary, secondary = metrics[0][0], metrics[1][0]
    if not full:
        n = " and ".join(str(len(r)) for r in theirs.values())
        lines += [
            f"No answer yet: the rule is applied once both arms have {cell.seeds} runs (now {n}). The numbers above "
            "are interim, and nothing is concluded from them.",
            "",
        ]
    elif primary in comparisons:
        outcome, why = decide(comparisons[primary], cell.gain)
        reading = {"replicated": "their code shows the gap", "not replicated": "their code does not show a gap as "
                   "large as the paper's", "inconclusive": "inconclusive"}[outcome]  # fmt: skip
        lines += [
            f"**Answer (pre-registered, on their primary metric): {reading}** (the rule's outcome: {outcome}; {why}).",
            "",
        ]
        if secondary in comparisons:
            outcome2, _ = decide(comparisons[secondary], cell.gain)
            lines += [f"The same rule on the last 10 training episodes, outside the answer: {outcome2}.", ""]
    return lines


def authors_q2(cell, ours, theirs, metrics, full, reps):
    """Per arm and metric, ours - theirs, read as a difference in level once both arms are full."""
    lines = ["## Q2: per arm, is our level the authors' level? (ours − theirs)", ""]
    lines += ["| arm | metric | ours − theirs [95 % CI] | Welch | reading |", "|---|---|---|---|---|"]
    for their_arm, spec in cell.authors["arms"].items():
        for metric, label in metrics:
            x, y = scores(ours[spec["ours"]], metric), scores(theirs[their_arm], metric)
            if len(x) > 1 and len(y) > 1:
                c = compare(x, y, reps=reps)
                diff, welch_, _ = fmt(c)
                reading = level_reading(c["diff"]) if full else f"interim: none before {cell.seeds} runs each"
                lines.append(f"| {spec['ours']} | {label} | {diff} | {welch_} | {reading} |")
    return lines


def authors_report(cell, reps, plots):
    """authors/report.md and summary.csv (and curves.png). -> the line printed."""
    folder = os.path.join(cell.folder, "authors")
    ours, _ = load_ours(cell)
    theirs, skipped = load(folder, cell.authors["arms"], lambda data: check_authors(data, cell))
    with open(os.path.join(folder, "report.md"), "w") as f:
        f.write("\n".join(authors_sections(cell, ours, theirs, skipped, reps)))
    ours_of = {arm: v["ours"] for arm, v in cell.authors["arms"].items()}  # their arm -> our arm
    arms = {**{ours_of[a]: ours[ours_of[a]] for a in ours_of}, **theirs}
    with open(os.path.join(folder, "summary.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["arm", "code", "seed", "final_eval", "last10"])
        for arm, results in arms.items():
            for seed, r in sorted(results.items()):
                w.writerow([ours_of.get(arm, arm), "theirs" if arm in ours_of else "ours", seed, r["final_eval"],
                            r["last10"]])  # fmt: skip
    if plots:
        plot_authors(cell, arms, os.path.join(folder, "curves.png"))
    return f"report: {os.path.join(folder, 'report.md')} ({sum(map(len, theirs.values()))} of the authors' runs)"


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:3]))  # fmt: skip
    parser.add_argument("folder", help="a cell's folder: its cell.toml and result files (docs/results/replication)")
    parser.add_argument("--reps", type=int, default=REPS, help="bootstrap replicates (pre-registered: 10000)")
    parser.add_argument("--no-plots", action="store_true", help="skip the figures")
    args = parser.parse_args(argv)
    if not os.path.isdir(args.folder):
        print(f"replication.py: error: no folder {args.folder}", file=sys.stderr)
        return 2
    try:
        cell = read_cell(args.folder)
    except SpecError as e:
        print(f"replication.py: error: {e}", file=sys.stderr)
        return 2
    print(our_report(cell, args.folder, args.reps, not args.no_plots))
    if cell.authors and os.path.isdir(os.path.join(args.folder, "authors")):
        print(authors_report(cell, args.reps, not args.no_plots))
    return 0


if __name__ == "__main__":
    sys.exit(main())
