"""Output folders: the lock never follows a planted link, and clean-up touches only the
temporaries this tool named."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hdfd_cli.errors import InputError
from hdfd_cli.io import atomic_path, write_json
from hdfd_cli.lock import LOCK_NAME, folder_lock, remove_orphans


def test_a_planted_lock_symlink_is_refused_and_its_target_untouched(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(victim)
    with pytest.raises(InputError, match="symbolic link"), folder_lock(out):
        pass
    assert victim.read_text() == "precious\n"


def test_infer_refuses_a_planted_lock_symlink_in_one_line(tmp_path):
    from fakes import make_triplet

    triplet = make_triplet(tmp_path / "t")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "pred"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(victim)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hdfd_cli",
            "-q",
            "infer",
            str(triplet),
            "--model",
            "sgbm",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert "symbolic link" in result.stderr and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1
    assert victim.read_text() == "precious\n"


def test_clean_up_removes_only_this_tools_temporaries(tmp_path):
    folder = tmp_path / "projects" / "thesis"
    folder.mkdir(parents=True)
    users = [
        folder / ".chapter3.tmp-backup.tex",
        folder / ".x.tmp-1a2b.png",
        folder / ".notes.hdfd-tmp-short.txt",
    ]
    for path in users:
        path.write_text("mine")
    ours = folder / ".disparity.hdfd-tmp-0123456789abcdef.pfm"
    ours.write_bytes(b"Pf\n")
    assert remove_orphans(tmp_path) == [ours]
    assert all(p.read_text() == "mine" for p in users)


def test_atomic_path_names_are_what_clean_up_recognises(tmp_path):
    with atomic_path(tmp_path / "a.json") as tmp:
        seen = tmp
        tmp.write_text("{}")
        assert remove_orphans(tmp_path) == [tmp]  # as a killed writer would leave it
        tmp.write_text("{}")
    assert seen.name.startswith(".a.hdfd-tmp-") and (tmp_path / "a.json").is_file()
    write_json(tmp_path / "b.json", {"x": np.float32(1.0).item()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]


def test_a_map_without_any_finite_value_is_never_written_as_a_result(tmp_path):
    from fakes import make_triplet

    from hdfd_cli.errors import HdfdError
    from hdfd_cli.methods.baselines import SGBMBaseline
    from hdfd_cli.steps import infer

    class Broken(SGBMBaseline):
        def predict(self, images):
            return np.full_like(super().predict(images), np.nan)

    triplet = make_triplet(tmp_path / "t")
    with pytest.raises(HdfdError, match="non-finite"):
        infer.infer(
            [triplet],
            Broken(max_disparity_px=16.0),
            tmp_path / "pred",
            infer.InferConfig(workers=1),
            progress=True,
        )
    assert not list((tmp_path / "pred").rglob("disparity.*"))


def test_a_float_image_with_nan_pixels_is_refused_naming_the_file(tmp_path):
    import cv2

    from hdfd_cli.errors import FormatError
    from hdfd_cli.io import read_image

    image = np.full((8, 8, 3), 0.5, np.float32)
    image[2, 3] = np.nan
    path = tmp_path / "left.tiff"
    cv2.imwrite(str(path), image)
    with pytest.raises(FormatError, match="left.tiff: 1 pixels are NaN"):
        read_image(path)


def _children(pid: int) -> set[int]:
    from pathlib import Path

    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text() if (task / "children").exists() else ""
        found |= {int(v) for v in text.split()}
    return found


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_synth_workers_die_with_a_killed_parent(tmp_path):
    import os
    import signal
    import time

    command = [
        sys.executable,
        "-m",
        "hdfd_cli",
        "-q",
        "synth",
        "--procedural",
        "--train",
        "200",
        "--test",
        "0",
        "--size",
        "256x128",
        "--workers",
        "2",
        "--seed",
        "3",
        "--out",
        str(tmp_path / "ds"),
    ]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        workers: set[int] = set()
        while time.monotonic() < deadline and len(workers) < 2:
            workers = _children(parent.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the workers never started"
        time.sleep(1.0)  # let them initialise (the death signal is set in the initializer)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)]
    finally:
        if parent.poll() is None:
            parent.kill()
