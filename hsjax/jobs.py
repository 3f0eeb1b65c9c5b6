"""Execute a parsed scene file: initial configurations, the protocol list, outputs, a summary.

Output contract of a run folder:

* ``summary.json``: scene, seed, replicas, per-member results, wall time, trial moves per second.
* ``trace.csv``: one row per member every ``every`` sweeps (100 by default; a sample protocol's
  own ``every``): protocol index and kind, member, sweep, potential energy ``U / (m_ref g d_ref)``,
  acceptance rate over the interval, lowest and highest centre height. It is the equivalent of
  the thesis's per-pass energy file ``mc3d.erg``.
* ``final.npz``: ``positions`` (B, N, 3), ``diameters`` (N,), ``box`` (3,), ``periodic`` (3,),
  ``active`` (B, N).
* ``samples.npz`` (sample protocols): ``positions`` (B, S, N, 3), ``sweeps`` (S,).
"""

from __future__ import annotations

import os
import platform
import time
from typing import Optional

import jax
import numpy as np

from . import __version__
from . import initial
from . import io as io_lib
from . import protocols as protocols_lib
from . import rng as rng_lib
from . import run as run_lib
from .config import RunSpec

__all__ = ["initial_positions", "execute", "bulk_summary"]


def initial_positions(scene, init_spec, key) -> np.ndarray:
    """(N, 3) start of one member following the scene file's ``[init]`` table."""
    method, options = init_spec.method, dict(init_spec.options)
    if method == "random":
        return initial.random_insertion(scene, key, max_attempts=options.get("max_attempts"))
    if method == "lattice":
        return initial.lattice(scene, spacing=options.get("spacing"))
    if method == "layered":
        return initial.layered(scene, key, options["layers"], max_attempts=options.get("max_attempts"))
    if method == "file":
        positions, diameters = initial.load_positions(options["path"])
        if diameters is not None and not np.allclose(diameters, np.asarray(scene.diameters)):
            raise initial.InsertionError("init.path: the file's diameters differ from the scene's")
        return initial.from_array(scene, positions)
    raise ValueError(f"init.method: unknown {method!r}")


def bulk_summary(scene, positions, active=None) -> dict:
    """Bulk packing fraction (3 d above the floor to 2 d below the top) and mean height per member."""
    from .analysis import bulk_packing_fraction

    pos = np.asarray(positions, np.float64)
    diam = np.asarray(scene.diameters, np.float64)
    act = np.ones(pos.shape[:2], bool) if active is None else np.asarray(active, bool)
    out = dict(mean_height=[float(np.mean(p[a, 2])) for p, a in zip(pos, act)])
    if scene.has_floor:
        try:
            bulk = bulk_packing_fraction(pos, diam, np.asarray(scene.box), scene.periodic, act)
            out["bulk_packing_fraction"] = [float(v) for v in np.atleast_1d(bulk.packing_fraction)]
        except ValueError as exc:  # bed too thin for a bulk region
            out["bulk_packing_fraction"] = None
            out["bulk_packing_fraction_note"] = str(exc)
    else:
        volume = float(np.prod(np.asarray(scene.box)))
        out["packing_fraction"] = float(np.sum(np.pi / 6 * diam**3) / volume)
    return out


def _trace_rows(infos, protocol_index, kind, sweep_offset, every):
    rows = []
    sweeps, batch = infos["accepted"].shape
    for start in range(0, sweeps, every):
        stop = min(sweeps, start + every)
        acc = infos["accepted"][start:stop].sum(0)
        att = np.maximum(infos["attempted"][start:stop].sum(0), 1)
        for b in range(batch):
            rows.append([protocol_index, kind, b, sweep_offset + stop,
                         f"{infos['potential_energy'][stop - 1, b]:.9g}", f"{acc[b] / att[b]:.6g}",
                         f"{infos['z_min'][stop - 1, b]:.9g}", f"{infos['z_max'][stop - 1, b]:.9g}"])
    return rows


def execute(spec: RunSpec, out_dir: Optional[str] = None, *, replicas: Optional[int] = None,
            progress: bool = True, trace_every: int = 100) -> dict:
    """Run a scene file's protocols on ``replicas`` members and write the outputs to ``out_dir``."""
    if out_dir is not None:
        io_lib.ensure_writable_dir(out_dir)
    scene = spec.scene
    batch = int(replicas or spec.replicas)
    if batch < 1:
        raise ValueError(f"--replicas: must be >= 1, got {batch}")
    order_key, member_keys, init_keys = rng_lib.ensemble_keys(spec.seed, batch)
    t0 = time.perf_counter()
    starts = np.stack([initial_positions(scene, spec.init, init_keys[b]) for b in range(batch)])
    init_time = time.perf_counter() - t0
    ens = run_lib.make_ensemble(scene, starts, order_key=order_key, member_keys=member_keys)
    rows, results = [], []
    samples = None
    wall, trials, done = 0.0, 0, 0
    for index, protocol in enumerate(spec.protocols):
        opts = dict(protocol.options)
        if protocol.kind == "pour":
            res = protocols_lib.pour(ens, progress=progress, **opts)
            run_res = res.run
            results.append(dict(kind="pour", passes=res.passes.tolist(),
                                converged=res.converged.tolist(), sweeps=run_res.sweeps))
            every = trace_every
        elif protocol.kind == "sample":
            run_res, samples, sample_sweeps = protocols_lib.sample(
                ens, opts["sweeps"], equilibrate=opts["equilibrate"], every=opts["every"],
                progress=progress)
            results.append(dict(kind="sample", sweeps=run_res.sweeps + opts["equilibrate"],
                                samples=int(samples.shape[1])))
            every = opts["every"]
        else:  # pragma: no cover - the config validator rejects other kinds
            raise ValueError(f"protocol[{index}].kind: unsupported {protocol.kind!r}")
        rows.extend(_trace_rows(run_res.infos, index, protocol.kind, done, every))
        done += run_res.infos["accepted"].shape[0]
        wall += run_res.wall_time
        trials += run_res.trial_moves
        ens = run_res.ensemble
    final = np.asarray(ens.state.positions)
    active = np.asarray(ens.state.active)
    check = [initial.check_configuration(scene, p) for p in final]
    summary = dict(
        hsjax_version=__version__,
        scene=scene.to_dict(),
        seed=spec.seed,
        replicas=batch,
        init=dict(method=spec.init.method, seconds=init_time),
        protocols=results,
        sweeps=done,
        wall_time_s=wall,
        trial_moves=trials,
        trial_moves_per_second=trials / wall if wall > 0 else None,
        overlaps=[c["overlaps"] for c in check],
        outside=[c["outside"] for c in check],
        machine=dict(platform=platform.platform(), processor=platform.processor(),
                     jax_backend=jax.default_backend(), cpu_count=os.cpu_count()),
    )
    summary.update(bulk_summary(scene, final, active))
    if out_dir is not None:
        io_lib.write_npz(os.path.join(out_dir, "final.npz"), positions=final,
                         diameters=np.asarray(scene.diameters), box=np.asarray(scene.box),
                         periodic=np.asarray(scene.periodic), active=active)
        io_lib.write_csv(os.path.join(out_dir, "trace.csv"),
                         ["protocol", "kind", "member", "sweep", "potential_energy", "acceptance",
                          "z_min", "z_max"], rows)
        if samples is not None:
            io_lib.write_npz(os.path.join(out_dir, "samples.npz"), positions=samples,
                             sweeps=np.asarray(sample_sweeps))
        io_lib.write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary
