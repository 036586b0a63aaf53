"""Compact, versioned, pickle-free encoding of queue jobs and results (for the Redis backend).

Layout of one encoded value (version 1)::

    b"LGJ" | version byte (1) | u32 little-endian header length | header (UTF-8 JSON) | array bytes

The JSON header holds the object tree; numpy arrays (and ``bytes``) are replaced by
``{"$a": i}`` references into ``header["arrays"]`` (dtype, shape, offset, nbytes) whose raw
C-order bytes follow the header, so a 2 M-particle float64 terrain costs 48 MB, not 64 MB of
base64. Other markers: ``{"$t": [...]}`` tuple, ``{"$dc": name, "f": {...}}`` a dataclass from
the allow-list, ``{"$exc": type, "msg": ..., "attrs": {...}}`` an exception, ``{"$d": {...}}`` a
dict whose keys start with ``$``. Decoding only ever builds registered dataclasses and known
exception types: nothing is imported or executed because a message says so.
"""

from __future__ import annotations

import builtins
import dataclasses
import inspect
import json
import math
import struct
from typing import Any

import numpy as np

MAGIC = b"LGJ"
VERSION = 1
_HEAD = struct.Struct("<3sBI")


class CodecError(ValueError):
    """A message that is not a valid job encoding (wrong magic/version, unknown type, bad arrays)."""


class RemoteJobError(RuntimeError):
    """An exception raised on a worker whose type is not known here; ``type`` names it."""

    def __init__(self, type: str, message: str, attrs: dict | None = None):
        super().__init__(f"{type}: {message}")
        self.type = type
        self.message = message
        self.attrs = attrs or {}


_DATACLASSES: dict[str, type] = {}
_EXCEPTIONS: dict[str, type] = {
    name: getattr(builtins, name)
    for name in ("ValueError", "RuntimeError", "TimeoutError", "KeyError", "LookupError", "MemoryError", "TypeError")
}
_defaults_loaded = False


def register(cls: type, name: str | None = None) -> type:
    """Allow ``cls`` (a dataclass or an exception class) to be encoded and decoded."""
    name = name or f"{cls.__module__}.{cls.__qualname__}"
    if isinstance(cls, type) and issubclass(cls, BaseException):
        _EXCEPTIONS[name] = cls
    elif dataclasses.is_dataclass(cls):
        _DATACLASSES[name] = cls
    else:
        raise TypeError(f"{cls!r} is neither a dataclass nor an exception class")
    return cls


def register_module(module) -> None:
    """Register every dataclass and exception class *defined* in ``module``."""
    for obj in vars(module).values():
        if isinstance(obj, type) and obj.__module__ == module.__name__:
            if dataclasses.is_dataclass(obj) or issubclass(obj, BaseException):
                register(obj)


def _load_defaults() -> None:
    """The service's job types (engine, plans) and the shared terrain types, if importable."""
    global _defaults_loaded
    if _defaults_loaded:
        return
    _defaults_loaded = True
    import importlib

    for mod in ("lgbnd_service.engine", "lgbnd_service.plans", "lgbnd_service.batching", "lgbnd_types.terrain",
                "lgbnd_types.trajectory", "lgbnd_service.models"):
        try:
            register_module(importlib.import_module(mod))
        except Exception:  # noqa: BLE001 - an optional module that does not import here
            pass
    register(CodecError)
    register(RemoteJobError)


def _name(obj) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def encode(value: Any) -> bytes:
    _load_defaults()
    arrays: list[dict] = []
    blobs: list[bytes] = []
    offset = 0

    def add_array(a: np.ndarray) -> dict:
        nonlocal offset
        if a.dtype.kind not in "biuf" or a.dtype.hasobject:
            raise CodecError(f"cannot encode an array of dtype {a.dtype}")
        a = np.ascontiguousarray(a)
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        raw = a.astype(dt, copy=False).tobytes()
        arrays.append({"dtype": dt.str, "shape": list(a.shape), "offset": offset, "nbytes": len(raw)})
        blobs.append(raw)
        offset += len(raw)
        return {"$a": len(arrays) - 1}

    def walk(v):
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            return int(v)
        if isinstance(v, (float, np.floating)):
            f = float(v)
            return f if math.isfinite(f) else {"$f": repr(f)}
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, np.ndarray):
            return add_array(v)
        if isinstance(v, (bytes, bytearray, memoryview)):
            out = add_array(np.frombuffer(bytes(v), np.uint8))
            out["bytes"] = True
            return out
        if isinstance(v, tuple):
            return {"$t": [walk(x) for x in v]}
        if isinstance(v, list):
            return [walk(x) for x in v]
        if isinstance(v, dict):
            if not all(isinstance(k, str) for k in v):
                raise CodecError("dict keys must be strings")
            body = {k: walk(x) for k, x in v.items()}
            return {"$d": body} if any(k.startswith("$") for k in v) else body
        if isinstance(v, BaseException):
            attrs = {}
            for k, x in vars(v).items():
                if not k.startswith("_") and isinstance(x, (str, int, float, bool, type(None))):
                    attrs[k] = x
            msg = v.args[0] if len(v.args) == 1 and isinstance(v.args[0], str) else str(v)
            return {"$exc": _name(v), "msg": msg, "attrs": attrs}
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            name = _name(v)
            if name not in _DATACLASSES:
                raise CodecError(f"dataclass {name} is not registered with lgbnd_service.jobcodec.register")
            return {"$dc": name, "f": {f.name: walk(getattr(v, f.name)) for f in dataclasses.fields(v)}}
        raise CodecError(f"cannot encode a value of type {type(v).__name__}")

    root = walk(value)
    header = json.dumps({"root": root, "arrays": arrays}, separators=(",", ":")).encode()
    return b"".join([_HEAD.pack(MAGIC, VERSION, len(header)), header, *blobs])


