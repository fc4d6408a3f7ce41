"""The replication's machinery (docs/replication.md): the pre-registered statistics against scipy and closed cases,
the decision rule's every branch, the result files of benchmark/results.py, and benchmark/run.sh --results skipping
what already has a result (a sweep carried on on a new machine)."""

import copy
import itertools
import json
import os
import shutil
import subprocess
import sys
import warnings

import fork_server
import numpy as np
import pytest
import torch
from conftest import ROOT

from symrl_utils.continuous import Normalizer

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import authors_arm  # noqa: E402
import replication  # noqa: E402
import replication_pi  # noqa: E402
import results  # noqa: E402

RUN = os.path.join(ROOT, "benchmark", "run.sh")
A2C = os.path.join(ROOT, "docs", "results", "replication")  # the cells' folders: spec and result files
PPO = os.path.join(ROOT, "docs", "results", "replication_ppo")
CELL = replication.read_cell(A2C)


@pytest.mark.parametrize("df", [1.0, 2.5, 7.0, 29.3, 58.0, 400.0])
def test_student_t_tail_matches_scipy(df):
    scipy_stats = pytest.importorskip("scipy.stats")
    for t in (-6.0, -2.0, -0.3, 0.0, 0.7, 1.96, 3.5, 12.0):
        assert replication.student_t_sf(t, df) == pytest.approx(scipy_stats.t.sf(t, df), rel=1e-9, abs=1e-14)


def test_welch_matches_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    for n, m in ((30, 30), (30, 17), (5, 40)):
        x, y = rng.normal(179, 66, n), rng.normal(106, 110, m)
        t, df, p = replication.welch(x, y)
        ref = scipy_stats.ttest_ind(x, y, equal_var=False)
        assert t == pytest.approx(ref.statistic, rel=1e-12)
        assert p == pytest.approx(ref.pvalue, rel=1e-9)
        assert df == pytest.approx(ref.df, rel=1e-12)


def test_compare_on_known_scores():
    x, y = np.arange(10.0) + 100, np.arange(10.0)  # every x beats every y by 100
    c = replication.compare(x, y, reps=500)
    assert c["diff"][0] == pytest.approx(100.0)
    assert c["diff"][1] > 95 and c["diff"][2] < 105  # the bootstrap of a constant shift stays near it
    assert c["prob"] == (1.0, 1.0, 1.0)
    tie = replication.compare(np.ones(5), np.ones(5), reps=100)
    assert tie["prob"][0] == 0.5


@pytest.mark.parametrize(
    "diff, p, outcome",
    [
        ((80.0, 30.0, 130.0), 0.001, "replicated"),  # above 0, holds 73
        ((20.0, 5.0, 40.0), 0.01, "replicated"),  # above 0, smaller than the paper's
        ((5.0, -30.0, 40.0), 0.7, "not replicated"),  # rules out 73, holds 0
        ((-60.0, -100.0, -20.0), 0.001, "not replicated"),  # the other way
        ((40.0, -10.0, 90.0), 0.12, "inconclusive"),  # holds both 0 and 73
        ((30.0, 1.0, 75.0), 0.06, "inconclusive"),  # the interval and Welch's test disagree
        ((30.0, 1.0, 60.0), 0.06, "not replicated"),  # they disagree, and 73 is ruled out: rows read in order
    ],
)
def test_decision_rule_branches(diff, p, outcome):
    verdict, why = replication.decide({"diff": diff, "welch": (0.0, 50.0, p), "prob": (0.5, 0.4, 0.6)}, CELL.gain)
    assert verdict == outcome, why
    if outcome == "replicated":
        assert ("lies in the interval" in why) == (diff[1] <= 73 <= diff[2])
    if outcome == "not replicated":  # the reason says truly which side of 0 the interval is on
        assert ("does not lie above 0" in why) == (diff[1] <= 0) and ("lies above 0 but" in why) == (diff[1] > 0)


