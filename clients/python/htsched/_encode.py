"""Turning numpy arrays and Python sequences into the JSON the server reads.

Integer columns (``t``, ``s``, ``s_next``, ``key`` and discrete ``a``) are sent as JSON integers,
float columns (``r``, ``phi_next``, ``state``, Q values, weights) as JSON floats, each through
``ndarray.tolist()`` so the numbers are exact (Python writes the shortest round-trip form).
JSON has no NaN or infinity, so a non-finite float is refused here, before anything is sent,
with :class:`~htsched.errors.InvalidInput` naming the element (``r[3]``).
"""

from __future__ import annotations

import json
import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .errors import InvalidInput

#: Q values beyond this magnitude are refused by the server (a diverged learner).
Q_LIMIT = 1e100

INT_COLUMNS = ("t", "s", "s_next", "key")
FLOAT_COLUMNS = ("r",)
FLOAT_ROW_COLUMNS = ("phi_next", "state")


def _np_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    tolist = getattr(value, "tolist", None)  # torch tensors, jax arrays, ...
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(value: Any) -> bytes:
    """Compact JSON bytes; numpy values are converted, NaN/infinity refused (``ValueError``)."""
    return json.dumps(
        value, separators=(",", ":"), allow_nan=False, default=_np_default, ensure_ascii=False
    ).encode("utf-8")


def _index_path(field: str, index: Tuple[int, ...]) -> str:
    return field + "".join(f"[{i}]" for i in index)


def _non_finite(field: str, arr: np.ndarray) -> InvalidInput:
    bad = np.argwhere(~np.isfinite(arr))
    index = tuple(int(i) for i in bad[0]) if len(bad) else ()
    value = arr[index] if index else arr
    path = _index_path(field, index)
    return InvalidInput(
        f"non-finite value {value!r} at `{path}`: JSON cannot carry NaN or infinity "
        "(refused by the client; nothing was sent)",
        status=422,
        code="invalid_input",
        field=path,
    )


def _as_array(value: Any) -> Optional[np.ndarray]:
    """``value`` as a numeric ndarray, or ``None`` when it is ragged or not numeric."""
    if isinstance(value, np.ndarray):
        arr = value
    else:
        if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor
            value = value.detach().cpu().numpy()
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError):
            return None
    if arr.dtype.kind not in "biuf":
        return None
    return arr


def int_column(field: str, value: Any) -> Any:
    """A column of integers (ids, steps): numpy ints as ints; integral floats cast to ints.

    A float column with fractional values is sent as floats, and the server names the
    element it refuses.
    """
    arr = _as_array(value)
    if arr is None:
        return value
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise _non_finite(field, arr)
        if np.all(arr == np.round(arr)):
            return arr.astype(np.int64).tolist()
        return arr.tolist()
    if arr.dtype.kind == "b":
        return arr.astype(np.int64).tolist()
    return arr.tolist()


def float_column(field: str, value: Any) -> Any:
    """A column (or matrix) of floats, checked finite; ragged rows are converted row by row."""
    arr = _as_array(value)
    if arr is None:
        if isinstance(value, (list, tuple)):
            return [float_column(f"{field}[{i}]", row) for i, row in enumerate(value)]
        return value
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise _non_finite(field, arr)
    return arr.tolist()


def action_column(field: str, value: Any) -> Any:
    """``a``: integer actions (1-D, sent as ints) or action vectors (2-D, sent as floats)."""
    arr = _as_array(value)
    if arr is None:
        if isinstance(value, (list, tuple)):
            return [float_column(f"{field}[{i}]", row) for i, row in enumerate(value)]
        return value
    if arr.ndim >= 2:
        return float_column(field, arr)
    return int_column(field, arr)


def scalar(field: str, value: Any, kind: str) -> Any:
    """One value of a single-transition NDJSON line (a ``phi_next`` row is a sequence)."""
    if isinstance(value, np.generic):
        value = value.item()
    elif isinstance(value, (np.ndarray, list, tuple)) or hasattr(value, "tolist"):
        if kind == "int":
            return int_column(field, value)
        if kind == "action":
            return action_column(field, value)
        return float_column(field, value)
    if kind == "float" and isinstance(value, (int, float)) and not isinstance(value, bool):
        value = float(value)
        if not math.isfinite(value):
            raise InvalidInput(
                f"non-finite value {value!r} at `{field}`: JSON cannot carry NaN or infinity "
                "(refused by the client; nothing was sent)",
                status=422,
                code="invalid_input",
                field=field,
            )
    if kind in ("int", "action") and isinstance(value, float) and value.is_integer():
        value = int(value)
    return value


