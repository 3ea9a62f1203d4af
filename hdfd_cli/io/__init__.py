"""Files ↔ numpy: PFM, PNG 8/16-bit, disparity PNG, previews, DSLR RAW, JSON, triplets.

Layer 0 of the package: imports numpy, OpenCV and (lazily) rawpy, never torch. The modules:
``files`` (atomic writes, JSON), ``pfm``, ``images`` (PNG, rasters, RAW), ``disparity``
(disparity PNG, previews, PLY) and ``layout`` (triplets and datasets on disk); this package
re-exports their public names, so ``from hdfd_cli import io`` then ``io.read_pfm`` etc.

Conventions (see DESIGN.md):

* Images in memory are float32 ``H×W×3`` **RGB** in [0, 1]; BGR never leaves this module.
  PNG/JPEG/TIFF pixels are returned as stored (sRGB-encoded for ordinary photographs);
  DSLR RAW files are returned as *linear* RGB.
* Disparity maps are float32 ``H×W`` in pixels, positive, left view as reference; invalid
  pixels are NaN or inf.
* Every writer goes through :func:`atomic_path`: the data is written under a temporary name
  in the destination folder (keeping the real suffix, which OpenCV needs to pick a codec) and
  renamed into place, so an interrupted or failed write never leaves a file that looks done.

A *triplet* is a folder::

    <triplet>/
      left.png        all-focus left view   (8- or 16-bit; .tif/.jpg/RAW also read)
      right.png       all-focus right view
      defocus.png     defocused left view
      disparity.pfm   ground-truth left disparity, px (optional)
      meta.json       how it was made (optional for user captures)

A *dataset* is a folder with ``train/`` and ``test/`` folders of triplets and a
``manifest.json`` written last.
"""

from hdfd_cli.io.disparity import (
    DISPARITY_PNG_SCALE,
    PLY_VERTEX,
    disparity_preview,
    disparity_range,
    read_disparity_png,
    write_disparity_png,
    write_disparity_preview,
    write_ply,
)
from hdfd_cli.io.files import atomic_path, loads_json, read_json, write_bytes, write_json
from hdfd_cli.io.images import (
    IMAGE_OUTPUT_SUFFIXES,
    RASTER_SUFFIXES,
    RAW_SUFFIXES,
    check_output_image,
    png_size,
    raw_camera_white_balance,
    read_image,
    read_png,
    read_raw,
    to_float_rgb,
    write_image,
    write_png,
)
from hdfd_cli.io.layout import (
    GLOB_CHARACTERS,
    IMAGE_NAMES,
    Triplet,
    check_disparity_within_width,
    expand_globs,
    find_image,
    find_triplets,
    is_triplet_dir,
    manifest_samples,
    read_ground_truth,
    read_triplet,
    write_triplet,
)
from hdfd_cli.io.pfm import read_pfm, write_pfm

__all__ = [
    "DISPARITY_PNG_SCALE",
    "GLOB_CHARACTERS",
    "IMAGE_NAMES",
    "IMAGE_OUTPUT_SUFFIXES",
    "PLY_VERTEX",
    "RASTER_SUFFIXES",
    "RAW_SUFFIXES",
    "Triplet",
    "atomic_path",
    "check_disparity_within_width",
    "check_output_image",
    "disparity_preview",
    "disparity_range",
    "expand_globs",
    "find_image",
    "find_triplets",
    "loads_json",
    "is_triplet_dir",
    "manifest_samples",
    "png_size",
    "raw_camera_white_balance",
    "read_disparity_png",
    "read_ground_truth",
    "read_image",
    "read_json",
    "read_pfm",
    "read_png",
    "read_raw",
    "read_triplet",
    "to_float_rgb",
    "write_bytes",
    "write_disparity_png",
    "write_disparity_preview",
    "write_image",
    "write_json",
    "write_pfm",
    "write_ply",
    "write_png",
    "write_triplet",
]
