"""Dataset synthesis: source detection on miniature trees, skips, seeds, workers, resume, CLI."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli.app import cli
from hdfd_cli.errors import InputError
from hdfd_cli.synth import datasets
from hdfd_cli.synth.datasets import SynthConfig, synthesize, synthesize_image

W, H = 48, 32


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((H, W, 3)) * 255).astype(np.uint8)


def _disparity(seed: int, lo: float = 3.0, hi: float = 30.0) -> np.ndarray:
    d = np.full((H, W), lo, np.float32)
    d[8:24, 10 + seed % 5 : 30] = hi
    return d


def _write_pfm_ft3d(path: Path, d: np.ndarray) -> None:
    """FlyingThings3D-style header: trailing spaces, '-1.0' scale, rows bottom-to-top."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = b"Pf \n%d %d \n-1.0\n" % (d.shape[1], d.shape[0])
    path.write_bytes(header + np.ascontiguousarray(d[::-1], "<f4").tobytes())


def _write_pfm_cv2(path: Path, d: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), d):
        io.write_pfm(path, d)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _make_ft3d_full(root: Path) -> dict[str, np.ndarray]:
    """TRAIN: 6 good + 3 bad frames + 1 listed unused; TEST: 3 good frames."""
    truth = {}
    frames = [("TRAIN", "A", "0000", f"{i:04d}") for i in range(6, 16)]
    frames += [("TEST", "B", "0001", f"{i:04d}") for i in range(6, 9)]
    writers = [_write_pfm_ft3d, _write_pfm_cv2, io.write_pfm]
    for n, (split, letter, seq, num) in enumerate(frames):
        d = _disparity(n)
        if (split, num) == ("TRAIN", "0007"):
            d[0, 0] = -1.0
        if (split, num) == ("TRAIN", "0008"):
            d[5, 5] = 120.0
        if (split, num) == ("TRAIN", "0009"):
            d[3, 3] = np.nan
        rel = Path(split, letter, seq)
        for side in ("left", "right"):
            _write_png(root / "frames_cleanpass" / rel / side / f"{num}.png", _image(n))
        writers[n % 3](root / "disparity" / rel / "left" / f"{num}.pfm", d)
        truth[f"{rel.as_posix()}/left/{num}"] = d
    (root / "all_unused_files.txt").write_text("TRAIN/A/0000/left/0010.png\n")
    return truth


def _tree_digest(out: Path) -> dict[str, str]:
    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file()
    }


CFG = SynthConfig(train=3, test=2, seed=4, size=(96, 64))


@pytest.mark.slow
def test_procedural_bytes_do_not_depend_on_workers(tmp_path):
    one = synthesize(None, tmp_path / "w1", CFG, progress=True)
    two = synthesize(
        None, tmp_path / "w2", SynthConfig(**{**CFG.__dict__, "workers": 2}), progress=True
    )
    assert one.counts == two.counts == {"train": 3, "test": 2}
    assert one.manifest is not None and two.manifest is not None
    digest = _tree_digest(tmp_path / "w1")
    assert digest == _tree_digest(tmp_path / "w2")
    assert len([k for k in digest if k.endswith("meta.json")]) == 5
    t = io.read_triplet(tmp_path / "w1" / "train" / "000000", need_disparity=True)
    assert t.left.shape == (64, 96, 3) and t.disparity.shape == (64, 96)
    meta = t.meta
    assert meta["max_kernel_px"] in datasets.KERNEL_SIZES_PX
    assert meta["K"] == pytest.approx(
        (meta["max_kernel_px"] - 1)
        / 2
        / max(
            abs(np.nanmax(t.disparity) - meta["focus_disparity_px"]),
            abs(np.nanmin(t.disparity) - meta["focus_disparity_px"]),
        ),
        rel=1e-5,
    )
    assert 300 <= meta["noise_peak_photons"] <= 3000
    assert meta["seed"] == [4, 0, 0]


