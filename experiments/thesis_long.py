"""The thesis at its own run lengths: combine the long runs into one result and its figures.

Reads, under ``--long`` (default ``results/thesis_long``), the outputs of:

* ``sizes_passes/``: ``thesis_sizes.py --criterion passes --max-sweeps 400000 --replicas 8`` for
  N = 64 / 125 / 216 / 343 (plateau disabled);
* ``contacts_f32/``: ``thesis_contacts.py --replicas 8`` (415 000 passes of the thesis pour,
  N = 1000, float32). Its beds at 400 000 passes give the size table's N = 1000 row (the size
  study's N = 1000 system is this scene: 1000 spheres of d = 0.3 in on the 3 x 3 in floor,
  delta = d/6, athermal), analysed by the same :func:`thesis_sizes.system_row`;
* ``contacts_f64/`` and ``contacts_fixed_last/``: the same pour in float64, and with the thesis's
  fixed-last visiting order;
* ``sizes_64_550k/``: N = 64 for 550 000 passes (the thesis's non-annealed 64-sphere run);
* ``sizes_plateau/``: all five sizes with the plateau criterion (capped at 400 000 passes);
* ``anneal/``: ``thesis_anneal.py --replicas 8`` (the full 680 000-pass schedule, both boxes);

and, for comparison, the short size study of ``--short`` (default ``results/thesis_full``,
44 000-pass cap). Writes ``thesis_long.json`` (every number the report quotes), ``thesis_long.md``
(the report's section; ``make_report.py --long`` puts it in REPORT.md) and the figures
``contacts_gap.png``, ``contacts_z.png``, ``sizes_long.png`` into ``--long``.

Usage::

    python3 experiments/thesis_long.py
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import thesis_common as tc
import thesis_sizes
from make_report import table

HERE = Path(__file__).resolve().parent
#: The thesis's pour after 4.15e5 passes (Sec. 4.5, C.9 and C.1): median NN gap [d], Z at 1.01 /
#: 1.05 / 1.10 d.
THESIS_GAP, THESIS_GAP_PASSES = 6.6e-6, 415_000
THESIS_Z = {"1.01": 4.98, "1.05": 5.97, "1.1": 6.90}
THESIS_ANNEAL = 0.618
CONTACT_RUNS = (("contacts_f32", "float32, random order"), ("contacts_f64", "float64, random order"),
                ("contacts_fixed_last", "float32, fixed-last order"))


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _mean(stat):
    return None if stat is None else stat.get("mean")


def _slim(row: dict) -> dict:
    """A size row without its per-replica tables (they stay in each run's own JSON)."""
    return {k: v for k, v in row.items() if k != "replicas"}


def size_rows(long_dir: Path, size_passes: int) -> dict:
    """The size study's rows per form: ``passes`` (400k, plateau disabled, N = 1000 from the
    contact-closure beds), ``n64_550k``, ``plateau``."""
    forms = {}
    sizes = _read(long_dir / "sizes_passes" / "thesis_sizes.json")
    rows = list(sizes["systems"]) if sizes else []
    beds = long_dir / "contacts_f32" / f"beds_{size_passes}.npz"
    if beds.is_file():
        z = np.load(beds)
        row = thesis_sizes.system_row(int(z["positions"].shape[1]), float(z["diameters"][0]), z["positions"],
                                      z["diameters"], z["box"],
                                      np.full(len(z["positions"]), int(z["passes"])))
        rows.append(json.loads(json.dumps(tc.io.json_ready(row))))
        rows[-1]["source"] = f"contacts_f32/beds_{size_passes}.npz"
    forms["passes"] = {"rows": [_slim(r) for r in rows], "settings": None if sizes is None else sizes["settings"],
                       "wall_time_s": None if sizes is None else sizes["wall_time_s"]["total"],
                       "command": None if sizes is None else sizes["command"]}
    for key, folder in (("n64_550k", "sizes_64_550k"), ("plateau", "sizes_plateau")):
        data = _read(long_dir / folder / "thesis_sizes.json")
        forms[key] = None if data is None else {"rows": [_slim(r) for r in data["systems"]], "settings": data["settings"],
                                                "wall_time_s": data["wall_time_s"]["total"],
                                                "command": data["command"]}
    return forms


def gap_closure(short_rows, long_rows, key="plane_growth_mean") -> list:
    """Per size: thesis minus hsjax at the short and at the long run length, and the fraction of
    the short run's difference that the long run closes (1 = all of it, < 0: it grew)."""
    short = {r["n"]: r for r in short_rows}
    out = []
    for r in long_rows:
        s = short.get(r["n"])
        thesis = r["thesis_phi"]
        lo, sh = _mean(r.get(key)), None if s is None else _mean(s.get(key))
        if thesis is None or lo is None or sh is None:
            continue
        out.append({"n": r["n"], "thesis": thesis, "short": sh, "long": lo, "diff_short": thesis - sh,
                    "diff_long": thesis - lo,
                    "closed_fraction": None if sh == thesis else 1.0 - (thesis - lo) / (thesis - sh),
                    "long_spread": (r.get(key) or {}).get("spread")})
    return out


def contacts(long_dir: Path) -> dict:
    """Each contact-closure variant's records, its power-law slope and its state at the thesis's
    4.15e5 passes; and the variants compared at every common record point."""
    runs = {}
    for folder, label in CONTACT_RUNS:
        data = _read(long_dir / folder / "thesis_contacts.json")
        if data is None:
            continue
        last = data["summary"][-1]
        runs[folder] = {"label": label, "summary": data["summary"], "slope": data.get("slope"),
                        "settings": data["settings"], "command": data["command"],
                        "overlaps_float64": data.get("overlaps_float64"),
                        "min_gap": min(r["min_gap"] for r in data["summary"]),
                        "wall_time_s": (data.get("wall_time_s") or {}).get("total"),
                        "final": last, "complete": data.get("wall_time_s") is not None}
        late = (data.get("slope") or {}).get("late") or {}
        if late.get("slope") and late["slope"] < 0:
            # where the fitted power law reaches the thesis's gap
            runs[folder]["passes_to_thesis_gap"] = THESIS_GAP_PASSES * (
                late["gap_at_415000"] / THESIS_GAP) ** (-1.0 / late["slope"])
    comparisons = {}
    base = runs.get("contacts_f32")
    for other in ("contacts_f64", "contacts_fixed_last"):
        if base is None or other not in runs:
            continue
        by_pass = {r["passes"]: r for r in base["summary"]}
        rows = []
        for r in runs[other]["summary"]:
            b = by_pass.get(r["passes"])
            if b is None:
                continue
            g0, g1 = b["median_gap"], r["median_gap"]
            # difference of the means over the standard error of that difference (replica spreads)
            se = math.sqrt((g0["spread"] or 0) ** 2 / g0["n"] + (g1["spread"] or 0) ** 2 / g1["n"])
            rows.append({"passes": r["passes"], "ratio": g1["mean"] / g0["mean"],
                         "z_score": None if se == 0 else (g1["mean"] - g0["mean"]) / se,
                         "z101_diff": r["z_1.01"]["mean"] - b["z_1.01"]["mean"]})
        comparisons[other] = rows
    return {"runs": runs, "comparisons": comparisons}


def anneal(long_dir: Path) -> dict:
    data = _read(long_dir / "anneal" / "thesis_anneal.json")
    if data is None:
        return {}
    boxes = []
    for b in data["boxes"]:
        final = b["variants"][f"annealed_{b['passes']}"]
        quench = b["variants"][f"not_annealed_{b['passes']}"]
        nearest = min((k for k in final if _mean(final[k]["phi"]) is not None),
                      key=lambda k: abs(final[k]["phi"]["mean"] - THESIS_ANNEAL))
        boxes.append({"label": b["label"], "n": b["n"], "floor_over_d": b["floor_over_d"], "passes": b["passes"],
                      "crystallinity": b["crystallinity"], "annealed": final, "not_annealed": quench,
                      "comparison_passes": b["comparison_passes"],
                      "not_annealed_at_comparison": b["variants"].get(f"not_annealed_{b['comparison_passes']}"),
                      "nearest_to_thesis": nearest,
                      "overlaps": [rep["checks"]["overlapping_pairs"] for g in ("annealed", "not_annealed")
                                   for rep in b["final"][g]["replicas"]],
                      "wall_time_s": b["wall_time_s"]})
    return {"boxes": boxes, "settings": data["settings"], "command": data["command"],
            "wall_time_s": data["wall_time_s"]["total"]}


# ----------------------------------------------------------------------------- figures
def _figure(cols=1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.4 * cols, 3.9))
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, cols, k + 1) for k in range(cols)]


