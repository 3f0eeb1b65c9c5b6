"""Batched studies in one call: system-size scans and schedule sweeps.

**Size scans** (:func:`size_scan`, ``hsjax scan``). The thesis's study (Park 1990, Sec. 4.4: N = 64,
125, 216, 343 with d = 0.75, 0.55, 0.45, 0.40 in the same 3 x 3 x 5 box, plus 1000 with d = 0.3)
runs in one call, in one of two layouts (``layout=``):

* ``"padded"``: *one* ensemble of every member, each padded to the largest N (below);
* ``"grouped"``: one ensemble per system, its replicas batched, no padding; each on its own
  compiled program, and their outputs are merged into one summary and one ``final.*`` set. How
  the systems share the cores: with several local devices (the ``hsjax`` command makes one per
  core, :func:`hsjax.use_cores`), at least as many replicas per system as devices and no
  ``workers``, the systems run one after the other, each system's replicas split over the
  devices by the job runner (:mod:`hsjax.parallel`: R = 3 on 2 devices runs 2 + 2 slots, one a
  duplicate). Otherwise (one device, fewer replicas than devices, or ``workers`` given) the jobs
  run side by side in host threads (:func:`hsjax.jobs.run_side_by_side`; default one thread per
  CPU core, each job on one device), a system holding more than one worker's share of the moves
  split into replica blocks (:func:`plan_jobs`): one replica per system on two cores still keeps
  both busy. Both give the same bits.
* ``"auto"`` (default): grouped on a CPU backend, padded on an accelerator.

Why two: a CPU executes every slot of a padded sweep. With the thesis's sizes (65 % of the
slots padding, 3 replicas), one padded call took 1.6-1.9x as long as the 15 members run one by
one on the project's 2-core CPU. The grouped call took 0.65-0.70x as long
(``experiments/bench_protocols.py``): it runs no padding, batches each system's replicas and
keeps both cores busy. An accelerator runs the members of one program in parallel, which is
what padding pays for. Both layouts give every member the same start (the same insertion key)
and the same member key; they differ in the sequential visiting order (a permutation of N_max
slots against one of the system's own n), so they agree in distribution, not bit for bit. A
grouped member is bit-identical to its system run alone with the same keys (tested).

The grouped output folder holds ``run.json``, ``starts.npz`` (every member's start),
``summary.json``, ``size_scan.csv``, ``trace.csv`` (global member numbers) and ``final.npz`` /
``final.gsd`` / ``final.xyz`` in the padded layout's format (members padded to N_max with an
``active`` mask, one frame per member), plus one complete run folder per job
(``system_00_n64``, ``system_04_n1000_r0-1``, ...: its own checkpoints, trace, cycles, samples
and trajectories). ``hsjax run --resume OUT`` resumes every job from its own latest checkpoint.

**Padded layout.** Every member is padded to the largest N with inactive slots, which never
move and never collide (they are left out of the neighbour lists and of every sweep). Each member
has its own diameters (the scene is polydisperse-flagged so per-member diameters are honoured),
its own trial step ``delta = max_move_fraction * d`` and its own masses ``m = d_ref / d``
(relative to ``m_ref``), which make its energy ``U = g sum z / d`` and its reduced temperature
``T* = kT / (m g d)`` exactly those of the same system run alone. The padding slots are parked on
a sparse grid in the upper half of the box (distinct points; they are never seen by the physics).
The scene's own ``diameters`` are placeholders (the largest and smallest diameter of the scan and
the largest system's): ``final.npz`` stores each member's own (``diameters`` (B, N)).

A padded member samples the same distribution as the unpadded system: its active spheres see
the same constraints and the same Metropolis rule. It is *not* bit-identical to the unpadded run:
the sequential visiting order is a random permutation of all ``N_max`` slots (shared by the
members), so the active spheres are visited in a different order, and the padding slots consume
random numbers. It *is* bit-identical to the same padded member run alone with the same order key
and member key (tested), since members never influence each other.

**Schedule sweeps** (:func:`schedule_sweep`, ``hsjax anneal --schedules``): K temperature
schedules x R replicas as one ensemble of K R members, one table column per member; per
schedule, the final bulk packing fraction's mean, standard deviation and standard error.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import time
import zipfile
from typing import Optional, Sequence

import numpy as np

from . import io as io_lib
from . import rng as rng_lib
from . import run as run_lib
from . import schedules as schedules_lib
from .config import (
    ConfigError,
    InitSpec,
    ProtocolSpec,
    RunSpec,
    check_protocol,
    check_protocols,
)
from .outputs import holds_checkpoints, is_grouped_scan
from .scene import Scene
from .tables import group_statistics, size_scan_table, write_size_scan_csv

__all__ = [
    "THESIS_SIZES",
    "padded_ensemble",
    "grouped_ensembles",
    "park_positions",
    "size_scan",
    "resume_size_scan",
    "plan_jobs",
    "grouped_workers",
    "ScanJob",
    "SizeScanResult",
    "schedule_sweep",
    "ScheduleSweepResult",
    "group_statistics",
]

THESIS_SIZES = ((64, 0.75), (125, 0.55), (216, 0.45), (343, 0.40), (1000, 0.3))


def park_positions(box, count: int, z_range=None) -> np.ndarray:
    """(count, 3) distinct points on a sparse grid (default: the upper half of the box)."""
    box = np.asarray(box, np.float64)
    if count <= 0:
        return np.zeros((0, 3))
    lo, hi = (0.5 * box[2], box[2]) if z_range is None else z_range
    volume = box[0] * box[1] * (hi - lo)
    spacing = (volume / count) ** (1.0 / 3.0)
    nx = max(1, int(math.ceil(box[0] / spacing)))
    ny = max(1, int(math.ceil(box[1] / spacing)))
    nz = max(1, int(math.ceil(count / (nx * ny))))
    grid = np.stack(np.meshgrid((np.arange(nx) + 0.5) * box[0] / nx, (np.arange(ny) + 0.5) * box[1] / ny,
                                hi - (np.arange(nz) + 0.5) * (hi - lo) / nz, indexing="ij"), -1)
    return grid.reshape(-1, 3)[:count]


def _systems(systems):
    out = []
    for i, item in enumerate(systems):
        try:
            n, d = item
        except (TypeError, ValueError):
            raise ValueError(f"systems[{i}]: expected (n, diameter), got {item!r}") from None
        if isinstance(n, bool) or int(n) != n or int(n) < 1:
            raise ValueError(f"systems[{i}]: n must be an integer >= 1, got {n!r}")
        if not (float(d) > 0 and math.isfinite(float(d))):
            raise ValueError(f"systems[{i}]: diameter must be a finite number > 0, got {d!r}")
        out.append((int(n), float(d)))
    if not out:
        raise ValueError("systems: expected at least one (n, diameter)")
    return out


def padded_ensemble(systems, box=(3.0, 3.0, 5.0), *, replicas: int = 1, seed=0, temperature: float = 0.0,
                    thermal: Optional[bool] = None, max_move_fraction: float = 1.0 / 6.0,
                    periodic=(True, True, False), dtype: str = "float32", strategy: str = "sequential",
                    max_attempts: Optional[int] = None, positions=None):
    """One padded ensemble of ``len(systems) * replicas`` members (system-major order).

    Args:
        systems: ``[(n, diameter), ...]``.
        box: the common box ``(Lx, Ly, H)``.
        replicas: members per system.
        seed: the ensemble seed (:func:`hsjax.rng.ensemble_keys`).
        temperature, thermal: the reduced temperature (each member in its own units m g d).
        max_move_fraction: each member's ``delta / d``.
        positions: optional list of (n_s, 3) or (R, n_s, 3) starts per system (default random
            insertion of each member with its own diameter).

    Returns:
        ``(ensemble, members (B,) system index, scene)``.
    """
    systems = _systems(systems)
    replicas = int(replicas)
    if replicas < 1:
        raise ValueError(f"replicas: must be >= 1, got {replicas}")
    n_max = max(n for n, _ in systems)
    diam = np.array([d for _, d in systems])
    d_min, d_ref = float(diam.min()), float(diam.max())
    # The scene's own diameters are placeholders (every member brings its own (B, N) diameters):
    # the largest one sizes the neighbour cells, the smallest bounds delta, and their being unequal
    # flags the scene polydisperse so that the kernel honours per-member diameters.
    slot = np.full(n_max, diam[int(np.argmax([n for n, _ in systems]))])
    slot[0] = d_ref
    slot[-1] = d_min
    delta = min(max_move_fraction * d_ref, 0.5 * d_min)
    try:
        scene = Scene.create(n_max, box, diameters=slot if d_min != d_ref else None,
                             diameter=None if d_min != d_ref else d_ref, temperature=temperature,
                             thermal=thermal, max_move=delta, reference_diameter=d_ref, periodic=periodic,
                             dtype=dtype, strategy=strategy)
    except ValueError as exc:
        raise ValueError(f"size scan: {exc}") from None
    batch = len(systems) * replicas
    order_key, member_keys, init_keys = rng_lib.ensemble_keys(seed, batch)
    pos = np.zeros((batch, n_max, 3))
    active = np.zeros((batch, n_max), bool)
    member_d = np.zeros((batch, n_max))
    masses = np.ones((batch, n_max))
    max_move = np.zeros(batch)
    members = np.repeat(np.arange(len(systems)), replicas)
    for s, (n, d) in enumerate(systems):
        try:
            alone = Scene.create(n, box, d, temperature=temperature, thermal=thermal,
                                 max_move=min(max_move_fraction * d, delta), periodic=periodic, dtype=dtype)
        except ValueError as exc:
            raise ValueError(f"systems[{s}] = ({n}, {d}): {exc}") from None
        from . import initial

        for r in range(replicas):
            b = s * replicas + r
            if positions is not None:
                start = np.asarray(positions[s], np.float64)
                start = start if start.ndim == 2 else start[r]
                start = initial.from_array(alone, start)
            else:
                start = initial.random_insertion(alone, init_keys[b], max_attempts=max_attempts)
            pos[b, :n] = start
            pos[b, n:] = park_positions(box, n_max - n)
            active[b, :n] = True
            member_d[b] = d
            masses[b] = d_ref / d
            max_move[b] = min(max_move_fraction * d, delta)
    ens = run_lib.make_ensemble(scene, pos, active=active, diameters=member_d, masses=masses,
                                order_key=order_key, member_keys=member_keys,
                                defaults=dict(max_move=max_move))
    return ens, members, scene


def grouped_ensembles(systems, box=(3.0, 3.0, 5.0), *, replicas: int = 1, seed=0, temperature: float = 0.0,
                      thermal: Optional[bool] = None, max_move_fraction: float = 1.0 / 6.0,
                      periodic=(True, True, False), dtype: str = "float32", strategy: str = "sequential",
                      max_attempts: Optional[int] = None, positions=None):
    """One unpadded ensemble per system, the grouped layout of :func:`size_scan`.

    Member ``b = s * replicas + r`` (system-major, as :func:`padded_ensemble`) gets the same
    insertion key and member key as in the padded layout, so it starts from the same
    configuration; every system's ensemble shares the scan's order key. System ``s`` is its own
    scene ``Scene.create(n_s, box, d_s, ...)`` with ``delta = max_move_fraction * d_s``, so a
    member is bit-identical to that scene run alone with the same keys.

    Args: as :func:`padded_ensemble`.

    Returns:
        ``[(ensemble, members (R,) global member numbers), ...]``, one per system.
    """
    from . import initial

    systems = _systems(systems)
    replicas = int(replicas)
    if replicas < 1:
        raise ValueError(f"replicas: must be >= 1, got {replicas}")
    order_key, member_keys, init_keys = rng_lib.ensemble_keys(seed, len(systems) * replicas)
    out = []
    for s, (n, d) in enumerate(systems):
        try:
            scene = Scene.create(n, box, d, temperature=temperature, thermal=thermal,
                                 max_move=max_move_fraction * d, periodic=periodic, dtype=dtype, strategy=strategy)
        except ValueError as exc:
            raise ValueError(f"systems[{s}] = ({n}, {d}): {exc}") from None
        members = np.arange(s * replicas, (s + 1) * replicas)
        starts = []
        for r, b in enumerate(members):
            if positions is not None:
                start = np.asarray(positions[s], np.float64)
                starts.append(initial.from_array(scene, start if start.ndim == 2 else start[r]))
            else:
                starts.append(initial.random_insertion(scene, init_keys[b], max_attempts=max_attempts))
        ens = run_lib.make_ensemble(scene, np.stack(starts), order_key=order_key,
                                    member_keys=member_keys[members[0]:members[-1] + 1])
        out.append((ens, members))
    return out


def _protocol_specs(protocols):
    specs = []
    for i, p in enumerate(protocols):
        if isinstance(p, ProtocolSpec):
            p = dict(kind=p.kind, **p.options)
        try:
            specs.append(check_protocol(i, dict(p)))
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
    return specs


def _recipe(scene, seed, replicas, protocols, study, init):
    from .config import scene_recipe, to_plain

    out = scene_recipe(scene)
    out.update(seed=int(seed) if isinstance(seed, (int, np.integer)) else str(seed), replicas=int(replicas),
               init=init, protocol=[dict(kind=p.kind, **to_plain(p.options)) for p in protocols], study=study)
    return out


@dataclasses.dataclass
class SizeScanResult:
    """Outcome of :func:`size_scan`.

    Attributes:
        summary: the run summary (as ``summary.json``).
        systems: ``[(n, d), ...]``.
        members: (B,) system index of each member.
        table: per system: ``n``, ``diameter``, ``bulk_packing_fraction`` (mean, std, sem, values)
            and, after a pour, ``passes`` per member.
        ensemble: the final padded ensemble (padded layout; None in the grouped one).
        samples: ``(positions (B, S, N, 3), sweeps (S,))`` of the last sample protocol, or None;
            in the grouped layout a list with one such pair (or None) per job.
        layout: ``"padded"`` or ``"grouped"``.
        jobs: grouped layout: one :class:`ScanJob` per job (None when padded).
    """

    summary: dict
    systems: list
    members: np.ndarray
    table: list
    ensemble: object = None
    samples: object = None
    layout: str = "padded"
    jobs: Optional[list] = None

    def system_members(self, system: int) -> np.ndarray:
        """Global member numbers of system ``system``."""
        return np.flatnonzero(np.asarray(self.members) == system)

    def _stack(self, system, values_of):
        """``values_of(ensemble)`` (B, N, ...) for the system's members, padding slots dropped."""
        if self.layout == "grouped":
            return np.concatenate([np.asarray(values_of(j.ensemble), np.float64)
                                   for j in self.jobs if j.system == system])
        n = self.systems[system][0]
        return np.asarray(values_of(self.ensemble), np.float64)[self.system_members(system)][:, :n]

    def final_positions(self, system: int) -> np.ndarray:
        """(R, n, 3) final positions of the system's members, without padding slots [length]."""
        return self._stack(system, lambda ens: ens.state.positions)

    def final_diameters(self, system: int) -> np.ndarray:
        """(R, n) the system's members' diameters [length]."""
        return self._stack(system, lambda ens: ens.diameters)

    @property
    def box(self) -> np.ndarray:
        ens = self.ensemble if self.layout == "padded" else self.jobs[0].ensemble
        return np.asarray(ens.scene.box, np.float64)