@pytest.mark.slow
def test_shards_and_seed(tmp_path):
    for i in range(2):
        cfg = SynthConfig(**{**CFG.__dict__, "shard": (i, 2)})
        summary = synthesize(None, tmp_path / "sh", cfg, progress=True)
        assert (summary.manifest is None) == (i == 0)
    full = synthesize(None, tmp_path / "full", CFG, progress=True)
    assert _tree_digest(tmp_path / "sh") == _tree_digest(full.out)
    other = synthesize(
        None, tmp_path / "seed5", SynthConfig(**{**CFG.__dict__, "seed": 5}), progress=True
    )
    a = (tmp_path / "full/train/000000/defocus.png").read_bytes()
    assert a != (other.out / "train/000000/defocus.png").read_bytes()


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_result(tmp_path, monkeypatch):
    reference = synthesize(None, tmp_path / "ref", CFG, progress=True)
    real_write = io.write_triplet
    calls = {"n": 0}

    def dying_write(folder, triplet, bits=16):
        calls["n"] += 1
        if calls["n"] == 3:  # die half-way through writing the third sample
            (Path(folder)).mkdir(parents=True, exist_ok=True)
            io.write_image(Path(folder) / "left.png", triplet.left)
            raise KeyboardInterrupt
        return real_write(folder, triplet, bits)

    monkeypatch.setattr(datasets.io, "write_triplet", dying_write)
    with pytest.raises(KeyboardInterrupt):
        synthesize(None, tmp_path / "run", CFG, progress=True)
    assert not (tmp_path / "run" / "manifest.json").exists()
    monkeypatch.setattr(datasets.io, "write_triplet", real_write)
    resumed = synthesize(None, tmp_path / "run", CFG, progress=True)
    assert resumed.already_done == 2 and resumed.written == 3
    assert _tree_digest(tmp_path / "run") == _tree_digest(reference.out)
    again = synthesize(None, tmp_path / "run", CFG, progress=True)
    assert again.written == 0
    redo = synthesize(
        None, tmp_path / "run", SynthConfig(**{**CFG.__dict__, "overwrite": True}), progress=True
    )
    assert redo.written == 5 and _tree_digest(tmp_path / "run") == _tree_digest(reference.out)


def test_flyingthings_full_tree_ingests_and_counts_skips(tmp_path):
    truth = _make_ft3d_full(tmp_path / "ft3d")
    cfg = SynthConfig(train=5, test=3, seed=1, noise=False)
    summary = synthesize(tmp_path / "ft3d", tmp_path / "out", cfg, progress=True)
    assert summary.counts == {"train": 5, "test": 3}
    skipped = summary.skipped["train"]
    assert skipped["listed in all_unused_files.txt"] == 1
    assert sum(v for k, v in skipped.items() if k != "listed in all_unused_files.txt") <= 3
    manifest = io.read_json(tmp_path / "out" / "manifest.json")
    assert manifest["source"] == "flyingthings3d" and manifest["counts"]["train"] == 5
    frames = set()
    for folder in io.find_triplets([tmp_path / "out"]):
        t = io.read_triplet(folder, need_disparity=True)
        frames.add(t.meta["frame"])
        np.testing.assert_array_equal(t.disparity, truth[t.meta["frame"]])
        assert t.meta["noise_peak_photons"] is None
    assert "TRAIN/A/0000/left/0010" not in frames
    assert not frames & {
        "TRAIN/A/0000/left/0007",
        "TRAIN/A/0000/left/0008",
        "TRAIN/A/0000/left/0009",
    }


def test_flyingthings_bad_frames_are_counted_by_reason(tmp_path):
    _make_ft3d_full(tmp_path / "ft3d")
    with pytest.raises(InputError) as info:  # 20 asked, 6 usable: refused, nothing written
        synthesize(
            tmp_path / "ft3d",
            tmp_path / "out",
            SynthConfig(train=20, test=0, noise=False),
            progress=True,
        )
    assert "only 6 usable train frames, asked for 20" in str(info.value)
    for reason in (
        "1 listed in all_unused_files.txt",
        "1 max disparity >= 100 px",
        "1 negative disparity",
        "1 non-finite disparity",
        "at most 6",
    ):
        assert reason in str(info.value)
    assert not (tmp_path / "out").exists()
    summary = synthesize(
        tmp_path / "ft3d",
        tmp_path / "out",
        SynthConfig(train=6, test=0, noise=False),
        progress=True,
    )
    assert summary.counts["train"] == 6
    assert summary.skipped["train"]["listed in all_unused_files.txt"] == 1


