"""Protobuf request bodies for ingest, when the ``protobuf`` package is importable.

The server takes ``Content-Type: application/x-protobuf`` for ``POST .../transitions`` and
``POST .../q-snapshots`` (``proto/htsched.proto``: ``TransitionBatch``, ``QSnapshot``, ``Row``).
No ``protoc`` is needed: the three messages are described here with ``descriptor_pb2`` (the
field names and numbers of the .proto, which a test checks against the file) and their classes
are made at import time. Integer actions travel as ``a_ids`` (packed), action vectors as
``a_vectors`` (one ``Row`` each); the JSON-only ``a`` is never set.

The answers are still asked for in JSON, so everything after the request is the same for both
encodings. ``available()`` says whether this module can be used; the client falls back to JSON
otherwise.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

try:  # pragma: no cover - which branch runs depends on the environment
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    _IMPORT_ERROR: Optional[BaseException] = None
except ImportError as exc:  # pragma: no cover
    descriptor_pb2 = None  # type: ignore[assignment]
    _IMPORT_ERROR = exc

CONTENT_TYPE = "application/x-protobuf"

# (name, number, type, repeated, message type or None, proto3 optional)
_U64 = 4  # FieldDescriptorProto.TYPE_UINT64
_F64 = 1  # TYPE_DOUBLE
_MSG = 11  # TYPE_MESSAGE
FIELDS = {
    "Row": [("values", 1, _F64, True, None, False)],
    "QSnapshot": [
        ("t", 1, _U64, False, None, True),
        ("q", 2, _MSG, True, "Row", False),
        ("candidates", 3, _MSG, True, "Row", False),
        ("weights", 4, _F64, True, None, False),
    ],
    "TransitionBatch": [
        ("t", 1, _U64, True, None, False),
        ("s", 2, _U64, True, None, False),
        ("r", 4, _F64, True, None, False),
        ("s_next", 5, _U64, True, None, False),
        ("key", 6, _U64, True, None, False),
        ("state", 7, _MSG, True, "Row", False),
        ("phi_next", 8, _MSG, True, "Row", False),
        ("snapshot", 9, _MSG, False, "QSnapshot", True),
        ("a_ids", 10, _U64, True, None, False),
        ("a_vectors", 11, _MSG, True, "Row", False),
    ],
}

_CLASSES: Dict[str, Any] = {}


def _build() -> None:
    fdp = descriptor_pb2.FileDescriptorProto()
    fdp.name = "htsched_client_ingest.proto"
    fdp.package = "htsched.v1.client"
    fdp.syntax = "proto3"
    for name, fields in FIELDS.items():
        message = fdp.message_type.add()
        message.name = name
        for field_name, number, kind, repeated, type_name, optional in fields:
            field = message.field.add()
            field.name = field_name
            field.number = number
            field.type = kind
            field.label = 3 if repeated else 1  # LABEL_REPEATED / LABEL_OPTIONAL
            if type_name:
                field.type_name = f".htsched.v1.client.{type_name}"
            if optional:
                # proto3 `optional`: a synthetic oneof of one field
                field.proto3_optional = True
                field.oneof_index = len(message.oneof_decl)
                message.oneof_decl.add().name = f"_{field_name}"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    for name in FIELDS:
        descriptor = pool.FindMessageTypeByName(f"htsched.v1.client.{name}")
        _CLASSES[name] = message_factory.GetMessageClass(descriptor)


if _IMPORT_ERROR is None:
    _build()


def available() -> bool:
    """Whether the ``protobuf`` package was importable (protobuf bodies can be sent)."""
    return _IMPORT_ERROR is None


def _rows(target: Any, rows: Any) -> None:
    for row in rows:
        if not isinstance(row, (list, tuple)):
            raise TypeError("a row must be a list of numbers")
        target.add().values.extend(row)


def _column(target: Any, value: Any) -> None:
    if not isinstance(value, (list, tuple)) or not value:
        # proto3 cannot send an empty column (it reads as absent): JSON says it exactly
        raise ValueError("not a non-empty list")
    target.extend(value)


def _is_vectors(value: Any) -> bool:
    if isinstance(value, np.ndarray):
        return value.ndim >= 2
    if isinstance(value, (list, tuple)) and value:
        first = value[0]
        return isinstance(first, (list, tuple, np.ndarray))
    return False


def _snapshot(message: Any, body: Dict[str, Any]) -> None:
    for name, value in body.items():
        if name == "t":
            message.t = int(value)
        elif name in ("q", "candidates"):
            _column([], value)
            _rows(getattr(message, name), value)
        elif name == "weights":
            _column(message.weights, value)
        else:
            raise KeyError(name)


def encode_batch(body: Dict[str, Any]) -> bytes:
    """A ``TransitionBatch`` from the JSON-ready batch object of ``_encode.batch_body``.

    Raises ``KeyError``/``TypeError``/``ValueError`` for what protobuf cannot carry (a column of
    mixed values, an unknown key): the caller then sends the batch as JSON, so the server names
    the problem exactly as it does for JSON.
    """
    message = _CLASSES["TransitionBatch"]()
    for name, value in body.items():
        if name == "a":
            if _is_vectors(value):
                _rows(message.a_vectors, value)
            else:
                _column(message.a_ids, value)
        elif name in ("state", "phi_next"):
            _column([], value)
            _rows(getattr(message, name), value)
        elif name == "snapshot":
            _snapshot(message.snapshot, value)
        elif name in ("t", "s", "s_next", "key", "r"):
            _column(getattr(message, name), value)
        else:
            raise KeyError(name)
    return message.SerializeToString()


def encode_snapshot(body: Dict[str, Any]) -> bytes:
    """A ``QSnapshot`` from the JSON-ready snapshot object (same fallback rule)."""
    message = _CLASSES["QSnapshot"]()
    _snapshot(message, body)
    return message.SerializeToString()
