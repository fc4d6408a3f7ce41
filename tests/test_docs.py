"""Docs that cannot drift: every fenced shell block in README.md and docs/*.md is marked, and the runnable ones run.

The convention (docs/tests.md): the line right before a ```bash / ```sh / ```console / ```shell block is one of

    <!-- docs-check: run -->
    <!-- docs-check: skip (the reason: needs a GPU, submits to Slurm, downloads from the hub, hours of compute, ...) -->

HTML comments, so GitHub does not render them. The quick tier checks that every shell block carries one (a new
command cannot slip in unchecked), that every relative link and anchor resolves, that the README's test command is the
one `.ci/run` runs, and that every `pip install -r FILE` names a file that exists.

The slow tier runs each `run` block, verbatim, with bash, in one copy of the repository in a temporary directory (so
nothing lands in the repo), page by page and block by block in order (a later block sees what earlier ones made, as in
one reader's checkout). Shell functions stand in for a few commands:

- `python SCRIPT.py ...` for the six scripts: the flags of `TINY` are appended (tyro lets the last occurrence of a flag
  win: `test_a_repeated_flag_takes_the_last_value`), so `--total-timesteps 10000000` becomes one small update. They
  run in processes forked from one server that imported torch and the rest once (tests/fork_server.py: a run costs
  its work, not seconds of imports). `<run>` (and the example run name in usage.md) is the newest run directory of that script. A command
  that an earlier block already ran with the same flags (the README repeats some of usage.md's) is not run twice.
- `python -m pytest ...` is not run from inside the suite: the quick tier checks it is `.ci/run`'s command.
- `pip install -r FILE`: the files must exist; nothing is installed (the suite runs in the installed environment).
- `bash benchmark/run.sh`: `--dry-run` is added (the job list), except for the `cpu_smoke` preset, whose 8 jobs run
  (at the tiny budget, through the same `python` function) so that the `report.py` line after it reads a real sweep,
  and `--slurm`, which writes and "submits" its array to a stand-in `sbatch` that only records it.
"""

import functools
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

import fork_server
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGES = ["README.md"] + sorted(f"docs/{f}" for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md"))
SHELL = {"bash", "sh", "console", "shell"}
MARKER = re.compile(r"^<!-- docs-check: (?:(run)|skip \((.+)\)) -->$")
SCRIPTS = ["sppo_atari", "sa2c_atari", "sppo_continuous_discrete", "sa2c_continuous_discrete"]
RLHF = ["sppo_rlhf_imdb", "sppo_rlhf_tldr"]

# Tiny budgets, appended to every runnable command of each script (the last occurrence of a flag wins).
# {fixtures} is the folder of tests/rlhf_fixtures.py's tiny models and data, built once.
TINY = {
    "sppo_atari": "--num-envs 2 --num-steps 16 --num-minibatches 2 --update-epochs 1 --total-timesteps 32"
    " --env-threads 1 --eval-episodes 1",
    "sa2c_atari": "--num-envs 2 --num-steps 5 --total-timesteps 20 --log-every 2 --env-threads 1 --eval-episodes 1",
    "sppo_continuous_discrete": "--num-steps 64 --num-minibatches 2 --update-epochs 1 --total-timesteps 64"
    " --eval-episodes 1",
    "sa2c_continuous_discrete": "--num-envs 2 --num-steps 8 --total-timesteps 32 --log-every 2 --eval-episodes 1",
    "sppo_rlhf_imdb": "--policy {fixtures}/tiny-gpt2 --reward-model {fixtures}/tiny-rm --dataset {fixtures}/reviews.csv"
    " --cache-dir {fixtures}/cache --rm-train-size 1 --rm-eval-size 1 --val-size 8 --num-updates 1"
    " --trajectories-per-update 4 --minibatch-size 4 --update-epochs 1 --prompt-len 16 --gen-len 4 --eval-every 1"
    " --eval-prompts 4 --eval-ppl-reviews 4 --eval-batch-size 4 --ppl-len 32 --checkpoint-every 1",
    "sppo_rlhf_tldr": "--policy {fixtures}/tiny-gpt2 --rm-base {fixtures}/tiny-bert --dataset {fixtures}/articles.csv"
    " --cache-dir {fixtures}/cache --val-size 8 --test-size 8 --num-updates 1 --trajectories-per-update 4"
    " --minibatch-size 4 --update-epochs 1 --prompt-len 32 --gen-len 4 --eval-every 1 --eval-prompts 4"
    " --test-prompts 4 --eval-batch-size 4 --sft-steps 2 --sft-batch-size 4 --rm-max-len 48 --checkpoint-every 1",
}
# Placeholders in the docs' commands, each replaced by the newest run directory of the line's script.
RUN_PLACEHOLDERS = ["<run>", "BreakoutNoFrameskip-v4__sppo_atari__1__1765512345"]


# ------------------------------------------------------------------------------------------------
# Reading the pages
# ------------------------------------------------------------------------------------------------
def read(page):
    with open(os.path.join(ROOT, page), encoding="utf-8") as f:
        return f.read().split("\n")


def fenced_blocks(page):
    """Every fenced block of a page: (line number of the opening fence, language, marker line above, body lines)."""
    lines, out, i = read(page), [], 0
    while i < len(lines):
        m = re.match(r"^\s*(`{3,})(\S*)", lines[i])
        if not m:
            i += 1
            continue
        fence, j = m.group(1), i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence):
            j += 1
        out.append((i + 1, m.group(2).lower(), lines[i - 1].strip() if i else "", lines[i + 1 : j]))
        i = j + 1
    return out


