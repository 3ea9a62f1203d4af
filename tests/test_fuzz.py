"""Fuzzing every file hdfd reads: only `HdfdError` may escape, and the CLI prints one line.

Formats: PFM, PNG/TIFF, checkpoints (.pt, .safetensors), meta.json, manifest.json, and a run
folder's config.json and metrics.jsonl. Each gets 1000 derandomized (seeded, reproducible)
hypothesis cases mixing arbitrary bytes, byte-level mutations (flip, insert, delete,
truncate) of a valid file, and structured values (JSON of any shape, header fields).
Targets are the cheapest library entry that parses the file.
"""

from __future__ import annotations

import dataclasses
import functools
import io as stdio
import json
import logging
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import HdfdError
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint
from hdfd_cli.steps import train as train_module
from hdfd_cli.steps import train_state

CASES = 1000
FUZZ = settings(
    max_examples=CASES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

pytestmark = [pytest.mark.fuzz, pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """The folder the cases write into, with the triplet, dataset and run folder they parse
    (module-scoped: hypothesis runs every example of a test in one call of it)."""
    root = tmp_path_factory.mktemp("fuzz")
    io.write_triplet(
        root / "triplet", io.Triplet(left=np.full((4, 4, 3), 0.5, np.float32), meta={"a": 1})
    )
    io.write_triplet(
        root / "dataset" / "train" / "000000",
        io.Triplet(left=np.full((4, 4, 3), 0.5, np.float32), meta={}),
    )
    (root / "run").mkdir()
    (root / "run" / "last.pt").write_bytes(b"not a checkpoint")
    return root


def _png(pixels: np.ndarray, suffix: str = ".png") -> bytes:
    ok, data = cv2.imencode(suffix, pixels)
    assert ok
    return data.tobytes()


_RNG = np.random.default_rng(0)
PFM_SEEDS = [
    b"Pf\n3 2\n-1\n" + np.arange(6, dtype="<f4").tobytes(),
    b"PF\n2 2\n1.0\n" + np.arange(12, dtype=">f4").tobytes(),
    b"Pf \n4 1 \n-1.0\n" + np.ones(4, dtype="<f4").tobytes(),  # FlyingThings3D quirks
]
IMAGE_SEEDS = [
    (".png", _png(_RNG.integers(0, 256, (6, 5, 3), dtype=np.uint8))),
    (".png", _png(_RNG.integers(0, 65536, (4, 7), dtype=np.uint16))),
    (".tif", _png(_RNG.integers(0, 65536, (5, 4, 3), dtype=np.uint16), ".tif")),
    (".tif", _png(_RNG.integers(0, 256, (3, 3), dtype=np.uint8), ".tif")),
]


@functools.cache
def checkpoint_seeds() -> dict[str, bytes]:
    """An hdfd checkpoint per format, small (a few tensors, so mutations stay cheap): every
    field of the format, train state included; its weights do not fit the arch. Made on
    first use (in a temporary folder, removed at once), not at import."""
    model = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 1), torch.nn.BatchNorm2d(2))
    model.preset = "tiny"
    seeds = {}
    with tempfile.TemporaryDirectory(prefix="hdfd-fuzz-") as folder:
        for suffix in (".pt", ".safetensors"):
            path = Path(folder) / f"seed{suffix}"
            save_checkpoint(
                path,
                model,
                "dfd",
                {},
                metrics={"mae_px": 1.0},
                train_state={"step": 3, "rng": torch.zeros(4)},
            )
            seeds[suffix] = path.read_bytes()
    return seeds


