"""A checkpoint's two files checked and its metadata read without loading a tensor (no torch): what a command checks first.

A checkpoint is ``x.safetensors`` (the tensors) and ``x.json`` beside it ({"format": kind, "version": ..., **meta});
:mod:`casf.checkpoint` writes and loads them.
"""

from __future__ import annotations

import json
from pathlib import Path

FORMAT_VERSION = 1
SUFFIX = ".safetensors"
HEADER_BYTES = 8  # a safetensors file opens with its JSON header's length, a little-endian u64


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, metadata) of a checkpoint named ``path``: ``x.safetensors`` and ``x.json``; a name without the
    suffix gets it (``x`` -> ``x.safetensors``)."""
    path = Path(path)
    if path.suffix != SUFFIX:
        path = path.with_name(path.name + SUFFIX)
    return path, path.with_suffix(".json")


def read_meta(path: str | Path, kind: str) -> dict:
    """The metadata of the checkpoint ``path`` written as ``kind``, after checking its files: the weights a
    safetensors file (its header, not its tensors), the JSON beside it of this kind and format version."""
    given = Path(path)
    if given.suffix == ".json":
        raise ValueError(f"{path} is a checkpoint's metadata: give its weights, {given.with_suffix(SUFFIX)}")
    if given.is_file() and given.suffix != SUFFIX:
        raise ValueError(f"{path} is not a checkpoint: a checkpoint is a {SUFFIX} file with its .json beside it")
    weights, sidecar = checkpoint_paths(path)
    for p in (weights, sidecar):
        if p.is_dir():
            raise ValueError(f"checkpoint file {p} is a directory")
        if not p.is_file():
            raise ValueError(f"checkpoint file {p} does not exist")
    try:
        meta = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{sidecar} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != kind:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{sidecar} is not a {kind!r} checkpoint (format {found!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{sidecar} has format version {meta.get('version')!r}; this casf reads version {FORMAT_VERSION}")
    check_safetensors_header(weights)
    return meta


def check_safetensors_header(path: Path) -> None:
    """``path`` opens as a safetensors file does: a header length that fits in the file, then that many bytes of JSON."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        length = int.from_bytes(f.read(HEADER_BYTES), "little") if size >= HEADER_BYTES else None
        if length is None or length > size - HEADER_BYTES:
            raise ValueError(f"{path} is not a readable safetensors file ({size} bytes: no complete header)")
        try:
            header = json.loads(f.read(length))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path} is not a readable safetensors file (its header is not JSON: {err})") from err
    if not isinstance(header, dict):
        raise ValueError(f"{path} is not a readable safetensors file (its header is not a JSON object)")

