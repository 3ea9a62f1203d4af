"""How long `hdfd --help` takes, against bare Python and `import torch`, in one run.

Shell completion runs the program on every TAB, so start-up must stay near bare Python.

    .venv/bin/python bench/cli_startup.py [--repeat 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time


def _time(cmd: list[str], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=10)
    args = parser.parse_args()
    py = sys.executable
    probe = (
        "import sys; from hdfd_cli import cli; "
        "print(','.join(m for m in ('torch', 'cv2', 'numpy') if m in sys.modules) or '-')"
    )
    heavy = subprocess.run([py, "-c", probe], check=True, capture_output=True, text=True)
    bare = _time([py, "-c", "pass"], args.repeat)
    helps = _time([py, "-m", "hdfd_cli", "--help"], args.repeat)
    torch = _time([py, "-c", "import torch"], max(3, args.repeat // 3))
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    print(f"python -c pass          {bare * 1000:7.1f} ms")
    print(f"hdfd --help             {helps * 1000:7.1f} ms  ({helps / bare:.2f}x bare Python)")
    print(f"python -c 'import torch' {torch * 1000:6.1f} ms  ({torch / helps:.1f}x hdfd --help)")
    print(f"heavy modules imported by the CLI module: {heavy.stdout.strip()}")


if __name__ == "__main__":
    main()
