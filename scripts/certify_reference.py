#!/usr/bin/env python3
"""Independent numpy/scipy reference for `htsched certify` (SPEC §2.1, §2.3).

Reads a path JSON (SPEC §2.1) and does the per-point work the way a user would write it: at
every evaluation point a fresh policy-iteration solve (numpy.linalg.solve for dense kernels,
scipy.sparse.linalg.spsolve for sparse ones), then the implicit-function derivatives with the
policy fixed,

    (I − γP_π)V'  = r'_π + γ(P'V)_π,                Q'  = r' + γ(P'V + PV'),
    (I − γP_π)V'' = r''_π + γ(P''V + 2P'V')_π,       Q'' = r'' + γ(P''V + 2P'V' + PV''),

and prints a JSON of per-point {tau, gap, speed, curvature} (speed = ‖Q'‖∞, curvature =
‖Q''‖∞, gap = min over states of best − second-best Q) with the wall times, so the engine can be
cross-checked numerically and timed against a straightforward implementation.

Evaluation points: in every segment [τ_k, τ_{k+1}] the `grid` points τ_k + (i/grid)·Δτ,
i = 0..grid−1, then the last knot (`grid` is `options.grid` of the input, default 8, or
`--grid`). Derivatives are one-sided from the right at a knot (from the left at the last knot);
under `linear` interpolation the point masses of M'' at interior knots are not included (the
engine adds them to Curv separately, SPEC §2.1). `--taus` evaluates at given τ instead.

A binary path (docs/certificates.md, "Binary paths"; recognised by its magic) is read too, with
numpy alone.

Usage: certify_reference.py PATH.json|PATH.htspath [--grid N] [--taus 0.1,0.2] [--out FILE] [--threads N]
       [--policy]
Timing goes to stderr; JSON to stdout (or --out).
"""

import argparse
import json
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def weights(interp, u, dtau):
    """w(u), dw/dτ, d²w/dτ² of a segment (SPEC §2.1)."""
    if interp == "smoothstep":
        return 3 * u**2 - 2 * u**3, (6 * u - 6 * u**2) / dtau, (6 - 12 * u) / dtau**2
    return u, 1.0 / dtau, 0.0


class Path:
    def __init__(self, doc):
        self.gamma = float(doc["gamma"])
        self.S = int(doc["n_states"])
        self.A = int(doc["n_actions"])
        spec = doc["path"]
        self.interp = spec.get("interpolation", "linear") if spec["kind"] == "knots" else "linear"
        knots = spec["knots"]
        self.taus = np.array([k["tau"] for k in knots], dtype=float)
        self.r = [np.asarray(k["rewards"], dtype=float) for k in knots]
        first = knots[0]["transitions"]
        if isinstance(first, dict):  # a binary path's CSR arrays (see load_binary)
            self.sparse = True
            shape = (self.S * self.A, self.S)
            self.P = [
                sp.csr_matrix((k["transitions"]["data"], k["transitions"]["indices"], k["transitions"]["indptr"]), shape=shape)
                for k in knots
            ]
            self.grid = int((doc.get("options") or {}).get("grid") or 8)
            return
        # Dense S×A×S, or per (s,a) rows of [s', p] pairs.
        self.sparse = len(first) > 0 and len(first[0]) > 0 and len(first[0][0]) > 0 and isinstance(
            first[0][0][0], list
        )
        if self.sparse:
            self.P = [self._sparse_kernel(k["transitions"]) for k in knots]
        else:
            self.P = [np.asarray(k["transitions"], dtype=float) for k in knots]
        self.grid = int((doc.get("options") or {}).get("grid") or 8)

    def _sparse_kernel(self, rows):
        """CSR matrix of shape (S·A)×S, row s·A + a is P(·|s,a)."""
        indptr = [0]
        indices = []
        data = []
        for s in range(self.S):
            for a in range(self.A):
                for sn, p in rows[s][a]:
                    indices.append(int(sn))
                    data.append(float(p))
                indptr.append(len(indices))
        return sp.csr_matrix((data, indices, indptr), shape=(self.S * self.A, self.S))

    def segment(self, tau):
        k = int(np.searchsorted(self.taus, tau, side="right")) - 1
        return min(max(k, 0), len(self.taus) - 2)

    def at(self, tau):
        """(r, P, r', P', r'', P'') at τ; P as S×A×S array or (S·A)×S CSR."""
        k = self.segment(tau)
        dtau = self.taus[k + 1] - self.taus[k]
        u = (tau - self.taus[k]) / dtau
        w, w1, w2 = weights(self.interp, u, dtau)
        dr = self.r[k + 1] - self.r[k]
        dP = self.P[k + 1] - self.P[k]
        r = self.r[k] + w * dr
        P = self.P[k] + w * dP
        return r, P, w1 * dr, w1 * dP, w2 * dr, w2 * dP

    def eval_points(self, grid):
        pts = []
        for k in range(len(self.taus) - 1):
            a, b = self.taus[k], self.taus[k + 1]
            pts.extend(a + (b - a) * i / grid for i in range(grid))
        pts.append(self.taus[-1])
        return pts


def expect(P, V, S, A, sparse):
    """(PV)(s,a) as an S×A array."""
    if sparse:
        return (P @ V).reshape(S, A)
    return P @ V