@dataclasses.dataclass
class ScanJob:
    """One job of a grouped size scan: some (or all) replicas of one system, batched.

    Attributes:
        system: the system index.
        members: (R_j,) global member numbers.
        folder: its run folder's name under the scan's output folder.
        ensemble: its final ensemble.
    """

    system: int
    members: np.ndarray
    folder: str
    ensemble: object = None


LAYOUTS = ("auto", "padded", "grouped")


def resolve_layout(layout: str) -> str:
    """``"padded"`` or ``"grouped"``; ``"auto"`` is grouped on a CPU backend, padded otherwise."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout == "auto":
        import jax

        return "grouped" if jax.default_backend() == "cpu" else "padded"
    return layout


def _check_workers(workers) -> Optional[int]:
    if workers is None:
        return None
    if isinstance(workers, bool) or int(workers) != workers or int(workers) < 1:
        raise ValueError(f"workers: expected an integer >= 1 (host threads), got {workers!r}")
    return int(workers)


def size_scan(systems=THESIS_SIZES, box=(3.0, 3.0, 5.0), *, replicas: int = 3, seed=0, protocols=None,
              temperature: float = 0.0, thermal: Optional[bool] = None, max_move_fraction: float = 1.0 / 6.0,
              dtype: str = "float32", strategy: str = "sequential", out_dir: Optional[str] = None,
              progress: bool = False, trace_every: int = 100, checkpoint_every: int = 0,
              chunk_hook=None, positions=None, layout: str = "auto",
              workers: Optional[int] = None, overwrite: bool = False) -> SizeScanResult:
    """Run systems of different N and diameter in one call (see the module notes on layouts).

    Args:
        systems: ``[(n, diameter), ...]`` (default the thesis's five sizes).
        box: the common box.
        replicas: members per system.
        seed: the ensemble seed.
        protocols: protocol list (dicts ``{"kind": ..., options}`` or ProtocolSpecs); default a
            pour with the plateau criterion (the pour's window and tolerance, at most
            :data:`hsjax.settings.SIZE_SCAN_MAX_SWEEPS` passes: the thesis's 1000-sphere bed needs a
            little over its 40,000; :func:`hsjax.settings.size_scan_pour`).
        temperature, thermal, max_move_fraction, dtype, strategy: see :func:`padded_ensemble`
            (``max_move_fraction`` in (0, 0.5]; the padded layout also caps every member's delta
            at half the scan's smallest diameter, the grouped one gives each ``fraction * d``).
        out_dir, progress, trace_every, checkpoint_every, chunk_hook: as
            :func:`hsjax.jobs.run_job` (``hsjax run --resume OUT`` continues a scan).
            ``chunk_hook(job)`` runs in the job's worker thread when grouped.
        positions: optional starts per system (see :func:`padded_ensemble`).
        layout: ``"auto"`` (default), ``"padded"`` or ``"grouped"``.
        workers: grouped layout: jobs run at once in host threads, each on one device (at most
            the number of jobs; 1 runs them in turn in the calling thread, unsplit). Default: with
            several local devices and at least as many replicas, the systems in turn, each split
            over the devices; otherwise one thread per CPU core.
        overwrite: remove another run's files from ``out_dir`` first (else such a folder is
            refused).

    Example:
        >>> result = size_scan([(20, 0.5), (40, 0.3)], (1.5, 1.5, 3.0), replicas=1,
        ...                    protocols=[{"kind": "pour", "max_sweeps": 200}])  # doctest: +SKIP
    """
    from . import jobs

    layout = resolve_layout(layout)
    workers = _check_workers(workers)
    if not (isinstance(max_move_fraction, (int, float)) and 0 < float(max_move_fraction) <= 0.5):
        raise ValueError(f"max_move_fraction: expected delta / d in (0, 0.5], got {max_move_fraction!r}")
    if isinstance(trace_every, bool) or int(trace_every) < 1:
        raise ValueError(f"trace_every: expected an integer >= 1, got {trace_every!r}")
    if isinstance(checkpoint_every, bool) or int(checkpoint_every or 0) < 0:
        raise ValueError(f"checkpoint_every: expected an integer >= 0, got {checkpoint_every!r}")
    if protocols is None:
        from .settings import size_scan_pour

        protocols = [dict(kind="pour", **size_scan_pour().to_options())]
    specs = _protocol_specs(protocols)
    systems = _systems(systems)
    if layout == "grouped":
        settings = dict(box=[float(v) for v in box], replicas=int(replicas), seed=_plain_seed(seed),
                        temperature=float(temperature), thermal=thermal, max_move_fraction=float(max_move_fraction),
                        dtype=dtype, strategy=strategy, trace_every=int(trace_every))
        return _grouped_scan(systems, settings, specs, out_dir=out_dir, progress=progress,
                             checkpoint_every=int(checkpoint_every or 0), chunk_hook=chunk_hook,
                             positions=positions, workers=workers, overwrite=overwrite)
    t0 = time.perf_counter()
    ens, members, scene = padded_ensemble(systems, box, replicas=replicas, seed=seed, temperature=temperature,
                                          thermal=thermal, max_move_fraction=max_move_fraction, dtype=dtype,
                                          strategy=strategy, positions=positions)
    try:
        check_protocols(scene, specs)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    study = dict(kind="size_scan", layout="padded", systems=[list(s) for s in systems],
                 replicas_per_system=int(replicas), members=members.tolist(),
                 max_move_fraction=float(max_move_fraction))
    recipe = _recipe(scene, seed, ens.size, specs, study, dict(method="random (per system)"))
    summary, job = jobs.run_job_outcome(ens, specs, recipe=recipe, out_dir=out_dir, progress=progress,
                                 trace_every=trace_every, checkpoint_every=checkpoint_every,
                                 chunk_hook=chunk_hook, init_seconds=time.perf_counter() - t0,
                                 overwrite=overwrite)
    return SizeScanResult(summary=summary, systems=systems, members=members, table=summary["size_scan"],
                          ensemble=job.ens, samples=job.samples, layout="padded")


def _plain_seed(seed):
    return int(seed) if isinstance(seed, (int, np.integer)) else str(seed)


# ----------------------------------------------------------------------------- grouped layout
GROUPED_STARTS = "starts.npz"


def system_folder(index: int, n: int, replicas=None) -> str:
    """The run folder of a grouped scan's job: ``system_00_n64`` for all of a system's replicas,
    ``system_04_n1000_r0-1`` for replicas 0 to 1 only."""
    name = f"system_{index:02d}_n{n}"
    return name if replicas is None else f"{name}_r{replicas[0]}-{replicas[-1]}"


def plan_jobs(systems, replicas: int, workers: int) -> list:
    """Split a grouped scan into jobs: ``[(system, replica indices), ...]`` in member order.

    A system whose replicas together cost more than one worker's fair share (cost ~ n R, the
    sphere moves per sweep) is split into blocks of consecutive replicas so that no job is larger
    than that share; otherwise its replicas stay one batched job. With the thesis's five sizes, 3
    replicas and 2 workers, the 1000-sphere system (57 % of the moves) becomes two jobs (2 + 1
    replicas) and each worker gets about half of the work. The split never changes a trajectory:
    members of an ensemble never interact.
    """
    total = sum(n for n, _ in systems) * replicas
    share = total / max(workers, 1)
    plan = []
    for s, (n, _) in enumerate(systems):
        blocks = min(replicas, max(1, math.ceil(n * replicas / share - 1e-9))) if workers > 1 else 1
        for part in np.array_split(np.arange(replicas), blocks):
            plan.append((s, [int(r) for r in part]))
    return plan


def grouped_workers(workers: Optional[int], replicas: int, device_count: int):
    """``(threads, devices per job)`` of a grouped scan (``devices`` None: all local devices).

    Given ``workers``: that many threads, each job on one device. Otherwise, with several devices
    and every system's replicas enough to fill them (``1 < device_count <= replicas``): one
    thread, the systems in turn, each split over every device; else one thread per CPU core.
    """
    if workers is not None:
        return int(workers), 1
    if 1 < device_count <= replicas:
        return 1, None
    return os.cpu_count() or 1, 1


def _grouped_recipe(systems, settings, specs, plan):
    from .config import to_plain

    replicas = settings["replicas"]
    members = np.repeat(np.arange(len(systems)), replicas)
    jobs = [dict(system=s, replicas=reps, members=[s * replicas + r for r in reps],
                 folder=system_folder(s, systems[s][0], None if len(reps) == replicas else reps))
            for s, reps in plan]
    return dict(study=dict(kind="size_scan", layout="grouped", systems=[list(s) for s in systems],
                           replicas_per_system=replicas, members=members.tolist(), jobs=jobs),
                settings=settings, protocol=[dict(kind=p.kind, **to_plain(p.options)) for p in specs])


def _grouped_scan(systems, settings, specs, *, out_dir, progress, checkpoint_every, chunk_hook, positions,
                  workers, plan=None, resuming=False, overwrite=False):
    import jax

    from . import outputs

    workers, devices = grouped_workers(workers, settings["replicas"], jax.local_device_count())
    if plan is None:
        plan = plan_jobs(systems, settings["replicas"], workers)
    recipe = _grouped_recipe(systems, settings, specs, plan)
    job_specs = recipe["study"]["jobs"]
    workers = max(1, min(workers, len(job_specs)))
    folder = None
    if out_dir is not None:  # refuses a folder holding another run (its checkpoints included)
        folder = outputs.RunFolder(out_dir, option="--resume" if resuming else "--out", resuming=resuming,
                                   overwrite=overwrite).claim()
    with outputs.aborting(folder):
        return _run_grouped(systems, settings, specs, recipe, folder, progress=progress,
                            checkpoint_every=checkpoint_every, chunk_hook=chunk_hook, positions=positions,
                            workers=workers, resuming=resuming, devices=devices)


def _run_grouped(systems, settings, specs, recipe, folder, *, progress, checkpoint_every, chunk_hook,
                 positions, workers, resuming, devices=None):
    from . import jobs as jobs_lib

    job_specs = recipe["study"]["jobs"]
    t0 = time.perf_counter()
    groups = grouped_ensembles(systems, settings["box"], replicas=settings["replicas"], seed=settings["seed"],
                               temperature=settings["temperature"], thermal=settings["thermal"],
                               max_move_fraction=settings["max_move_fraction"], dtype=settings["dtype"],
                               strategy=settings["strategy"], positions=positions)
    init_seconds = time.perf_counter() - t0
    for s, (ens, _) in enumerate(groups):
        try:
            check_protocols(ens.scene, specs)
        except ConfigError as exc:
            raise ValueError(f"systems[{s}]: {exc}") from None
    if folder is not None and not resuming:  # in place with the first checkpoint of any job
        io_lib.write_json(folder.live("run.json"), dict(recipe, checkpoint_every=checkpoint_every))
        io_lib.write_npz(folder.live(GROUPED_STARTS),
                         **{f"system_{s}": np.asarray(ens.state.positions) for s, (ens, _) in enumerate(groups)})
    total = sum(n for n, _ in systems) * settings["replicas"]

    def run_job(index, hook):
        spec = job_specs[index]
        s = spec["system"]
        n, d = systems[s]
        ens = groups[s][0] if len(spec["replicas"]) == settings["replicas"] else \
            run_lib.select_members(groups[s][0], spec["replicas"])
        sub = None if folder is None else os.path.join(folder.path, spec["folder"])
        job_study = dict(kind="size_scan_job", system=s, n=n, diameter=d, members=spec["members"])
        with run_lib.progress_label(f"N={n} "):
            if resuming and sub is not None and holds_checkpoints(sub):
                return jobs_lib.resume_job_outcome(sub, progress=progress, chunk_hook=hook,
                                                   checkpoint_every=checkpoint_every, parent=folder,
                                                   name=spec["folder"], devices=devices)
            job_recipe = _recipe(ens.scene, settings["seed"], ens.size, specs, job_study,
                                 dict(method="random (per system)"))
            return jobs_lib.run_job_outcome(ens, specs, recipe=job_recipe, out_dir=None, progress=progress,
                                            trace_every=settings["trace_every"], checkpoint_every=checkpoint_every,
                                            chunk_hook=hook, init_seconds=init_seconds * n * ens.size / total,
                                            parent=folder, name=spec["folder"], devices=devices)

    # the largest jobs first, so that the pool's last jobs are short ones
    order = sorted(range(len(job_specs)),
                   key=lambda j: -systems[job_specs[j]["system"]][0] * len(job_specs[j]["replicas"]))
    t0 = time.perf_counter()
    outcomes = jobs_lib.run_side_by_side([functools.partial(run_job, j) for j in range(len(job_specs))],
                                         workers=workers, order=order, chunk_hook=chunk_hook)
    wall = time.perf_counter() - t0
    summaries = [o[0] for o in outcomes]
    runs = [o[1] for o in outcomes]
    summary = _merge_summaries(systems, settings, recipe, summaries, wall, workers,
                               max(jobs_lib.devices_used(r.ens) for r in runs))
    _add_system_estimates(summary, systems, job_specs, runs, summaries, specs)
    result = SizeScanResult(
        summary=summary, systems=systems, members=np.asarray(recipe["study"]["members"]),
        table=summary["size_scan"], layout="grouped", samples=[r.samples for r in runs],
        jobs=[ScanJob(system=spec["system"], members=np.asarray(spec["members"]), folder=spec["folder"],
                      ensemble=r.ens) for spec, r in zip(job_specs, runs)])
    if folder is not None:
        _write_grouped_outputs(folder, result, runs, specs)
        folder.commit()
    return result


# per-member lists in a job summary's protocol results (concatenated in member order when merged)
_MEMBER_FIELDS = {"passes", "converged", "amplitude", "stalled", "initial_bulk_packing_fraction",
                  "schedule_of_member", "final_temperature", "energy", "lifted_energy", "bulk_packing_fraction",
                  "window", "last_window_drift", "previous_window_drift", "stopped_by", "expected_under_read"}


def _scan_members(text: str, members) -> str:
    """A job's note or warning with its own member numbers (0, 1, ...) put as the scan's."""
    text = re.sub(r"member\(s\) \[([\d, ]+)\]",
                  lambda m: "member(s) " + str([members[int(i)] for i in m.group(1).split(",")]), text)
    return re.sub(r"\bmember (\d+):", lambda m: f"member {members[int(m.group(1))]}:", text)


def _merge_results(results, sizes):
    """Merge one protocol's results of several jobs: per-member fields are concatenated, equal
    fields kept, and fields that differ between jobs become ``{"per_job": [...]}``."""
    merged = {}
    for key in results[0]:
        values = [r.get(key) for r in results]
        if key in _MEMBER_FIELDS and all(isinstance(v, list) and len(v) == m for v, m in zip(values, sizes)):
            merged[key] = [x for v in values for x in v]
        elif key == "records" and len({len(v) for v in values}) == 1:
            merged[key] = [_merge_results(list(recs), sizes) for recs in zip(*values)]
        elif all(v == values[0] for v in values):
            merged[key] = values[0]
        else:
            merged[key] = dict(per_job=values)
    return merged


def _merge_summaries(systems, settings, recipe, summaries, wall, workers, devices=1) -> dict:
    from . import __version__
    from .outputs import FORMAT_VERSION

    sizes = [s["replicas"] for s in summaries]
    per_member = {}
    for key in ("mean_height", "bulk_packing_fraction", "overlaps", "outside"):
        values = []
        for s, m in zip(summaries, sizes):
            v = s.get(key)
            values += list(v) if isinstance(v, list) else [None] * m
        per_member[key] = values
    trials = int(sum(s["trial_moves"] for s in summaries))
    job_specs = recipe["study"]["jobs"]
    scenes = {}
    for spec, s in zip(job_specs, summaries):
        scenes.setdefault(spec["system"], s["scene"])
    summary = dict(
        format_version=FORMAT_VERSION,
        hsjax_version=__version__,
        study=dict(recipe["study"], workers=int(workers), devices=int(devices)),
        settings=settings,
        seed=settings["seed"],
        replicas=int(sum(sizes)),
        scenes=[scenes[k] for k in sorted(scenes)],
        init=dict(method="random (per system)", seconds=float(sum(s["init"]["seconds"] for s in summaries))),
        protocols=[_merge_results([s["protocols"][i] for s in summaries], sizes)
                   for i in range(len(summaries[0]["protocols"]))],
        sweeps=max(s["sweeps"] for s in summaries),
        jobs=[dict(folder=spec["folder"], system=spec["system"], members=spec["members"], sweeps=s["sweeps"],
                   wall_time_s=s["wall_time_s"], trial_moves=s["trial_moves"])
              for spec, s in zip(job_specs, summaries)],
        wall_time_s=wall,
        trial_moves=trials,
        trial_moves_per_second=trials / wall if wall > 0 else None,
        machine=dict(summaries[0]["machine"], devices=int(devices)),
        **per_member,
    )
    notes = [f"N = {systems[spec['system']][0]}: {_scan_members(s['bulk_packing_fraction_note'], spec['members'])}"
             for spec, s in zip(job_specs, summaries) if s.get("bulk_packing_fraction_note")]
    if notes:
        summary["bulk_packing_fraction_note"] = "; ".join(dict.fromkeys(notes))
    summary["size_scan"] = size_scan_table(summary, systems, recipe["study"]["members"])
    return summary


def _add_system_estimates(summary, systems, job_specs, runs, summaries, specs):
    """The merged summary's ``estimates``, per system: each system's members (from all of its
    jobs) with their errors, as a padded scan's summary gives them; and the jobs' warnings."""
    from . import estimates

    blocks = []
    bulk = summary.get("bulk_packing_fraction")
    for s, (n, d) in enumerate(systems):
        mine = [j for j, spec in enumerate(job_specs) if spec["system"] == s]
        if not mine:
            continue
        ensembles = [runs[j].ens for j in mine]
        final = np.concatenate([np.asarray(e.state.positions, np.float64) for e in ensembles])
        diameters = np.concatenate([np.asarray(e.diameters, np.float64) for e in ensembles])
        active = np.concatenate([np.asarray(e.state.active) for e in ensembles])
        members = [m for j in mine for m in job_specs[j]["members"]]
        series, sampled = None, 0
        if specs[-1].kind == "sample" and all(runs[j].samples is not None for j in mine):
            samples = np.concatenate([np.asarray(runs[j].samples[0]) for j in mine])
            weights = np.concatenate([np.asarray(e.weights) for e in ensembles])
            series = estimates.sample_series(ensembles[0].scene, samples, diameters, active, weights)
            sampled = int(specs[-1].options.get("sweeps", 1000))
        block = estimates.run_estimates(ensembles[0].scene, final, diameters, active, summary["protocols"],
                                        summaries[mine[0]]["cost"], series=series, sampled_sweeps=sampled,
                                        bulk=None if bulk is None else [bulk[m] for m in members])
        blocks.append(dict(group=s, label=f"N = {n}, d = {d:g}", members=members, **block))
    summary["estimates"] = dict(by_group=blocks, note="per system: a mean over different systems would mix them; "
                                "each system's cost is that of its (first) job")
    summary["warnings"] = list(dict.fromkeys(
        f"N = {systems[spec['system']][0]}: {_scan_members(w, spec['members'])}"
        for spec, s in zip(job_specs, summaries) for w in s.get("warnings", [])))


def _write_grouped_outputs(folder, result, runs, specs):
    """Top-level outputs of a grouped scan in the padded layout's format (members padded to N_max
    with an ``active`` mask), so readers of ``final.*`` need not know the layout; staged in the
    scan's :class:`~hsjax.outputs.RunFolder`."""
    from . import outputs
    from . import protocols as protocols_lib

    stage = folder.stage

    n_max = max(n for n, _ in result.systems)
    batch = len(result.members)
    box = result.box
    positions = np.zeros((batch, n_max, 3))
    diameters = np.zeros((batch, n_max))
    masses = np.zeros((batch, n_max))
    active = np.zeros((batch, n_max), bool)
    energies, sweeps = np.zeros(batch), np.zeros(batch, np.int64)
    park = {}
    for job, run in zip(result.jobs, runs):
        ens = job.ensemble
        n = result.systems[job.system][0]
        rows = job.members
        positions[rows, :n] = np.asarray(ens.state.positions, np.float64)
        positions[rows, n:] = park.setdefault(n, park_positions(box, n_max - n))
        diameters[rows, :n] = np.asarray(ens.diameters, np.float64)
        masses[rows, :n] = np.asarray(ens.weights, np.float64) * float(ens.scene.reference_diameter)
        active[rows, :n] = True
        energies[rows] = protocols_lib.member_energies(ens)
        sweeps[rows] = run.done
    scene = result.jobs[0].ensemble.scene
    final = positions.astype(np.asarray(result.jobs[0].ensemble.state.positions).dtype)
    outputs.write_final(stage("final.npz"), final, diameters, box, np.asarray(scene.periodic), active,
                        groups=np.asarray(result.members),
                        labels=[f"N = {int(n)}, d = {float(d):g}" for n, d in result.systems])
    members = np.arange(batch)
    outputs.write_final_frames(stage("final.gsd"), stage("final.xyz"), final, diameters, box, scene.periodic,
                               active=active, masses=masses, sweeps=sweeps, members=members, energies=energies)
    kinds = [p.kind for p in specs]
    rows = []
    for job, run in zip(result.jobs, runs):
        for row in run.recorder.csv_rows(kinds):
            row = list(row)
            row[2] = int(job.members[int(row[2])])
            rows.append(row)
    rows.sort(key=lambda r: (int(r[0]), int(r[3]), int(r[2])))  # protocol, sweep, member
    outputs.write_trace(stage("trace.csv"), rows)
    write_size_scan_csv(stage("size_scan.csv"), result.table)
    io_lib.write_json(stage("summary.json"), result.summary)


