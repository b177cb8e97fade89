"""Binary certificate paths: the path JSON of SPEC §2.1 with every knot's arrays as raw bytes.

A dense path of S = 1000, A = 4 and 11 knots is 969 MB of JSON, which the server spends seconds
parsing; as a binary path it is 352 MB of little-endian float64 that it copies. Both give the
same certificate. The layout (documented in ``docs/certificates.md``, "Binary paths"):

====== =========================================================================
bytes  content
====== =========================================================================
0..8   magic ``b"HTSPATH\\0"``
8..12  format version, u32 little-endian = 1
12..16 reserved, u32 = 0
16..24 header length H, u64 little-endian
24..   the header: UTF-8 JSON, padded with spaces
…      the arrays, each at its ``offset`` (from the file start, a multiple of 8)
====== =========================================================================

The header is the path JSON (``gamma``, ``n_states``, ``n_actions``, ``metric``, ``path.kind``,
``path.interpolation``, ``options``) with ``rewards`` and ``transitions`` of each knot replaced
by array names — a dense kernel by one name, a sparse one by ``{indptr, indices, data}`` of a
(S·A)×S CSR matrix — plus ``arrays: [{name, dtype, shape, offset}]`` (numpy dtype strings).

::

    from htsched.binpath import path_from_arrays, encode_path
    path = path_from_arrays(0.9, taus=[0.0, 1.0], rewards=[r0, r1], transitions=[P0, P1])
    client.certify(path, binary=True)         # or: open("p.htspath", "wb").write(encode_path(path))
"""

from __future__ import annotations

import json
import struct
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "MAGIC",
    "VERSION",
    "MEDIA_TYPE",
    "EXTENSION",
    "encode_path",
    "decode_path",
    "write_path",
    "read_path",
    "path_from_arrays",
]

MAGIC = b"HTSPATH\x00"
VERSION = 1
#: The ``Content-Type`` of a binary path on ``POST /v1/certificates``.
MEDIA_TYPE = "application/vnd.htsched.path"
#: The file extension ``htsched certify`` reads as binary.
EXTENSION = ".htspath"
_ALIGN = 64  # the server needs 8; 64 keeps every array on its own cache line


def _csr_parts(kernel: Any, n_states: int, n_actions: int) -> Optional[Tuple[Any, Any, Any]]:
    """(indptr, indices, data) of a sparse kernel, or None for a dense one.

    Accepts a scipy.sparse matrix of shape (S·A)×S, a mapping with ``indptr``, ``indices`` and
    ``data``, or the JSON form: per state, per action, a list of ``[s', p]`` pairs.
    """
    if hasattr(kernel, "tocsr") and hasattr(kernel, "shape"):
        csr = kernel.tocsr()
        return csr.indptr, csr.indices, csr.data
    if isinstance(kernel, Mapping):
        return kernel["indptr"], kernel["indices"], kernel["data"]
    if isinstance(kernel, np.ndarray):
        return None
    # lists: sparse when the first non-empty row's first entry is a pair
    for state in kernel:
        for row in state:
            for entry in row:
                if np.ndim(entry) == 0:
                    return None
                indptr: List[int] = [0]
                indices: List[int] = []
                data: List[float] = []
                for st in kernel:
                    for rw in st:
                        for j, p in rw:
                            indices.append(int(j))
                            data.append(float(p))
                        indptr.append(len(indices))
                return indptr, indices, data
    return None


