"""Seed table: each architecture's test metrics over training seeds (mean, spread, per seed).

Reads the JSON of ``hdfd evaluate --format json`` whose methods are run folders named ARCH
(seed 0, ``runs/ARCH``) and ARCH.sN (seed N, ``seeds/ARCH.sN``), and prints a markdown table
sorted by mean MAE, then the order the means give:

    python examples/paper/seed_table.py build/paper/tables/seeds.json
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

SEED_SUFFIX = re.compile(r"^(?P<arch>.+)\.s(?P<seed>\d+)$")
BAD_KEYS = ("bad_1px_pct", "bad_3px_pct", "bad_5px_pct")


def arch_and_seed(method: str) -> tuple[str, int]:
    """``"fusion.s2"`` → ``("fusion", 2)``; a name without the suffix is seed 0."""
    match = SEED_SUFFIX.match(method)
    return (match["arch"], int(match["seed"])) if match else (method, 0)


def group_rows(rows: list[dict]) -> dict[str, dict[int, dict]]:
    """Evaluate rows grouped as {arch: {seed: row}}."""
    groups: dict[str, dict[int, dict]] = {}
    for row in rows:
        arch, seed = arch_and_seed(row["method"])
        if seed in groups.setdefault(arch, {}):
            raise SystemExit(f"seed_table: {row['method']}: seed {seed} of {arch} twice")
        groups[arch][seed] = row
    return groups


def mean(values: list[float]) -> float:
    return sum(values) / len(values)


def table(groups: dict[str, dict[int, dict]]) -> list[str]:
    """Markdown lines: one row per arch, best mean MAE first."""
    lines = [
        "| Method | Seeds | MAE mean (px) | MAE spread (px) | MAE per seed (px) "
        "| >1 px (%) | >3 px (%) | >5 px (%) |",
        "|:---|---:|---:|---:|:---|---:|---:|---:|",
    ]
    ranked = sorted(groups, key=lambda a: mean([r["mae_px"] for r in groups[a].values()]))
    for arch in ranked:
        seeds = sorted(groups[arch])
        maes = [groups[arch][s]["mae_px"] for s in seeds]
        bads = [mean([groups[arch][s][k] for s in seeds]) for k in BAD_KEYS]
        per_seed = ", ".join(f"{s}: {m:.3f}" for s, m in zip(seeds, maes))
        lines.append(
            f"| {arch} | {len(seeds)} | {mean(maes):.3f} | {max(maes) - min(maes):.3f} "
            f"| {per_seed} | " + " | ".join(f"{b:.2f}" for b in bads) + " |"
        )
    order = " < ".join(ranked)
    lines += [
        "",
        f"Order of the mean MAE: {order}. Spread = max − min over the seeds; "
        ">N px columns are means over the seeds.",
    ]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("report", type=Path, help="hdfd evaluate --format json output")
    args = ap.parse_args()
    report = json.loads(args.report.read_text(encoding="utf-8"))
    lines = table(group_rows(report["rows"]))
    lines.append(
        f"{report['triplets']} test triplets; scoring as `hdfd evaluate`: "
        f"{report['policy']['averaging']}."
    )
    print("\n".join(lines))


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "seed_table.py")
