"""Paired comparison of two ``mboa bench paper`` runs of the same tasks, methods and seeds: per task, the
per-seed difference (second run minus first) of the mean return over every episode (the area under the
learning curve, divided by its length) and of the best return so far at episodes 5, 10 and the last.

Each pair is one seed of one task: both runs drew the same episode random numbers for it (``mboa bench
paper`` seeds the worker's generator by the seed), so the difference is the optimizer's alone. The table
gives the mean difference with a 95% t interval and the seeds where the second run was better, worse or
equal (within 1e-9 of the return's scale).

    python -m mboa.bench.paired_tasks FIRST_DIR SECOND_DIR [--method mboa] [--write FILE.md]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from scipy import stats

CHECKPOINTS = (5, 10)


def curves(directory: Path, task: str, method: str) -> dict[int, np.ndarray]:
    """seed -> the returns of its episodes in order, from ``DIR/<task>.csv``."""
    rows: dict[int, list[tuple[int, float]]] = {}
    with open(directory / f"{task}.csv", newline="") as handle:
        for row in csv.DictReader(handle):
            if row["method"] == method:
                rows.setdefault(int(row["seed"]), []).append((int(row["episode"]), float(row["return"])))
    return {seed: np.array([r for _, r in sorted(pairs)]) for seed, pairs in rows.items()}


def measures(returns: np.ndarray) -> dict[str, float]:
    """The per-seed numbers compared: the mean return and the best so far at the checkpoints and the end."""
    best = np.maximum.accumulate(returns)
    out = {"mean return": float(np.mean(returns))}
    for k in CHECKPOINTS:
        if k <= len(returns):
            out[f"best at {k}"] = float(best[k - 1])
    out[f"best at {len(returns)}"] = float(best[-1])
    return out


def paired_rows(first: Path, second: Path, method: str) -> list[list[str]]:
    tasks = sorted(p.stem for p in first.glob("*.csv") if (second / p.name).exists())
    table = []
    for task in tasks:
        a, b = curves(first, task, method), curves(second, task, method)
        seeds = sorted(set(a) & set(b))
        if not seeds:
            continue
        ma, mb = [measures(a[s]) for s in seeds], [measures(b[s]) for s in seeds]
        scale = max(float(np.std(np.concatenate([a[s] for s in seeds]))), 1e-12)
        for name in ma[0]:
            x = np.array([m[name] for m in ma])
            y = np.array([m[name] for m in mb])
            d = y - x
            half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.nan
            better = int(np.sum(d > 1e-9 * scale))
            worse = int(np.sum(d < -1e-9 * scale))
            table.append(
                [
                    task,
                    name,
                    str(len(d)),
                    f"{np.mean(x):.4g}",
                    f"{np.mean(y):.4g}",
                    f"{np.mean(d):+.4g} (+-{half:.3g})",
                    f"{better}/{worse}/{len(d) - better - worse}",
                ]
            )
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    parser.add_argument("--method", default="mboa")
    parser.add_argument("--write", default=None, help="append the table to this Markdown file")
    args = parser.parse_args(argv)
    header = [
        "task",
        "measure",
        "seeds",
        "first: mean",
        "second: mean",
        "difference (95% CI)",
        "better/worse/tie",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in paired_rows(args.first, args.second, args.method)]
    text = "\n".join(lines)
    print(text)
    if args.write:
        with open(args.write, "a") as handle:
            handle.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
