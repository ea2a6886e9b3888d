"""Encoder weights files (``--encoder-weights FILE``): ``.npz`` or ``.safetensors``, read
from the local disk only (nothing is ever downloaded).

A file maps parameter names to arrays, the names and PyTorch layouts of the encoder's own
parameters (:mod:`prefekf.maths.image_encoder`, :mod:`prefekf.maths.resnet18`; the full
lists: docs/pixels.md, or ``sorted(encoder.init(key))``). :func:`load_encoder_weights`
checks every name and shape against the encoder: a missing parameter, an unknown one or a
wrong shape is one :class:`~prefekf.common.fields.ConfigError` naming the file and the
parameter. Tolerated: torchvision's ``fc.*`` (the classifier, unused) and
``*.num_batches_tracked``; a first convolution for single frames (3 input channels) is
inflated over the frame stack (:func:`~prefekf.maths.image_encoder.inflate_first_conv`).
The conv encoder's ``proj.weight`` is read in PyTorch's column order (the ``Flatten`` of
NCHW maps: c, h, w) and permuted to the encoder's NHWC order (h, w, c;
:meth:`~prefekf.maths.image_encoder.ConvEncoder.proj_from_torch`), so a PyTorch model of
the same layers computes the same embedding.

safetensors (an 8-byte little-endian header length, a JSON header of ``{name: {dtype,
shape, data_offsets}}``, then the raw little-endian bytes) is read and written here with
NumPy (F64, F32, F16, BF16, I64, I32): no extra package.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..common.fields import ConfigError
from ..maths.image_encoder import inflate_first_conv

__all__ = ["read_weights", "write_safetensors", "load_encoder_weights", "IGNORED_PREFIXES"]

IGNORED_PREFIXES = ("fc.",)
_ST_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32}


def _st_dtype(name: str) -> np.dtype:
    if name == "BF16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    if name not in _ST_DTYPES:
        raise ValueError(f"unsupported safetensors dtype {name!r}")
    return np.dtype(_ST_DTYPES[name])


def _read_safetensors(p: Path) -> dict[str, np.ndarray]:
    raw = p.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8: 8 + n])
    base, out = 8 + n, {}
    for name, spec in header.items():
        if name == "__metadata__":
            continue
        lo, hi = spec["data_offsets"]
        out[name] = np.frombuffer(raw[base + lo: base + hi], dtype=_st_dtype(spec["dtype"]).newbyteorder("<")).reshape(spec["shape"])
    return out


def write_safetensors(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` (float32/float64/float16/int) as a safetensors file."""
    names = {np.dtype(v): k for k, v in _ST_DTYPES.items()}
    header, blobs, off = {}, [], 0
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        data = a.astype(a.dtype.newbyteorder("<")).tobytes()
        header[name] = {"dtype": names[a.dtype], "shape": list(a.shape), "data_offsets": [off, off + len(data)]}
        blobs.append(data)
        off += len(data)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    p = Path(path)
    p.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(blobs))
    return p


def read_weights(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Name → array of a ``.npz`` or ``.safetensors`` file (ConfigError naming the file)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise ConfigError(f"--encoder-weights {path}: no such file")
    try:
        if p.suffix == ".safetensors":
            return _read_safetensors(p)
        if p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as f:
                return {k: np.asarray(f[k]) for k in f.files}
    except (OSError, ValueError, KeyError, struct.error) as exc:
        raise ConfigError(f"--encoder-weights {path}: cannot be read ({exc})") from None
    raise ConfigError(f"--encoder-weights {path}: expected a .npz or .safetensors file")


def load_encoder_weights(path: str | os.PathLike[str], encoder: Any, template: dict[str, Any]) -> dict[str, np.ndarray]:
    """The weights of ``path`` as ``encoder``'s parameters, checked against ``template``
    (``encoder.init(key)``): float32 arrays of exactly its names and shapes."""
    raw = {k: v for k, v in read_weights(path).items()
           if not k.startswith(IGNORED_PREFIXES) and not k.endswith("num_batches_tracked")}
    where = f"--encoder-weights {path}"
    missing = sorted(set(template) - set(raw))
    unknown = sorted(set(raw) - set(template))
    if missing:
        raise ConfigError(f"{where}: no parameter {missing[0]!r} ({len(missing)} missing) for the {encoder.name} encoder "
                          "(docs/pixels.md lists the names)")
    if unknown:
        raise ConfigError(f"{where}: unknown parameter {unknown[0]!r} for the {encoder.name} encoder")
    out = {}
    for name, ref in template.items():
        a = np.asarray(raw[name], np.float32)
        if name == "conv1.weight" and a.ndim == 4 and a.shape[1] == 3 and ref.shape[1] == 3 * encoder.frame_stack != 3:
            a = inflate_first_conv(a, encoder.frame_stack)
        if a.shape != tuple(ref.shape):
            raise ConfigError(f"{where}: parameter {name!r} has shape {list(a.shape)}; the {encoder.name} encoder needs "
                              f"{list(ref.shape)}")
        if name == "proj.weight" and hasattr(encoder, "proj_from_torch"):
            a = encoder.proj_from_torch(a)
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{where}: parameter {name!r} holds non-finite values")
        out[name] = a
    return out
