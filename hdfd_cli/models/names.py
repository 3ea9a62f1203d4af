"""Architecture, preset and precision names, and what each architecture reads and writes.

Torch-free, so that `hdfd_cli.cli.app` can build its option choices without importing torch;
`hdfd_cli.models._registry` builds the networks from the same tables. Adding an architecture
means adding it here and to the registry's builders, nothing outside `models/`.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ArchSpec:
    """What one architecture is.

    Attributes:
        inputs: the images it reads, in its order (names of a triplet folder's files).
        optional_inputs: per-sample values it uses when given (``optics``: (d_f px, K)).
        outputs: disparity maps its forward returns (intermediate..., final).
        presets: the width presets it can be built with (the first is its default).
        family: ``paper`` (Chen et al. 2018) or ``hybrid`` (`hdfd_cli.models.hybrid`).
    """

    inputs: tuple[str, ...]
    outputs: int
    presets: tuple[str, ...]
    family: str
    optional_inputs: tuple[str, ...] = ()

    def output_count(self, stacks: int | None = None) -> int:
        """Outputs of a network built with ``stacks`` hourglasses per stream (paper nets: one
        per hourglass and stream, plus the final map); None: the default build."""
        if stacks is None or self.family != "paper":
            return self.outputs
        streams = (self.outputs - 1) // 2
        return streams * stacks + 1


PAPER_PRESETS: tuple[str, ...] = ("paper", "medium", "small", "tiny")
HYBRID_PRESETS: tuple[str, ...] = ("base", "small", "tiny")
_STEREO_DFD = ("defocus", "left", "right")

ARCH_SPECS: dict[str, ArchSpec] = {
    "dfd": ArchSpec(("defocus", "left"), 3, PAPER_PRESETS, "paper"),
    "stereo": ArchSpec(("left", "right"), 3, PAPER_PRESETS, "paper"),
    "fusion": ArchSpec(_STEREO_DFD, 5, PAPER_PRESETS, "paper"),
    "fusion-nointer": ArchSpec(_STEREO_DFD, 5, PAPER_PRESETS, "paper"),
    "fusion-less": ArchSpec(_STEREO_DFD, 5, PAPER_PRESETS, "paper"),
    "fusion-identity": ArchSpec(_STEREO_DFD, 5, PAPER_PRESETS, "paper"),
    "hybrid": ArchSpec(_STEREO_DFD, 3, HYBRID_PRESETS, "hybrid", ("optics",)),
}
"""Every architecture; ``outputs`` of the paper nets is for their default 2 stacks."""

ARCHS: tuple[str, ...] = tuple(ARCH_SPECS)
PAPER_ARCHS: tuple[str, ...] = tuple(a for a, s in ARCH_SPECS.items() if s.family == "paper")
PRESETS: tuple[str, ...] = tuple(dict.fromkeys(p for s in ARCH_SPECS.values() for p in s.presets))
INPUTS: dict[str, tuple[str, ...]] = {arch: spec.inputs for arch, spec in ARCH_SPECS.items()}
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
TRAIN_PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16", "fp16")
DEFAULT_MODEL = "hybrid"
"""The shipped model `hdfd infer` uses when --model is omitted."""


def default_preset(arch: str) -> str:
    """The preset an architecture is built with when none is named."""
    return ARCH_SPECS[arch].presets[0]


SHIPPED_INDEX = Path(__file__).resolve().parent.parent / "pretrained" / "models.json"
"""The shipped models' index (name -> entry); each entry may hold a ``bf16`` record."""


def shipped_model_names() -> tuple[str, ...]:
    """The names ``models.json`` ships (for shell completion and messages); () when the
    index is missing or unreadable."""
    try:
        entries = json.loads(SHIPPED_INDEX.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return ()
    return (
        tuple(name for name in entries if isinstance(name, str))
        if isinstance(entries, dict)
        else ()
    )


BF16_TOLERANCE_PX = 0.05
"""A bf16 run agrees with fp32 when its MAE against ground truth is within this of fp32's."""


@functools.cache
def bf16_verified_archs() -> frozenset[str]:
    """Archs whose shipped model's bf16 output was measured to agree with its fp32 output.

    An entry of ``models.json`` counts when its ``bf16`` record (written by
    ``bench/bf16_agreement.py --record``) says ``agrees`` and was measured on the weights
    the entry ships (the same ``sha256``): retrained weights are unverified until measured.
    """
    try:
        entries = json.loads(SHIPPED_INDEX.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return frozenset()
    if not isinstance(entries, dict):
        return frozenset()
    verified = set()
    for entry in entries.values():
        record = entry.get("bf16") if isinstance(entry, dict) else None
        if (
            isinstance(record, dict)
            and record.get("agrees") is True
            and record.get("sha256") == entry.get("sha256")
        ):
            verified.add(entry.get("arch"))
    return frozenset(a for a in verified if isinstance(a, str))