def resume_size_scan(run_dir, *, progress: bool = True, checkpoint_every: Optional[int] = None,
                     chunk_hook=None, workers: Optional[int] = None) -> SizeScanResult:
    """Continue a grouped size scan: every job from its own latest checkpoint (bit-identical to an
    uninterrupted scan); a job that had saved none starts again from its stored start. The jobs
    are those the scan was started with, whatever ``workers`` is now.

    Raises:
        CheckpointError: ``run_dir`` is not a grouped scan, or a checkpoint is corrupt or belongs
            to another run.
    """
    import json

    from . import checkpoint as ckpt_lib

    run_dir = os.fspath(run_dir)
    if not is_grouped_scan(run_dir):
        raise ckpt_lib.CheckpointError(f"--resume {run_dir!r}: not the folder of a grouped size scan")
    where = f"--resume {run_dir!r}"
    try:
        with open(os.path.join(run_dir, "run.json")) as handle:
            recipe = json.load(handle)
        systems = [(int(n), float(d)) for n, d in recipe["study"]["systems"]]
        settings = dict(recipe["settings"])
        plan = [(int(job["system"]), [int(r) for r in job["replicas"]]) for job in recipe["study"]["jobs"]]
        specs = _protocol_specs(recipe["protocol"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ckpt_lib.CheckpointError(f"{where}: run.json is not a complete grouped scan recipe ({exc})") \
            from None
    starts_path = os.path.join(run_dir, GROUPED_STARTS)
    if os.path.isfile(starts_path) and not zipfile.is_zipfile(starts_path):
        raise ckpt_lib.CheckpointError(f"{where}: {GROUPED_STARTS} is not a valid .npz archive (not a zip file)")
    try:
        with np.load(starts_path, allow_pickle=False) as data:
            starts = [np.asarray(data[f"system_{s}"], np.float64) for s in range(len(systems))]
    except (OSError, KeyError, ValueError) as exc:
        raise ckpt_lib.CheckpointError(f"{where}: {GROUPED_STARTS} is missing or corrupt ({exc})") from None
    every = int(recipe.get("checkpoint_every", 0)) if checkpoint_every is None else int(checkpoint_every)
    return _grouped_scan(systems, settings, specs, out_dir=run_dir, progress=progress, checkpoint_every=every,
                         chunk_hook=chunk_hook, positions=starts, workers=_check_workers(workers), plan=plan,
                         resuming=True)


@dataclasses.dataclass
class ScheduleSweepResult:
    """Outcome of :func:`schedule_sweep`.

    Attributes:
        summary: the run summary.
        schedules: the K schedules.
        members: (K R,) schedule index of each member.
        table: per schedule: ``label`` and the final ``bulk_packing_fraction`` (mean, std, sem,
            count, values).
    """

    summary: dict
    schedules: list
    members: np.ndarray
    table: list


def schedule_sweep(scene, schedules: Sequence, *, replicas: int = 1, seed: int = 0,
                   init: Optional[InitSpec] = None, before: Sequence = (), quench: int = 0,
                   chunk: int = 500, out_dir: Optional[str] = None, progress: bool = False,
                   trace_every: int = 100, checkpoint_every: int = 0, chunk_hook=None,
                   overwrite: bool = False) -> ScheduleSweepResult:
    """K temperature schedules x R replicas as one ensemble; per-schedule final packing fraction.

    Args:
        scene: a thermal scene (``thermal=True``).
        schedules: K schedules (:class:`~hsjax.schedules.Schedule`, dicts or strings) of equal
            length (unequal lengths are refused: padding would invent temperatures).
        replicas: R members per schedule (member ``k R + r`` follows schedule k).
        seed: ensemble seed; init: initial configuration (default random insertion).
        before: protocols to run first (for example a pour), as dicts or ProtocolSpecs.
        quench: athermal sweeps appended to every schedule (T* = 0; the packing fraction is then
            that of a mechanically settled bed).
        chunk: anneal chunk length; out_dir, progress, trace_every, checkpoint_every, chunk_hook:
            as :func:`hsjax.jobs.execute`; overwrite: remove another run's files from
            ``out_dir`` first.
    """
    from . import jobs

    parsed = [schedules_lib.from_dict(s) for s in schedules]
    if not parsed:
        raise ValueError("schedules: expected at least one schedule")
    try:  # padding a shorter schedule would invent temperatures: refused, as scene files do
        schedules_lib.check_equal_lengths(parsed, hint="give each the same number of sweeps")
    except schedules_lib.ScheduleError as exc:
        raise ValueError(str(exc)) from None
    if quench:
        parsed = [schedules_lib.join([p, schedules_lib.constant(0.0, int(quench))]) for p in parsed]
    specs = _protocol_specs(list(before) + [dict(kind="anneal", schedules=[p.to_dict() for p in parsed],
                                                 chunk=int(chunk))])
    spec = RunSpec(scene=scene, init=init or InitSpec("random", {}), protocols=specs, seed=seed,
                   replicas=len(parsed) * int(replicas))
    summary = jobs.execute(spec, out_dir, progress=progress, trace_every=trace_every,
                           checkpoint_every=checkpoint_every, chunk_hook=chunk_hook, overwrite=overwrite)
    anneal = [p for p in summary["protocols"] if p["kind"] == "anneal"][-1]
    members = np.asarray(anneal["schedule_of_member"])
    return ScheduleSweepResult(summary=summary, schedules=parsed, members=members,
                               table=summary["schedule_sweep"])


