"""Decoding and validating request bodies, encoding results.

The checks of one input frame (its size, its values) and of a body's content coding; which input
takes which form and check is declared once in :mod:`service.inputs`; outputs are encoded through
:mod:`models.outputs`.

Every problem raises a :class:`service.errors.ServiceError` whose message names it (4xx).
Bodies may carry ``Content-Encoding: zstd``; the decoded size is bounded.
"""

from __future__ import annotations

import base64
import binascii
import io
import zlib
from dataclasses import dataclass

import numpy as np
import zstandard

from models.geometry import voxelize
from models.outputs import OUTPUTS, OutputUnavailable, output_names
from models.outputs import check_encoding as check_label_encoding
from models.semkitti import KNOWN_RAW_IDS, NUM_CLASSES, RAW_TO_TRAIN
from service.errors import BadInput, PayloadTooLarge, UnprocessableInput, UnsupportedMediaType

SCAN_VOXEL_CONVENTION = "v1.1"
_IGNORED_RAW = frozenset(int(r) for r in KNOWN_RAW_IDS if RAW_TO_TRAIN[r] == 255)


@dataclass(frozen=True)
class Grid:
    """The voxel grid a deployment serves: shape (X, Y, Z) and the byte sizes that follow from it."""

    shape: tuple[int, int, int]

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def packed_bytes(self) -> int:
        return self.num_voxels // 8


@dataclass
class DecodedInput:
    """What a request hands to the pipeline. ``occupancy`` bool ``[X, Y, Z]`` or None; ``scan``
    float32 ``[N, 4]`` or None; ``base_labels`` uint8 train ids ``[X, Y, Z]`` or None."""

    occupancy: np.ndarray | None = None
    scan: np.ndarray | None = None
    base_labels: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# Content coding


def decode_content(body: bytes, content_encoding: str | None, max_decompressed_bytes: int) -> bytes:
    """Undo ``Content-Encoding`` (identity, zstd, or gzip/deflate as the Triton client sends them);
    the decoded size may not exceed the bound (413)."""
    coding = (content_encoding or "identity").strip().lower()
    if coding in ("", "identity"):
        return body
    if coding == "zstd":
        out = _bounded_zstd(body, max_decompressed_bytes)
    elif coding in ("gzip", "deflate"):
        out = _bounded_zlib(body, coding, max_decompressed_bytes)
    else:
        raise UnsupportedMediaType(
            f"unsupported Content-Encoding {content_encoding!r}; use zstd, gzip, deflate or none"
        )
    if len(out) > max_decompressed_bytes:
        raise PayloadTooLarge(f"{coding} body decompresses to more than the limit of {max_decompressed_bytes:,} bytes")
    if body and not out:
        raise BadInput(f"{coding} body is corrupt or truncated: it decodes to nothing")
    return out


def _bounded_zstd(body: bytes, bound: int) -> bytes:
    """Decode at most ``bound + 1`` bytes (one more than allowed tells a bomb from a fit)."""
    reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(body), read_across_frames=True)
    out = bytearray()
    try:
        while len(out) <= bound:
            chunk = reader.read(min(1 << 20, bound + 1 - len(out)))
            if not chunk:
                break
            out += chunk
    except zstandard.ZstdError as exc:
        raise BadInput(f"zstd body is corrupt or truncated: {exc}") from None
    return bytes(out)


def _bounded_zlib(body: bytes, coding: str, bound: int) -> bytes:
    """Decode at most ``bound + 1`` bytes. gzip may hold several members back to back (RFC 1952);
    anything after the last complete stream that is not another member is trailing garbage (400)."""
    out = bytearray()
    rest = body
    while True:
        decoder = zlib.decompressobj(wbits=31 if coding == "gzip" else 15)
        try:
            out += decoder.decompress(rest, bound + 1 - len(out))
        except zlib.error as exc:
            raise BadInput(f"{coding} body is corrupt or truncated: {exc}") from None
        if len(out) > bound:
            return bytes(out)  # the caller answers 413
        if not decoder.eof:
            raise BadInput(f"{coding} body is corrupt or truncated: the stream does not end")
        rest = decoder.unused_data
        if not rest:
            return bytes(out)
        if coding != "gzip" or not rest.startswith(b"\x1f\x8b"):
            raise BadInput(f"{coding} body has {len(rest):,} bytes of trailing garbage after the compressed stream")


def encode_content(data: bytes, accept_encoding: str | None) -> tuple[bytes, str | None]:
    """zstd-compress a response body when the client accepts it; returns (body, Content-Encoding)."""
    accepted = {part.split(";")[0].strip().lower() for part in (accept_encoding or "").split(",")}
    if "zstd" in accepted and len(data) > 1024:
        return zstandard.ZstdCompressor(level=3).compress(data), "zstd"
    return data, None


