"""benchmark/run.sh --seed-batch N: which jobs of a sweep run together as one process (`--num-seeds`).

A sweep's jobs stay one a seed (each its own name, run directory, status and result file); this only plans the
processes. Jobs of one cell (the same script and flags but the seed, named `<cell>s<seed>` as run.sh's `job` names
them) of a script that has `--num-seeds` run as batches of at most N consecutive seeds, one process each. Every other
job (an Atari or RLHF script, a lone seed, a name of another form) is a batch of one: run.sh runs it as before.
The batches come out round-robin over the cells (every cell's first batch, then every cell's second ...), so an
interrupted sweep leaves the arms balanced, as the presets order their jobs seed by seed.

A batch that was stopped part-way (its own directory, SWEEP/jobs/<cell>s<first>-<last>, holds a checkpoint and the
seed list seed_batch.tsv) keeps its seeds whatever N is now, and comes first: the sweep resumed with another
--seed-batch resumes it, instead of starting its seeds again from update 0 and leaving its checkpoint unused.

    python benchmark/seed_batches.py SWEEP/jobs.tsv N ROOT [RESULTS]   # one line a batch: its job numbers (1-based)
"""

import os
import sys


def supports_seed_batches(root: str, script: str) -> bool:
    """A script with `--num-seeds` (its Args has the field): the continuous scripts."""
    path = os.path.join(root, f"{script}.py")
    return os.path.isfile(path) and "\n    num_seeds: int" in open(path).read()


def plan(
    jobs: list[list[str]], n: int, batched=lambda script: True, finished=lambda name: False, held=()
) -> list[list[int]]:
    """`jobs`: jobs.tsv's rows (name, script, flags...). -> batches of 1-based job numbers, consecutive seeds. A job
    `finished` already is planned alone (run.sh skips it), so the seeds around it still batch. `held`: the batches
    already started (lists of job numbers), planned as they are, first."""
    cells, order = {}, []
    taken = {number for batch in held for number in batch}
    for number, (name, script, *flags) in enumerate(jobs, 1):
        if number in taken:
            continue
        at = [i for i, f in enumerate(flags) if f == "--seed"]
        seed = flags[at[-1] + 1] if at and at[-1] + 1 < len(flags) else None
        key = None
        if n > 1 and seed and seed.isdigit() and name.endswith(f"s{seed}") and batched(script) and not finished(name):
            rest = flags[: at[-1] + 1] + ["{seed}"] + flags[at[-1] + 2 :]
            if "--num-seeds" not in flags and "--run-name" not in flags:
                key = (name[: -len(seed)], script, *rest)
        if key is None:
            key = ("job", number)  # alone
        if key not in cells:
            cells[key] = []
            order.append(key)
        cells[key].append((int(seed) if key[0] != "job" else 0, number))
    chunks = {}
    for key in order:
        runs, last = [], None
        for seed, number in sorted(cells[key]):
            if runs and last is not None and seed == last + 1 and len(runs[-1]) < n:
                runs[-1].append(number)
            else:
                runs.append([number])
            last = seed
        chunks[key] = runs
    out = [list(batch) for batch in held]
    for j in range(max((len(c) for c in chunks.values()), default=0)):
        out += [chunks[key][j] for key in order if j < len(chunks[key])]
    return out


def started_batches(jobs_dir: str, jobs: list[list[str]], finished) -> list[list[int]]:
    """The batches stopped part-way in `jobs_dir`: each a directory with a checkpoint and its seed list (the script's
    seed_batch.tsv: seed, run directory = job name), every seed a job of this sweep not finished. Newest checkpoint
    first; a seed in a newer one leaves an older batch out (its seeds were started again since)."""
    number = {row[0]: i for i, row in enumerate(jobs, 1)}
    found = []
    for entry in os.listdir(jobs_dir) if os.path.isdir(jobs_dir) else []:
        ckpt, seeds = (os.path.join(jobs_dir, entry, f) for f in ("checkpoint.pt", "seed_batch.tsv"))
        if os.path.isfile(ckpt) and os.path.isfile(seeds):
            with open(seeds) as f:
                names = [line.rstrip("\n").split("\t")[-1] for line in f if line.strip()]
            found.append((os.path.getmtime(ckpt), entry, names))
    out, taken = [], set()
    for _, _, names in sorted(found, reverse=True):
        if taken.isdisjoint(names) and len(names) > 1 and all(n in number and not finished(n) for n in names):
            out.append([number[name] for name in names])
        taken.update(names)
    return out


def main(argv):
    path, n, root = argv[0], int(argv[1]), argv[2]
    results = argv[3] if len(argv) > 3 else ""
    jobs_dir = os.path.join(os.path.dirname(os.path.abspath(path)), "jobs")

    def finished(name):  # as run.sh's run_job reads it: a DONE file, or a result file under --results
        done = os.path.exists(os.path.join(jobs_dir, name, "DONE"))
        return done or bool(results) and os.path.exists(os.path.join(results, f"{name}.json"))

    with open(path) as f:
        jobs = [line.rstrip("\n").split("\t") for line in f if line.strip()]
    memo = {}

    def batched(script):
        if script not in memo:
            memo[script] = supports_seed_batches(root, script)
        return memo[script]

    for batch in plan(jobs, n, batched, finished, started_batches(jobs_dir, jobs, finished)):
        print(" ".join(map(str, batch)))


if __name__ == "__main__":
    main(sys.argv[1:])
