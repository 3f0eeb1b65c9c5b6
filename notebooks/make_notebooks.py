"""Write the example notebooks of ``notebooks/`` (outputs cleared) with nbformat.

The ``.ipynb`` files are the deliverable; this script is how they are kept tidy: edit the cell
sources here and run ``python3 notebooks/make_notebooks.py``. Every notebook's first code cell is
tagged ``parameters`` (papermill's convention) and holds a ``QUICK`` flag: ``QUICK = True`` is a
small, compile-dominated version that runs in well under a minute on a laptop (it is what
``tests/test_notebooks.py`` executes); ``QUICK = False`` is a real study of a few minutes.
Every notebook ends with one ``HSJAX_RESULT {json}`` line of its key results, which the test reads.
"""

from __future__ import annotations

import os
import textwrap

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = os.path.dirname(os.path.abspath(__file__))


def md(text: str):
    return new_markdown_cell(textwrap.dedent(text).strip("\n"))


def code(text: str, tags=None):
    cell = new_code_cell(textwrap.dedent(text).strip("\n"))
    if tags:
        cell.metadata["tags"] = list(tags)
    return cell


def params(text: str):
    return code(text, tags=["parameters"])


# Shared by the three notebooks: the plotting set-up and the result line.
def setup(*modules: str) -> str:
    """The first lines of every notebook's import cell (plus the standard ``modules``)."""
    stdlib = "\n".join(f"import {m}" for m in sorted({"json", "time", *modules}))
    return stdlib + """

import hsjax
import matplotlib.pyplot as plt
import numpy as np

hsjax.use_cores()  # one JAX CPU device per core, before any JAX work: ensembles split over them
t_start = time.perf_counter()
plt.rcParams.update({"figure.dpi": 90, "axes.grid": True, "grid.alpha": 0.3})
"""


