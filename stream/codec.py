"""The msgpack codec of the wire protocol (the schema is in stream/protocol.py).

Float arrays travel either as msgpack arrays of numbers or as the extension
type 1: the raw little-endian float64 bytes of the C-ordered array, whose
shape the schema gives. ``encode`` writes numpy float arrays as extension 1,
which is what makes a 31-joint frame cost microseconds instead of hundreds of
them; ``decode_raw`` turns extension 1 back into flat numpy arrays.
"""

from __future__ import annotations

import threading
from typing import Any

import msgpack
import numpy as np

from ..index.errors import ProtocolError

EXT_FLOAT64 = 1  # msgpack extension code: raw little-endian float64 array


class BadExt:
    """Placeholder for an undecodable extension; validation turns it into bad_schema
    (so the error names the field it arrived in)."""

    def __init__(self, why: str):
        self.why = why


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            return msgpack.ExtType(EXT_FLOAT64, np.ascontiguousarray(obj, dtype="<f8").tobytes())
        if obj.dtype.kind in "iub":
            return obj.tolist()
        raise TypeError(f"cannot encode numpy array of dtype {obj.dtype}")
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


_F8 = np.dtype("<f8")  # the dtype object, not its string: parsing "<f8" cost part of every array's decode
_frombuffer = np.frombuffer


def _ext_hook(code: int, data: bytes) -> Any:
    # called for every float array of every message (2-3 per frame): the usual case first, in few steps
    if code == EXT_FLOAT64 and not len(data) & 7:
        return _frombuffer(data, _F8)
    if code == EXT_FLOAT64:
        return BadExt(f"extension {EXT_FLOAT64} payload of {len(data)} bytes is not a multiple of 8")
    return BadExt(f"unknown msgpack extension type {code}")


_packers = threading.local()  # a msgpack.Packer keeps a buffer: one per thread


def encode(msg: dict) -> bytes:
    """Pack a message or report dict; numpy float arrays become extension 1."""
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(default=_default, use_bin_type=True)
    return packer.pack(msg)


def decode_raw(data: bytes) -> Any:
    """Unpack bytes into Python objects (float64 extensions as flat numpy arrays).

    Raises ProtocolError("bad_msgpack") on anything that is not one msgpack object.
    """
    try:
        return msgpack.unpackb(data, raw=False, ext_hook=_ext_hook, strict_map_key=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise ProtocolError("bad_msgpack", f"undecodable message ({len(data)} bytes): {exc}") from None
    except Exception as exc:  # msgpack raises a few undocumented types on garbage
        why = f"{type(exc).__name__}: {exc}"
        raise ProtocolError("bad_msgpack", f"undecodable message ({len(data)} bytes): {why}") from None