def encode_path(path: Mapping[str, Any]) -> bytes:
    """The binary form of a path dict (SPEC §2.1): knots' ``rewards`` (S×A) and
    ``transitions`` (S×A×S dense, or sparse: see :func:`_csr_parts`) may be numpy arrays or
    lists; every other field is copied into the header as it is (it must be JSON-serialisable;
    numpy scalars and arrays are converted).
    """
    header: Dict[str, Any] = {k: v for k, v in path.items() if k != "path"}
    n_states, n_actions = int(path["n_states"]), int(path["n_actions"])
    spec = dict(path["path"])
    arrays: List[Tuple[str, np.ndarray]] = []
    knots = []
    for k, knot in enumerate(spec["knots"]):
        entry = {key: value for key, value in knot.items() if key not in ("rewards", "transitions")}
        rewards = np.ascontiguousarray(np.asarray(knot["rewards"], dtype="<f8"))
        arrays.append((f"knots[{k}].rewards", rewards))
        entry["rewards"] = f"knots[{k}].rewards"
        csr = _csr_parts(knot["transitions"], n_states, n_actions)
        if csr is None:
            dense = np.ascontiguousarray(np.asarray(knot["transitions"], dtype="<f8"))
            arrays.append((f"knots[{k}].transitions", dense))
            entry["transitions"] = f"knots[{k}].transitions"
        else:
            names = {}
            for part, values, dtype in zip(("indptr", "indices", "data"), csr, ("<i8", "<i8", "<f8")):
                name = f"knots[{k}].transitions.{part}"
                arrays.append((name, np.ascontiguousarray(np.asarray(values, dtype=dtype))))
                names[part] = name
            entry["transitions"] = names
        knots.append(entry)
    spec["knots"] = knots
    header["path"] = spec

    def layout(room: int) -> Tuple[bytes, List[int], int]:
        start = -(-(24 + room) // _ALIGN) * _ALIGN
        at, table, offsets = start, [], []
        for name, array in arrays:
            table.append({"name": name, "dtype": array.dtype.str, "shape": list(array.shape), "offset": at})
            offsets.append(at)
            at = -(-(at + array.nbytes) // _ALIGN) * _ALIGN
        header["arrays"] = table
        return json.dumps(header, default=_json_default).encode(), offsets, start

    room = 0
    while True:
        text, offsets, start = layout(room)
        if len(text) <= room:
            break
        room = len(text) + 64
    end = offsets[-1] + arrays[-1][1].nbytes if arrays else start
    out = bytearray(end)
    out[0:24] = MAGIC + struct.pack("<IIQ", VERSION, 0, start - 24)
    out[24:start] = text.ljust(start - 24, b" ")
    for (_, array), at in zip(arrays, offsets):
        out[at : at + array.nbytes] = array.tobytes()
    return bytes(out)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def decode_path(data: bytes) -> Dict[str, Any]:
    """The path dict of a binary path, knots' arrays as numpy arrays (sparse kernels as
    ``{indptr, indices, data}``). Checks only what it needs to read the arrays; the server
    validates everything.
    """
    if data[:8] != MAGIC:
        raise ValueError(f"not a binary htsched path: it starts with {data[:8]!r}, not {MAGIC!r}")
    version, _, length = struct.unpack("<IIQ", data[8:24])
    if version != VERSION:
        raise ValueError(f"binary path version {version} is not supported")
    header = json.loads(data[24 : 24 + length])
    table = {a["name"]: a for a in header.pop("arrays")}

    def array(name: str) -> np.ndarray:
        a = table[name]
        count = int(np.prod(a["shape"], dtype=np.int64))
        return np.frombuffer(data, dtype=a["dtype"], count=count, offset=a["offset"]).reshape(a["shape"])

    for knot in header["path"]["knots"]:
        knot["rewards"] = array(knot["rewards"])
        t = knot["transitions"]
        knot["transitions"] = array(t) if isinstance(t, str) else {k: array(v) for k, v in t.items()}
    return header


def write_path(path: Mapping[str, Any], filename: Any) -> None:
    """Write :func:`encode_path` of ``path`` to ``filename`` (conventionally ``*.htspath``)."""
    with open(filename, "wb") as f:
        f.write(encode_path(path))


def read_path(filename: Any) -> Dict[str, Any]:
    """:func:`decode_path` of a file."""
    with open(filename, "rb") as f:
        return decode_path(f.read())


def path_from_arrays(
    gamma: float,
    taus: Sequence[float],
    rewards: Sequence[Any],
    transitions: Sequence[Any],
    *,
    interpolation: str = "linear",
    kind: str = "knots",
    metric: Any = "discrete",
    options: Optional[Mapping[str, Any]] = None,
) -> Dict[str, Any]:
    """A path dict from per-knot arrays: ``rewards[k]`` of shape S×A, ``transitions[k]`` of
    shape S×A×S (dense) or a scipy.sparse matrix of shape (S·A)×S (row s·A + a is P(·|s,a)).
    ``kind="samples"`` reads the knots as samples (always linear). Send it with
    ``Client.certify(path, binary=True)`` or write it with :func:`write_path`.
    """
    if not (len(taus) == len(rewards) == len(transitions)):
        raise ValueError(
            f"taus, rewards and transitions must have one entry per knot, got "
            f"{len(taus)}, {len(rewards)} and {len(transitions)}"
        )
    r0 = np.asarray(rewards[0])
    if r0.ndim != 2:
        raise ValueError(f"rewards[0] must be S×A, got shape {r0.shape}")
    spec: Dict[str, Any] = {
        "kind": kind,
        "knots": [
            {"tau": float(t), "rewards": np.asarray(r, dtype=float), "transitions": p}
            for t, r, p in zip(taus, rewards, transitions)
        ],
    }
    if kind == "knots":
        spec["interpolation"] = interpolation
    path: Dict[str, Any] = {
        "gamma": float(gamma),
        "n_states": int(r0.shape[0]),
        "n_actions": int(r0.shape[1]),
        "metric": metric,
        "path": spec,
    }
    if options:
        path["options"] = dict(options)
    return path
