"""report.md, the targets table and the figures (matplotlib, Agg)."""

from __future__ import annotations

import math
import numbers
import pathlib

import numpy as np


def _r(x):
    if isinstance(x, float):
        if not math.isfinite(x):
            return None
        return float(f"{x:.6g}")
    return x


def jsonable(obj):
    """Make results JSON-safe: numpy → python, NaN/inf → null, floats to 6 significant digits."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        return _r(float(obj))
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float):
        return _r(obj)
    return obj


def compact(v, max_len: int = 600):
    """Down-sample long curves (bin means) so results.json stays small."""
    if isinstance(v, dict):
        return {k: compact(x, max_len) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        arr = list(v)
        if len(arr) <= max_len or not all(isinstance(x, numbers.Number) or x is None for x in arr):
            return arr
        a = np.array([math.nan if x is None else float(x) for x in arr])
        edges = np.linspace(0, len(a), max_len + 1).astype(int)
        return [float(np.nanmean(a[i:j])) if j > i else math.nan for i, j in zip(edges[:-1], edges[1:])]
    return v


def fmt(x, se=None, pct=False, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if pct:
        s = f"{100 * x:+.1f}%"
        if se is not None and isinstance(se, float) and math.isfinite(se):
            s += f" ± {100 * se:.1f}"
        return s
    s = f"{x:.{digits}g}"
    if se is not None and isinstance(se, float) and math.isfinite(se):
        s += f" ± {se:.{max(1, digits - 1)}g}"
    return s


def markdown(doc: dict, tasks: dict) -> str:
    L = []
    q = " (quick)" if doc["quick"] else ""
    L.append(f"# htsched evaluation{q}\n")
    g = doc.get("git") or {}
    srv = doc.get("server") or {}
    L.append(f"- commit `{g.get('commit')}` ({g.get('dirty_files')} uncommitted files in the tree); "
             f"server {srv.get('healthz') or srv.get('openapi_version') or 'not started'}")
    L.append(f"- tuning seeds {doc['seeds']['tuning']}, test seeds {doc['seeds']['test']} (disjoint); "
             f"every comparison is paired by seed")
    t = doc["timings"]
    L.append(f"- wall time {t.get('total_s', 0):.0f} s (tuning {t.get('tuning_s', 0):.0f} s, "
             f"test {t.get('test_s', 0):.0f} s) on {doc['config'].get('workers', 2)} workers"
             + (f"; {t['reused_runs']} runs were reused from an earlier invocation's runs.jsonl "
                "(`--resume`), so these times are not the suite's" if t.get("reused_runs") else ""))
    jw = t.get("job_wall_s_per_task") or t.get("cpu_s_per_task") or {}
    jc = t.get("worker_cpu_s_per_task") or {}
    if jw:
        L.append("- summed run time per task (wall of its runs in the workers"
                 + (", and the workers' CPU" if jc else "") + "): "
                 + ", ".join(f"{n} {jw[n]:.0f} s" + (f" ({jc[n]:.0f} s CPU)" if n in jc else "") for n in jw))
    if doc.get("deep_note"):
        L.append(f"- deep tasks skipped: {doc['deep_note']}")
    L.append("")
    L.append("Relative differences are (method − reference)/|reference| per seed, mean ± standard "
             "error over the test seeds; *better* counts the seeds on which the method beat the "
             "reference. Regret: lower is better; area (mean episode return): higher is better.\n")

    L.append("## Targets\n")
    L.append(targets_markdown(doc))
    L.append("")

    L.append("## Chosen static bases (tuning seeds only)\n")
    L.append("| task | metric | hindsight-tuned (under drift) | stationary-tuned |")
    L.append("|---|---|---|---|")
    for name, tu in doc["tuning"].items():
        L.append(f"| {name} | {tu['metric']} ({'higher' if tu['higher_is_better'] else 'lower'} is better) "
                 f"| {tu['hindsight']} | {tu['stationary']} |")
    L.append("")
    L.append("<details><summary>tuning grids (mean metric over the tuning seeds)</summary>\n")
    for name, tu in doc["tuning"].items():
        L.append(f"**{name}**: drifting: " + ", ".join(
            f"{r['base']} → {fmt(r.get('mean'))}" for r in tu["grid_drifting"]))
        L.append(f"; stationary: " + ", ".join(
            f"{r['base']} → {fmt(r.get('mean'))}" for r in tu["grid_stationary"]) + "\n")
    L.append("</details>\n")

    L.append("## Results per task\n")
    for name, table in doc["tables"].items():
        tk = doc["tasks"][name]
        L.append(f"### {name}{' (stationary control)' if tk['control'] else ''}\n")
        L.append(f"metric: {tk['metric']} ({'higher' if tk['higher_is_better'] else 'lower'} is better)\n")
        L.append("| method | metric | vs static_hindsight | better | vs static of same base | better | changes/100 ticks | diverged |")
        L.append("|---|---|---|---|---|---|---|---|")
        notes = []
        for label, row in table.items():
            if "na" in row:
                short = row["na"].split(":")[0]
                if row["na"] != short and row["na"] not in notes:
                    notes.append(row["na"])
                L.append(f"| {label} | {short} | | | | | | |")
                continue
            if label == "static_hindsight":
                L.append(f"| {label} | {fmt(row.get('mean'), row.get('se'), digits=4)} | reference | | reference | | — | {row.get('diverged', 0)} |")
                continue
            n = row.get("n", len(row.get("per_seed", [])))
            err = f" ({row['errors']} failed: {row.get('error', '')[:80]})" if row.get("errors") else ""
            L.append(
                f"| {label} | {fmt(row.get('mean'), row.get('se'), digits=4)}{err} "
                f"| {fmt(row.get('rel_hindsight'), row.get('rel_hindsight_se'), pct=True)} "
                f"| {row.get('better_hindsight', '—')}/{n} "
                f"| {fmt(row.get('rel_own'), row.get('rel_own_se'), pct=True)} "
                f"| {row.get('better_own', '—')}/{n} "
                f"| {fmt(row.get('changes_per_100_ticks'), digits=3)} | {row.get('diverged', 0)} |")
        L.append("")
        for nt in notes:
            L.append(f"- server: {nt}")
        if notes:
            L.append("")
        extra = _extras(doc, name)
        if extra:
            L.append(extra)
        img = f"{name}.png"
        L.append(f"![{name}]({img})\n")

    L.append("## Proxy – true drift correlations\n")
    L.append("Pearson correlation over the ticks of one run (mean ± se over test seeds) between the "
             "service's proxies (history) and the true drift per tick: ‖Q*_τt − Q*_τ(t−h)‖∞ (`q`) "
             "and |Δτ| (`tau`). Schedule methods from the hindsight base.\n")
    any_corr = False
    for name, per in doc["correlations"].items():
        rows = {lab: v for lab, v in per.items() if lab.endswith("@hindsight")}
        if not rows or doc["tasks"][name]["control"]:
            continue
        names = sorted({k for v in rows.values() for k in v})
        if not names:
            continue
        any_corr = True
        proxies = sorted({k.split("~")[0] for k in names}, key=lambda p: (p.startswith("smoothed"), p))
        drifts = sorted({k.split("~")[1] for k in names})
        cols = [(lab, d) for lab in rows for d in drifts]
        L.append(f"**{name}**\n")
        L.append("| proxy | " + " | ".join(f"{lab.split('@')[0]} ~ {d}" for lab, d in cols) + " |")
        L.append("|---|" + "---|" * len(cols))
        for p in proxies:
            L.append(f"| {p} | " + " | ".join(
                fmt(*(rows[lab].get(f"{p}~{d}") or (None, None)), digits=2) for lab, d in cols) + " |")
        L.append("")
    if not any_corr:
        L.append("(no schedule history available)\n")

    L.append("## How this was measured\n")
    L.append("See `evals/README.md`: the tasks, the protocol, the session configs (from "
             "`evals/config.json`, reproduced in results.json) and how to read this report.\n")
    return "\n".join(L)


def _extras(doc, name):
    """Task-specific extra columns (cliff: final return and regret; planning: compute ratio)."""
    plan = doc["plan"][name]
    runs = doc["runs"]
    cols = {"cliff": ["final", "regret", "episodes"], "planning": ["compute_ratio", "depth_mean", "budget_mean", "mean_reward"],
            "ring": ["tracking_error_mean", "mean_reward", "eta_mean"], "deep": ["final"]}
    grp = doc["tasks"][name]["group"]
    keys = cols.get(grp, [])
    if not keys:
        return ""
    L = ["| method | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    have = False
    for label, seeds in plan.items():
        vals = {k: [] for k in keys}
        for s, key in seeds.items():
            run = runs.get(key) if key else None
            if not run:
                continue
            for k in keys:
                v = run.get(k)
                if isinstance(v, (int, float)) and v is not None and math.isfinite(v):
                    vals[k].append(float(v))
        if not any(vals.values()):
            continue
        have = True
        L.append(f"| {label} | " + " | ".join(
            fmt(float(np.mean(v)), float(np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else None, digits=4)
            if v else "—" for v in vals.values()) + " |")
    return ("\n".join(L) + "\n") if have else ""


def targets_markdown(doc: dict) -> str:
    tg = doc["targets"]
    L = ["| target | " + " | ".join(m for m in tg if not m.startswith("_")) + " |",
         "|---|" + "---|" * len([m for m in tg if not m.startswith("_")])]
    methods = [m for m in tg if not m.startswith("_")]

    def cell_a(c):
        parts = []
        for n, v in c["cells"].items():
            if isinstance(v, str):
                parts.append(f"{n}: {v[:40]}")
            else:
                parts.append(f"{n}: {fmt(v['rel'], v.get('rel_se'), pct=True)}, {fmt(v.get('changes_per_100_ticks'), digits=2)} ch/100")
        return f"**{c['verdict']}** " + "; ".join(parts)

    def cell_b(c):
        parts = []
        for n, v in c["cells"].items():
            if isinstance(v, str):
                parts.append(f"{n}: {v[:40]}")
            elif "recovered" in v:
                se = v.get("recovered_se", math.nan)
                se_txt = f" ± {100 * se:.0f}%" if isinstance(se, float) and math.isfinite(se) else ""
                cell = (f"{n}: {fmt(v['recovered'], pct=True)}{se_txt} of a "
                        f"{fmt(abs(v['gap_rel']), pct=True).lstrip('+')} gap")
                if "recovered_moving" in v:
                    cell += (f" ({fmt(v['burn_in_share'], pct=True).lstrip('+')} of it in the burn-in;"
                             f" moving phase alone {fmt(v['recovered_moving'], pct=True)})")
                parts.append(cell)
            else:
                parts.append(f"{n}: no gap")
        return f"**{c['verdict']}** " + "; ".join(parts)

    def cell_c(c):
        parts = []
        for n, v in c["cells"].items():
            if isinstance(v, str):
                parts.append(f"{n}: {v[:40]}")
            else:
                parts.append(f"{n}: {fmt(v['improvement'], v.get('se'), pct=True)}")
        return f"**{c['verdict']}** ({c['n_better']} better ≥ 5%) " + "; ".join(parts)

    def cell_d(c):
        return f"**{c['verdict']}** {c['diverged']}/{c['runs']} diverged" + (f", {c['errors']} failed" if c["errors"] else "")

    def squeeze(f):
        def g(c):
            strs = {v.split(":")[0] for v in c["cells"].values() if isinstance(v, str)}
            if c["cells"] and all(isinstance(v, str) for v in c["cells"].values()) and len(strs) == 1:
                return f"**{c['verdict']}** {strs.pop()}"
            c = dict(c, cells={n: (v.split(":")[0] if isinstance(v, str) else v) for n, v in c["cells"].items()})
            return f(c)
        return g

    cell_a, cell_b, cell_c = squeeze(cell_a), squeeze(cell_b), squeeze(cell_c)
    rows = [("(a) stationary controls: within ±2% of the base learner, ≤ 1 change/100 ticks", "a", cell_a),
            ("(b) from the stationary-tuned base: recovers ≥ 50% of the gap on every drifting task", "b", cell_b),
            ("(c) from the hindsight-tuned base: never worse by > 5%, better by ≥ 5% on ≥ 2 tasks (improvement, + = better)", "c", cell_c),
            ("(d) no run diverges", "d", cell_d)]
    for title, key, f in rows:
        L.append(f"| {title} | " + " | ".join(f(tg[m][key]) for m in methods) + " |")
    if tg.get("_static_diverged"):
        L.append(f"\nStatic learners diverged in {tg['_static_diverged']} runs.")
    return "\n".join(L)


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------


def _smooth(y, k):
    y = np.asarray(y, float)
    if len(y) < 2 * k or k <= 1:
        return y
    c = np.convolve(y, np.ones(k) / k, mode="valid")
    return np.r_[np.full(k - 1, np.nan), c]


def figures(doc: dict, tasks: dict, out_dir: pathlib.Path) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for name in doc["plan"]:
        try:
            made += _figure(doc, name, out_dir, plt)
        except Exception as e:  # noqa: BLE001 - a broken figure must not lose the report
            print(f"figure {name} failed: {type(e).__name__}: {e}")
            plt.close("all")
    return made


_COLORS: dict = {}
_FIXED = {"static_hindsight": "#1f77b4", "static_stationary": "#ff7f0e", "paper": "#2ca02c",
          "robust": "#9467bd", "tracking": "#d62728"}


def _color(label, colors, palette):
    key = label.split("@")[0]
    if label in _FIXED:
        return _FIXED[label]
    if key in _FIXED:
        return _FIXED[key]
    return colors.setdefault(key, palette[(len(colors) + 5) % len(palette)])


def _figure(doc, name, out_dir, plt):
    made = []
    seed = doc["representative_seed"]
    colors = _COLORS
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for name, plan in [(name, doc["plan"][name])]:
        tk = doc["tasks"][name]
        runs = {lab: doc["runs"].get(keys.get(seed) or keys.get(str(seed)) or "") for lab, keys in plan.items()}
        runs = {lab: r for lab, r in runs.items() if r and "curve" in r}
        if not runs:
            continue
        fig, axes = plt.subplots(4, 1, figsize=(11, 13), sharex=True)
        ax0, ax1, axn, ax2 = axes
        planning = tk["group"] == "planning"
        for i, (lab, r) in enumerate(runs.items()):
            col = _color(lab, colors, palette)
            ls = "--" if lab.endswith("@stationary") or lab == "static_stationary" else "-"
            x = np.asarray(r.get("curve_x") or np.arange(len(r["curve"])), float)
            y = np.asarray([np.nan if v is None else v for v in r["curve"]], float)
            if len(x) > len(y) > 0:
                x = np.asarray(compact(x.tolist(), len(y)), float)
            if len(x) != len(y):
                x = np.arange(len(y))
            k = max(1, len(y) // 60) if tk["group"] in ("cliff", "deep") else max(1, len(y) // 40)
            ax0.plot(x, _smooth(y, k), ls, color=col, lw=1.2, label=lab)
            h = r.get("history")
            base = doc["tuning"][name]["stationary" if lab == "static_stationary" else "hindsight"] or {}
            if planning:
                d, b = r.get("depth_applied"), r.get("budget_applied")
                if d and len(d) == len(x):
                    ax1.step(x, d, ls, where="pre", color=col, lw=1.2, label=f"{lab} D")
                if b and len(b) == len(x):
                    axn.step(x, b, ls, where="pre", color=col, lw=1.2, label=f"{lab} B")
            elif isinstance(h, dict) and h.get("tick"):
                ax1.plot(h["tick"], h.get("eta", []), ls, color=col, lw=1.2, label=f"{lab} η")
                if lab.endswith("@hindsight"):
                    axn.plot(h["tick"], h.get("nu", []), "-", color=col, lw=1.2, label=f"{lab} ν")
                    axn.plot(h["tick"], h.get("lambda", []), ":", color=col, lw=1.5, label=f"{lab} λ")
            elif lab.startswith("static"):
                v = base.get("eta", base.get("lr"))
                if v is not None:
                    ax1.axhline(v, color=col, ls=ls, lw=0.8, label=f"{lab} η")
        ylab = {"regret": "dynamic regret per step\n(mean_s V* − V^π, exact DP)", "area": "episode return (smoothed)"}
        ax0.set_ylabel(ylab.get(tk["metric"], tk["metric"]))
        ax0.set_title(f"{name} — test seed {seed}{' (stationary control)' if tk['control'] else ''}")
        ax0.legend(fontsize=7, ncol=4, loc="best", framealpha=0.6)
        ax0.grid(alpha=0.3)
        if planning:
            ax1.set_ylabel("lookahead depth D applied")
            axn.set_ylabel("simulations B per decision\n(rescaled: equal total compute)")
        else:
            ax1.set_ylabel("η (schedule / static)")
            ax1.set_yscale("log")
            axn.set_ylabel("ν and λ from the history\n(@hindsight; applied only by\nlearners that have them)")
            axn.set_yscale("log")
        for ax in (ax1, axn):
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, ncol=4, loc="best", framealpha=0.6)
            ax.grid(alpha=0.3, which="both")
        # true drift and the smoothed PL proxies
        any_r = next(iter(runs.values()))
        td = any_r.get("true_drift")
        if isinstance(td, dict) and td.get("tick"):
            name_td = next((k for k in ("q", "speed", "drift", "tau", "z") if td.get(k)), None)
            if name_td is not None and len(td[name_td]) == len(td["tick"]):
                lab_td = {"q": "true drift ‖Q*_t − Q*_{t−h}‖∞", "speed": "true drift speed |dz/dt|"}.get(
                    name_td, f"true drift ({name_td})")
                ax2.plot(td["tick"], td[name_td], color="k", lw=1.5, label=lab_td)
        elif isinstance(td, list):
            ax2.plot(np.arange(len(td)), td, color="k", lw=1.5, label="true drift")
        ax2.set_ylabel("true drift per tick")
        ax2.set_xlabel("step")
        axr = ax2.twinx()
        for lab, r in runs.items():
            h = r.get("history")
            if lab.endswith("@hindsight") and isinstance(h, dict) and h.get("tick"):
                axr.plot(h["tick"], h.get("smoothed_pl", []), color=_color(lab, colors, palette), lw=1, alpha=0.8,
                         label=f"{lab.split('@')[0]} smoothed PL")
        axr.set_ylabel("smoothed PL proxy (service)")
        h1, l1 = ax2.get_legend_handles_labels()
        h2, l2 = axr.get_legend_handles_labels()
        ax2.legend(h1 + h2, l1 + l2, fontsize=7, loc="best", framealpha=0.6)
        ax2.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        made.append(path)
    return made


def main(argv=None) -> int:
    """Re-render report.md and the figures from a results.json: python -m evals.report DIR."""
    import json
    import sys

    args = sys.argv[1:] if argv is None else argv
    out_dir = pathlib.Path(args[0] if args else "evals/results")
    doc = json.loads((out_dir / "results.json").read_text())
    (out_dir / "report.md").write_text(markdown(doc, None))
    figs = figures(doc, None, out_dir)
    print(f"wrote {out_dir}/report.md and {len(figs)} figures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