def test_flyingthings_subset_negative_disparity_made_positive(tmp_path):
    root = tmp_path / "subset"
    truth = {}
    for part, n in (("train", 3), ("val", 2)):
        for i in range(n):
            name = f"{i:07d}"
            for side in ("left", "right"):
                _write_png(root / part / "image_clean" / side / f"{name}.png", _image(i))
            d = _disparity(i)
            _write_pfm_ft3d(root / part / "disparity" / "left" / f"{name}.pfm", -d)
            truth[f"{part}/{name}"] = d
    summary = synthesize(
        root, tmp_path / "out", SynthConfig(train=3, test=2, noise=False), progress=True
    )
    assert summary.counts == {"train": 3, "test": 2}
    for folder in io.find_triplets([tmp_path / "out"]):
        t = io.read_triplet(folder, need_disparity=True)
        np.testing.assert_array_equal(t.disparity, truth[t.meta["frame"]])
        assert t.meta["frame_meta"]["disparity_negated"] is True
    assert io.read_json(tmp_path / "out" / "manifest.json")["source"] == "flyingthings3d-subset"


def test_middlebury_inf_stays_invalid_and_is_filled_for_rendering(tmp_path):
    root = tmp_path / "mb"
    for i, name in enumerate(("Adirondack-perfect", "Bicycle1-perfect", "Cable-perfect")):
        _write_png(root / name / "im0.png", _image(i))
        _write_png(root / name / "im1.png", _image(i + 10))
        d = _disparity(i)
        d[:, 40:] = np.inf
        gt = "disp0GT.pfm" if i else "disp0.pfm"
        io.write_pfm(root / name / gt, d)
    summary = synthesize(
        root, tmp_path / "out", SynthConfig(train=2, test=1, noise=False), progress=True
    )
    assert summary.counts == {"train": 2, "test": 1}
    for folder in io.find_triplets([tmp_path / "out"]):
        t = io.read_triplet(folder, need_disparity=True)
        assert np.isinf(t.disparity[:, 40:]).all() and np.isfinite(t.disparity[:, :40]).all()
        assert np.isfinite(t.defocus).all()
    assert io.read_json(tmp_path / "out" / "manifest.json")["source"] == "middlebury2014"


def test_fill_invalid_disparity_takes_the_farther_row_neighbour():
    d = np.array(
        [[5.0, np.inf, np.inf, 9.0], [np.inf, 7.0, np.nan, np.inf], [np.inf] * 4], np.float32
    )
    f = datasets.fill_invalid_disparity(d)
    np.testing.assert_array_equal(f, [[5, 5, 5, 9], [7, 7, 7, 7], [5, 5, 5, 5]])


def test_unknown_tree_names_the_layouts(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "a.txt").write_text("x")
    with pytest.raises(InputError, match="FlyingThings3D full.*Middlebury"):
        synthesize(tmp_path / "junk", tmp_path / "out", CFG)