def b64decode(text: str, what: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise BadInput(f"{what}: not valid base64 ({exc})") from None


def b64encode(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


# ---------------------------------------------------------------------------------------------
# Inputs: the checks of one frame (service.inputs declares which input and form runs which)


def check_size(data: bytes | memoryview, expected: int, what: str) -> None:
    if len(data) < expected:
        raise BadInput(f"{what}: body truncated: got {len(data):,} bytes, expected {expected:,}")
    if len(data) > expected:
        raise BadInput(f"{what}: wrong size: got {len(data):,} bytes, expected {expected:,}")


def unpack_occupancy(bits: np.ndarray, grid: Grid) -> np.ndarray:
    """Packed bits (MSB first), uint8 ``[X*Y*Z/8]`` -> bool ``[X, Y, Z]``."""
    return np.unpackbits(bits.reshape(-1)).reshape(grid.shape).astype(bool)


def occupancy_from_uint8(values: np.ndarray, grid: Grid) -> np.ndarray:
    """One uint8 0/1 a voxel -> bool ``[X, Y, Z]``."""
    if values.max(initial=0) > 1:
        raise BadInput(
            f"occupancy (uint8 per voxel) must hold 0 or 1, found {int(values.max())}; "
            "send packed bits with dtype=packed"
        )
    return values.reshape(grid.shape).astype(bool)


def decode_occupancy(data: bytes, grid: Grid, dtype: str = "packed") -> np.ndarray:
    """Packed bits (MSB first) or uint8 0/1 per voxel -> bool ``[X, Y, Z]`` (a mask such as
    ``/v1/evaluate``'s ``invalid``)."""
    if dtype == "packed":
        check_size(data, grid.packed_bytes, f"occupancy (packed bits, {grid.shape})")
        return unpack_occupancy(np.frombuffer(data, dtype=np.uint8), grid)
    if dtype == "uint8":
        check_size(data, grid.num_voxels, f"occupancy (uint8 per voxel, {grid.shape})")
        return occupancy_from_uint8(np.frombuffer(data, dtype=np.uint8), grid)
    raise BadInput(f"occupancy dtype {dtype!r} is not supported; use one of ('packed', 'uint8')")


def check_scan_points(points: np.ndarray, max_points: int) -> np.ndarray:
    """A velodyne scan, float32 ``[N, 4]``: at least one point, at most ``max_points``, all finite."""
    if points.shape[0] == 0:
        raise BadInput("scan: empty body; expected float32 N x 4 points")
    if points.shape[0] > max_points:
        raise BadInput(f"scan: {points.shape[0]:,} points exceed the limit of {max_points:,}")
    bad = int((~np.isfinite(points)).sum())
    if bad:
        raise BadInput(f"scan: {bad} values are NaN or infinite")
    return points.astype(np.float32)


def scan_to_occupancy(points: np.ndarray, grid: Grid) -> np.ndarray:
    """Voxelise a live scan (every point in range kept) into bool ``[X, Y, Z]``."""
    return voxelize(points, version=SCAN_VOXEL_CONVENTION, grid_shape=grid.shape)


def train_ids_from_raw(raw: np.ndarray, grid: Grid) -> np.ndarray:
    """Raw SemanticKITTI ids (uint16, every id a known, non-ignored class) -> uint8 train ids ``[X, Y, Z]``."""
    present = {int(v) for v in np.unique(raw)}
    unknown = sorted(present - KNOWN_RAW_IDS)
    if unknown:
        raise BadInput(f"base prediction: unknown raw SemanticKITTI ids {unknown[:10]}")
    ignored = sorted(present & _IGNORED_RAW)
    if ignored:
        raise BadInput(f"base prediction: raw ids {ignored} are ignore classes, not predictions of the 20 classes")
    return RAW_TO_TRAIN[raw.astype(np.int64)].reshape(grid.shape)


def train_ids_from_uint8(train: np.ndarray, grid: Grid) -> np.ndarray:
    """Train ids 0..19 (uint8) -> uint8 train ids ``[X, Y, Z]``."""
    top = int(train.max(initial=0))
    if top >= NUM_CLASSES:
        raise BadInput(f"base prediction: train ids must lie in 0..{NUM_CLASSES - 1}, found {top}")
    return train.reshape(grid.shape).copy()


# ---------------------------------------------------------------------------------------------
# Outputs


def check_encoding(encoding: str) -> str:
    """``encoding`` if it is a label encoding (:func:`models.outputs.check_encoding`), else 400."""
    try:
        check_label_encoding(encoding)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    return encoding


def encode_output(name: str, output, encoding: str) -> np.ndarray:
    """One frame's output ``name`` (see :mod:`models.outputs`) as sent; 422 when this request cannot
    give it (confidence with steps = 0)."""
    try:
        return OUTPUTS.get(name).encode(output, check_encoding(encoding))
    except OutputUnavailable as exc:
        raise UnprocessableInput(str(exc)) from None


def parse_outputs(value: str | list[str] | None) -> tuple[str, ...]:
    """``"labels,bev"`` or ``["labels", "bev"]`` -> validated output names, labels by default."""
    if value is None or value == "" or value == []:
        return ("labels",)
    names = [v.strip() for v in (value.split(",") if isinstance(value, str) else value)]
    if not all(names):  # "labels," or "": an output nobody named, which would run the pipeline for nothing
        raise UnprocessableInput(f"outputs {list(names)} hold a blank name; choose from {list(output_names())}")
    known = output_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise BadInput(f"unknown outputs {unknown}; choose from {list(known)}")
    return tuple(dict.fromkeys(names))