def shell_blocks():
    """(page, line, marker kind or None, skip reason, body) of every fenced shell block."""
    for page in PAGES:
        for line, lang, above, body in fenced_blocks(page):
            if lang in SHELL:
                m = MARKER.match(above)
                kind = None if m is None else ("run" if m.group(1) else "skip")
                yield page, line, kind, (m.group(2) if m and m.group(2) else None), body


def commands(body):
    """The body's command lines, continuation lines joined, comments kept (bash ignores them)."""
    text = "\n".join(body).replace("\\\n", " ")
    return [line.strip() for line in text.split("\n") if line.strip() and not line.strip().startswith("#")]


RUNNABLE = [(page, line, body) for page, line, kind, _, body in shell_blocks() if kind == "run"]


# ------------------------------------------------------------------------------------------------
# Quick tier: markers, links, the test command, pip lines
# ------------------------------------------------------------------------------------------------
def test_every_shell_block_is_marked_run_or_skip_with_a_reason():
    unmarked = [f"{page}:{line}" for page, line, kind, _, _ in shell_blocks() if kind is None]
    assert not unmarked, (
        "fenced shell blocks without '<!-- docs-check: run -->' or '<!-- docs-check: skip (reason) -->' on the line "
        f"above: {unmarked}"
    )


def test_every_marker_sits_right_above_a_shell_block():
    stray = []
    for page in PAGES:
        lines = read(page)
        blocks = fenced_blocks(page)
        shell_at = {line - 1 for line, lang, _, _ in blocks if lang in SHELL}  # 1-based marker lines
        inside = {n for line, _, _, body in blocks for n in range(line, line + len(body) + 2)}  # examples in code
        for n, text in enumerate(lines, 1):
            if "docs-check:" in text and n not in inside and (not MARKER.match(text.strip()) or n not in shell_at):
                stray.append(f"{page}:{n}: {text.strip()}")
    assert not stray, f"markers that are malformed or not right above a fenced shell block: {stray}"


def test_the_marker_check_sees_the_blocks():
    # guard against a parser that finds nothing (and so checks nothing)
    blocks = list(shell_blocks())
    assert len(blocks) >= 20 and len(RUNNABLE) >= 10 and {b[0] for b in blocks} >= {"README.md", "docs/usage.md"}


def github_anchor(heading, seen):
    """GitHub's id for a heading: lower case, punctuation dropped (not - or _), spaces to hyphens; repeats get -1, -2."""
    text = re.sub(r"`|\*\*|\*", "", heading.strip().lower())
    slug = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
    n = seen.get(slug, 0)
    seen[slug] = n + 1
    return slug if n == 0 else f"{slug}-{n}"


def anchors(page):
    seen, out, fenced = {}, set(), False
    for line in read(page):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"^#{1,6} ", line):
            out.add(github_anchor(line.lstrip("#"), seen))
    return out