def _exception(name: str, msg: str, attrs: dict) -> BaseException:
    cls = _EXCEPTIONS.get(name)
    if cls is None:
        return RemoteJobError(name.rsplit(".", 1)[-1], msg, attrs)
    try:
        params = [p for p in inspect.signature(cls).parameters.values() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        if params and all(p.name in attrs or p.default is not p.empty for p in params) and attrs:
            exc = cls(**{p.name: attrs[p.name] for p in params if p.name in attrs})
        else:
            exc = cls(msg)
    except Exception:  # noqa: BLE001 - a constructor we cannot satisfy
        return RemoteJobError(name.rsplit(".", 1)[-1], msg, attrs)
    for k, x in attrs.items():
        try:
            setattr(exc, k, x)
        except Exception:  # noqa: BLE001
            pass
    return exc


def decode(data: bytes) -> Any:
    _load_defaults()
    if len(data) < _HEAD.size:
        raise CodecError("message too short")
    magic, version, hlen = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise CodecError("not an lgbnd job message (bad magic)")
    if version != VERSION:
        raise CodecError(f"job message version {version} is not supported (this side speaks {VERSION})")
    start = _HEAD.size + hlen
    try:
        header = json.loads(data[_HEAD.size : start])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(f"bad header: {e}") from None
    body = memoryview(data)[start:]
    arrays = header.get("arrays", [])

    def array(i: int, as_bytes: bool):
        spec = arrays[i]
        lo, n = int(spec["offset"]), int(spec["nbytes"])
        if lo < 0 or lo + n > len(body):
            raise CodecError("array bytes out of range")
        dt = np.dtype(spec["dtype"])
        if dt.kind not in "biuf":
            raise CodecError(f"bad array dtype {dt}")
        if as_bytes:
            return bytes(body[lo : lo + n])
        shape = tuple(int(s) for s in spec["shape"])
        if int(np.prod(shape, dtype=np.int64)) * dt.itemsize != n:
            raise CodecError("array shape does not match its bytes")
        return np.frombuffer(body[lo : lo + n], dt).reshape(shape).copy()

    def walk(v):
        if isinstance(v, list):
            return [walk(x) for x in v]
        if not isinstance(v, dict):
            return v
        if "$a" in v:
            return array(int(v["$a"]), bool(v.get("bytes")))
        if "$f" in v:
            return float(v["$f"])
        if "$t" in v:
            return tuple(walk(x) for x in v["$t"])
        if "$d" in v:
            return {k: walk(x) for k, x in v["$d"].items()}
        if "$exc" in v:
            return _exception(str(v["$exc"]), str(v.get("msg", "")), dict(v.get("attrs") or {}))
        if "$dc" in v:
            cls = _DATACLASSES.get(v["$dc"])
            if cls is None:
                raise CodecError(f"unknown dataclass {v['$dc']!r} (not registered on this side)")
            values = {k: walk(x) for k, x in v["f"].items()}
            names = {f.name for f in dataclasses.fields(cls)}
            init = {k: x for k, x in values.items() if k in names}
            try:
                obj = cls(**{f.name: init[f.name] for f in dataclasses.fields(cls) if f.init and f.name in init})
            except TypeError as e:
                raise CodecError(f"cannot build {v['$dc']}: {e}") from None
            for f in dataclasses.fields(cls):
                if not f.init and f.name in init:
                    object.__setattr__(obj, f.name, init[f.name])
            return obj
        return {k: walk(x) for k, x in v.items()}

    return walk(header["root"])
