"""Binary certificate paths (htsched.binpath) against the real server: the same certificate as
JSON, dense and sparse, from numpy arrays; bad containers refused in the error shape."""

from __future__ import annotations

import struct

import numpy as np
import pytest

import htsched
from htsched import binpath


def _untimed(cert):
    meta = {k: v for k, v in cert["meta"].items() if k not in ("wall_ms", "phases_ms")}
    return {**cert, "meta": meta}


def _dense_arrays(seed=3, S=5, A=2, K=3):
    rng = np.random.default_rng(seed)
    rewards = [rng.random((S, A)) for _ in range(K)]
    transitions = []
    for _ in range(K):
        P = rng.random((S, A, S)) + 0.05
        transitions.append(P / P.sum(axis=2, keepdims=True))
    return rewards, transitions


def test_a_path_from_numpy_arrays_gives_the_json_paths_certificate(client):
    rewards, transitions = _dense_arrays()
    path = binpath.path_from_arrays(
        0.9,
        taus=[0.0, 0.4, 1.0],
        rewards=rewards,
        transitions=transitions,
        interpolation="smoothstep",
        options={"grid": 4, "refine": 2, "tube_epsilons": [0.1]},
    )
    binary = client.certify(path, wait=True, progress=False, binary=True)
    as_json = client.certify(path, wait=True, progress=False)
    assert binary["meta"]["input_sha256"] == as_json["meta"]["input_sha256"]
    assert _untimed(binary) == _untimed(as_json)
    # the file decodes to the same arrays, bit for bit
    back = binpath.decode_path(binpath.encode_path(path))
    for k in range(3):
        assert back["path"]["knots"][k]["rewards"].tobytes() == rewards[k].astype("<f8").tobytes()
        assert np.array_equal(back["path"]["knots"][k]["transitions"], transitions[k])


def test_a_sparse_path_from_scipy_matrices_gives_the_json_paths_certificate(client, tmp_path):
    sparse = pytest.importorskip("scipy.sparse")
    S, A = 6, 2
    kernels, rewards, json_knots = [], [], []
    for k, p in enumerate([0.2, 0.7]):
        rows, cols, vals = [], [], []
        for s in range(S):
            for a in range(A):
                step = 1 if a == 0 else S - 1
                rows += [s * A + a, s * A + a]
                cols += [(s + step) % S, s]
                vals += [p, 1 - p]
        kernels.append(sparse.csr_matrix((vals, (rows, cols)), shape=(S * A, S)))
        rewards.append(np.linspace(0, 1, S * A).reshape(S, A) * (k + 1))
    path = binpath.path_from_arrays(
        0.8, taus=[0.0, 1.0], rewards=rewards, transitions=kernels, metric="ring",
        options={"grid": 3, "refine": 2},
    )
    # the same path as JSON, sparse rows of [s', p] pairs
    json_path = dict(path)
    json_path["path"] = {
        "kind": "knots",
        "interpolation": "linear",
        "knots": [
            {
                "tau": knot["tau"],
                "rewards": knot["rewards"],
                "transitions": [
                    [
                        [[int(j), float(v)] for j, v in zip(m[s * A + a].indices, m[s * A + a].data)]
                        for a in range(A)
                    ]
                    for s in range(S)
                ],
            }
            for knot, m in zip(path["path"]["knots"], kernels)
        ],
    }
    file = tmp_path / "ring.htspath"
    binpath.write_path(path, file)
    binary = client.certify(file.read_bytes(), wait=True, progress=False)
    as_json = client.certify(json_path, wait=True, progress=False)
    assert _untimed(binary) == _untimed(as_json)
    job = client.submit_certificate(path, binary=True)
    assert client.wait_certificate(job, progress=False)["meta"]["input_sha256"] == as_json["meta"]["input_sha256"]


def test_a_bad_binary_path_is_refused_naming_the_problem(client):
    rewards, transitions = _dense_arrays()
    transitions[1] = transitions[1].copy()
    transitions[1][2, 1, 0] += 0.25  # a row that sums to 1.25
    path = binpath.path_from_arrays(0.9, taus=[0, 1, 2], rewards=rewards, transitions=transitions)
    with pytest.raises(htsched.Unprocessable) as info:
        client.certify(path, binary=True, progress=False)
    assert info.value.code == "invalid_input"
    assert info.value.field == "path.knots[1].transitions[2][1]"
    assert "sum to 1.25" in str(info.value)
    good = binpath.encode_path(binpath.path_from_arrays(0.9, [0, 1, 2], *_dense_arrays()))
    with pytest.raises(htsched.BadRequest) as info:
        client.certify(b"NOTAPATH" + good[8:], progress=False)
    assert info.value.code == "malformed_binary" and "magic" in str(info.value)
    with pytest.raises(htsched.BadRequest) as info:
        client.certify(good[:-8], progress=False)
    assert info.value.code == "malformed_binary" and "truncated" in str(info.value)
    wrong_version = good[:8] + struct.pack("<I", 7) + good[12:]
    with pytest.raises(htsched.BadRequest) as info:
        client.certify(wrong_version, progress=False)
    assert "version 7" in str(info.value)