# ----------------------------------------------------------------------------------------------
# 01: pour and analyse
# ----------------------------------------------------------------------------------------------
NB1 = [
    md("""
    # Pour one packing and analyse it like the thesis

    This notebook pours one random packing of hard spheres under gravity with **hsjax** and
    analyses it the way Park (1990, *Simulation of Random Packing of Hard Spheres using Monte
    Carlo Method*, NJIT) did, so that each number can be set beside the thesis's
    (Park 1990, Sec. 4 and Appendix C; docs/thesis.md).

    **The model.** N equal hard spheres of diameter d = 0.3 in sit on a 3 x 3 in floor, periodic
    in x and y, with a hard floor at z = 0 and a free top. They start at random, non-overlapping
    positions below z = 5 in. A Metropolis pass tries to move every sphere once by a uniform
    displacement in a cube of half-side delta = d/6. A trial is accepted if the sphere overlaps
    nothing and its potential energy m g z does not rise. This is the thesis's beta = 1e30: an
    athermal, purely downhill Monte Carlo "pour", which has no dynamics and no friction. The bed
    settles into a loose random packing.

    **Axes.** z is vertical in hsjax. The thesis's vertical axis is y, so the thesis's "y" and
    "yhigh" are z here.

    **What is measured** (all from `hsjax.analysis`):
    * the bulk packing fraction, away from the floor and the free surface;
    * the thesis's "plane growth" profile: the cumulative packing fraction of the layer
      [0, z_high] (Table C.5), next to the local profile phi(z);
    * coordination numbers at separations of 1.01, 1.05 and 1.10 d (Table C.1);
    * g(r), normalised and in the thesis's own un-normalised form (Table C.7);
    * nearest-neighbour distances: the median D_mnn/d, the thesis's de-duplicated count, the
      cumulative distribution (Sec. 4.5, Table C.9) and the "corrected" density;
    * the Steinhardt bond order q6. The thesis has no q6; it measures how close the packing
      is to a crystal.

    **Run time.** `QUICK = True` pours a quarter of the thesis scene: a 1.5 x 1.5 in floor with
    N = 250 spheres, the same bed height and d. The pour is short, so the run is dominated by
    the one-off JAX compilation (under a minute). `QUICK = False` pours the full thesis scene
    (N = 1000), a few minutes on a laptop CPU.
    """),
    params("""
    QUICK = True          # True: a quarter scene and a short pour (tests, a first look); False: the thesis scene
    SEED = 1              # seeds the initial insertion and every Monte Carlo draw
    QUICK_FLOOR = 1.5     # floor side [in] of the quick scene; N is scaled to keep the thesis's bed height
    QUICK_MAX_SWEEPS = 3_000
    FULL_MAX_SWEEPS = 100_000   # the thesis ran "more than a hundred thousand passes"
    """),
    code(setup() + """
from hsjax import analysis, initial, protocols, run
from hsjax.scene import thesis_scene

FLOOR = QUICK_FLOOR if QUICK else 3.0
N = round(1000 * (FLOOR / 3.0) ** 2)   # 1000 spheres on the thesis's 3 x 3 in floor
MAX_SWEEPS = QUICK_MAX_SWEEPS if QUICK else FULL_MAX_SWEEPS
scene = thesis_scene(n=N, box=(FLOOR, FLOOR, 5.0))
d = float(scene.diameters[0])
print(f"N = {scene.num_spheres}, box = {tuple(round(float(v), 4) for v in scene.box)} in, d = {d:.4g} in, "
      f"delta = {float(scene.max_move):.4f} in = d/{d / float(scene.max_move):.0f}, T* = {float(scene.temperature)}")
    """),
    md("""
    ## Pour

    `protocols.pour` runs jitted chunks of passes until the bed has settled. The default
    "plateau" criterion averages the potential energy over windows of 500 passes. A member
    has settled when that average falls by less than 2e-4 d per sphere from one window to
    the next. The thesis's own running-mean criterion is available as `criterion="thesis"`,
    but it does not certify a plateau (docs/thesis.md, 'Convergence'). The pass cap `MAX_SWEEPS` ends a pour
    that has not settled. The thesis ran "more than a hundred thousand passes" for its tables,
    so a quick pour is a young bed: it is still compacting slowly.
    """),
    code("""
start = initial.random_insertion(scene, SEED)           # (N, 3), non-overlapping, below z = 5 in
ensemble = run.make_ensemble(scene, start[None], seed=SEED)
poured = protocols.pour(ensemble, max_sweeps=MAX_SWEEPS, window=500, tolerance=2e-4)
wall = poured.run.wall_time
print(f"{int(poured.passes[0])} passes, converged by the criterion: {bool(poured.converged[0])}, "
      f"{wall:.1f} s (including compilation), {poured.run.trial_moves / wall:.3g} trial moves/s")

positions = np.asarray(poured.run.ensemble.state.positions, np.float64)[0]   # (N, 3) [in]
diameters = np.asarray(scene.diameters, np.float64)                          # (N,) [in]
box = np.asarray(scene.box, np.float64)
check = initial.check_configuration(scene, positions)
print(f"overlapping pairs: {check['overlaps']}, spheres outside the walls: {check['outside']}, "
      f"smallest gap r/d - 1 = {check['min_gap']:.2e}")
    """),
    md("""
    ## Look at it

    On the left, a 3D view: one marker per sphere, coloured by height. The marker area is
    proportional to d^2 and scaled so that a marker is about one diameter across at this
    view; the scaling is approximate, because matplotlib's 3D markers are drawn in screen
    units. On the right, a side view of a slab one diameter thick (|y - Ly/2| < d/2). There
    the circles are true to scale, drawn in data units. Ordered layers against the flat
    floor, the "wall effect", are visible at the bottom of the side view.

    Below them, the energy trace. U / (m g d N) is the mean centre height in diameters, so
    its fall is the bed's settling. The acceptance rate falls as the spheres lock into cages.
    """),
    code("""
from matplotlib.collections import EllipseCollection


def draw_spheres_3d(ax, pos, diam, box):
    top = pos[:, 2].max() + 0.5 * diam.max()
    ax.set_box_aspect((box[0], box[1], top))
    ax.set(xlim=(0, box[0]), ylim=(0, box[1]), zlim=(0, top), xlabel="x [in]", ylabel="y [in]", zlabel="z [in]")
    # points per data unit, roughly, at the default view: the axes' width spans about the box diagonal
    fig = ax.figure
    width_pt = ax.get_position().width * fig.get_figwidth() * 72
    per_unit = 0.7 * width_pt / np.hypot(box[0], box[1])
    return ax.scatter(pos[:, 0], pos[:, 1], pos[:, 2], s=(diam * per_unit) ** 2, c=pos[:, 2],
                      cmap="viridis", edgecolors="k", linewidths=0.2, depthshade=True)


def draw_side_slab(ax, pos, diam, box, thickness):
    keep = np.abs(pos[:, 1] - 0.5 * box[1]) < 0.5 * thickness
    circles = EllipseCollection(diam[keep], diam[keep], np.zeros(keep.sum()), units="xy",
                                offsets=pos[keep][:, [0, 2]], offset_transform=ax.transData,
                                cmap="viridis", edgecolors="k", linewidths=0.3)
    circles.set_array(pos[keep, 2])
    ax.add_collection(circles)
    ax.set(xlim=(0, box[0]), ylim=(0, pos[:, 2].max() + diam.max()), aspect="equal",
           xlabel="x [in]", ylabel="z [in]", title=f"side view, slab |y - Ly/2| < {thickness / 2:.2f} in")
    return circles


fig = plt.figure(figsize=(11, 5))
ax3 = fig.add_subplot(1, 2, 1, projection="3d")
points = draw_spheres_3d(ax3, positions, diameters, box)
fig.colorbar(points, ax=ax3, shrink=0.6, label="z [in]")
ax3.set_title(f"{N} spheres after {int(poured.passes[0])} passes")
draw_side_slab(fig.add_subplot(1, 2, 2), positions, diameters, box, thickness=d)
fig.tight_layout()

infos = poured.run.infos                       # per-pass arrays (S, B)
sweeps = np.arange(1, infos["potential_energy"].shape[0] + 1)
fig, (ax_e, ax_a) = plt.subplots(1, 2, figsize=(11, 3.5))
ax_e.plot(sweeps, infos["potential_energy"][:, 0] / N)
ax_e.set(xscale="log", xlabel="pass", ylabel="U / (m g d N) = mean height / d", title="energy trace")
ax_a.plot(sweeps, infos["accepted"][:, 0] / np.maximum(infos["attempted"][:, 0], 1))
ax_a.set(xscale="log", xlabel="pass", ylabel="accepted / attempted", title="acceptance")
fig.tight_layout()
    """),
    md("""
    ## Packing fraction

    **Bulk.** The packing fraction of the horizontal region from 3 d above the floor to 2 d
    below the measured bed top. Sphere volumes are cut exactly at the region's faces.

    **Plane growth (thesis Table C.5).** The cumulative fraction of the layer [0, z_high]
    for z_high = 0.5 ... 2.9 in. The thesis's headline 0.551 +- 0.01 is the mean +- std over
    those rows. The rows include the floor layer, which is less dense, and the rows near the
    top. The local profile phi(z) in 0.05 d slabs shows the floor layering behind this.

    **Spherical growth (thesis Table C.3).** The thesis's headline 0.555 +- 0.015 is the
    mean +- std over 19 sample radii (d ... 4 d) of the solid fraction inside spheres centred
    on the sphere centres within 3 d of the bed's centre. `mode="thesis"` reproduces the
    method, including its flaw: sample spheres are not clipped to the bed, so they lose
    volume below the floor and above the top. `mode="corrected"` uses only sample spheres
    that lie inside the bed.
    """),
    code("""
bulk = analysis.bulk_packing_fraction(positions, diameters, box)
print(f"bulk packing fraction {bulk.packing_fraction:.4f} in z = [{bulk.z_lo:.3f}, {bulk.z_hi:.3f}] in "
      f"(bed top {bulk.bed_top:.3f} in)")

# Thesis Table C.5 (pour): cumulative fraction of [0, z_high], z_high = 2.9, 2.8, ..., 0.5 in
C5_HEIGHTS = np.round(np.arange(2.9, 0.45, -0.1), 1)
C5_POUR = np.array([0.5401, 0.5534, 0.5601, 0.5615, 0.5611, 0.5599, 0.5595, 0.5586, 0.5571, 0.5562, 0.5554,
                    0.5557, 0.5552, 0.5531, 0.5535, 0.5536, 0.5520, 0.5509, 0.5492, 0.5464, 0.5417, 0.5386,
                    0.5358, 0.5290, 0.5252])
plane = analysis.cumulative_packing_fraction(positions, diameters, box, C5_HEIGHTS)
profile = analysis.packing_fraction_profile(positions, diameters, box, bin_width=0.05)
print(f"plane growth, mean +- std over the {len(C5_HEIGHTS)} rows: {plane.mean():.4f} +- {plane.std(ddof=1):.4f} "
      f"(thesis 0.551 +- 0.01)")
spherical = {mode: analysis.spherical_growth_packing_fraction(positions, diameters, box, mode=mode, centre_half_width=3.0)
             for mode in ("thesis", "corrected")}
for mode, sg in spherical.items():
    print(f"spherical growth ({mode}), mean +- std over {len(sg.radii)} radii: {sg.mean:.4f} +- {sg.std:.4f}"
          + ("  (thesis C.3, 3 d column: 0.555 +- 0.015)" if mode == "thesis" else ""))

fig, ax = plt.subplots(figsize=(7, 4))
ax.plot(profile.centres, profile.packing_fraction, color="0.7", lw=1, label="local phi(z), 0.05 d slabs")
ax.plot(C5_HEIGHTS, plane, "o-", label="hsjax: cumulative phi of [0, z]")
ax.plot(C5_HEIGHTS, C5_POUR, "s--", label="thesis C.5 (pour)")
ax.axhline(bulk.packing_fraction, color="C2", ls=":", label=f"bulk {bulk.packing_fraction:.3f}")
ax.set(xlabel="z [in]", ylabel="packing fraction", ylim=(0.3, 0.75), title="plane growth")
ax.legend(fontsize=8)
fig.tight_layout()
    """),
    md("""
    ## Coordination, g(r), nearest neighbours, q6

    **Coordination.** The number of neighbours whose centre lies within 1.01, 1.05 or 1.10 d,
    counted for the spheres of the bulk region; the thesis's comparison basis is 1.05 d.
    A pour compacted for longer has more contacts, so the quick bed should fall somewhat
    below the thesis's values.

    **g(r).** `radial_distribution` is normalised by the region's number density, with an
    edge correction for the floor and the top. `thesis_radial_distribution` reproduces the
    thesis's un-normalised g_code = N(r) / (4 pi (r/d)^2) in bins of 0.2 d; its row "1.1"
    holds the first shell.

    **Nearest neighbours (Sec. 4.5).** Every sphere's nearest centre distance r/d. A settled
    athermal bed is held up by contacts, so the median D_mnn/d is 1 to a few parts per
    million. A quick, young bed is still compacting, and its gaps are nearer 1e-3 d. The
    thesis de-duplicated mutual nearest-neighbour pairs, which left 710 of 1000 values. The cumulative distribution P(r/d - 1) is plotted on a log axis. The thesis's
    "corrected" density is phi (D_mnn/d)^3.

    **q6.** The Steinhardt order over the 12 nearest neighbours. `local_mean` is the mean
    per-sphere q6 (about 0.575 for fcc and 0.485 for hcp); `global_order` is the bond-averaged
    Q6 over the region, close to 0 for an isotropic packing.
    """),
    code("""
coord = analysis.coordination_numbers(positions, diameters, box, tolerances=(1.01, 1.05, 1.10))
rdf = analysis.radial_distribution(positions, diameters, box, bin_width=0.02, r_max=4.0)
gcode = analysis.thesis_radial_distribution(positions, diameters, box)
nn = analysis.nearest_neighbours(positions, diameters, box)
order = analysis.steinhardt_order(positions, diameters, box, degrees=(4, 6))
corrected = analysis.corrected_packing_fraction(bulk.packing_fraction, nn.median_ratio)

fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
for t, dist in zip(coord.tolerances, coord.distribution):
    axes[0].plot(np.arange(dist.size), 100 * dist / dist.sum(), "o-", label=f"{t:.2f} d (mean {dist @ np.arange(dist.size) / dist.sum():.2f})")
axes[0].set(xlim=(0, 12), xlabel="contacts", ylabel="% of bulk spheres", title=f"coordination ({int(coord.num_spheres[1])} spheres)")
axes[0].legend(fontsize=8)
axes[1].plot(rdf.centres / d, rdf.g)
axes[1].set(xlabel="r / d", ylabel="g(r)", ylim=(0, 6), title="radial distribution")
ratio = nn.ratio[np.isfinite(nn.ratio)]
x, count, prob = analysis.nearest_neighbour_cdf(ratio)
axes[2].plot(np.maximum(x - 1, 1e-9), prob, drawstyle="steps-post")
axes[2].axvline(nn.median_ratio - 1, color="C1", ls=":", label=f"median D_mnn/d - 1 = {nn.median_ratio - 1:.1e}")
axes[2].set(xscale="log", xlabel="r/d - 1 (nearest neighbour)", ylabel="P", title="nearest-neighbour CDF")
axes[2].legend(fontsize=8)
fig.tight_layout()
    """),
    md("""
    ## Side by side with the thesis

    The thesis's values are from its 1000-sphere pour (Sec. 4 and Appendix C), run "more than a
    hundred thousand passes". A quick run is a smaller, younger bed: expect a lower packing
    fraction and fewer contacts. A small system also scatters more, because the bulk region
    holds only a few hundred spheres.
    """),
    code("""
g_code_11 = float(gcode.g_code[np.argmin(np.abs(gcode.midpoints_over_d - 1.1))])
rows = [
    ("bulk packing fraction", bulk.packing_fraction, "-"),
    ("spherical growth (thesis method)", spherical["thesis"].mean, "0.555 +- 0.015"),
    ("spherical growth (corrected)", spherical["corrected"].mean, "-"),
    ("plane growth, mean of C.5 rows", plane.mean(), "0.551 +- 0.01"),
    ("coordination at 1.01 d", coord.mean[0], "4.98"),
    ("coordination at 1.05 d", coord.mean[1], "5.97"),
    ("coordination at 1.10 d", coord.mean[2], "6.90"),
    ("g_code, bin (1.0, 1.2] d", g_code_11, "0.5409"),
    ("median NN distance D_mnn/d", nn.median_ratio, "1.0000066"),
    ("de-duplicated NN values / N", nn.num_unique / nn.num_spheres, "710 / 1000 = 0.71"),
    ("corrected packing fraction", corrected, "0.5338 (from 0.5335)"),
    ("mean local q6 (12 neighbours)", order.local_mean[1], "- (fcc 0.575)"),
    ("global Q6", order.global_order[1], "- (isotropic: ~0)"),
]
print(f"{'quantity':34s} {'hsjax':>12s}   thesis (N = 1000 pour)")
for name, ours, thesis in rows:
    print(f"{name:34s} {float(ours):12.6g}   {thesis}")
    """),
    code("""
# One machine-readable line of key results (read by tests/test_notebooks.py).
results = dict(
    quick=QUICK, n=N, passes=int(poured.passes[0]), overlaps=int(check["overlaps"]), outside=int(check["outside"]),
    bulk_packing_fraction=float(bulk.packing_fraction), plane_growth_mean=float(plane.mean()),
    spherical_growth_thesis=float(spherical["thesis"].mean), spherical_growth_corrected=float(spherical["corrected"].mean),
    coordination={f"{t:.2f}": float(m) for t, m in zip(coord.tolerances, coord.mean)},
    g_code_first_bin=g_code_11, rdf_peak_r_over_d=float(rdf.centres[np.nanargmax(rdf.g)] / d),
    median_nn_ratio=float(nn.median_ratio), min_nn_ratio=float(np.nanmin(nn.ratio)),
    q6_local=float(order.local_mean[1]), q6_global=float(order.global_order[1]),
    energy_first=float(infos["potential_energy"][0, 0] / N), energy_last=float(infos["potential_energy"][-1, 0] / N),
    seconds=time.perf_counter() - t_start, cpu_seconds=time.process_time(),
)
print("HSJAX_RESULT " + json.dumps(results))
    """),
]