def _save(fig, out: Path, name: str, made: list):
    fig.tight_layout()
    fig.savefig(out / name, dpi=120)
    made.append(name)


def figures(result: dict, out: Path) -> list:
    made = []
    runs = result["contacts"]["runs"]
    if runs:
        fig, (ax,) = _figure()
        for run in runs.values():
            x = np.array([r["passes"] for r in run["summary"]], float)
            m = np.array([r["median_gap"]["mean"] for r in run["summary"]], float)
            lo = np.array([r["median_gap"]["min"] for r in run["summary"]], float)
            hi = np.array([r["median_gap"]["max"] for r in run["summary"]], float)
            ax.loglog(x, m, marker="o", ms=3, label=run["label"])
            ax.fill_between(x, lo, hi, alpha=0.2, color=ax.lines[-1].get_color())
        ax.loglog([THESIS_GAP_PASSES], [THESIS_GAP], "k*", ms=11, label="thesis (4.15e5 passes)")
        ax.set_xlabel("passes")
        ax.set_ylabel("median nearest-neighbour gap  D_nn/d - 1")
        ax.set_title("Contact closure of the thesis pour (N = 1000)")
        ax.legend(fontsize=8)
        _save(fig, out, "contacts_gap.png", made)
        fig, axes = _figure(3)
        for ax, t in zip(axes, ("1.01", "1.05", "1.1")):
            for run in runs.values():
                x = [r["passes"] for r in run["summary"]]
                ax.semilogx(x, [r[f"z_{t}"]["mean"] for r in run["summary"]], marker="o", ms=3, label=run["label"])
            ax.axhline(THESIS_Z[t], color="k", ls="--", lw=1, label="thesis")
            ax.set_xlabel("passes")
            ax.set_ylabel(f"Z({t} d)")
        axes[0].legend(fontsize=7)
        _save(fig, out, "contacts_z.png", made)
    sizes = result["sizes"]
    if sizes["passes"]["rows"]:
        fig, (ax,) = _figure()
        rows = sizes["passes"]["rows"]
        ns = [r["n"] for r in rows]
        ax.plot(ns, [r["thesis_phi"] for r in rows], "k*", ms=10, label="thesis")
        for key, label in (("short", "44 000-pass cap (plateau)"), ("passes", "400 000 passes"),
                           ("plateau", "plateau, cap 400 000")):
            form = result["short_sizes"] if key == "short" else sizes.get(key)
            if not form:
                continue
            rr = form["rows"]
            ax.errorbar([r["n"] for r in rr], [_mean(r["plane_growth_mean"]) for r in rr],
                        yerr=[(r["plane_growth_mean"] or {}).get("spread") or 0 for r in rr], marker="o",
                        capsize=3, label=label)
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("plane-growth packing fraction")
        ax.legend(fontsize=8)
        _save(fig, out, "sizes_long.png", made)
    return made