def links(page):
    """(line number, target) of every inline markdown link outside code."""
    fenced = False
    for n, line in enumerate(read(page), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        for target in re.findall(r"\]\(([^)\s]+)\)", re.sub(r"`[^`]*`", "", line)):
            yield n, target


def test_every_relative_link_and_anchor_resolves():
    broken = []
    for page in PAGES:
        for n, target in links(page):
            if re.match(r"^[a-z]+:", target):  # http(s):, mailto:
                continue
            path, _, anchor = target.partition("#")
            file = os.path.normpath(os.path.join(os.path.dirname(os.path.join(ROOT, page)), path)) if path else None
            if file and not os.path.exists(file):
                broken.append(f"{page}:{n}: {target} (no such file)")
            elif anchor and (file or os.path.join(ROOT, page)).endswith(".md"):
                target_page = os.path.relpath(file or os.path.join(ROOT, page), ROOT)
                if anchor not in anchors(target_page):
                    broken.append(f"{page}:{n}: {target} (no such heading in {target_page})")
    assert not broken, broken


def test_every_page_opens_with_a_table_of_contents():
    # the docs pages, not the README (which is short) nor the generated paired_sps_*.md tables
    missing = []
    for page in PAGES:
        if page == "README.md" or os.path.basename(page).startswith("paired_sps_"):
            continue
        head = read(page)[:30]
        if not any(re.match(r"^\s*- \[.+\]\(#.+\)", line) for line in head):
            missing.append(page)
    assert not missing, f"pages without a table of contents near the top: {missing}"


def ci_test_command():
    with open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8") as f:
        lines = [line.strip() for line in f if line.strip() and not line.lstrip().startswith("#")]
    return lines[-1]


def test_the_readme_test_command_is_what_ci_runs():
    readme = [c for page, _, body in RUNNABLE if page == "README.md" for c in commands(body) if "pytest" in c]
    assert readme, "the README has no runnable test command"
    for c in readme:
        assert c.split("#")[0].strip() == ci_test_command(), (c, ci_test_command())


def test_every_pip_install_names_files_that_exist():
    bad = []
    for page, line, _, _, body in shell_blocks():
        for c in commands(body):
            for part in re.split(r"&&|;|\|\|", c.split(" #")[0]):
                if not part.strip().startswith("pip install"):
                    continue
                words = shlex.split(part)
                files = [words[k + 1] for k, w in enumerate(words) if w in ("-r", "--requirement")]
                if not files or any(not w.startswith("-") and w not in files for w in words[2:]):
                    bad.append(f"{page}:{line}: {part.strip()} (install requirement files only, with -r)")
                bad += [f"{page}:{line}: no {f}" for f in files if not os.path.isfile(os.path.join(ROOT, f))]
    assert not bad, bad


def test_every_script_a_runnable_block_calls_has_a_tiny_budget():
    called = set()
    for _, _, body in RUNNABLE:
        called |= set(re.findall(r"\b(\w+)\.py\b", "\n".join(body)))
    readers = {"report", "replication"}  # they read result files and train nothing: no budget to shrink
    assert called - readers <= set(TINY), called - set(TINY) - readers
    assert set(TINY) == set(SCRIPTS + RLHF)


def test_a_repeated_flag_takes_the_last_value():
    # why appending the tiny flags is enough: tyro (all six scripts' parser) keeps the last occurrence of a flag
    import sppo_atari

    args, _ = sppo_atari.parse_args(["--total-timesteps", "10000000", "--total-timesteps", "256", "--num-envs", "2"])
    assert args.total_timesteps == 256 and args.num_envs == 2
    args, _ = sppo_atari.parse_args(["--no-anneal-clip", "--anneal-clip"])
    assert args.anneal_clip


# ------------------------------------------------------------------------------------------------
# Slow tier: run the runnable blocks
# ------------------------------------------------------------------------------------------------
SHIMS = r"""
set -eu -o pipefail
_since() { echo "$1 $EPOCHREALTIME" | awk '{printf "%.1f", $2 - $1}'; }
_newest_run() {  # the newest run directory of script $1 under runs/
  local d; d=$(ls -td runs/*__"$1"__* 2>/dev/null | head -n 1); [ -n "$d" ] || { echo "no run of $1" >&2; return 1; }
  echo "$d"
}
python() {
  case "${1:-}" in
    -m)
      if [ "${2:-}" = pytest ]; then echo "docs-check: '$*' is not run from inside the suite (it is .ci/run's)"; return 0; fi
      command python "$@" ;;
    *.py)
      local script; script=$(basename "$1" .py)
      local tiny="TINY_$script"
      if [ -n "${!tiny+x}" ]; then
        local run="" args=() a
        for a in "$@"; do
          if [[ "$a" == *@RUN@* ]]; then run=$(_newest_run "$script" | sed 's|^runs/||'); a=${a//@RUN@/$run}; fi
          args+=("$a")
        done
        # the same command (and flags) already run by an earlier block of this session is not run again; one that
        # reads a run (--resume) always is
        local key; key=$(printf '%s\n' "$script" "${args[@]:1}" | md5sum | cut -c1-32)
        if [[ " ${args[*]} " != *" --resume "* ]] && [ -e "$DOCS_CHECK_BASE/ran/$key" ]; then
          echo "+ python ${args[*]}: ran earlier in this session (exit 0)" >&2
          return 0
        fi
        # run directories are named by the second they start in (CleanRL's {env}__{exp}__{seed}__{time}): one a second
        while [ "$(date +%s)" = "$(cat "$DOCS_CHECK_BASE/last_start" 2>/dev/null)" ]; do sleep 0.05; done
        date +%s >"$DOCS_CHECK_BASE/last_start"
        echo "+ python ${args[*]} ${!tiny}" >&2
        local t0=$EPOCHREALTIME rc=0
        # shellcheck disable=SC2086
        command python "$DOCS_CHECK_CLIENT" "$DOCS_CHECK_ROOT/$script.py" "${args[@]:1}" ${!tiny} || rc=$?
        echo "  ($(_since "$t0") s, exit $rc)" >&2
        if [ "$rc" = 0 ]; then mkdir -p "$DOCS_CHECK_BASE/ran" && touch "$DOCS_CHECK_BASE/ran/$key"; fi
        return $rc
      else
        echo "+ python $*" >&2
        command python "$DOCS_CHECK_CLIENT" "$@"
      fi ;;
    *) command python "$@" ;;
  esac
}
pip() {
  [ "${1:-}" = install ] || { echo "docs-check: only 'pip install -r FILE' is understood" >&2; return 1; }
  shift
  while [ $# -gt 0 ]; do
    case "$1" in
      -r|--requirement) [ -f "$2" ] || { echo "pip: no $2" >&2; return 1; }; shift 2 ;;
      --no-deps|-q) shift ;;
      *) echo "docs-check: pip install $1: install requirement files only" >&2; return 1 ;;
    esac
  done
  echo "docs-check: pip install: files exist, nothing installed"
}
bash() {
  if [ "${1:-}" = benchmark/run.sh ]; then
    local opts=() rest=() seen=0 a
    for a in "${@:2}"; do if [ "$seen" = 1 ] || [ "$a" = -- ]; then seen=1; rest+=("$a"); else opts+=("$a"); fi; done
    case " ${opts[*]} " in
      *" --preset cpu_smoke "*|*" --slurm "*|*" --summary "*|*" --help "*|*" --dry-run "*) ;;
      *) opts+=(--dry-run) ;;
    esac
    echo "+ bash benchmark/run.sh ${opts[*]} ${rest[*]}" >&2
    local t0=$EPOCHREALTIME rc=0
    command bash benchmark/run.sh "${opts[@]}" "${rest[@]}" || rc=$?
    echo "  ($(_since "$t0") s, exit $rc)" >&2
    # --summary exits 1 while jobs are pending (here: all of a sweep just handed to the stand-in sbatch)
    if [ "$rc" = 1 ] && [ "${opts[0]:-}" = --summary ]; then return 0; fi
    return $rc
  else
    command bash "$@"
  fi
}
export -f python pip bash _newest_run _since
"""


@functools.cache
def workspace():
    """A copy of the repository's files, the tiny RLHF fixtures and a stand-in sbatch; the scripts run through the fork
    server (tests/fork_server.py)."""
    base = tempfile.mkdtemp(prefix="docs_check_")
    files = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split("\n")
    repo = os.path.join(base, "repo")
    for f in files:
        if f and os.path.isfile(os.path.join(ROOT, f)):
            os.makedirs(os.path.dirname(os.path.join(repo, f)), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, f), os.path.join(repo, f))
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import rlhf_fixtures

    fixtures = os.path.join(base, "fixtures")
    rlhf_fixtures.build_tldr(fixtures)  # the IMDB fixtures too (tiny-gpt2, tiny-rm, reviews.csv)
    bin_dir = os.path.join(base, "bin")
    os.makedirs(bin_dir)
    with open(os.path.join(bin_dir, "sbatch"), "w") as f:
        f.write('#!/bin/sh\necho "$@" >> "$DOCS_CHECK_BASE/sbatch.log"\necho "Submitted batch job 1"\n')
    os.chmod(os.path.join(bin_dir, "sbatch"), 0o755)
    with open(os.path.join(base, "shims.sh"), "w") as f:
        f.write(SHIMS)
    env = dict(
        os.environ,
        PATH=bin_dir + os.pathsep + os.environ["PATH"],
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        WANDB_MODE="offline",
        MPLBACKEND="Agg",
        DOCS_CHECK_BASE=base,
        DOCS_CHECK_ROOT=repo,
        DOCS_CHECK_CLIENT=fork_server.CLIENT,  # each script through the fork server: no import time each
        FORK_CLIENT_CPU="1",
        **{f"TINY_{s}": t.format(fixtures=fixtures) for s, t in TINY.items()},
    )
    env.pop("PYTHON", None)
    return base, repo, fork_server.environment(env)


