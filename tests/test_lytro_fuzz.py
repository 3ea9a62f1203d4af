"""Malformed metadata never escapes as anything but `HdfdError` (property-based, hypothesis).

Each case takes a valid F01 or Illum frame (container, metadata, private metadata) or white-image
TXT, changes one value, type or piece of structure anywhere in the JSON, rebuilds the container
byte-exact with fresh SHA-1 names, and parses it: the parser must either succeed or raise
`HdfdError` naming the file. Parser-level (tiny raw images), so 2000 cases take seconds.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdfd_cli.errors import FormatError, HdfdError
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import decode as lf
from hdfd_cli.lightfield import sim as lfsim

WHERE = Path("fuzz.lfp")


def _frame(generation: str) -> tuple[lytro.FrameInfo, np.ndarray]:
    spec = lfsim.camera_spec(generation)
    plan = lfsim.plan_capture(spec, sensor_wh=(16, 8))
    info = lfsim.frame_info(spec, plan)
    raw = np.random.default_rng(0).integers(0, 1 << info.raw.bits, (8, 16), dtype=np.uint16)
    return info, raw


BASE = {g: _frame(g) for g in ("F01", "ILLUM")}
RAW_BYTES = {
    g: lytro.pack_raw(raw, info.raw.bits, info.raw.endianness) for g, (info, raw) in BASE.items()
}
DOCS = {
    g: dict(zip(("meta", "private"), lytro.build_frame_metadata(info), strict=True))
    for g, (info, _raw) in BASE.items()
}


def _paths(node, prefix=()):
    """Every path (tuple of keys/indices) to a node of a JSON document, the root included."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


PATHS = {(g, d): list(_paths(doc)) for g, docs in DOCS.items() for d, doc in docs.items()}
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(-(2**40), 2**40)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=6)
)
JSON = (
    SCALARS
    | st.lists(SCALARS, max_size=3)
    | st.dictionaries(st.text(max_size=4), SCALARS, max_size=2)
)  # one level of structure: deeper values add generation time, not new failure modes


def _mutate(doc, path, kind: str, value):
    """A copy of `doc` with the node at `path` replaced, deleted, wrapped or renamed."""
    doc = copy.deepcopy(doc)
    if not path:
        return value if kind == "value" else [doc]
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    key = path[-1]
    if kind == "value":
        parent[key] = value
    elif kind == "wrap":
        parent[key] = [parent[key]]
    elif kind == "delete" and isinstance(parent, dict):
        del parent[key]
    elif kind == "delete":
        parent.pop(key)
    elif isinstance(parent, dict):  # rename
        parent[str(value)[:8] + "_"] = parent.pop(key)
    return doc


def _container(generation: str, meta, private) -> bytes:
    raw_b = RAW_BYTES[generation]
    meta_b, priv_b = (json.dumps(x).encode() for x in (meta, private))
    frame = {
        "metadataRef": lytro.sha1_ref(meta_b),
        "privateMetadataRef": lytro.sha1_ref(priv_b),
        "imageRef": lytro.sha1_ref(raw_b),
    }
    toc = {"picture": {"frameArray": [{"frame": frame}]}}
    return lytro.encode_container(toc, [raw_b, meta_b, priv_b], toc_first=True)


def _parse(generation: str, meta, private) -> None:
    """What lf-extract does with a capture's metadata before the heavy work."""
    cont = lytro.parse_container(_container(generation, meta, private), WHERE)
    cap = lytro.capture_from_container(cont)
    info = cap.info
    lf.grid_from_metadata(info.mla, info.raw.width, info.raw.height)
    lytro.parse_white_txt(
        json.dumps(
            {
                "master": {
                    "picture": {
                        "frameArray": [{"frame": {"metadata": meta, "privateMetadata": private}}]
                    }
                }
            }
        ).encode(),
        str(WHERE),
    )


@pytest.mark.fuzz
@settings(max_examples=2000, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(
    generation=st.sampled_from(sorted(DOCS)),
    which=st.sampled_from(["meta", "meta", "meta", "private"]),
    kind=st.sampled_from(["value", "value", "delete", "wrap", "rename"]),
    pick=st.integers(min_value=0, max_value=10**4),
    value=JSON,
)
def test_malformed_metadata_raises_only_hdfd_errors(generation, which, kind, pick, value):
    paths = PATHS[(generation, which)]
    docs = dict(DOCS[generation])
    docs[which] = _mutate(docs[which], paths[pick % len(paths)], kind, value)
    try:
        _parse(generation, docs["meta"], docs["private"])
    except HdfdError as err:
        assert str(WHERE) in str(err) and "\n" not in str(err)


@pytest.mark.parametrize(
    ("path", "value", "words"),
    [
        (("devices", "mla", "rotation"), "0.001", ["devices.mla.rotation", "expected a number"]),
        (("devices", "mla"), 3, ["devices.mla", "expected an object"]),
        (("image", "color", "ccm"), 1.5, ["image.color.ccm", "9 numbers"]),
        (("image", "width"), 7728.5, ["image.width", "whole number"]),
        (("devices", "sensor", "pixelPitch"), 0, ["devices.sensor.pixelPitch"]),
        (("image", "pixelFormat", "black", "gr"), [64], ["pixelFormat.black.gr"]),
        (("devices", "lens", "zoomStep"), {"a": 1}, ["devices.lens.zoomStep"]),
    ],
)
def test_wrong_types_name_the_file_and_the_field(path, value, words):
    meta = _mutate(DOCS["ILLUM"]["meta"], path, "value", value)
    with pytest.raises(FormatError) as err:
        _parse("ILLUM", meta, DOCS["ILLUM"]["private"])
    for word in [str(WHERE), *words]:
        assert word in str(err.value)


def test_the_unmutated_documents_parse():
    for generation, docs in DOCS.items():
        _parse(generation, docs["meta"], docs["private"])


def test_a_text_value_with_a_line_break_stays_on_one_line():
    """hypothesis found it: the raw packing's endianness "\\n" broke the one-line message."""
    meta = _mutate(DOCS["ILLUM"]["meta"], ("image", "pixelPacking", "endianness"), "value", "\n")
    with pytest.raises(FormatError) as err:
        _parse("ILLUM", meta, DOCS["ILLUM"]["private"])
    assert "unsupported raw packing" in str(err.value) and "\n" not in str(err.value)