def policy_rows(P, pi, S, A, sparse):
    """P_π as a dense S×S array or a CSC sparse matrix."""
    if sparse:
        return P[np.arange(S) * A + pi, :].tocsc()
    return P[np.arange(S), pi, :]


def solve_point(path, tau, with_policy=False):
    S, A, g = path.S, path.A, path.gamma
    r, P, dr, dP, ddr, ddP = path.at(tau)
    sparse = path.sparse
    eye = sp.identity(S, format="csc") if sparse else np.eye(S)
    lin = spla.spsolve if sparse else np.linalg.solve
    idx = np.arange(S)
    # Policy iteration from the greedy-on-reward policy: a fresh solve per point.
    pi = r.argmax(axis=1)
    for it in range(1000):
        M = eye - g * policy_rows(P, pi, S, A, sparse)
        V = lin(M, r[idx, pi])
        Q = r + g * expect(P, V, S, A, sparse)
        best = Q.max(axis=1)
        # Keep the current action on ties (to 1e-12) so PI terminates.
        keep = Q[idx, pi] >= best - 1e-12 * max(1.0, np.abs(best).max())
        new = np.where(keep, pi, Q.argmax(axis=1))
        if np.array_equal(new, pi):
            break
        pi = new
    resid = np.abs(Q.max(axis=1) - V).max()
    M = eye - g * policy_rows(P, pi, S, A, sparse)
    dPV = expect(dP, V, S, A, sparse)
    V1 = lin(M, dr[idx, pi] + g * dPV[idx, pi])
    Q1 = dr + g * (dPV + expect(P, V1, S, A, sparse))
    ddPV = expect(ddP, V, S, A, sparse)
    dPV1 = expect(dP, V1, S, A, sparse)
    V2 = lin(M, ddr[idx, pi] + g * (ddPV[idx, pi] + 2 * dPV1[idx, pi]))
    Q2 = ddr + g * (ddPV + 2 * dPV1 + expect(P, V2, S, A, sparse))
    srt = np.sort(Q, axis=1)
    gap = float((srt[:, -1] - srt[:, -2]).min()) if A > 1 else float("inf")
    out = {
        "tau": float(tau),
        "gap": gap,
        "speed": float(np.abs(Q1).max()),
        "curvature": float(np.abs(Q2).max()),
        "bellman_residual": float(resid),
        "pi_iterations": it + 1,
    }
    if with_policy:
        out["policy"] = [int(a) for a in pi]
    return out


def load_binary(raw):
    """A binary path (docs/certificates.md, "Binary paths"): magic, u32 version, u32 0, u64
    header length, JSON header naming each knot's arrays, then the arrays at their offsets.
    Read with numpy alone (no htsched code), arrays as views of `raw`."""
    import struct

    assert raw[:8] == b"HTSPATH\x00", "not a binary path"
    version, _, length = struct.unpack("<IIQ", raw[8:24])
    assert version == 1, f"version {version}"
    doc = json.loads(raw[24 : 24 + length])
    table = {a["name"]: a for a in doc.pop("arrays")}

    def array(name):
        a = table[name]
        n = int(np.prod(a["shape"], dtype=np.int64))
        return np.frombuffer(raw, dtype=a["dtype"], count=n, offset=a["offset"]).reshape(a["shape"])

    for knot in doc["path"]["knots"]:
        knot["rewards"] = array(knot["rewards"])
        t = knot["transitions"]
        knot["transitions"] = array(t) if isinstance(t, str) else {k: array(v) for k, v in t.items()}
    return doc


def blas_info():
    try:
        from threadpoolctl import threadpool_info

        return [
            {k: d.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
            for d in threadpool_info()
        ]
    except ImportError:
        return "threadpoolctl not installed"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path")
    ap.add_argument("--grid", type=int)
    ap.add_argument("--taus", help="comma-separated τ values instead of the grid")
    ap.add_argument("--out")
    ap.add_argument("--threads", type=int, help="limit BLAS threads (threadpoolctl)")
    ap.add_argument("--policy", action="store_true", help="include the optimal policy per point")
    args = ap.parse_args()

    t0 = time.perf_counter()
    with open(args.path, "rb") as f:
        raw = f.read()
    doc = load_binary(raw) if raw[:8] == b"HTSPATH\x00" else json.loads(raw)
    path = Path(doc)
    t_load = time.perf_counter() - t0

    taus = (
        [float(x) for x in args.taus.split(",")]
        if args.taus
        else path.eval_points(args.grid or path.grid)
    )
    limiter = None
    if args.threads:
        from threadpoolctl import threadpool_limits

        limiter = threadpool_limits(limits=args.threads)
    t1 = time.perf_counter()
    points = [solve_point(path, t, args.policy) for t in taus]
    t_compute = time.perf_counter() - t1
    if limiter is not None:
        limiter.unregister()

    out = {
        "n_states": path.S,
        "n_actions": path.A,
        "sparse": path.sparse,
        "interpolation": path.interp,
        "load_seconds": t_load,
        "compute_seconds": t_compute,
        "blas": blas_info(),
        "points": points,
    }
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        print(text)
    print(
        f"reference: S={path.S} A={path.A} {'sparse' if path.sparse else 'dense'} "
        f"points={len(points)} load={t_load:.3f}s compute={t_compute:.3f}s",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