# ----------------------------------------------------------------------------------------------
# 02: annealing-schedule sweep
# ----------------------------------------------------------------------------------------------
NB2 = [
    md("""
    # Annealing schedules, swept in one batched call

    Sec. 4.6 of the thesis anneals a 64-sphere bed: d = 0.75 in, a 3 x 3 in floor, periodic in
    x and y, inserted below 5 in. It starts hot, at a reduced temperature T* = kT/(m g d) =
    15.81, and lowers T* in stages (1.58, 0.158, 0.0158, 0.00316, 0.00211) over 680,000
    passes. The bed reached a packing fraction of **0.618**. The same system poured
    athermally (T* = 0, the thesis's beta = 1e30) reached only **0.565** after 550,000 passes
    (Park 1990, Sec. 4.6). T* is the barometric scale height in diameters: at T* = 1 an upward move
    of one diameter is accepted with probability 1/e. A hot bed is a gas, whose spheres
    leave their cages freely. Cooling it slowly lets it find denser arrangements before it
    freezes.

    Does the *shape* of the schedule matter? Each schedule is one column of a per-pass
    temperature table. `hsjax.studies.schedule_sweep` runs K schedules x R replicas as one
    ensemble of K R members in **one jitted call**, so the whole sweep costs one
    compilation. Member k R + r follows schedule k. The schedules compared here:

    * **thesis**: the staged schedule, `hsjax.schedules.thesis(scale=...)`. `scale`
      shortens every stage by the same factor;
    * **exponential**: `optax.exponential_decay` from 15.81 to 0.00211 over the same number
      of passes;
    * **cosine**: `optax.cosine_decay_schedule` over the same range;
    * **no anneal**: T* = 0 throughout, the thesis's athermal baseline.

    After each schedule comes a short athermal quench (T* = 0). The packing fraction
    measured at the end is then that of a mechanically settled bed, not of a bed still
    vibrating at the last T*.

    **Caveat.** L = 4d exactly, so a 4 x 4 square layer fits the periodic cell
    perfectly. The thesis's 0.62 may partly reflect this commensurate ordering; q6 is
    reported to look for it.

    **Run time.** `QUICK = True` shortens the schedules 1000-fold (680 passes) and runs 2
    replicas. That is far too short to equilibrate at each stage, so it shows the machinery
    rather than the physics. `QUICK = False` (scale 0.02, 13,600 passes, 6 replicas) takes a
    few minutes.
    """),
    params("""
    QUICK = True         # True: 1/1000 schedules, 2 replicas (tests, a first look); False: a real sweep
    SEED = 3
    QUICK_SCALE, FULL_SCALE = 0.001, 0.02         # fraction of the thesis's 680,000 passes
    QUICK_REPLICAS, FULL_REPLICAS = 2, 6          # packings per schedule
    QUICK_QUENCH, FULL_QUENCH = 120, 400          # athermal passes appended to every schedule
    QUICK_CHUNK, FULL_CHUNK = 400, 500            # passes per jitted chunk (one compiled shape)
    T_HOT, T_COLD = 15.81, 0.00211                # the thesis's first and last T*
    """),
    code(setup("os", "tempfile") + """
from hsjax import analysis, schedules, studies
from hsjax.scene import Scene

SCALE = QUICK_SCALE if QUICK else FULL_SCALE
REPLICAS = QUICK_REPLICAS if QUICK else FULL_REPLICAS
QUENCH = QUICK_QUENCH if QUICK else FULL_QUENCH
CHUNK = QUICK_CHUNK if QUICK else FULL_CHUNK
TRACE_EVERY = 10 if QUICK else 100

# The thesis's annealing system (Sec. 4.4 / 4.6): 64 spheres, d = 0.75 in, delta = d/6, thermal.
scene = Scene.create(64, (3.0, 3.0, 5.0), 0.75, thermal=True, temperature=T_HOT, max_move=0.75 / 6)

thesis = schedules.thesis(scale=SCALE)
S = thesis.num_sweeps
sweep = {
    "thesis (staged)": thesis,
    "exponential": schedules.exponential(T_HOT, T_COLD, S),
    "cosine": schedules.cosine(T_HOT, T_COLD, S),
    "no anneal (T* = 0)": schedules.constant(0.0, S),
}
names = list(sweep)
print(f"{len(sweep)} schedules x {REPLICAS} replicas = {len(sweep) * REPLICAS} members, "
      f"{S} + {QUENCH} passes each")

fig, ax = plt.subplots(figsize=(7, 3.6))
for name, schedule in sweep.items():
    table = schedule.table()
    if table.max() > 0:                       # T* = 0 has no place on a log axis
        ax.plot(np.arange(S), table, label=name)
ax.set(yscale="log", xlabel="pass", ylabel="T* = kT / (m g d)", title="temperature schedules")
ax.legend(fontsize=8)
fig.tight_layout()
    """),
    md("""
    ## The sweep: one call

    `schedule_sweep` builds the K R-member ensemble and the (passes, K R) temperature
    table, anneals, quenches, and returns a per-schedule table of the final bulk packing
    fraction. The run folder goes to a temporary directory. It holds `trace.csv`, the energy
    of every member every `TRACE_EVERY` passes, and `final.npz`, the final packings.

    The bulk region of a 64-sphere bed is thin: the bed is under 4 d high. The default
    region (3 d above the floor, 2 d below the top) is then empty, and the table falls back
    to 1 d above the floor to 1 d below the top, as its `region` says.
    """),
    code("""
out_dir = tempfile.mkdtemp(prefix="hsjax-anneal-")
result = studies.schedule_sweep(scene, list(sweep.values()), replicas=REPLICAS, seed=SEED,
                                quench=QUENCH, chunk=CHUNK, out_dir=out_dir, trace_every=TRACE_EVERY)
summary = result.summary
print(f"{summary['sweeps']} passes x {len(result.members)} members in {summary['wall_time_s']:.1f} s "
      f"(including compilation), overlaps per member: {summary['overlaps']}")
print("region:", result.table[0]["bulk_packing_fraction"]["region"])
for name, row in zip(names, result.table):
    s = row["bulk_packing_fraction"]
    print(f"  {name:20s} phi = {s['mean']:.4f} +- {s['std']:.4f} (std of {s['count']}; sem {s['sem']:.4f})")
    """),
    md("""
    ## Energy traces and final packing fractions

    The energy is U / (m g d N), the mean centre height in diameters. At T* = 15.81 the
    spheres fill the box like a gas. As T* falls through about 1 to 0.1, the bed condenses
    onto the floor; the quench removes the last thermal expansion. The right-hand panel shows the
    final packing fraction of every replica (dots) and the schedule's mean +- std, beside
    the thesis's annealed 0.618 and non-annealed 0.565.
    """),
    code("""
trace = np.genfromtxt(os.path.join(out_dir, "trace.csv"), delimiter=",", names=True, dtype=None, encoding="utf-8")
schedule_of = np.asarray(result.members)          # (K R,) schedule index of each member
fig, (ax_e, ax_p) = plt.subplots(1, 2, figsize=(12, 4))
for b, k in enumerate(schedule_of):
    rows = trace[trace["member"] == b]
    ax_e.plot(rows["sweep"], rows["potential_energy"] / scene.num_spheres, color=f"C{k}", alpha=0.7,
              label=names[k] if b % REPLICAS == 0 else None)
ax_e.axvline(S, color="k", ls=":", lw=1, label="quench starts")
ax_e.set(xlabel="pass", ylabel="U / (m g d N) = mean height / d", title="energy traces")
ax_e.legend(fontsize=8)

means = np.array([row["bulk_packing_fraction"]["mean"] for row in result.table])
stds = np.array([row["bulk_packing_fraction"]["std"] for row in result.table])
for k, row in enumerate(result.table):
    values = row["bulk_packing_fraction"]["values"]
    ax_p.plot(np.full(len(values), k) + np.linspace(-0.1, 0.1, len(values)), values, "o", color=f"C{k}", alpha=0.6)
ax_p.errorbar(np.arange(len(names)), means, yerr=np.nan_to_num(stds), fmt="s", color="k", capsize=4, label="mean +- std")
ax_p.axhline(0.618, color="C3", ls="--", label="thesis annealed 0.618")
ax_p.axhline(0.565, color="C7", ls="--", label="thesis not annealed 0.565")
ax_p.set_xticks(np.arange(len(names)), names, rotation=15, fontsize=8)
ax_p.set(ylabel="final bulk packing fraction", title="per schedule")
ax_p.legend(fontsize=8)
fig.tight_layout()
    """),
    md("""
    ## Bond order: crystal or glass?

    q6 of the final packings, over the same region as the packing fraction: the mean
    per-sphere q6 over the 12 nearest neighbours (fcc 0.575), and the bond-averaged Q6,
    which is near 0 for an isotropic packing and large for a crystal that spans the region.
    In this commensurate box a schedule that orders the bed shows up as a larger Q6.
    """),
    code("""
final = analysis.load_run(out_dir)
order = analysis.steinhardt_order(final["positions"], final["diameters"], final["box"], final["periodic"],
                                  active=final["active"], degrees=(6,), floor_margin=1.0, top_margin=1.0)
q6_local, q6_global = order.local_mean[:, 0], order.global_order[:, 0]      # (K R,)
print(f"{'schedule':20s} {'mean local q6':>14s} {'global Q6':>10s}")
for k, name in enumerate(names):
    members = schedule_of == k
    print(f"{name:20s} {q6_local[members].mean():14.3f} {q6_global[members].mean():10.3f}")
    """),
    md("""
    ## Reading the result

    The quick version is about 1/1000 of the thesis's anneal, so the beds are cooled far
    too fast to equilibrate at each stage. Its results mostly reflect how many passes each
    schedule leaves for settling at low T*. The cosine ramp stays hot longest and typically
    ends loosest. The ordering is not yet a statement about annealing. With `QUICK = False`
    every stage is 20 times longer, and the replicas resolve differences of about 0.01. The
    question is then whether the annealed beds pull ahead of the T* = 0 pour, as the
    thesis's did. The next steps: longer schedules, larger N and a
    box that is not commensurate with the spheres.
    """),
    code("""
results = dict(
    quick=QUICK, schedules=names, replicas=REPLICAS, sweeps=int(summary["sweeps"]),
    rows=[dict(label=row["label"], count=row["bulk_packing_fraction"]["count"],
               mean=row["bulk_packing_fraction"]["mean"], std=row["bulk_packing_fraction"]["std"],
               values=row["bulk_packing_fraction"]["values"]) for row in result.table],
    overlaps=[int(v) for v in summary["overlaps"]], outside=[int(v) for v in summary["outside"]],
    first_temperature=[float(s.table()[0]) for s in sweep.values()],
    final_temperature=summary["protocols"][-1]["final_temperature"],
    q6_global=[float(v) for v in q6_global], q6_local=[float(v) for v in q6_local],
    seconds=time.perf_counter() - t_start, cpu_seconds=time.process_time(),
)
print("HSJAX_RESULT " + json.dumps(results))
    """),
]


