"""Keep a training run's resumable state in the repository, and sum its progress.

    python examples/hybrid/save_state.py --run build/hybrid/runs/hybrid-world \\
        --state examples/hybrid/state

Copies ``last.pt`` (weights, Adam moments, scheduler, RNG, counters: what ``--resume``
needs) and ``config.json`` into ``--state`` and updates ``progress.json`` there: the step
reached, and the training hours summed over the step records of ``metrics.jsonl`` newer than
the step saved last time (each record covers ``log_every`` steps of ``batch_size`` patches at
its ``patches_per_s``). `make -C examples/hybrid stage3` restores the state into an empty run
folder and resumes it, so training accumulates across sessions and machines.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def slice_hours(run: Path, after_step: int, up_to_step: int) -> float:
    """Training hours of the step records of run/metrics.jsonl past ``after_step`` and not
    past ``up_to_step`` (the step the saved checkpoint holds). A record slower than a
    quarter of the slice's median rate spans a pause (the process stopped with SIGSTOP
    while a test suite ran) and counts at that quarter rate, not at its wall time."""
    config = json.loads((run / "config.json").read_text())["train"]
    per_record = config["log_every"] * config["batch_size"]
    metrics = run / "metrics.jsonl"
    lines = metrics.read_text().splitlines() if metrics.is_file() else []
    rates = []
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if record.get("kind") != "step" or not after_step < record.get("step", 0) <= up_to_step:
            continue
        rate = record.get("patches_per_s") or 0.0
        if rate > 0:
            rates.append(rate)
    if not rates:
        return 0.0
    floor = 0.25 * sorted(rates)[len(rates) // 2]
    return sum(per_record / max(rate, floor) for rate in rates) / 3600.0


def checkpoint_step(path: Path) -> int:
    """The optimizer step a ``last.pt`` holds (what ``--resume`` continues from)."""
    from hdfd_cli.models.checkpoint import load_checkpoint

    _, info = load_checkpoint(path)
    return int(info["train_state"]["step"])


def main() -> None:
    from hdfd_cli.io import atomic_path, write_json

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--state", type=Path, required=True)
    args = parser.parse_args()
    if not (args.run / "last.pt").is_file():
        raise SystemExit(f"{args.run}: no last.pt to save")
    args.state.mkdir(parents=True, exist_ok=True)
    progress_path = args.state / "progress.json"
    progress = (
        json.loads(progress_path.read_text())
        if progress_path.is_file()
        else {"steps": 0, "hours": 0.0, "slices": []}
    )
    step = checkpoint_step(args.run / "last.pt")
    if step == progress["steps"] and (args.state / "last.pt").is_file():
        # nothing trained since the last save (a finished run resumed): no empty slice
        print(f"{args.state}: step {step}, already saved")
        return
    hours = slice_hours(args.run, progress["steps"], step)
    for name in ("last.pt", "config.json"):
        with atomic_path(args.state / name) as tmp:
            shutil.copyfile(args.run / name, tmp)
    progress["slices"].append(
        {
            "from_step": progress["steps"],
            "to_step": step,
            "hours": round(hours, 3),
            "saved": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        }
    )
    progress["steps"] = step
    progress["hours"] = round(progress["hours"] + hours, 3)
    write_json(progress_path, progress)
    print(
        f"{args.state}: step {step}, {progress['hours']:.2f} h in {len(progress['slices'])} slices"
    )


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "save_state.py")