def fake_result(arm, seed, last10, final_eval, cell=CELL):
    args = {**cell.arms.setting, **cell.arms.args[arm], "seed": str(seed), "exp_name": arm}
    return {
        "method": arm,
        "env": cell.arms.setting["env_id"],
        "noise": 0.05,
        "seed": seed,
        "last_step": cell.finished_at,
        "episodes": 3000,
        "last10": last10,
        "final_eval": final_eval,
        "curve": {"step": [0, 1_000_000, 2_000_000], "return_last10": [-200.0, 0.0, last10]},
        "eval": {"step": [2_000_000], "return": [final_eval]},
        "args": args,
        "code": {"commit": (cell.commit or "").ljust(40, "0"), "dirty": False},
    }


def write_results(folder, n_seeds, shift):
    os.makedirs(folder, exist_ok=True)
    shutil.copy(os.path.join(A2C, "cell.toml"), folder)
    rng = np.random.default_rng(0)
    for seed in range(1, n_seeds + 1):
        for arm, mean in (("DA2C", 106.0), ("DSA2C", 106.0 + shift)):
            r = fake_result(arm, seed, float(rng.normal(mean, 60)), float(rng.normal(mean, 60)))
            with open(os.path.join(folder, f"{arm}__LunarLanderContinuous__n0.05__s{seed}.json"), "w") as f:
                json.dump(r, f)