def test_cli_single_image_and_procedural(tmp_path):
    _write_png(tmp_path / "L.png", _image(0))
    io.write_pfm(tmp_path / "D.pfm", _disparity(0))
    runner = CliRunner()
    args = [
        "synth",
        "--image",
        str(tmp_path / "L.png"),
        "--disparity",
        str(tmp_path / "D.pfm"),
        "--focus-disparity",
        "3",
        "--max-kernel",
        "9",
        "--out",
        str(tmp_path / "X.png"),
    ]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(tmp_path / "X.png")
    out = io.read_image(tmp_path / "X.png")
    src = io.read_image(tmp_path / "L.png")
    near = _disparity(0) > 3
    assert np.abs(out - src)[near].mean() > 0.05  # the near block is blurred
    assert np.abs(out - src)[:, :5].max() < 1e-4  # in focus, > r_max from the block: kept
    result = runner.invoke(
        cli,
        [
            "-q",
            "synth",
            "--procedural",
            "--out",
            str(tmp_path / "ds"),
            "--train",
            "1",
            "--test",
            "1",
            "--size",
            "96x64",
        ],
    )
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(tmp_path / "ds")
    assert (tmp_path / "ds" / "manifest.json").is_file()
    result = runner.invoke(
        cli,
        [
            "-q",
            "synth",
            "--procedural",
            "--out",
            str(tmp_path / "n"),
            "--train",
            "0",
            "--test",
            "1",
            "--size",
            "96x64",
            "--noise-peak",
            "50",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (
        io.read_json(tmp_path / "n" / "test" / "000000" / "meta.json")["noise_peak_photons"] == 50.0
    )
    result = runner.invoke(cli, ["synth", "--out", str(tmp_path / "z")])
    assert result.exit_code == 2


def test_procedural_disparity_range_follows_the_frame_width_by_default(tmp_path):
    small = SynthConfig(train=4, test=0, size=(256, 128))
    assert datasets.resolved_max_disparity_px(small, procedural=True) == pytest.approx(
        100.0 * 256 / 960
    )
    assert datasets.resolved_max_disparity_px(small, procedural=False) == 100.0
    source = datasets.Procedural(None, small)
    tops = [float(source.load(ref).disparity_px.max()) for ref in source.frames("train")]
    assert max(tops) <= 0.96 * 100.0 * 256 / 960 + 1e-3
    summary = synthesize(
        None, tmp_path / "ds", SynthConfig(train=1, test=0, size=(96, 64)), progress=True
    )
    manifest = io.read_json(summary.manifest)
    assert manifest["parameters"]["max_disparity_px"] == pytest.approx(10.0)


def test_explicit_max_disparity_draws_the_same_scenes_as_before():
    """--max-disparity 32 at 256x128 (the paper Makefile's setting) keeps its scene range."""
    from hdfd_cli.synth import scenes

    cfg = SynthConfig(train=2, test=0, size=(256, 128), max_disparity_px=32.0)
    source = datasets.Procedural(None, cfg)
    for ref in source.frames("train"):
        frame = source.load(ref)
        scene_cfg = scenes.SceneConfig(
            width=256, height=128, disparity_min_px=2.0, disparity_max_px=0.96 * 32.0
        )
        views = scenes.render_stereo(scenes.make_scene(frame.meta["scene_seed"], scene_cfg))
        assert np.array_equal(views.left, frame.left)
        assert np.array_equal(views.disparity_left.astype(np.float32), frame.disparity_px)


def test_fixed_optics_keep_focus_and_aperture_and_the_rest_of_each_sample(tmp_path):
    """--focus-disparity / --aperture-k: one camera for every sample; noise draws unchanged."""
    base = SynthConfig(train=3, test=1, seed=2, size=(96, 64))
    fixed = SynthConfig(**{**base.__dict__, "focus_disparity_px": 0.0, "aperture_k": 0.25})
    for split, index in (("train", 0), ("train", 2), ("test", 0)):
        d = _disparity(index, lo=2.0, hi=10.0)
        drawn = datasets.sample_parameters(base, split, index, d)
        camera = datasets.sample_parameters(fixed, split, index, d)
        assert camera["focus_disparity_px"] == 0.0 and camera["K"] == 0.25
        assert camera["max_blur_radius_px"] == pytest.approx(0.25 * float(d.max()))
        assert camera["max_kernel_px"] == 2 * int(np.ceil(0.25 * float(d.max()))) + 1
        assert camera["noise_peak_photons"] == drawn["noise_peak_photons"]
        assert drawn["focus_disparity_px"] != 0.0 and drawn["K"] != 0.25
    kernel = SynthConfig(**{**base.__dict__, "focus_disparity_px": 5.0, "max_kernel_px": 9})
    params = datasets.sample_parameters(kernel, "train", 1, _disparity(1, lo=2.0, hi=10.0))
    assert params["max_kernel_px"] == 9 and params["max_blur_radius_px"] == 4.0
    assert params["K"] == pytest.approx(4.0 / 5.0)  # the far end, 10 px, is 5 px from focus
    both = SynthConfig(**{**base.__dict__, "max_kernel_px": 9, "aperture_k": 0.2})
    with pytest.raises(InputError, match="not both"):
        synthesize(None, tmp_path / "both", both)


def test_cli_fixed_optics_dataset(tmp_path):
    runner = CliRunner()
    out = tmp_path / "cam"
    args = [
        "-q",
        "synth",
        "--procedural",
        "--out",
        str(out),
        "--train",
        "2",
        "--test",
        "0",
        "--size",
        "96x64",
        "--focus-disparity",
        "0",
        "--aperture-k",
        "0.3",
    ]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    for name in ("000000", "000001"):
        meta = io.read_json(out / "train" / name / "meta.json")
        assert meta["focus_disparity_px"] == 0.0 and meta["K"] == 0.3
    manifest = io.read_json(out / "manifest.json")
    assert manifest["parameters"]["aperture_k"] == 0.3
    assert manifest["parameters"]["focus_disparity_px"] == 0.0
    result = runner.invoke(cli, [*args[:-2], "--max-kernel", "9", "--aperture-k", "0.3"])
    assert isinstance(result.exception, InputError) and "not both" in str(result.exception)
    bad = runner.invoke(cli, ["synth", "--image", "x", "--aperture-k", "0.3", "--out", "y"])
    assert bad.exit_code == 2


SMALL = SynthConfig(train=2, test=0, seed=3, size=(48, 32))
"""Two 48×32 procedural training samples."""


def test_unknown_scene_preset_is_named(tmp_path):
    with pytest.raises(InputError, match="unknown scene preset 'nope'; choose from flying"):
        synthesize(None, tmp_path / "ds", SynthConfig(train=1, test=0, scene_preset="nope"))
    assert not (tmp_path / "ds").exists()


def test_zero_samples_is_named(tmp_path):
    with pytest.raises(InputError, match="nothing to synthesize"):
        synthesize(None, tmp_path / "ds", SynthConfig(train=0, test=0))


def test_synth_image_refuses_negative_disparity(tmp_path):
    rgb = np.full((16, 16, 3), 0.5, np.float32)
    io.write_image(tmp_path / "l.png", rgb)
    d = np.full((16, 16), 5.0, np.float32)
    d[3, 3] = -2.0
    io.write_pfm(tmp_path / "d.pfm", d)
    with pytest.raises(InputError, match="d.pfm: disparity has negative values"):
        synthesize_image(tmp_path / "l.png", tmp_path / "d.pfm", tmp_path / "o.png", 5.0, 7)
    assert not (tmp_path / "o.png").exists()


def test_fewer_usable_frames_than_asked_is_refused(tmp_path):
    root = tmp_path / "midd"
    for i in range(3):
        scene = root / f"Scene{i}"
        scene.mkdir(parents=True)
        rgb = np.full((16, 24, 3), 0.3 + 0.1 * i, np.float32)
        io.write_image(scene / "im0.png", rgb)
        io.write_image(scene / "im1.png", rgb)
        io.write_pfm(scene / "disp0GT.pfm", np.full((16, 24), 4.0, np.float32))
    with pytest.raises(InputError, match=r"only 3 usable train frames, asked for 750 .*at most 3"):
        synthesize(root, tmp_path / "out", SynthConfig(train=750, test=1, noise=False))
    assert not (tmp_path / "out").exists()


def test_smaller_rerun_removes_the_samples_beyond_the_manifest(tmp_path):
    out = tmp_path / "ds"
    big = SynthConfig(**{**SMALL.__dict__, "train": 4, "test": 2})
    synthesize(None, out, big, progress=True)
    small = SynthConfig(**{**SMALL.__dict__, "train": 2, "test": 1})
    synthesize(None, out, small, progress=True)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"train": 2, "test": 1}
    found = io.find_triplets([out])
    assert [f"{p.parent.name}/{p.name}" for p in found] == [
        "test/000000",
        "train/000000",
        "train/000001",
    ]


def test_folders_the_manifest_does_not_list_are_not_part_of_the_dataset(tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    out = tmp_path / "ds"
    synthesize(None, out, SMALL, progress=True)
    stray = out / "train" / "000009"  # e.g. left by an older hdfd or copied in by hand
    io.write_triplet(stray, io.Triplet(left=np.full((32, 48, 3), 0.5, np.float32), meta={}))
    assert stray not in io.find_triplets([out])
    assert len(io.find_triplets([out])) == 2
    assert "1 triplet folder(s) not in manifest.json ignored" in caplog.text