# ----------------------------------------------------------------------------- the report section
def _f(stat, digits=3):
    if stat is None or stat.get("mean") is None:
        return "n/a"
    sp = stat.get("spread")
    return f"{stat['mean']:.{digits}f}" + ("" if sp is None else f" ± {sp:.{digits}f}") + f" (n={stat['n']})"


def _e(stat):
    if stat is None or stat.get("mean") is None:
        return "n/a"
    sp = stat.get("spread")
    return f"{stat['mean']:.2e}" + ("" if sp is None else f" ± {sp:.1e}")


def _passes(row):
    p = np.asarray(row["passes"]).ravel()
    return f"{int(p.min())}" if p.min() == p.max() else f"{int(p.min())}-{int(p.max())}"


def markdown(result: dict, fig_prefix: str) -> str:
    L = ["## At the thesis's run lengths", "",
         "The size study, the contact closure and the anneal rerun at the thesis's own lengths "
         "(`experiments/thesis_long.py` combines the runs; the commands below ran from `experiments/`, with their "
         "wall times on this 2-core CPU). "
         "Spreads are sample standard deviations over replicas.", ""]
    sizes = result["sizes"]
    L += ["### System size at 400 000 passes (plateau disabled)", ""]
    head = ["N", "d [in]", "thesis φ", "plane growth", "whole bed", "bulk", "Z(1.05)", "thesis Z̄ [in]",
            "Z̄ [in]", "passes", "float64 overlapping pairs"]
    for key, title in (("passes", None), ("n64_550k", "N = 64 at 550 000 passes (the thesis's non-annealed run: 0.565)"),
                       ("plateau", "Plateau criterion enabled")):
        form = sizes.get(key)
        if not form or not form["rows"]:
            continue
        if key == "plateau" and form.get("settings"):
            st = form["settings"]
            title += f" (window {st.get('window')}, tolerance {st.get('tolerance')} d, cap {st.get('max_sweeps')})"
        if title:
            L += [f"**{title}**", ""]
        rows = [(r["n"], f"{r['diameter']:.3g}", r["thesis_phi"] if r["thesis_phi"] is not None else "–",
                 _f(r["plane_growth_mean"]), _f(r["bed_packing_fraction"]), _f(r["bulk_packing_fraction"]),
                 _f(r["coordination_1_05"], 2), r["thesis_mean_height"] if r["thesis_mean_height"] else "–",
                 _f(r["mean_height"]), _passes(r), int((r.get("overlapping_pairs") or {}).get("max") or 0))
                for r in form["rows"]]
        L += [table(head, rows), ""]
        if key == "plateau":
            L += [plateau_sentence(form["rows"], sizes["passes"]["rows"]), ""]
    L += [f"The N = 1000 row is the float32 contact-closure pour below at 400 000 passes (same scene). "
          f"Commands: `{(sizes['passes'] or {}).get('command')}` "
          f"({(sizes['passes'] or {}).get('wall_time_s') or 0:.0f} s)"]
    for key in ("n64_550k", "plateau"):
        if sizes.get(key):
            L[-1] += f"; `{sizes[key]['command']}` ({sizes[key]['wall_time_s']:.0f} s)"
    L[-1] += "."
    L += ["", "Does the gap to the thesis close with length? Plane growth, thesis minus hsjax:", ""]
    L += [table(["N", "thesis", "44 000-pass cap", "400 000 passes", "thesis − short", "thesis − long",
                    "fraction closed"],
                   [(g["n"], g["thesis"], f"{g['short']:.3f}", f"{g['long']:.3f}", f"{g['diff_short']:+.3f}",
                     f"{g['diff_long']:+.3f}", "n/a" if g["closed_fraction"] is None else f"{g['closed_fraction']:.2f}")
                    for g in result["size_closure"]]), ""]
    if "sizes_long.png" in result["figures"]:
        L += [f"![sizes at the thesis's lengths]({fig_prefix}sizes_long.png)", ""]
    runs = result["contacts"]["runs"]
    if runs:
        L += ["### Contact closure of the thesis pour", ""]
        L += ["Median nearest-neighbour gap D_nn/d − 1 (median over spheres, mean ± spread over replicas) and "
              "coordination in the bulk region against passes; the thesis: 6.6e-6 d and Z = 4.98 / 5.97 / 6.90 "
              "after 4.15e5 passes.", ""]
        for run in runs.values():
            L += [f"**{run['label']}** (`{run['command']}`, {run['settings']['replicas']} replicas"
                  + (f", {run['wall_time_s']:.0f} s" if run["wall_time_s"] else ", incomplete") + ")", ""]
            L += [table(["passes", "median gap [d]", "Z(1.01)", "Z(1.05)", "Z(1.10)", "bulk φ", "smallest gap [d]"],
                           [(r["passes"], _e(r["median_gap"]), _f(r["z_1.01"], 2), _f(r["z_1.05"], 2),
                             _f(r["z_1.1"], 2), _f(r["bulk_packing_fraction"]), f"{r['min_gap']:.1e}")
                            for r in run["summary"]]), ""]
            sl = (run.get("slope") or {}).get("late") or {}
            if sl.get("slope") is not None:
                reach = run.get("passes_to_thesis_gap")
                L += [f"Power law after 2e4 passes: gap ∝ passes^{sl['slope']:.2f}"
                      + ("" if reach is None else f", which reaches the thesis's 6.6e-6 d after {reach:.1e} passes")
                      + f"; float64 overlap recheck of the final beds: {run['overlaps_float64']} overlapping pairs.", ""]
        for other, rows in result["contacts"]["comparisons"].items():
            if rows:
                L += [f"{runs[other]['label']} against float32 random order, median gap ratio per record point: "
                      + ", ".join(f"{r['passes']}: {r['ratio']:.2f}"
                                  + ("" if r["z_score"] is None else f" ({r['z_score']:+.1f} σ)") for r in rows[-5:]),
                      ""]
        for name in ("contacts_gap.png", "contacts_z.png"):
            if name in result["figures"]:
                L += [f"![{name[:-4]}]({fig_prefix}{name})", ""]
    ann = result["anneal"]
    if ann:
        L += ["### The anneal: which measure gives 0.618?", "",
              f"`{ann['command']}` ({ann['wall_time_s']:.0f} s), {ann['settings']['replicas']} replicas per group. "
              "Every reading of the packing density at the end of the schedule, with the local q6 of the spheres of "
              "the same region against the crystallinity threshold (halfway from the box's not-annealed beds to "
              "perfect hcp). In boxes 4-4.5 d wide the thesis's 2 d, 3 d and 4 d sample cubes all span the whole "
              "floor, so its three spherical-growth columns select (nearly) the same centres.", ""]
        for b in ann["boxes"]:
            c = b["crystallinity"]
            L += [f"**{b['label']}** (N = {b['n']}, L = {b['floor_over_d']:.2f} d): q6 threshold {c['threshold']:.3f} "
                  f"(not annealed {c['q6_reference']:.3f}, hcp {c['q6_hcp']:.3f}, fcc {c['q6_fcc']:.3f}); nearest to "
                  f"0.618: **{b['nearest_to_thesis']}**; float64 overlapping pairs {max(b['overlaps'])}.", ""]
            rows = []
            for name, row in b["annealed"].items():
                q = b["not_annealed"][name]
                rows.append((name, _f(row["phi"]), _f(row["q6_local"]),
                             "yes" if row.get("crystalline") else "no", _f(q["phi"]), _f(q["q6_local"])))
            L += [table(["measure", "annealed φ", "annealed q6", "crystalline", "not annealed φ",
                            "not annealed q6"], rows), ""]
            cmp_ = b.get("not_annealed_at_comparison")
            if cmp_:
                L += [f"Not annealed at {b['comparison_passes']} passes (thesis 0.565): whole bed "
                      f"{_f(cmp_['whole_bed']['phi'])}, core {_f(cmp_['core_1d']['phi'])}, plane growth "
                      f"{_f(cmp_['plane_growth']['phi'])}.", ""]
    return "\n".join(L).rstrip() + "\n"