def test_interim_report_draws_no_verdict(tmp_path):
    write_results(tmp_path, 7, shift=200.0)
    assert replication.main([str(tmp_path), "--reps", "200", "--no-plots"]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "DA2C 7 / 30, DSA2C 7 / 30" in md
    assert "**Interim: no verdict" in md and "None yet" in md
    assert "**replicated**" not in md and "Not pre-registered" not in md
    assert "## Result files left out\n\nNone." in md  # said, so that a reader can check it


def test_full_report_decides_and_leaves_out_what_was_not_preregistered(tmp_path):
    write_results(tmp_path, 30, shift=200.0)
    wrong = fake_result("DSA2C", 31, 500.0, 500.0)
    wrong["args"]["optimizer"] = "rmsprop"
    (tmp_path / "wrong.json").write_text(json.dumps(wrong))
    short = copy.deepcopy(fake_result("DA2C", 5, -50.0, -50.0))  # a registered seed, unfinished
    short["last_step"] = 100_000
    (tmp_path / "short.json").write_text(json.dumps(short))
    (tmp_path / "broken.json").write_text("{")
    assert replication.main([str(tmp_path), "--reps", "500", "--no-plots"]) == 0  # the figure: the committed reports
    md = (tmp_path / "report.md").read_text()
    assert "DA2C 30 / 30, DSA2C 30 / 30" in md and "Interim" not in md
    assert "**replicated**: the interval lies above 0" in md
    # the same rule on the secondary metric (the authors' logged score), beside the decision and labelled
    decision = md[md.index("## Decision") :]
    assert "Not pre-registered: the same rule on the secondary metric" in decision
    assert md.count("| DSA2C | 30 |") == 2 and md.count("179 ± 12") == 2  # the paper beside both tables
    assert "`wrong.json`: optimizer is 'rmsprop', not 'torch-rmsprop'" in md
    assert "`short.json`: unfinished (step 100000)" in md
    assert "`broken.json`: unreadable" in md
    assert not (tmp_path / "curves.png").exists()
    rows = (tmp_path / "summary.csv").read_text().splitlines()
    assert rows[0] == "metric,arm,n,mean,se,seeds" and len(rows) == 5  # 2 metrics x 2 arms


def write_ppo_results(folder, seeds, shift, arms=("DPPO", "DSPPO", "DPPO_scaled")):
    """Result files of the SPPO cell: DPPO ~ N(57, 20), DSPPO ~ N(57 + shift, 20), and DPPO_scaled the same scores as
    DSPPO seed for seed (what the identity predicts: the same seeds start as one run)."""
    shutil.copy(os.path.join(PPO, "cell.toml"), folder)
    cell = replication.read_cell(str(folder))
    for seed in seeds:
        rng = np.random.default_rng(seed)
        dppo, dsppo = rng.normal(57, 20, 2), rng.normal(57 + shift, 20, 2)
        for arm, (last10, final) in (("DPPO", dppo), ("DSPPO", dsppo), ("DPPO_scaled", dsppo)):
            if arm in arms:
                r = fake_result(arm, seed, float(last10), float(final), cell=cell)
                (folder / f"{arm}__Swimmer__n0.05__s{seed}.json").write_text(json.dumps(r))
    return cell


def test_the_ppo_cell_is_the_pages_registration():
    """docs/replication_ppo.md's cell as its spec restates it: the arms' alpha and beta as the preset passes them, the
    paper's numbers, the final evaluation primary, the gain of +15, every arm complete before an answer."""
    cell = replication.read_cell(PPO)
    assert {a: (v["alpha"], v["beta"]) for a, v in cell.arms.args.items()} == {
        "DPPO": ("1.0", "0.0"),
        "DSPPO": ("0.5", "50.0"),
        "DPPO_scaled": ("50.5", "0.0"),
    }
    assert cell.arms.paper == {"DPPO": (57.0, 3.6), "DSPPO": (72.0, 5.1)} and cell.gain == 15.0
    assert [m for m, _ in cell.metrics] == ["final_eval", "last10"] and cell.pair == ("DSPPO", "DPPO")
    assert cell.complete == ["DPPO", "DSPPO", "DPPO_scaled"] and cell.finished_at == 976 * 2048
    assert cell.q2 == {"pair": ["DSPPO", "DPPO_scaled"], "paired": True} and cell.q3 == {"arms": ["DPPO", "DSPPO"]}
    assert cell.secondary is None  # the page registers no rule on the secondary metric
    # every flag the preset passes is a setting a result must carry (the preset's list is tested above)
    p = subprocess.run(
        ["bash", RUN, "--preset", "replication_ppo_swimmer", "--dry-run"], capture_output=True, text=True, cwd=ROOT
    )
    first = p.stdout.splitlines()[0]
    for key, value in cell.arms.setting.items():
        flag = "--" + key.replace("_", "-")
        if key in ("env_id", "eval_sample"):  # logged as the id the short name resolves to; the script's default
            continue
        if value in ("True", "False"):
            assert (flag if value == "True" else "--no-" + key.replace("_", "-")) + " " in first + " ", key
        else:
            assert f"{flag} {value} " in first + " " or f"{flag} {value.removesuffix('.0')} " in first + " ", key


def test_the_ppo_report_answers_q1_to_q3_once_every_arm_has_its_30_seeds(tmp_path):
    write_ppo_results(tmp_path, range(1, 31), shift=40.0, arms=("DPPO", "DSPPO"))
    write_ppo_results(tmp_path, range(1, 30), shift=40.0, arms=("DPPO_scaled",))  # one run short
    assert replication.main([str(tmp_path), "--reps", "300", "--no-plots"]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "DPPO 30 / 30, DSPPO 30 / 30, DPPO_scaled 29 / 30" in md and "**Interim: no answer" in md
    assert "None yet" in md and "No answer yet: Q2" in md and "| interim |" in md and "Answer" not in md
    assert "## Primary: final deterministic evaluation" in md.split("## Secondary")[0]
    write_ppo_results(tmp_path, [30], shift=40.0, arms=("DPPO_scaled",))
    assert replication.main([str(tmp_path), "--reps", "300", "--no-plots"]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "Interim" not in md and "| DPPO | 30 | " in md and "| 57 ± 3.6 |" in md and "| 72 ± 5.1 |" in md
    decision = md.split("## Decision (pre-registered rule, primary metric, DSPPO − DPPO)")[1].split("## Q2")[0]
    assert decision.strip().startswith("**replicated**") and "the paper's 15" in decision
    assert "Not pre-registered" not in md  # no rule on the secondary metric: the page registers none
    q2 = md.split("## Q2")[1].split("## Q3")[0]
    assert "0.00 [0.00, 0.00] (30 seeds) | 30 of 30 |" in q2  # paired: the same scores seed for seed
    assert "**not distinguishable** (the interval holds 0)" in q2 and "smaller than the gain under test" in q2
    q3 = md.split("## Q3")[1]
    dppo, dsppo = (line for line in q3.splitlines() if "| primary: " in line)
    assert dppo.startswith("| DPPO |") and dppo.endswith("| no detectable difference in level |")
    assert dsppo.startswith("| DSPPO |") and dsppo.endswith("| the levels differ: ours is higher |")
    assert "beside, answers nothing" in q3


def test_q2_reads_distinguishable_when_the_control_differs(tmp_path):
    write_ppo_results(tmp_path, range(1, 31), shift=0.0, arms=("DPPO", "DSPPO"))
    for seed in range(1, 31):  # the control 60 points below DSPPO, seed for seed
        r = json.loads((tmp_path / f"DSPPO__Swimmer__n0.05__s{seed}.json").read_text())
        r.update(method="DPPO_scaled", final_eval=r["final_eval"] - 60, last10=r["last10"] - 60)
        r["args"].update(alpha="50.5", beta="0.0")
        (tmp_path / f"DPPO_scaled__Swimmer__n0.05__s{seed}.json").write_text(json.dumps(r))
    assert replication.main([str(tmp_path), "--reps", "300", "--no-plots"]) == 0
    q2 = (tmp_path / "report.md").read_text().split("## Q2")[1].split("## Q3")[0]
    assert "60.00 [60.00, 60.00] (30 seeds) | 0 of 30 |" in q2
    assert "**distinguishable**: DSPPO − DPPO_scaled = 60.0 [" in q2 and "DSPPO higher" in q2


def test_a_cell_without_a_spec_or_with_an_unknown_arm_is_refused_in_one_line(tmp_path, capsys):
    assert replication.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "has no cell.toml" in err
    spec = (
        open(os.path.join(PPO, "cell.toml"))
        .read()
        .replace('pair = ["DSPPO", "DPPO_scaled"]', 'pair = ["DSPPO", "PPO"]')
    )
    (tmp_path / "cell.toml").write_text(spec)
    assert replication.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "names arms it does not define: PPO" in err
    (tmp_path / "cell.toml").write_text("title = 'no arms'")
    assert replication.main([str(tmp_path)]) == 2
    assert "missing or malformed 'arms'" in capsys.readouterr().err


def test_the_a2c_cells_authors_table_is_the_pages_registration():
    """The A2C cell's [authors] table, which benchmark/authors_arm.py runs and the report checks, is what
    docs/replication.md registered for the authors' arm: their only commit, LunarLanderContinuous-v2, 2M steps, the
    noise, the paper's seeds, and the two arms' robust_alpha and robust_beta."""
    t = authors_arm.theirs()
    assert t.commit == "9274694aadc9f059b4f894231cd5ccde1546c497" and t.steps == 2_000_000 and t.noise == 0.05
    assert (t.algo, t.env, t.conf) == ("sa2c", "LunarLanderContinuous-v2", "hyperparams/ra2c.yml")
    assert t.seeds == tuple(range(10000, 10030)) and t.packages == []
    assert t.arms == {"DA2C_authors": (1.0, 0.0), "DSA2C_authors": (0.5, 5.0)}
    assert CELL.commit == "9046c0c" and CELL.seed_range == (1, 30)


def test_a_result_of_another_seed_or_code_is_left_out_and_a_diverged_run_counts_without_a_score(tmp_path):
    cell = write_ppo_results(tmp_path, range(1, 31), shift=0.0)
    stray = fake_result("DPPO", 31, 500.0, 500.0, cell=cell)  # the setting, but not a registered seed
    (tmp_path / "stray.json").write_text(json.dumps(stray))
    dirty = json.loads((tmp_path / "DSPPO__Swimmer__n0.05__s30.json").read_text())
    dirty["code"]["dirty"] = True  # run from a tree with uncommitted changes: not the code under the sweep
    (tmp_path / "DSPPO__Swimmer__n0.05__s30.json").write_text(json.dumps(dirty))
    (tmp_path / "DPPO_scaled__Swimmer__n0.05__s30.json").unlink()
    assert replication.main([str(tmp_path), "--reps", "200", "--no-plots"]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "DPPO 30 / 30, DSPPO 29 / 30, DPPO_scaled 29 / 30" in md and "Interim" in md
    assert "`stray.json`: seed 31 is not one of the registered 1-30" in md
    assert "(dirty: True), not the sweep's 422c584" in md
    assert "None yet: the rule is applied once DPPO and DSPPO and DPPO_scaled have all 30 seeds." in md
    # the two runs the non-finite guard stopped, recorded in the spec: no score, not replaced, counted as run
    spec = (tmp_path / "cell.toml").read_text()
    (tmp_path / "cell.toml").write_text(
        spec.replace("\n[setting]", "\ndiverged = { DSPPO = [30], DPPO_scaled = [30] }\n[setting]", 1)
    )
    assert replication.main([str(tmp_path), "--reps", "200", "--no-plots"]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "DSPPO 29 / 30 (and 1 diverged: no score)" in md and "Interim" not in md
    assert "- DSPPO seed 30: diverged (stopped by the non-finite guard): no score, not replaced" in md


def test_the_rule_reads_against_the_cells_gain_of_15():
    ppo = replication.read_cell(PPO)
    verdict, why = replication.decide({"diff": (12.0, 2.0, 22.0), "welch": (0, 50, 0.02), "prob": (0, 0, 0)}, ppo.gain)
    assert verdict == "replicated" and "the paper's 15 lies in the interval" in why
    verdict, why = replication.decide({"diff": (3.0, -6.0, 12.0), "welch": (0, 50, 0.5), "prob": (0, 0, 0)}, ppo.gain)
    assert verdict == "not replicated" and "below the paper's 15" in why  # holds 0, and rules out +15


def test_q2_without_the_smaller_than_the_gain_clause_when_the_interval_is_wide(tmp_path):
    write_ppo_results(tmp_path, range(1, 31), shift=0.0, arms=("DPPO", "DSPPO"))
    for seed in range(1, 31):  # the control: DSPPO's scores moved +-60 seed by seed, so the interval is wide around 0
        r = json.loads((tmp_path / f"DSPPO__Swimmer__n0.05__s{seed}.json").read_text())
        shift = 60.0 * (1 if seed % 2 else -1)
        r.update(method="DPPO_scaled", final_eval=r["final_eval"] + shift, last10=r["last10"] + shift)
        r["args"].update(alpha="50.5", beta="0.0")
        (tmp_path / f"DPPO_scaled__Swimmer__n0.05__s{seed}.json").write_text(json.dumps(r))
    assert replication.main([str(tmp_path), "--reps", "300", "--no-plots"]) == 0
    q2 = (tmp_path / "report.md").read_text().split("## Q2")[1].split("## Q3")[0]
    assert "**not distinguishable** (the interval holds 0), as the identity predicts." in q2
    assert "smaller than the gain" not in q2


@pytest.mark.slow  # draws the figure: seconds
def test_figure_skips_an_arm_without_the_metric(tmp_path):
    # an arm whose runs all lack the final evaluation: the figure is still drawn, and no mean of an empty array
    arms = {arm: {} for arm in CELL.arms.args}
    for seed in (1, 2):
        arms["DA2C"][seed] = fake_result("DA2C", seed, 100.0 + seed, 90.0)
        scaled = fake_result("DA2C_scaled", seed, 120.0, None)
        scaled["eval"] = {"step": [], "return": []}
        arms["DA2C_scaled"][seed] = scaled
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy's "Mean of empty slice"
        replication.plot_curves(CELL, arms, str(tmp_path / "curves.png"))
    assert (tmp_path / "curves.png").stat().st_size > 0


def untracked(tracked):
    """shutil.copytree's `ignore`: the files under docs/results/replication that git does not track."""
    keep = {os.path.join(ROOT, t) for t in tracked}

    def ignore(folder, names):
        return [n for n in names if os.path.isfile(os.path.join(folder, n)) and os.path.join(folder, n) not in keep]

    return ignore


@pytest.mark.slow  # draws the figures and bootstraps 10,000 times: seconds
@pytest.mark.parametrize(
    "cell, reports",
    [
        ("replication", ["", "authors"]),  # ours, and the authors' arms in authors/
        ("replication_ppo", [""]),
    ],
)
def test_the_committed_reports_are_what_the_committed_results_give(cell, reports, tmp_path, monkeypatch):
    """Each cell's committed report.md and summary.csv (ours, and the authors' arms' where it has them) are rebuilt
    from its committed spec and result files byte for byte: a report that drifted from its results, or a change to the
    report code that moves a number, fails here."""
    rel = os.path.join("docs", "results", cell)
    committed = os.path.join(ROOT, rel)
    folder = tmp_path / rel  # the reports name the folder as it was given
    # what git tracks: a sweep running in this checkout writes its result files here before they are committed
    listed = subprocess.run(["git", "ls-files", rel], cwd=ROOT, capture_output=True, text=True)
    tracked = listed.stdout.split() if listed.returncode == 0 and listed.stdout else None
    shutil.copytree(committed, folder, ignore=None if tracked is None else untracked(tracked))
    monkeypatch.chdir(tmp_path)
    names = [os.path.join(sub, name) for sub in reports for name in ("report.md", "summary.csv")]
    figures = [os.path.join(sub, "curves.png") for sub in reports]
    for name in names + figures:
        os.remove(folder / name)
    assert replication.main([rel]) == 0  # every report, with its figure: they link them
    for figure in figures:
        assert (folder / figure).stat().st_size > 0, figure  # drawn again
    for name in names:
        assert (folder / name).read_bytes() == open(os.path.join(committed, name), "rb").read(), name


def test_the_preset_is_the_preregistered_job_list():
    p = subprocess.run(
        ["bash", RUN, "--preset", "replication_a2c_lunar", "--dry-run"], capture_output=True, text=True, cwd=ROOT
    )
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == "90 jobs -> sweeps/replication_a2c_lunar"
    common = "--total-timesteps 2000000 --optimizer torch-rmsprop --eval-every 200000 --eval-episodes 10"
    assert lines[0] == (
        "DA2C__LunarLanderContinuous__n0.05__s1: python sa2c_continuous_discrete.py --exp-name DA2C --env-id "
        f"LunarLanderContinuous --seed 1 --reward-noise-std 0.05 --alpha 1 --beta 0 {common}"
    )
    assert lines[1].startswith("DSA2C__LunarLanderContinuous__n0.05__s1:") and "--alpha 0.5 --beta 5 " in lines[1]
    assert [line.split(":")[0] for line in lines[:60:2]] == [
        f"DA2C__LunarLanderContinuous__n0.05__s{s}" for s in range(1, 31)
    ]
    assert all(line.startswith("DA2C_scaled__") and "--alpha 5.5 --beta 0" in line for line in lines[60:90])


def test_the_ppo_preset_is_the_preregistered_job_list():
    """docs/replication_ppo.md's three arms on noisy Swimmer, seeds 1-30 seed by seed, every SB3 PPO default written
    out: the job list the page registers, flag for flag."""
    p = subprocess.run(
        ["bash", RUN, "--preset", "replication_ppo_swimmer", "--dry-run"], capture_output=True, text=True, cwd=ROOT
    )
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == "90 jobs -> sweeps/replication_ppo_swimmer"
    common = (
        "--total-timesteps 2000000 --actions discrete --bins 11 --learning-rate 0.0003 --no-anneal-lr --num-envs 1 "
        "--num-steps 2048 --num-minibatches 32 --update-epochs 10 --gamma 0.99 --gae-lambda 0.95 --norm-adv "
        "--clip-coef 0.2 --no-clip-vloss --ent-coef 0.0 --vf-coef 0.5 --max-grad-norm 0.5 --norm-obs --norm-reward "
        "--clip-obs 10.0 --clip-reward 10.0 --z -1.0 --eval-every 200000 --eval-episodes 10"
    )
    arms = [("DPPO", "1", "0"), ("DSPPO", "0.5", "50"), ("DPPO_scaled", "50.5", "0")]
    assert lines[:-1] == [
        f"{arm}__Swimmer__n0.05__s{seed}: python sppo_continuous_discrete.py --exp-name {arm} --env-id Swimmer "
        f"--seed {seed} --reward-noise-std 0.05 --alpha {alpha} --beta {beta} {common}"
        for seed in range(1, 31)
        for arm, alpha, beta in arms
    ]


@pytest.mark.slow
def test_run_sh_results_are_written_then_skipped_on_a_new_machine(tmp_path):
    """A tiny sweep with --results writes one result per job; a second sweep folder (a new machine: no runs, no
    checkpoints) with the same results folder runs nothing. Its jobs and result writers run through the fork server."""
    res = tmp_path / "results"
    argv = ["--script", "sa2c_continuous_discrete", "--envs", "LunarLanderContinuous", "--seeds", "1 2",
            "--methods", "DA2C=1:0", "--noise", "0.05", "--results", str(res), "--workers", "2",
            "--", "--total-timesteps", "1600", "--eval-every", "0", "--eval-episodes", "1"]  # fmt: skip
    env = fork_server.run_sh_environment(argv, dict(os.environ, PYTHON=sys.executable))
    first = subprocess.run(["bash", RUN, "--sweep-dir", str(tmp_path / "a"), *argv], capture_output=True,
                           text=True, env=env, cwd=ROOT, timeout=600)  # fmt: skip
    assert first.returncode == 0, first.stdout + first.stderr
    files = sorted(p.name for p in res.iterdir())
    assert files == ["DA2C__LunarLanderContinuous__n0.05__s1.json", "DA2C__LunarLanderContinuous__n0.05__s2.json"]
    data = json.loads((res / files[0]).read_text())
    assert data["method"] == "DA2C" and data["seed"] == 1 and data["noise"] == 0.05
    assert data["args"]["total_timesteps"] == "1600" and data["last_step"] == 1600
    assert data["episodes"] >= 1 and np.isfinite(data["last10"]) and np.isfinite(data["final_eval"])
    assert data["curve"]["step"][-1] <= 1600 and len(data["curve"]["step"]) <= results.CURVE_POINTS
    assert len(data["code"]["commit"]) == 40 and data["resumed_at"] == []  # never stopped part-way
    second = subprocess.run(["bash", RUN, "--sweep-dir", str(tmp_path / "b"), *argv], capture_output=True,
                            text=True, env=env, cwd=ROOT, timeout=600)  # fmt: skip
    assert second.returncode == 0, second.stdout + second.stderr
    assert "0 done (0 resumed), 2 skipped" in second.stdout
    assert not list((tmp_path / "b" / "jobs").glob("*/events.out.tfevents.*"))  # nothing ran


def test_thin_keeps_the_ends():
    steps, values = np.arange(1000) * 32, np.arange(1000.0)
    s, v = results.thin(steps, values, points=50)
    assert len(s) == 50 and s[0] == 0 and s[-1] == 999 * 32 and v[-1] == 999.0
    s, v = results.thin(steps[:10], values[:10], points=50)
    assert len(s) == 10


def test_expected_joint_probability_is_the_sum_over_every_joint_action():
    logits = torch.randn(5, 2, 3, dtype=torch.float64)
    p = logits.softmax(-1)
    brute = torch.zeros(5, dtype=torch.float64)
    for a0, a1 in itertools.product(range(3), range(3)):  # E[pi(a)] = sum_a pi(a)^2 over the 9 joint actions
        brute += (p[:, 0, a0] * p[:, 1, a1]) ** 2
    torch.testing.assert_close(replication_pi.expected_joint_probability(logits), brute)


def test_final_policy_mean_of_an_untrained_agent_is_one_over_the_number_of_joint_actions():
    sa2c = replication_pi.sa2c
    args = sa2c.Args(env_id="LunarLanderContinuous-v3")
    torch.manual_seed(0)
    agent = sa2c.Agent(8, 2, args.bins)  # the last layer's std 0.01: all but uniform over 11 x 11 joint actions
    checkpoint = {"args": vars(args), "model": agent.state_dict(), "normalizer": Normalizer(1, 8, 1, args).state_dict()}
    assert replication_pi.final_policy_mean(checkpoint) == pytest.approx(1 / 121, rel=0.02)


def test_replication_pi_refuses_a_folder_without_jobs(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        replication_pi.main([str(tmp_path)])
    assert e.value.code == 2 and "has no jobs/ folder" in capsys.readouterr().err