# ----------------------------------------------------------------------------------------------
# 03: system-size scan
# ----------------------------------------------------------------------------------------------
NB3 = [
    md("""
    # System-size scan: many N in one batched call

    Sec. 4.4 of the thesis asks whether its 1000-sphere results depend on system size. It
    keeps the same 3 x 3 x 5 in box and changes the diameter, so that the box is L/d = 4 to
    10 diameters wide. Each size was poured three times (Sec. 4.4):

    | N | d (in) | L/d | phi (thesis) |
    |---|---|---|---|
    | 64 | 0.75 | 4.0 | 0.553 +- 0.01 |
    | 125 | 0.55 | 5.45 | 0.535 +- 0.01 |
    | 216 | 0.45 | 6.67 | 0.545 +- 0.01 |
    | 343 | 0.40 | 7.5 | 0.564 +- 0.01 |
    | 1000 | 0.30 | 10 | 0.555 +- 0.015 |

    Its conclusion was that there is no size dependence. `hsjax.studies.size_scan` runs all
    the sizes and replicas in one call. This notebook uses its **padded** layout: one ensemble,
    one jitted program. (The other layout, `layout="grouped"`, the default on a CPU, gives each
    system its own unpadded ensemble and runs them side by side in threads; on a CPU it is the
    faster one, because a CPU executes every padding slot. Both give every member the same start
    and agree in distribution.)

    ## Padding: how different N share one compiled kernel

    A JAX kernel is compiled for fixed array shapes, so every member of an ensemble must
    have the same number of sphere slots. `size_scan` pads every member to the largest N with
    **inactive slots**:

    * an inactive slot is parked on a sparse grid in the upper half of the box. It never
      moves, it is left out of the neighbour lists, and no active sphere ever collides with
      it;
    * each member carries its own diameters and its own trial step delta = d/6;
    * each member's masses are m = d_ref / d, so its energy is g sum z / d and its reduced
      temperature T* = kT / (m g d) is in its own units. The member therefore runs exactly as
      it would alone.

    A padded member samples the same distribution as the unpadded system: its active spheres
    see the same constraints and the same Metropolis rule. It is not bit-identical to an
    unpadded run, because the random visiting order runs over all slots. The price is that
    every member costs as much as the largest system per pass. The padded slots are visible
    below: `active.sum(1)` is each member's true N.

    **Run time.** `QUICK = True` scans two sizes (64 and 125 spheres) with 2 replicas and
    short pours (under a minute). `QUICK = False` scans the four small thesis sizes, 3
    replicas each, with pours of up to 44,000 passes, the thesis's count (a few minutes). `INCLUDE_1000 = True`
    adds the 1000-sphere system. Every member is then padded to 1000 slots, which makes the
    run several times longer.
    """),
    params("""
    QUICK = True            # True: two sizes, short pours (tests, a first look); False: the thesis's sizes
    SEED = 5
    QUICK_SYSTEMS = [(64, 0.75), (125, 0.55)]                          # (N, d [in])
    FULL_SYSTEMS = [(64, 0.75), (125, 0.55), (216, 0.45), (343, 0.40)]
    INCLUDE_1000 = False    # full run only: add (1000, 0.30), padding every member to 1000 slots
    QUICK_REPLICAS, FULL_REPLICAS = 2, 3
    QUICK_MAX_SWEEPS, FULL_MAX_SWEEPS = 1_500, 44_000
    """),
    code(setup() + """
from hsjax import analysis, studies

BOX = (3.0, 3.0, 5.0)
SYSTEMS = QUICK_SYSTEMS if QUICK else FULL_SYSTEMS + ([(1000, 0.30)] if INCLUDE_1000 else [])
REPLICAS = QUICK_REPLICAS if QUICK else FULL_REPLICAS
MAX_SWEEPS = QUICK_MAX_SWEEPS if QUICK else FULL_MAX_SWEEPS
THESIS_PHI = {64: 0.553, 125: 0.535, 216: 0.545, 343: 0.564, 1000: 0.555}

result = studies.size_scan(SYSTEMS, BOX, replicas=REPLICAS, seed=SEED, layout="padded",
                           protocols=[dict(kind="pour", window=500, tolerance=2e-4, max_sweeps=MAX_SWEEPS)])
summary = result.summary
print(f"{len(SYSTEMS)} systems x {REPLICAS} replicas = {len(result.members)} members, "
      f"{summary['sweeps']} passes in {summary['wall_time_s']:.1f} s (including compilation)")
print("overlaps per member:", summary["overlaps"], " outside:", summary["outside"])
    """),
    md("""
    ## The padded ensemble

    Every member has `N_max` slots. `active` marks a member's own spheres, and
    `member_diameters` its own diameter. The inactive slots are where `park_positions` put
    them: they did not move during the pour.
    """),
    code("""
ens = result.ensemble
positions = np.asarray(ens.state.positions, np.float64)      # (B, N_max, 3) [in]
active = np.asarray(ens.state.active)                        # (B, N_max)
member_d = np.asarray(ens.diameters, np.float64)             # (B, N_max) [in]
box = np.asarray(ens.scene.box, np.float64)
n_max = positions.shape[1]
parked_still = []          # for each padded member: are its inactive slots where they were parked?
for b, s in enumerate(result.members):
    n, d = SYSTEMS[s]
    line = f"member {b}: N = {int(active[b].sum()):4d} active of {n_max} slots, d = {member_d[b, 0]:.2f} in"
    if n < n_max:
        parked = studies.park_positions(box, n_max - n)
        parked_still.append(bool(np.allclose(positions[b, n:], parked, atol=1e-5)))
        line += f", {n_max - n} inactive slots, unmoved: {parked_still[-1]}"
    print(line)
    """),
    md("""
    ## Packing fraction against system size

    The 64-sphere bed is under 4 d high, so the default bulk region (3 d above the
    floor to 2 d below the top) would be empty. For a fair comparison across sizes, every
    member is measured here with the same margins in its own diameters: 1 d above the floor
    and 1 d below the bed top. `bulk_packing_fraction` takes the `active` mask and the
    per-member diameters, so the padding is invisible to the analysis. The error bars are
    the standard deviation over replicas, as in the thesis's +- 0.01.
    """),
    code("""
bulk = analysis.bulk_packing_fraction(positions, member_d, box, active=active, floor_margin=1.0, top_margin=1.0)
phi = np.asarray(bulk.packing_fraction)                      # (B,)
stats = studies.group_statistics(phi, result.members, len(SYSTEMS))
passes = [row.get("passes") for row in result.table]
print(f"{'N':>5s} {'d [in]':>7s} {'L/d':>6s} {'phi (1 d margins)':>20s} {'thesis':>8s}   passes per replica")
for (n, d), st, p in zip(SYSTEMS, stats, passes):
    print(f"{n:5d} {d:7.2f} {box[0] / d:6.2f} {st['mean']:10.4f} +- {st['std']:.4f} {THESIS_PHI.get(n, float('nan')):8.3f}   {p}")

ns = np.array([n for n, _ in SYSTEMS])
fig, (ax_n, ax_l) = plt.subplots(1, 2, figsize=(11, 3.8))
for ax, x, label in ((ax_n, ns, "N"), (ax_l, box[0] / np.array([d for _, d in SYSTEMS]), "L / d")):
    for s, (n, d) in enumerate(SYSTEMS):
        values = np.asarray(stats[s]["values"])
        ax.plot(np.full(values.size, x[s]), values, "o", color="C0", alpha=0.4)
    ax.errorbar(x, [st["mean"] for st in stats], yerr=np.nan_to_num([st["std"] for st in stats]), fmt="s-",
                color="C0", capsize=4, label="hsjax (mean +- std)")
    ax.errorbar(x, [THESIS_PHI.get(n, np.nan) for n in ns], yerr=[0.015 if n == 1000 else 0.01 for n in ns],
                fmt="D--", color="C3", capsize=3, label="thesis (3 runs each)")
    ax.set(xlabel=label, ylabel="packing fraction")
    ax.legend(fontsize=8)
ax_n.set(xscale="log", title="packing fraction vs N")
ax_n.set_xticks(ns, [str(n) for n in ns])
ax_n.minorticks_off()
ax_l.set(title="packing fraction vs box width in diameters")
fig.tight_layout()
    """),
    md("""
    ## Reading the result

    The thesis's scatter across sizes (0.535-0.564) is about twice its quoted +- 0.01. Its
    pours were also short: 44,000 passes, or 400,000 in Sec. 5. Its "no size dependence"
    is therefore a statement within the noise. A quick scan of 1,500 passes per member gives
    young beds that are still compacting, so its values are low. With `QUICK = False` the
    pours run up to 44,000 passes, or until the plateau criterion stops them. Wall effects
    matter more in small systems: a larger share of the spheres sits next to the floor or
    the free surface, and the 1 d margins keep only part of the floor layering out.
    """),
    code("""
results = dict(
    quick=QUICK, systems=[list(s) for s in SYSTEMS], replicas=REPLICAS, n_max=int(n_max),
    active_per_member=[int(v) for v in active.sum(1)], members=[int(v) for v in result.members],
    inactive_unmoved=parked_still, rows=[dict(n=n, diameter=d, mean=st["mean"], std=st["std"], values=st["values"])
                                         for (n, d), st in zip(SYSTEMS, stats)],
    summary_rows=len(result.table), overlaps=[int(v) for v in summary["overlaps"]],
    outside=[int(v) for v in summary["outside"]], seconds=time.perf_counter() - t_start,
    cpu_seconds=time.process_time(),
)
print("HSJAX_RESULT " + json.dumps(results))
    """),
]


NOTEBOOKS = {
    "01_pour_and_analyse.ipynb": NB1,
    "02_anneal_schedule_sweep.ipynb": NB2,
    "03_size_scan.ipynb": NB3,
}


def build(cells) -> nbformat.NotebookNode:
    nb = new_notebook(cells=cells)
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"  # stable ids: regenerating a notebook does not churn them
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    nbformat.validate(nb)
    return nb


def main() -> None:
    for name, cells in NOTEBOOKS.items():
        path = os.path.join(HERE, name)
        nbformat.write(build(cells), path)
        print("wrote", path)


if __name__ == "__main__":
    main()