_KINDS = {
    "t": "int",
    "s": "int",
    "s_next": "int",
    "key": "int",
    "a": "action",
    "r": "float",
    "phi_next": "float",
    "state": "float",
}


def batch_body(columns: Dict[str, Any]) -> Dict[str, Any]:
    """The JSON object of a columnar batch; ``None`` columns are omitted."""
    body: Dict[str, Any] = {}
    for name, value in columns.items():
        if value is None:
            continue
        kind = _KINDS.get(name)
        if kind == "int":
            body[name] = int_column(name, value)
        elif kind == "action":
            body[name] = action_column(name, value)
        elif kind == "float":
            body[name] = float_column(name, value)
        else:
            body[name] = value
    return body


def line_object(item: Dict[str, Any]) -> Dict[str, Any]:
    """One NDJSON line: a columnar batch (``r`` is a sequence) or one transition."""
    r = item.get("r")
    is_batch = isinstance(r, (list, tuple)) or getattr(r, "ndim", 0) >= 1
    if is_batch:
        return batch_body(item)
    out: Dict[str, Any] = {}
    for name, value in item.items():
        if value is None:
            continue
        kind = _KINDS.get(name)
        out[name] = scalar(name, value, kind) if kind else value
    return out


def snapshot_problem(
    q: Any = None,
    candidates: Any = None,
    weights: Any = None,
    *,
    prefix: str = "",
) -> Tuple[Optional[str], Optional[str], Dict[str, Any]]:
    """Check and encode a Q snapshot.

    Returns ``(problem, field, encoded)``: ``problem`` is ``None`` when the snapshot is valid,
    else a sentence saying why the server would refuse it (non-finite values, ``|Q| > 1e100``)
    and ``field`` the element's JSON path; ``encoded`` holds the JSON-ready ``q`` /
    ``candidates`` / ``weights`` (empty when there is a problem).
    """
    encoded: Dict[str, Any] = {}
    for name, value in (("q", q), ("candidates", candidates)):
        if value is None:
            continue
        rows: Sequence[Any]
        arr = _as_array(value)
        if arr is not None and arr.ndim == 2:
            rows_arr = arr.astype(np.float64, copy=False)
            bad = _first_bad(rows_arr)
            if bad is not None:
                index, why = bad
                return why, _index_path(prefix + name, index), {}
            encoded[name] = rows_arr.tolist()
            continue
        if arr is not None and arr.ndim != 2:
            # the wrong shape: let the server say so (it names the field)
            if not np.all(np.isfinite(arr.astype(np.float64))):
                bad = _first_bad(arr.astype(np.float64))
                assert bad is not None
                return bad[1], _index_path(prefix + name, bad[0]), {}
            encoded[name] = arr.tolist()
            continue
        rows = list(value)
        out_rows: List[Any] = []
        for i, row in enumerate(rows):
            row_arr = _as_array(row)
            if row_arr is None:
                out_rows.append(row)
                continue
            row_arr = row_arr.astype(np.float64, copy=False)
            bad = _first_bad(row_arr)
            if bad is not None:
                index, why = bad
                return why, _index_path(f"{prefix}{name}[{i}]", index), {}
            out_rows.append(row_arr.tolist())
        encoded[name] = out_rows
    if weights is not None:
        arr = _as_array(weights)
        if arr is None:
            encoded["weights"] = weights
        else:
            arr = arr.astype(np.float64, copy=False)
            if not np.all(np.isfinite(arr)):
                where = np.argwhere(~np.isfinite(arr))
                index = tuple(int(i) for i in where[0]) if len(where) else ()
                return (
                    f"non-finite weight {arr[index]!r}",
                    _index_path(prefix + "weights", index),
                    {},
                )
            encoded["weights"] = arr.tolist()
    return None, None, encoded


def _first_bad(arr: np.ndarray) -> Optional[Tuple[Tuple[int, ...], str]]:
    finite = np.isfinite(arr)
    if not np.all(finite):
        index = tuple(int(i) for i in np.argwhere(~finite)[0])
        return index, f"non-finite Q value {arr[index]!r}"
    big = np.abs(arr) > Q_LIMIT
    if np.any(big):
        index = tuple(int(i) for i in np.argwhere(big)[0])
        return index, f"Q value {arr[index]!r} exceeds |Q| <= {Q_LIMIT:g} (a diverged learner?)"
    return None
