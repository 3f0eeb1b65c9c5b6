"""Build ``experiments/REPORT.md``: the thesis's numbers side by side with hsjax's.

Reads the JSON results of ``thesis_pour.py``, ``thesis_shake.py``, ``thesis_anneal.py`` and
``thesis_sizes.py`` (``--results``, default ``experiments/results/thesis``), or first reruns
them with ``--run`` (``--run --reduced`` for the quick forms), and writes the report (``--report``)
with PNG figures (``--figures``). For every thesis number it gives the thesis's value, hsjax's
mean +- spread (sample std over replicas) and the literature values, with a note wherever they
differ. Files ``experiments/results/past_thesis/*.md`` are appended verbatim as "Past the thesis".

Usage::

    python3 experiments/make_report.py                      # from existing results
    python3 experiments/make_report.py --run --reduced      # rerun the quick forms, then build
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
STUDIES = ("thesis_pour", "thesis_shake", "thesis_anneal", "thesis_sizes")

# ----------------------------------------------------------------------------- reference values
LITERATURE = [
    ("Scott (1960): poured / shaken steel balls", "0.601 / 0.637"),
    ("Scott & Kilgour (1969), Finney (1970): random close packing", "0.6366"),
    ("Visscher & Bolsterli (1972): sequential gravitational deposition", "0.582"),
    ("Onoda & Liniger (1990): random loose packing, zero effective gravity", "0.555"),
    ("Bernal & Mason: coordination at 1.05 d (thesis Sec. 4.1)", "7.99"),
    ("Isostatic frictionless jammed packing: mean contacts Z (non-rattlers)", "6"),
]
#: C.1 / C.2 distributions (% of central spheres) for 3..10 contacts.
C1 = {"1.1": [0.654, 2.748, 8.974, 23.29, 32.08, 23.38, 7.896, 0.972],
      "1.05": [2.064, 8.644, 23.71, 32.58, 24.18, 7.701, 1.044, 0.0],
      "1.01": [9.455, 24.57, 33.78, 23.78, 7.232, 0.797, 0.0, 0.0]}
C2 = {"1.1": [0.0, 1.07, 4.10, 12.12, 29.77, 31.55, 17.65, 3.743],
      "1.05": [0.178, 4.635, 13.90, 29.06, 30.48, 17.29, 4.099, 0.357],
      "1.01": [6.595, 21.39, 29.23, 25.13, 14.08, 3.030, 0.357, 0.0]}
#: C.3 / C.4 spherical growth, radii 0.30 ... 1.20 in, columns 2d / 3d / 4d.
C3 = {"2d": [.538, .573, .584, .571, .558, .560, .566, .569, .568, .565, .564, .565, .565, .563, .562, .560, .558, .556, .553],
      "3d": [.543, .578, .587, .572, .558, .560, .564, .566, .562, .558, .555, .554, .552, .549, .545, .541, .538, .534, .530],
      "4d": [.535, .566, .574, .558, .542, .542, .544, .543, .539, .532, .528, .526, .523, .519, .514, .510, .506, .502, .498]}
C4 = {"2d": [.574, .609, .615, .597, .584, .590, .598, .600, .597, .593, .593, .595, .596, .593, .590, .587, .585, .582, .579],
      "3d": [.578, .612, .617, .599, .585, .589, .596, .596, .591, .585, .582, .581, .579, .574, .568, .564, .560, .556, .551],
      "4d": [.560, .590, .593, .572, .555, .555, .558, .556, .549, .542, .538, .535, .532, .527, .521, .516, .512, .508, .504]}
#: C.5 / C.6 plane growth: yhigh 0.5 ... 2.9 in (ascending) -> phi (None: not tabulated).
C5 = [0.5252, 0.5290, 0.5358, 0.5386, 0.5417, 0.5464, 0.5492, 0.5509, 0.5520, 0.5536, 0.5535, 0.5531, 0.5552,
      0.5557, 0.5554, 0.5562, 0.5571, 0.5586, 0.5595, 0.5599, 0.5611, 0.5615, 0.5601, 0.5534, 0.5401]
C6 = [0.5726, 0.5725, 0.5782, 0.5784, 0.5819, 0.5833, 0.5824, 0.5824, 0.5834, 0.5818, 0.5815, 0.5833, 0.5832,
      0.5848, 0.5853, 0.5841, 0.5851, 0.5850, 0.5850, 0.5856, 0.5857, 0.5847, 0.5766, 0.5606, None]
#: C.7 / C.8 g_code at r/D = 1.1, 1.3, ..., 5.3.
C7 = [0.540864, 0.149267, 0.140551, 0.195392, 0.256588, 0.183299, 0.165834, 0.181920, 0.199566, 0.190853, 0.172073,
      0.172922, 0.181047, 0.177326, 0.168625, 0.166190, 0.167453, 0.166276, 0.162159, 0.157418, 0.148973, 0.133386]
C8 = [0.580587, 0.139755, 0.136803, 0.209765, 0.272812, 0.187088, 0.163367, 0.190731, 0.211617, 0.196455, 0.173282,
      0.177219, 0.188284, 0.184894, 0.172203, 0.170800, 0.170603, 0.171321, 0.165971, 0.161886, 0.151402, 0.136503]
#: C.9 / C.10 selected rows (upper edge r/d, P).
C9 = [(1.000002, 0.19577), (1.000004, 0.34366), (1.000006, 0.45352), (1.000008, 0.58169), (1.000010, 0.64930),
      (1.000020, 0.83803), (1.000030, 0.91972), (1.000040, 0.94789), (1.000050, 0.97042), (1.000080, 0.98732),
      (1.000198, 1.0)]
C10 = [(1.00001, 0.06162), (1.00002, 0.11485), (1.00005, 0.26471), (1.00008, 0.42577), (1.00010, 0.50560),
       (1.00020, 0.78992), (1.00030, 0.87815), (1.00040, 0.93838), (1.00050, 0.97059), (1.00060, 0.98880),
       (1.00097, 1.0)]
ANNEAL = [(1.58, 120_000, 0.249), (0.158, 280_000, 0.504), (0.0158, 440_000, 0.608), (0.00316, 560_000, 0.617),
          (0.00211, 680_000, 0.618)]


# ----------------------------------------------------------------------------- formatting
def fmt(stat, digits=3):
    """'mean +- spread (n)' of a spread() dict, or a plain number."""
    if stat is None:
        return "n/a"
    if isinstance(stat, (int, float)):
        return f"{stat:.{digits}f}"
    if stat.get("mean") is None:
        return "n/a"
    text = f"{stat['mean']:.{digits}f}"
    if stat.get("spread") is not None:
        text += f" ± {stat['spread']:.{digits}f}"
    return text + f" (n={stat['n']})"


def gap(stat, digits=2):
    """A ratio close to 1 shown as 1 + x e-k."""
    if stat is None or stat.get("mean") is None:
        return "n/a"
    text = f"1 + {stat['mean'] - 1:.{digits}e}"
    if stat.get("spread") is not None:
        text += f" ± {stat['spread']:.1e}"
    return text + f" (n={stat['n']})"


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def load(results: Path):
    out = {}
    for name in STUDIES:
        path = results / f"{name}.json"
        out[name] = json.loads(path.read_text()) if path.is_file() else None
    return out


# ----------------------------------------------------------------------------- figures
def _figure(cols=1, size=(5.0, 3.6)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0] * cols, size[1]))
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, cols, k + 1) for k in range(cols)]


def _band(ax, x, stat, label, **kw):
    mean = np.asarray([np.nan if v is None else v for v in stat["mean"]], float)
    ax.plot(x, mean, label=label, **kw)
    if stat.get("spread") is not None:
        sp = np.asarray([np.nan if v is None else v for v in stat["spread"]], float)
        if np.isfinite(sp).any():
            ax.fill_between(x, mean - sp, mean + sp, alpha=0.25, color=ax.lines[-1].get_color())


def figures(data, fig_dir: Path) -> dict:
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = {}
    pour, shake = data["thesis_pour"], data["thesis_shake"]
    beds = []
    if pour:
        beds.append(("pour", pour["summary"], C1, C3, C5, C7))
    if shake:
        beds.append(("shake (10 cycles)", shake["variants"]["10_cycles"]["summary"], C2, C4, C6, C8))
    if beds:
        fig, axes = _figure(len(beds))
        for ax, (label, sm, cref, *_rest) in zip(axes, beds):
            k = np.arange(13)
            for tol, colour in (("1.01", "C0"), ("1.05", "C1"), ("1.1", "C2")):
                _band(ax, k, sm[f"coordination/{tol}/percent"], f"hsjax {tol} d", color=colour)
                ax.plot(np.arange(3, 11), cref[tol], "o--", color=colour, ms=4, label=f"thesis {tol} d")
            ax.set(xlabel="contacts", ylabel="% of central spheres", title=f"coordination, {label}")
            ax.legend(fontsize=7)
        made["coordination"] = _save(fig, fig_dir / "coordination.png")

        fig, axes = _figure(len(beds))
        for ax, (label, sm, _c, sref, *_r) in zip(axes, beds):
            radii = np.arange(19) / 6.0 + 1.0
            for col, colour in (("2d", "C0"), ("3d", "C1"), ("4d", "C2")):
                _band(ax, radii, sm[f"spherical_growth/thesis_{col}/packing_fraction"], f"hsjax {col}", color=colour)
                ax.plot(radii, sref[col], "o--", ms=3, color=colour, label=f"thesis {col}")
            _band(ax, radii, sm["spherical_growth/corrected/packing_fraction"], "hsjax corrected", color="k")
            ax.set(xlabel="sample radius / d", ylabel="packing fraction", title=f"spherical growth, {label}")
            ax.legend(fontsize=7)
        made["spherical_growth"] = _save(fig, fig_dir / "spherical_growth.png")

        fig, axes = _figure(len(beds))
        for ax, (label, sm, _c, _s, pref, _g) in zip(axes, beds):
            if "plane_growth/packing_fraction" in sm:
                pg = sm["plane_growth/packing_fraction"]
                _band(ax, pg["heights"], pg, "hsjax")
            h = np.arange(5, 30) / 10.0
            ax.plot(h, [np.nan if v is None else v for v in pref], "o--", ms=3, label="thesis")
            ax.set(xlabel="plane height [in]", ylabel="cumulative packing fraction", title=f"plane growth, {label}")
            ax.legend(fontsize=7)
        made["plane_growth"] = _save(fig, fig_dir / "plane_growth.png")

        fig, axes = _figure(len(beds))
        for ax, (label, sm, _c, _s, _p, gref) in zip(axes, beds):
            _band(ax, sm["g_code/r_over_d"], sm["g_code/g"], "hsjax")
            ax.plot(np.arange(1.1, 5.31, 0.2), gref, "o--", ms=3, label="thesis")
            ax.set(xlabel="r / d (bin midpoint)", ylabel="g_code", title=f"g_code (0.2 d bins), {label}")
            ax.legend(fontsize=7)
        made["g_code"] = _save(fig, fig_dir / "g_code.png")

    nn_sets = []
    if pour:
        nn_sets.append(("pour", pour["replicas"], C9))
    if shake and "12_cycles" in shake["variants"]:
        nn_sets.append(("shake (12 cycles)", shake["variants"]["12_cycles"]["replicas"], C10))
    if nn_sets:
        fig, axes = _figure(len(nn_sets))
        for ax, (label, reps, ref) in zip(axes, nn_sets):
            for k, rep in enumerate(reps):
                c = rep["nn_cdf"]
                ax.step(np.asarray(c["upper_edge"]) - 1, c["probability"], where="post", lw=0.8,
                        label="hsjax replicas" if k == 0 else None, color="C0")
            x, p = zip(*ref)
            ax.plot(np.asarray(x) - 1, p, "o--", color="C3", ms=4, label="thesis")
            ax.set(xscale="log", xlabel="r_nn / d - 1", ylabel="cumulative probability",
                   title=f"nearest neighbours, {label}")
            ax.legend(fontsize=7)
        made["nn_cdf"] = _save(fig, fig_dir / "nn_cdf.png")

    if shake:
        fig, (ax,) = _figure(1)
        for name, v in shake["variants"].items():
            phi = np.asarray([[np.nan if x is None else x for x in row] for row in v["bulk_packing_fraction_per_cycle"]])
            ax.errorbar(np.arange(len(phi)), np.nanmean(phi, axis=1),
                        yerr=np.nanstd(phi, axis=1, ddof=1) if phi.shape[1] > 1 else None, marker="o",
                        ms=3, capsize=2, label=f"{name.replace('_', ' ')} x {v['passes_per_cycle']} passes")
        ax.axhline(0.582, ls=":", color="k", label="thesis shaken (C.4) / V-B 0.582")
        ax.axhline(0.555, ls="--", color="grey", label="thesis poured (C.3) / O-L 0.555")
        ax.set(xlabel="shake cycle", ylabel="bulk packing fraction", title="shaking")
        ax.legend(fontsize=7)
        made["shake_cycles"] = _save(fig, fig_dir / "shake_cycles.png")

    anneal = data["thesis_anneal"]
    if anneal:
        fig, (ax,) = _figure(1)
        for b, box in enumerate(anneal["boxes"]):
            x = [s["passes"] for s in box["stages"]]
            for key, ls in (("annealed", "-"), ("not_annealed", "--")):
                m = [s[key]["mean"] for s in box["stages"]]
                e = [s[key]["spread"] or 0 for s in box["stages"]]
                ax.errorbar(x, m, yerr=e, ls=ls, marker="o", ms=3, capsize=2, color=f"C{b}",
                            label=f"{box['label']} {key.replace('_', ' ')}")
        scale = anneal["settings"]["scale"]
        ax.plot([p * scale for _, p, _ in ANNEAL], [v for *_, v in ANNEAL], "ks:", ms=4, label="thesis annealed")
        ax.plot([550_000 * scale], [0.565], "k^", label="thesis not annealed")
        ax.set(xlabel="passes", ylabel="whole-bed packing fraction", title=f"annealing (stage lengths x {scale:g})")
        ax.legend(fontsize=6)
        made["anneal"] = _save(fig, fig_dir / "anneal.png")

    sizes = data["thesis_sizes"]
    if sizes:
        fig, (ax,) = _figure(1)
        rows = sizes["systems"]
        n = [r["n"] for r in rows]
        for key, label, marker in (("plane_growth_mean", "hsjax plane growth (C.5 heights)", "o"),
                                   ("bed_packing_fraction", "hsjax whole bed", "s"),
                                   ("bulk_packing_fraction", "hsjax bulk (3 d / 2 d margins)", "D")):
            m = [r[key]["mean"] if r.get(key) and r[key]["mean"] is not None else np.nan for r in rows]
            e = [r[key]["spread"] or 0 if r.get(key) and r[key]["mean"] is not None else 0 for r in rows]
            ax.errorbar(n, m, yerr=e, marker=marker, ms=4, capsize=2, label=label)
        ax.errorbar(n, [r["thesis_phi"] for r in rows], yerr=[0.015 if r["n"] == 1000 else 0.01 for r in rows],
                    fmt="k^:", capsize=2, label="thesis")
        ax.set(xscale="log", xlabel="N", ylabel="packing fraction", title="system size")
        ax.legend(fontsize=7)
        made["sizes"] = _save(fig, fig_dir / "sizes.png")
    return made


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# ----------------------------------------------------------------------------- report text
def _bed_rows(sm, ref):
    """Rows (quantity, thesis, hsjax) for a poured or shaken bed."""
    return [
        ("φ spherical growth, thesis form, centres within 3 d (C.3/C.4 '3d' average)", ref["sg3"],
         fmt(sm.get("spherical_growth/thesis_3d/mean"))),
        ("φ spherical growth, thesis form, 2 d / 4 d columns", ref["sg24"],
         f"{fmt(sm.get('spherical_growth/thesis_2d/mean'))} / {fmt(sm.get('spherical_growth/thesis_4d/mean'))}"),
        ("φ spherical growth, corrected (sample spheres inside the bed)", "–",
         fmt(sm.get("spherical_growth/corrected/mean"))),
        ("φ plane growth, mean over the heights 0.5 … top (C.5/C.6)", ref["pg"], fmt(sm.get("plane_growth/mean"))),
        ("φ bulk (3 d above the floor to 2 d below the top, exact caps)", "–", fmt(sm.get("bulk_packing_fraction"))),
        ("φ Voronoi (sphere volume / cell volume, bulk cells)", "–", fmt(sm.get("voronoi/region_packing_fraction"))),
        ("coordination at 1.01 d", ref["z101"], fmt(sm.get("coordination/1.01/mean"), 2)),
        ("coordination at 1.05 d", ref["z105"], fmt(sm.get("coordination/1.05/mean"), 2)),
        ("coordination at 1.10 d", ref["z110"], fmt(sm.get("coordination/1.1/mean"), 2)),
        ("coordination at 1.05 d, rattlers (< 4 contacts) removed", "–",
         fmt(sm.get("coordination/1.05/mean_without_rattlers"), 2)),
        ("Voronoi face neighbours (exact, tolerance-free)", "– (proposed in Sec. 5)",
         fmt(sm.get("voronoi/mean_num_faces"), 2)),
        ("g_code, bin (1.0, 1.2] d", ref["g11"], fmt(_first(sm.get("g_code/g")), 4)),
        ("median NN distance D_mnn / d", ref["dmnn"], gap(sm.get("nearest_neighbours/median_over_d"))),
        ("unique NN distances (C.9/C.10 n)", ref["nuniq"], fmt(sm.get("nearest_neighbours/num_unique"), 0)),
        ("corrected density φ_bulk (D_mnn / d)^3", ref["corr"], fmt(sm.get("nearest_neighbours/corrected_bulk"), 4)),
        ("corrected density from spherical growth 3 d", ref["corr"],
         fmt(sm.get("nearest_neighbours/corrected_spherical_growth_3d"), 4)),
        ("local q6 (12 neighbours) / global Q6", "–",
         f"{fmt(sm.get('order/q6_local'))} / {fmt(sm.get('order/Q6_global'))}"),
        ("bed top [in]", ref["top"], fmt(sm.get("bed_top"))),
        ("float64 recheck: smallest gap r/d - 1; overlaps", "≥ 0; 0",
         f"{fmt(sm.get('checks/min_gap'), 7)}; {fmt(overlaps(sm), 0)}"),
    ]


def overlaps(summary):
    """The float64 overlap count of a thesis summary: overlapping pairs
    (:func:`hsjax.initial.check_configuration`), or in results stored before that, overlapping
    spheres (zero exactly when there is no overlapping pair)."""
    return summary.get("checks/overlapping_pairs", summary.get("checks/overlapping_spheres"))


def _first(stat):
    if not stat:
        return None
    return {"mean": stat["mean"][0], "spread": stat["spread"][0], "n": stat.get("n", "replicas")} if stat["mean"] else None


def _peaks(reps, key="g_code"):
    return "; ".join("/".join(f"{p:.1f}" for p in r[key]["peaks"]) for r in reps)


POUR_REF = {"sg3": "0.555 ± 0.015", "sg24": "0.563 / 0.532", "pg": "0.551 ± 0.01", "z101": "4.98", "z105": "5.97 (C.1 %: 5.955)",
                "z110": "6.90", "g11": "0.5409", "dmnn": "1 + 6.6e-6 (415k passes)", "nuniq": "710", "corr": "0.5338 (0.5335 × 1.0000198 = 0.53351)",
                "top": "≈ 2.9"}
SHAKE_REF = {"sg3": "0.582 ± 0.018", "sg24": "0.592 / 0.543", "pg": "0.581 ± 0.006", "z101": "5.29", "z105": "6.55 (C.2 %: 6.551; abstract 6.33)",
                 "z110": "7.55", "g11": "0.5806", "dmnn": "1 + 9.7e-5 (12 × 20k)", "nuniq": "714", "corr": "0.57923 (from 0.579)",
                 "top": "≈ 2.75"}


def _pour_shake(pour, shake, tag=""):
    """Report lines of the pour and shake sections."""
    L = []
    if pour:
        sm = pour["summary"]
        L += [f"## Pour{tag} (Tables C.1, C.3, C.5, C.7, C.9; Secs. 4.1-4.3, 4.5)", "",
              f"{pour['scene']['n']} spheres, d = {pour['scene']['diameter']:.4g} in, floor {pour['scene']['box'][0]:.4g} × "
              f"{pour['scene']['box'][1]:.4g} in, δ = {pour['scene']['max_move']:.4g} in, athermal, {pour['scene'].get('dtype', 'float32')}; "
              f"pour settings {pour['settings']}; passes run per replica {pour['passes']} (converged by the plateau "
              f"criterion: {pour['converged']}).", "",
              table(("quantity", "thesis", "hsjax"), _bed_rows(sm, POUR_REF)), "",
              f"g_code peaks (thesis Table 4.2 'current': 1.0 / 1.9 / 2.7 / 3.5 / 4.5; C.7's fifth maximum is at 4.3): "
              f"hsjax per replica {_peaks(pour['replicas'])} (bin midpoints; the first bin (1.0, 1.2] is reported as 1.1).", ""]
        split = [r["rdf"]["split_second_peak"] for r in pour["replicas"] if r.get("rdf", {}).get("split_second_peak")]
        if split:
            L += ["Normalised, edge-corrected g(r) (0.02 d bins) per replica, split second peak (literature: "
                  "sub-peaks at √3 = 1.73 d and 2.0 d): " + "; ".join(
                      f"{sp['sqrt3_position']:.2f} d (g {sp['sqrt3_height']:.2f}) and {sp['two_position']:.2f} d "
                      f"(g {sp['two_height']:.2f}), split: {sp['is_split']}" for sp in split) + ".", ""]
    if shake:
        v10 = shake["variants"]["10_cycles"]
        sm = v10["summary"]
        L += [f"## Shake{tag}: 10 cycles of d/6 (Tables C.2, C.4, C.6, C.8; Secs. 4.1-4.3)", "",
              f"From the poured beds ({shake['poured_from']}); {v10['cycles']} cycles × {v10['passes_per_cycle']} passes, "
              f"lift {v10['amplitude_over_d']:.4f} d.", "",
              table(("quantity", "thesis", "hsjax"), _bed_rows(sm, SHAKE_REF)), "",
              f"g_code peaks per replica: {_peaks(v10['replicas'])} (thesis Table 4.2: 1.0 / 1.9 / 2.7 / 3.5 / 4.5).", ""]
        if "12_cycles" in shake["variants"]:
            v12 = shake["variants"]["12_cycles"]
            s12 = v12["summary"]
            L += [f"### The 12-cycle variant{tag} (Sec. 4.5, C.10, Figs. 4.11b / 4.12b)", "",
                  f"{v12['cycles']} cycles × {v12['passes_per_cycle']} passes (amplitude not stated in the thesis; d/6 here).", "",
                  table(("quantity", "thesis", "hsjax"), [
                      ("coordination (tolerance not stated; 1.05 d here)", "6.46", fmt(s12["coordination/1.05/mean"], 2)),
                      ("median NN distance D_mnn / d", "1 + 9.69e-5", gap(s12["nearest_neighbours/median_over_d"])),
                      ("unique NN distances", "714", fmt(s12["nearest_neighbours/num_unique"], 0)),
                      ("φ bulk", "0.579 (uncorrected)", fmt(s12.get("bulk_packing_fraction"))),
                      ("corrected density φ_bulk (D_mnn / d)^3", "0.57923", fmt(s12.get("nearest_neighbours/corrected_bulk"), 4)),
                  ]), ""]
        if pour:
            L += ["Pour → shake change (thesis: +0.027 spherical growth, +0.030 plane growth, +0.58 contacts at 1.05 d): "
                  f"hsjax φ_bulk {fmt(pour['summary'].get('bulk_packing_fraction'))} → {fmt(sm.get('bulk_packing_fraction'))}, "
                  f"Z(1.05) {fmt(pour['summary']['coordination/1.05/mean'], 2)} → {fmt(sm['coordination/1.05/mean'], 2)}.", ""]
    return L


def report(data, made, fig_dir: Path, report_path: Path, results: Path, rebuilt: str, longers=(),
           long_dir: Path | None = None) -> str:
    rel = lambda p: Path(p).resolve().relative_to(report_path.parent.resolve()).as_posix()
    L = ["# hsjax against Park (1990): the thesis reproduced side by side", "",
         f"Rebuilt with `{rebuilt}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. "
         f"Results read from `{results.resolve().relative_to(REPO) if results.resolve().is_relative_to(REPO) else results}`.",
         "", "Every hsjax number is **mean ± spread (sample standard deviation over independent replicas, n = replicas)**. "
         "Thesis values are from Park (1990): its Appendix C tables and the text of Sec. 4 (docs/thesis.md). z is vertical (the thesis's y); "
         "lengths are in inches (d = 0.3 in for the 1000-sphere beds).", ""]
    L += ["## Machines, forms and wall times", ""]
    rows = []
    for name in STUDIES:
        d = data[name]
        if not d:
            rows.append((name, "not run", "", "", ""))
            continue
        m = d["machine"]
        load = m.get("load_average")
        wall = f"{d['wall_time_s']['total']:.0f}" + (" (analysis only)" if d["form"].startswith("stored") else "")
        rows.append((name, d["form"], wall,
                     f"{m['backend']} ({m['cpus']} CPUs, {m['host']}); load avg at end "
                     f"{', '.join(f'{x:.1f}' for x in load) if load else 'n/a'}", f"`{d['command']}`"))
    for longer in longers:
        for name in ("thesis_pour", "thesis_shake"):
            d = longer["data"].get(name)
            if d:
                m = d["machine"]
                wall = f"{d['wall_time_s']['total']:.0f}" + (" (analysis only)" if d["form"].startswith("stored") else "")
                rows.append((f"{name} ({longer['label']})", d["form"], wall,
                             f"{m['backend']} ({m['cpus']} CPUs, {m['host']}); load avg at end "
                             f"{', '.join(f'{x:.1f}' for x in m['load_average'] or [])}", f"`{d['command']}`"))
    L += [table(("study", "form", "wall time [s]", "machine", "command"), rows), "",
          "The wall time includes insertion, the one-time jit compilation (~10-60 s per program on a loaded CPU) "
          "and the analysis; the phase split is in each JSON's `wall_time_s`. The development machine has 2 CPU "
          "cores shared with other jobs, so times are indicative only.", ""]
    forms = [data[n]["form"] for n in STUDIES if data[n]]
    if "reduced" in forms:
        L += ["> **Reduced forms.** The reduced runs are one to two orders of magnitude shorter than the thesis's "
              "(thousands of passes instead of 1e5-4e5) so that they finish in minutes on 2 cores. At T* = 0 a "
              "Metropolis bed keeps compacting slowly for a very long time (no move may raise the energy, so "
              "rearrangements are rare), so reduced beds are looser than the thesis's, their contacts are less "
              "closed (larger NN gaps, lower coordination at the tight 1.01 d tolerance), and the comparison below "
              "is about the method, not a converged number. The full forms (`--replicas R` without `--reduced`) use "
              "the thesis's pass counts; they have not been run yet. The full pour (3 replicas x 415,000 passes x 1000 "
              "spheres = 1.2e9 trial moves) takes about 15 minutes at the idle 1.7e6 trial moves / s of a 3-member "
              "ensemble on this 2-core CPU, the 10 x 40,000-pass shake about as long again; the runs behind this "
              "report were made while the machine was shared by several jobs (load average 8-25), at 2e3-6e4 trial "
              "moves / s.", ""]
    L += ["## Literature values", "", table(("reference", "value"), LITERATURE), ""]

    pour, shake = data["thesis_pour"], data["thesis_shake"]
    L += _pour_shake(pour, shake)
    for key in ("coordination", "spherical_growth", "plane_growth", "g_code", "nn_cdf", "shake_cycles"):
        if key in made:
            L += [f"![{key}]({rel(made[key])})", ""]

    for longer in longers:
        if not (longer["data"].get("thesis_pour") or longer["data"].get("thesis_shake")):
            continue
        L += [f"## Further runs (results in `{longer['label']}`)", "", longer["note"], ""]
        L += _pour_shake(longer["data"].get("thesis_pour"), longer["data"].get("thesis_shake"), tag=" (further run)")
        for key in ("coordination", "spherical_growth", "plane_growth", "g_code", "nn_cdf", "shake_cycles"):
            if key in longer["made"]:
                L += [f"![{key} (further run)]({rel(longer['made'][key])})", ""]

    anneal = data["thesis_anneal"]
    if anneal:
        scale = anneal["settings"]["scale"]
        L += ["## Annealing (Sec. 4.6, Table '4.3')", "",
              f"64 spheres of d = 0.75 in, floor 3 × 3 in (L = 4 d), stage lengths × {scale:g} "
              f"(total {anneal['boxes'][0]['passes']} passes), {anneal['settings']['replicas']} replicas per group; "
              "packing density (the thesis does not say how it measured it) = whole-bed fraction (solid below the measured "
              "bed top / floor area × top, which counts the floor layer and the rough free surface) and core fraction "
              "(exact caps between 1 d above the floor and 1 d below the top; the 3 d / 2 d bulk margins do not fit a "
              "3.7 d bed). Control: 81 spheres in a 4.5 d box (same bed height, no commensurate "
              "square layer).", ""]
        for box in anneal["boxes"]:
            rows = []
            for st in box["stages"]:
                ref = next((f"{v:.3f} (T* {t:g}, {p:,} passes)" for t, p, v in ANNEAL
                            if abs(p * scale - st["passes"]) < 1), "")
                if st["passes"] == box["comparison_passes"]:
                    ref = (ref + "; " if ref else "") + "not annealed 0.565 at 550k"
                rows.append((st["passes"], f"{st['temperature']:g}", ref, fmt(st["annealed"]), fmt(st["not_annealed"]),
                             fmt(st.get("core_annealed")), fmt(st.get("core_not_annealed"))))
            L += [f"**{box['label']}** (N = {box['n']}, L = {box['floor_over_d']:.2f} d)", "",
                  table(("passes", "T* (annealed)", "thesis", "hsjax annealed, whole bed", "hsjax not annealed, whole bed",
                         "annealed, core (1 d margins)", "not annealed, core"), rows), ""]
            fa, fn = box["final"]["annealed"]["summary"], box["final"]["not_annealed"]["summary"]
            L += [table(("final state", "annealed", "not annealed"), [
                ("local q6 (12 neighbours)", fmt(fa["order/q6_local"]), fmt(fn["order/q6_local"])),
                ("global Q6", fmt(fa["order/Q6_global"]), fmt(fn["order/Q6_global"])),
                ("coordination at 1.05 d", fmt(fa["coordination/1.05/mean"], 2), fmt(fn["coordination/1.05/mean"], 2)),
                ("Voronoi φ (cells inside the bed)", fmt(fa.get("voronoi/region_packing_fraction")),
                 fmt(fn.get("voronoi/region_packing_fraction"))),
                ("float64 overlaps", fmt(overlaps(fa), 0), fmt(overlaps(fn), 0)),
            ]), ""]
        lines = []
        for box in anneal["boxes"]:
            last = box["stages"][-1]
            fa, fn = box["final"]["annealed"]["summary"], box["final"]["not_annealed"]["summary"]
            if last.get("core_annealed") and last["core_annealed"]["mean"] is not None:
                lines.append(f"{box['label']}: core φ annealed − not annealed = "
                             f"{last['core_annealed']['mean'] - last['core_not_annealed']['mean']:+.3f}, whole bed "
                             f"{last['annealed']['mean'] - last['not_annealed']['mean']:+.3f}; global Q6 "
                             f"{fa['order/Q6_global']['mean']:.3f} vs {fn['order/Q6_global']['mean']:.3f}, local q6 "
                             f"{fa['order/q6_local']['mean']:.3f} vs {fn['order/q6_local']['mean']:.3f}.")
        if lines:
            L += ["Summary of the final states: " + " ".join(lines), ""]
        ordered = [box["label"] for box in anneal["boxes"]
                   if box["final"]["annealed"]["summary"]["order/Q6_global"]["mean"]
                   > max(0.15, 2 * box["final"]["not_annealed"]["summary"]["order/Q6_global"]["mean"])]
        if ordered:
            L += [f"**Verdict in these runs:** the annealed beds of {', '.join(ordered)} carry a global Q6 more than twice "
                  "that of the quenched beds and above 0.15, i.e. the annealing gain comes with partial crystallisation "
                  "(hard spheres equilibrated under gravity at low T* crystallise from the floor up); where the gain and "
                  "Q6 are larger in the 4 d box than in the 4.5 d control, the commensurate box adds to it. This is not "
                  "a denser *random* packing.", ""]
        L += ["Reading q6 (12 nearest neighbours): the poured 1000-sphere bed above has a local q6 of ~0.35 and a global "
              "Q6 of ~0.03; fcc / hcp crystals have 0.575 / 0.485 (perfect lattices, 12 neighbours). At N = 64 the global Q6 of a random "
              "bed is larger (a sum over few bonds, ~1/sqrt(bonds)). A gain of φ that came with a clear rise of q6 (and of "
              "Q6) in the 4 d box but not in the 4.5 d control would be ordering favoured by the commensurate box; a gain "
              "with Q6 staying at the quenched beds' level would be denser random packing.", ""]
        if "anneal" in made:
            L += [f"![anneal]({rel(made['anneal'])})", ""]

    sizes = data["thesis_sizes"]
    if sizes:
        rows = []
        for r in sizes["systems"]:
            rows.append((r["n"], r["diameter"], f"{r['floor_over_d']:.2f}",
                         f"{r['thesis_phi']}" + (" ± 0.015" if r["n"] == 1000 else " ± 0.01"),
                         fmt(r.get("plane_growth_mean")), fmt(r["bed_packing_fraction"]), fmt(r.get("bulk_packing_fraction")),
                         fmt(r["coordination_1_05"], 2),
                         f"{r['thesis_mean_height']:.3f}" if r["thesis_mean_height"] else "–", fmt(r["mean_height"]),
                         f"{min(r['passes'])}-{max(r['passes'])}"))
        L += ["## System size (Sec. 4.4, Fig. 4.10)", "",
              "One call (`studies.size_scan`, "
              + ("one unpadded ensemble per size, the sizes side by side in threads"
                 if sizes["settings"].get("layout") == "grouped" else "padded to 1000 slots")
              + f"), settings {sizes['settings']}.", "",
              table(("N", "d [in]", "L/d", "thesis φ", "hsjax φ plane growth", "hsjax φ whole bed", "hsjax φ bulk",
                     "Z(1.05)", "thesis Z̄ [in]", "hsjax Z̄ [in]", "passes"), rows), "",
              "Z̄ is the mean centre height (the thesis's 'normalised configuration energy' table gives g·Z̄; its implied "
              "Z̄ is listed). The bulk region (3 d / 2 d margins) does not fit the beds of the largest spheres (n/a).", ""]
        if "sizes" in made:
            L += [f"![sizes]({rel(made['sizes'])})", ""]

    if long_dir is not None:
        import thesis_long

        prefix = Path(os.path.relpath(long_dir.resolve(), report_path.parent.resolve())).as_posix() + "/"
        L += thesis_long.markdown(json.loads((long_dir / "thesis_long.json").read_text()), prefix).splitlines() + [""]

    L += ["## Why the numbers differ", "",
          "- **Unconverged runs, on both sides.** The thesis's own convergence test (running-mean ratio) dilutes as "
          "1/k² and does not certify a plateau (docs/thesis.md, 'Convergence'); its runs ended at pass caps of 1e5-4e5. hsjax's plateau "
          "criterion and pass caps are recorded per replica. A T* = 0 Metropolis bed compacts logarithmically slowly, "
          "so any finite run is a lower bound of its plateau; the reduced forms are far shorter still.",
          "- **The thesis's analysis wrapped vertically.** Its analysis programs (B.2-B.6) used a y (vertical) periodic "
          "image that the physical bed does not have (docs/thesis.md), and its spherical-growth samples were not "
          "clipped to the bed, so they lose volume to the space below the floor and above the free surface (hence its "
          "values falling with radius and with the 2 d / 3 d / 4 d column). hsjax's 'thesis form' reproduces the "
          "unclipped samples but never wraps through the floor; its 'corrected' form uses only samples inside the bed.",
          "- **Different central regions.** The thesis's coordination 'central 563 spheres' vs its listing's bounds "
          "(~110 spheres) are inconsistent (Sec. 4.1 vs App. B.2); hsjax uses the bulk region 3 d above the floor to 2 d "
          "below the top and reports the region with each number.",
          "- **Coordination depends on the tolerance**, and near-contacts of a random packing are dense (g(r) diverges "
          "at contact), so Z(1.01 d), Z(1.05 d), Z(1.10 d) differ by ~1 contact each. The Voronoi face count the thesis "
          "proposed as the 'exact coordination number' (Sec. 5) is tolerance-free but is a different quantity: "
          "geometric neighbours (~14 per sphere in a random packing), not contacts (~6).",
          "- **A shake cycle needs many passes to resettle.** The lift is a rigid translation, so it keeps every contact: "
          "the lifted bed can only come down from the floor up, one rarely accepted move at a time (in a settled bed "
          "about 3e-4 of the trial moves are accepted; experiments/results/bench_sampler.csv). With too few passes per "
          "cycle the upper layers still hang when the next lift comes, and the bed *dilates* cycle after cycle instead "
          "of compacting (see the per-cycle φ figure and the shake tables: hundreds of passes per cycle lower φ). The "
          "thesis's 40,000 passes per cycle (20,000 in Sec. 4.5) are needed for its +0.03; shorter forms test the "
          "protocol, not its result.",
          "- **Tight-tolerance coordination measures how closed the contacts are, and the thesis's contacts are closed "
          "far beyond what its algorithm gives in its run length.** Z(1.01 d) counts partners within 1 % of contact. In "
          "the thesis-length runs (section above) the median nearest-neighbour gap of the thesis pour falls as a power "
          "law, gap ∝ passes^-0.35 (5e2 to 4.15e5 passes), to 5.3e-4 d at 4.15e5 passes, 80 times the thesis's 6.6e-6 "
          "d; at that rate 6.6e-6 d would take 1e11-3e11 passes. float64 gives the same gaps as float32 (5.3e-4 d; float32's "
          "contact margin, 1.9e-6 d, only sets the smallest gap), and the thesis's fixed-last visiting order gives the "
          "same as a fresh permutation. So neither length, float32 nor the visiting order explains the difference. The "
          "thesis's C.9 has all 710 unique nearest-neighbour distances within 2e-4 d of contact and 65 % within 1e-5 d; "
          "hsjax's beds have 723 unique distances (so the de-duplication matches) but only 18 % within 2e-4 d and 1 % "
          "within 1e-5 d. Not tested: the VAX RAN generator of the moves and the chain of restarts its 60,009-pass arrays "
          "forced. Z(1.10 d) and Z(1.05 d), insensitive to the last 1e-3 d, exceed the thesis's (7.29 / 6.31 against "
          "6.90 / 5.97) while Z(1.01 d) stays below it (4.64 against 4.98).",
          "- **Corrected density.** The thesis's correction φ (D_mnn / d)³ is arithmetically inconsistent (0.5335 × 1.0000198 "
          "= 0.53351, printed 0.5338; Sec. 4.5). It is a tiny correction (the cube of a ratio within 1e-4 of 1) and "
          "is reported here only for completeness.",
          "- **NN distances and float32.** The thesis's C.9 bins are 2e-6 d. The default hsjax sampler is float32, whose "
          "coordinate spacing (~1e-7 in at 1-3 in, ~1e-6 d) is comparable; `--float64` runs the sampler in double "
          "precision. The float64 recheck of every final bed (smallest gap, overlapping pairs) is in the tables.",
          "- **Shake coordination.** The thesis quotes 6.33 (abstract), 6.55 (Sec. 4.1, C.2) and 6.46 (Sec. 4.5) for the "
          "shaken bed; the pour's 5.97 vs 5.91. They come from different runs and (for 6.46) an unstated tolerance.",
          "- **Annealing box.** L = 4 d exactly: a 4 × 4 square layer fits the periodic cell, so the thesis's 0.617-0.618 "
          "may be commensurate ordering; see the q6 / control-box table. For a bed only 3.7 d deep the measure matters "
          "by ~0.1 (compare the whole-bed and core columns), and the thesis does not state its measure. With 8 replicas "
          "of the full schedule, the readings near 0.618 are the Voronoi fraction of the core cells (0.619) and the "
          "core with 0.5 d margins (0.614), both over spheres whose q6 is above the crystallinity threshold, and the "
          "clipped spherical growth (0.623); the whole bed gives 0.542 and plane growth 0.590; the 4.5 d control box "
          "gives the same picture (section above). Its non-annealed 0.565 (550k passes) also "
          "disagrees with its own 0.553 ± 0.01 for the same 64-sphere system (Sec. 4.4). Scott's value is quoted there "
          "as 0.606 (Matheson's); Scott's are 0.601 / 0.637. '5.2 per cent' is the absolute difference.",
          "- **System sizes.** The thesis's 'φ reported' for Sec. 4.4 has no stated method; beds of 64 spheres of d = 0.75 "
          "are only ~3.7 d deep, so floor layering and the free surface dominate any whole-bed number. Sec. 4.4 says "
          "44,000 passes, Sec. 5 says 400,000. At 400,000 passes (8 replicas, plateau disabled) the plane-growth gap to "
          "the thesis closes by 30-61 % at every size: N = 125, 216 and 1000 come within the thesis's ±0.01 (0.531 / 0.535 "
          "/ 0.550 against 0.535 / 0.545 / 0.555) and the 64-sphere bed's mean height reaches the thesis's (1.484 ± 0.023 "
          "against 1.490 in), while N = 64 and 343 stay 0.024-0.027 low.", ""]

    past = sorted((HERE / "results" / "past_thesis").glob("*.md"))
    if past:
        L += ["## Past the thesis", ""]
        for p in past:
            L += [p.read_text().rstrip(), ""]
    text = "\n".join(L)
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", action="store_true", help="rerun the four studies first")
    p.add_argument("--reduced", action="store_true", help="with --run: the quick forms")
    p.add_argument("--replicas", type=int, default=None, help="with --run: replicas of every study")
    p.add_argument("--seed", type=int, default=0, help="with --run: seed of every study")
    p.add_argument("--results", type=Path, default=HERE / "results" / "thesis", help="JSON results directory")
    p.add_argument("--report", type=Path, default=HERE / "REPORT.md", help="report path")
    p.add_argument("--figures", type=Path, default=None, help="figure directory (default <report dir>/report_figures)")
    p.add_argument("--longer", type=Path, action="append", default=None,
                   help="a further results directory (other pour / shake runs) reported in its own section; "
                        "may be repeated")
    p.add_argument("--long", type=Path, default=None,
                   help="the thesis-length runs' folder (thesis_long.py's thesis_long.json) reported in its own section")
    p.add_argument("--longer-note", type=str, action="append", default=None,
                   help="a sentence describing each --longer directory, in the same order")
    args = p.parse_args(argv)
    fig_dir = args.figures or args.report.parent / "report_figures"
    if args.run:
        extra = (["--reduced"] if args.reduced else []) + \
                (["--replicas", str(args.replicas)] if args.replicas else []) + ["--seed", str(args.seed)]
        for name in STUDIES:
            cmd = [sys.executable, str(HERE / f"{name}.py"), "--out", str(args.results)] + extra
            print("running", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
    data = load(args.results)
    if not any(data.values()):
        raise SystemExit(f"--results: no study results (thesis_*.json) in {args.results}; run with --run")
    made = figures(data, fig_dir)
    rebuilt = "python3 experiments/make_report.py" + (" --run" if args.run else "") + \
              (" --reduced" if args.reduced and args.run else "")
    if args.results.resolve() != (HERE / "results" / "thesis").resolve():
        results = args.results.resolve()
        rebuilt += " --results " + (str(results.relative_to(REPO)) if results.is_relative_to(REPO) else str(results))
    longers = []
    notes = list(args.longer_note or [])
    for i, path in enumerate(args.longer or []):
        ldata = load(path)
        lmade = figures({**{k: None for k in STUDIES}, "thesis_pour": ldata["thesis_pour"],
                         "thesis_shake": ldata["thesis_shake"]}, fig_dir / ("longer" if i == 0 else f"longer{i + 1}"))
        label = str(path.resolve().relative_to(REPO)) if path.resolve().is_relative_to(REPO) else str(path)
        longers.append({"data": ldata, "made": lmade, "label": label, "note": notes[i] if i < len(notes) else ""})
        rebuilt += f" --longer {label}" + (" --longer-note '...'" if i < len(notes) else "")
    if args.long is not None:
        if not (args.long / "thesis_long.json").is_file():
            raise SystemExit(f"--long: no thesis_long.json in {args.long}; run experiments/thesis_long.py first")
        label = args.long.resolve()
        rebuilt += " --long " + (str(label.relative_to(REPO)) if label.is_relative_to(REPO) else str(label))
    report(data, made, fig_dir, args.report, args.results, rebuilt, longers, long_dir=args.long)
    print(f"wrote {args.report} and {len(made)} figures in {fig_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