@st.composite
def mutated(draw, seeds: list[bytes]) -> bytes:
    """A seed file with 1–8 byte-level edits (flip, overwrite, insert, delete, truncate)."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(1, 8))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[at] = draw(st.integers(0, 255))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and data:
            del data[at : at + draw(st.integers(1, 64))]
        elif op == "truncate":
            del data[at:]
    return bytes(data)


def file_bytes(seeds: list[bytes]) -> st.SearchStrategy[bytes]:
    """Mostly mutations of valid files, some arbitrary bytes (with a valid-looking start)."""
    heads = st.sampled_from([s[:8] for s in seeds] + [b""])
    noise = st.tuples(heads, st.binary(max_size=256)).map(lambda t: t[0] + t[1])
    return st.one_of(mutated(seeds), mutated(seeds), mutated(seeds), noise)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=20,
)


def _only_hdfd_errors(call) -> None:
    try:
        call()
    except HdfdError as err:
        text = str(err)
        assert text and "\n" not in text, repr(text)


def _write(work: Path, name: str, data: bytes) -> Path:
    path = work / name
    path.write_bytes(data)
    return path


# ----------------------------------------------------------------------------- PFM


@st.composite
def pfm_headers(draw) -> bytes:
    magic = draw(st.sampled_from([b"Pf", b"PF", b"pf", b"P5", b""]))
    dims = draw(
        st.sampled_from(
            [b"3 2", b"0 4", b"-3 2", b"99999999 99999999", b"3", b"a b", b"3 2 1", b"1 1"]
        )
    )
    scale = draw(st.sampled_from([b"-1", b"1.0", b"0", b"nan", b"inf", b"x", b"-1e-40"]))
    ends = draw(st.sampled_from([b"\n", b"\r\n", b" \n", b""]))
    return magic + ends + dims + ends + scale + ends + draw(st.binary(max_size=64))


@FUZZ
@given(st.one_of(file_bytes(PFM_SEEDS), pfm_headers()))
@example(b"Pf\n1 1\n-1\n" + b"\x00" * 3)
def test_fuzz_pfm(work, data):
    _only_hdfd_errors(lambda: io.read_pfm(_write(work, "fuzz.pfm", data)))


# ----------------------------------------------------------------------------- PNG / TIFF


@FUZZ
@given(st.sampled_from([".png", ".tif"]), file_bytes([s for _, s in IMAGE_SEEDS]))
def test_fuzz_png_tiff(work, suffix, data):
    path = _write(work, f"fuzz{suffix}", data)
    _only_hdfd_errors(lambda: io.read_image(path))


# ----------------------------------------------------------------------------- checkpoints


def _payload_strategy():
    """torch.save'd dicts with hdfd's fields holding values of any shape."""
    fields = st.fixed_dictionaries(
        {},
        optional={
            "format_version": st.one_of(st.integers(-2, 3), JSON_VALUES),
            "arch": st.one_of(st.sampled_from(["dfd", "fusion", "nope"]), JSON_VALUES),
            "preset": st.one_of(st.sampled_from(["tiny", "paper"]), JSON_VALUES),
            "config": st.one_of(st.just({}), JSON_VALUES),
            "state_dict": st.one_of(st.just({"w": torch.zeros(2)}), JSON_VALUES),
            "train_state": JSON_VALUES,
            "metrics": JSON_VALUES,
        },
    )
    return st.one_of(fields, JSON_VALUES)


def _saved(payload) -> bytes:
    buffer = stdio.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


@FUZZ
@given(
    st.one_of(
        st.deferred(lambda: file_bytes([checkpoint_seeds()[".pt"]])),
        _payload_strategy().map(_saved),
    )
)
def test_fuzz_checkpoint_pt(work, data):
    _only_hdfd_errors(lambda: load_checkpoint(_write(work, "fuzz.pt", data)))


@st.composite
def safetensors_metadata(draw) -> bytes:
    """A safetensors file whose metadata strings are drawn (values of any JSON shape)."""
    from safetensors.torch import save

    keys = ["format_version", "arch", "preset", "config", "metrics", "train_state"]
    metadata = {
        k: draw(
            st.one_of(
                st.sampled_from(["1", "dfd", "tiny", "{}", "[", '{"a": 1}']),
                JSON_VALUES.map(json.dumps),
            )
        )
        for k in keys
        if draw(st.booleans())
    }
    return save({"w": torch.zeros(2)}, metadata=metadata)


@FUZZ
@given(
    st.one_of(
        st.deferred(lambda: file_bytes([checkpoint_seeds()[".safetensors"]])),
        safetensors_metadata(),
    )
)
def test_fuzz_checkpoint_safetensors(work, data):
    _only_hdfd_errors(lambda: load_checkpoint(_write(work, "fuzz.safetensors", data)))


# ----------------------------------------------------------------------------- JSON files


def json_file_bytes(valid: bytes) -> st.SearchStrategy[bytes]:
    """Mutations of a valid file, JSON of any shape, and pathological text."""
    shapes = JSON_VALUES.map(lambda v: json.dumps(v).encode())
    odd = st.sampled_from([b"", b"[" * 5000, b'{"a":' * 3000, b"\xff\xfe", b"NaN", b"1e999"])
    return st.one_of(mutated([valid]), shapes, odd)


META_SEED = json.dumps({"a": 1}, indent=2).encode() + b"\n"


@FUZZ
@given(json_file_bytes(META_SEED))
def test_fuzz_meta_json(work, data):
    (work / "triplet" / "meta.json").write_bytes(data)
    _only_hdfd_errors(lambda: io.read_triplet(work / "triplet", images=("left",)))


MANIFEST_SEED = json.dumps(
    {
        "counts": {"train": 1, "test": 0},
        "samples": {"train": [{"name": "000000", "frame": "train/000000"}], "test": []},
    }
).encode()


@FUZZ
@given(
    st.one_of(
        json_file_bytes(MANIFEST_SEED),
        JSON_VALUES.map(lambda v: json.dumps({"samples": v}).encode()),
    )
)
def test_fuzz_manifest_json(work, data):
    (work / "dataset" / "manifest.json").write_bytes(data)
    _only_hdfd_errors(lambda: io.find_triplets([work / "dataset"]))


CTX = train_module.DistContext(0, 1, 0, torch.device("cpu"))
TRAIN_CONFIG = train_module.TrainConfig(preset="tiny", steps=3)
CONFIG_SEED = json.dumps(
    {"train": json.loads(json.dumps(dataclasses.asdict(TRAIN_CONFIG)))}, indent=2
).encode()


@FUZZ
@given(
    st.one_of(
        json_file_bytes(CONFIG_SEED), JSON_VALUES.map(lambda v: json.dumps({"train": v}).encode())
    )
)
def test_fuzz_config_json(work, data):
    run = work / "run"
    (run / "config.json").write_bytes(data)
    _only_hdfd_errors(lambda: train_state.prepare_run_dir(run, TRAIN_CONFIG, True, False, CTX))


METRICS_SEED = b"".join(
    json.dumps({"kind": "step", "step": s, "loss": 1.0 / s}).encode() + b"\n" for s in range(1, 6)
)


@FUZZ
@given(
    st.one_of(
        mutated([METRICS_SEED]),
        st.lists(json_file_bytes(METRICS_SEED[:40]), max_size=5).map(b"\n".join),
    ),
    st.integers(0, 6),
)
def test_fuzz_metrics_jsonl(work, data, step):
    run = work / "run"
    (run / "metrics.jsonl").write_bytes(data)
    _only_hdfd_errors(lambda: train_state.truncate_metrics(run, step))
    for line in (run / "metrics.jsonl").read_text(encoding="utf-8").splitlines():
        assert json.loads(line).get("step", 0) <= step  # what is kept is whole, not ahead


# ----------------------------------------------------------------------------- the CLI


def _main(monkeypatch, capfd, args: list[str]) -> tuple[int, str]:
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    monkeypatch.setattr(sys, "argv", ["hdfd", "-q", *args])
    try:
        with pytest.raises(SystemExit) as info:
            cli.main()
    finally:  # the CLI configures the root logger; leave it as the other tests expect
        root.handlers[:], root.level = saved[0], saved[1]
        logging.captureWarnings(False)
    return info.value.code, capfd.readouterr().err


def _corrupt(seed: bytes, at: int) -> bytes:
    return seed[:at] + bytes(b ^ 0x5A for b in seed[at : at + 24]) + seed[at + 24 :]


@pytest.mark.parametrize(
    "case", ["pfm", "png", "tif", "pt", "safetensors", "meta", "manifest", "config"]
)
def test_cli_prints_one_line_on_damaged_files(case, tmp_path, monkeypatch, capfd):
    image = tmp_path / "l.png"
    io.write_image(image, np.full((8, 8, 3), 0.5, np.float32))
    disparity = tmp_path / "d.pfm"
    io.write_pfm(disparity, np.full((8, 8), 3.0, np.float32))
    synth = [
        "synth",
        "--image",
        str(image),
        "--disparity",
        str(disparity),
        "--focus-disparity",
        "1",
        "--max-kernel",
        "3",
        "--out",
        str(tmp_path / "o.png"),
    ]
    data = tmp_path / "data"
    io.write_triplet(
        data / "test" / "000000",
        io.Triplet(
            left=np.full((16, 16, 3), 0.5, np.float32),
            right=np.full((16, 16, 3), 0.5, np.float32),
            disparity=np.full((16, 16), 2.0, np.float32),
            meta={},
        ),
    )
    evaluate = ["evaluate", str(data), "--baseline", "sgbm", "--workers", "1"]
    if case == "pfm":
        disparity.write_bytes(PFM_SEEDS[0][:-5])
        args = synth
    elif case in ("png", "tif"):
        image = image.with_suffix(f".{case}")
        image.write_bytes(_corrupt(dict(IMAGE_SEEDS)[f".{case}"], 30)[:60])
        args = [*synth[:2], str(image), *synth[3:]]
    elif case in ("pt", "safetensors"):
        model = tmp_path / f"m.{case}"
        model.write_bytes(_corrupt(checkpoint_seeds()[f".{case}"], 200))
        args = ["infer", str(data), "--model", str(model), "--out", str(tmp_path / "pred")]
    elif case == "meta":
        (data / "test" / "000000" / "meta.json").write_bytes(b"[" * 5000)
        args = evaluate
    elif case == "manifest":
        (data / "manifest.json").write_bytes(b'{"samples": [1, 2]}')
        args = evaluate
    else:
        run = tmp_path / "run"
        run.mkdir()
        (run / "config.json").write_bytes(CONFIG_SEED[:50])
        (run / "last.pt").write_bytes(b"PK\x03\x04")
        args = [
            "train",
            str(data),
            "--preset",
            "tiny",
            "--steps",
            "3",
            "--out",
            str(run),
            "--resume",
        ]
    code, err = _main(monkeypatch, capfd, args)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("hdfd: error: "), err