RESULTS = {}  # (page, line) -> (exit code, output tail, seconds), filled in RUNNABLE's order


def run_block(page, line):
    """Run the runnable blocks in order, in one fresh copy of the repository, up to (page, line); return its result.

    One copy for all pages, as one reader would use one checkout: a later block sees what earlier ones made (the
    `cpu_smoke` sweep that README.md runs is complete, so docs/sweeps.md's run of it skips its jobs, as a rerun does).
    Each test runs its own block (and any earlier one not run yet), so no single test pays for all of them.
    """
    base, repo, env = workspace()
    for p, n, body in RUNNABLE:
        if (page, line) in RESULTS:
            break
        if (p, n) in RESULTS:
            continue
        text = "\n".join(body)
        for placeholder in RUN_PLACEHOLDERS:
            text = text.replace(placeholder, "@RUN@")
        script = f"source {shlex.quote(os.path.join(base, 'shims.sh'))}\n{text}\n"
        start = time.monotonic()
        r = subprocess.run(
            ["bash", "-c", script],
            cwd=repo,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
            stdin=subprocess.DEVNULL,
        )
        RESULTS[p, n] = (r.returncode, r.stdout[-4000:] + "\n" + r.stderr[-6000:], time.monotonic() - start)
    return RESULTS[page, line]


@pytest.fixture(scope="module", autouse=True)
def remove_workspace():
    yield
    if workspace.cache_info().currsize:
        shutil.rmtree(workspace()[0], ignore_errors=True)


@pytest.mark.slow
@pytest.mark.parametrize("page,line", [(p, n) for p, n, _ in RUNNABLE], ids=[f"{p}:{n}" for p, n, _ in RUNNABLE])
def test_runnable_block_runs(page, line):
    code, output, seconds = run_block(page, line)
    assert code == 0, f"{page}:{line} exited {code} after {seconds:.1f} s:\n{output}"
    assert "Traceback" not in output, output


@pytest.mark.slow
def test_the_runs_land_in_the_copy_not_in_the_repository():
    run_block(*RUNNABLE[-1][:2])
    _, repo, _ = workspace()
    made = os.listdir(os.path.join(repo, "runs"))
    assert made and os.path.isfile(os.path.join(repo, "sweeps", "cpu_smoke", "report", "report.md"))
    here = set(os.listdir(os.path.join(ROOT, "runs"))) if os.path.isdir(os.path.join(ROOT, "runs")) else set()
    assert not here & set(made)