def plateau_sentence(plateau_rows, long_rows) -> str:
    """Where the plateau criterion stopped, against the cap, and what the longer runs add."""
    longest = max(int(np.max(r["passes"])) for r in plateau_rows)
    cap = {r["n"]: r for r in long_rows}
    gains = [_mean(cap[r["n"]]["plane_growth_mean"]) - _mean(r["plane_growth_mean"]) for r in plateau_rows
             if r["n"] in cap and _mean(r["plane_growth_mean"]) is not None]
    text = (f"With the plateau criterion every member stopped by {longest} passes, long before the cap: the "
            "criterion, not the cap, ends such a study")
    if gains:
        text += (f", and the beds were still compacting there: at 400 000 passes plane growth is higher by "
                 f"{min(gains):.3f}-{max(gains):.3f}")
    return text + "."


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--long", type=Path, default=HERE / "results" / "thesis_long", help="the long runs' folder")
    p.add_argument("--short", type=Path, default=HERE / "results" / "thesis_full", help="the short size study's folder")
    p.add_argument("--size-passes", type=int, default=400_000,
                   help="the record point of contacts_f32 that gives the N = 1000 size row")
    args = p.parse_args(argv)
    long_dir = args.long
    if not long_dir.is_dir():
        raise SystemExit(f"long: no folder {long_dir}")
    short = _read(args.short / "thesis_sizes.json")
    result = {"sizes": size_rows(long_dir, int(args.size_passes)),
              "short_sizes": None if short is None else {"rows": [_slim(r) for r in short["systems"]],
                                                         "settings": short["settings"]},
              "contacts": contacts(long_dir), "anneal": anneal(long_dir)}
    result["size_closure"] = gap_closure(short["systems"] if short else [], result["sizes"]["passes"]["rows"])
    result["figures"] = figures(result, long_dir)
    tc.write_json(long_dir, "thesis_long.json", result)
    (long_dir / "thesis_long.md").write_text(markdown(result, ""))
    print(f"thesis_long: wrote {long_dir / 'thesis_long.json'}, thesis_long.md and {len(result['figures'])} figures")
    return result


if __name__ == "__main__":
    main()
