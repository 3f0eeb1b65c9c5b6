"""Batched studies in one call: system-size scans and schedule sweeps.

**Size scans** (:func:`size_scan`, ``hsjax scan``). The thesis's study (seed-spec 9: N = 64,
125, 216, 343 with d = 0.75, 0.55, 0.45, 0.40 in the same 3 x 3 x 5 box, plus 1000 with d = 0.3)
runs as *one* ensemble: every member is padded to the largest N with inactive slots, which never
move and never collide (they are left out of the neighbour lists and of every sweep). Each member
has its own diameters (the scene is polydisperse-flagged so per-member diameters are honoured),
its own trial step ``delta = max_move_fraction * d`` and its own masses ``m = d_ref / d``
(relative to ``m_ref``), which make its energy ``U = g sum z / d`` and its reduced temperature
``T* = kT / (m g d)`` exactly those of the same system run alone. The padding slots are parked on
a sparse grid in the upper half of the box (distinct points; they are never seen by the physics).
The scene's own ``diameters`` are placeholders (the largest and smallest diameter of the scan and
the largest system's): ``final.npz`` stores the members' own as ``member_diameters``.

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
import math
import time
from typing import Optional, Sequence

import numpy as np

from . import rng as rng_lib
from . import run as run_lib
from . import schedules as schedules_lib
from .config import POUR_DEFAULTS, ConfigError, InitSpec, ProtocolSpec, RunSpec, _check_protocol, check_protocols
from .scene import Scene

__all__ = [
    "THESIS_SIZES",
    "padded_ensemble",
    "park_positions",
    "size_scan",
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


def group_statistics(values, groups, num_groups: int) -> list:
    """Per group: mean, standard deviation (ddof 1), standard error, count, values (NaN ignored)."""
    values = np.asarray([np.nan if v is None else v for v in values], np.float64)
    out = []
    for g in range(num_groups):
        v = values[np.asarray(groups) == g]
        v = v[~np.isnan(v)]
        std = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
        out.append(dict(mean=float(np.mean(v)) if len(v) else float("nan"), std=std,
                        sem=std / math.sqrt(len(v)) if len(v) > 1 else float("nan"), count=int(len(v)),
                        values=v.tolist()))
    return out


def _protocol_specs(protocols):
    specs = []
    for i, p in enumerate(protocols):
        if isinstance(p, ProtocolSpec):
            p = dict(kind=p.kind, **p.options)
        try:
            specs.append(_check_protocol(i, dict(p)))
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
    return specs


def _recipe(scene, seed, replicas, protocols, study, init):
    from .config import _plain

    out = dict(scene.to_dict())
    out.update(seed=int(seed) if isinstance(seed, (int, np.integer)) else str(seed), replicas=int(replicas),
               init=init, protocol=[dict(kind=p.kind, **_plain(p.options)) for p in protocols], study=study)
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
        ensemble: the final ensemble.
        samples: ``(positions (B, S, N, 3), sweeps (S,))`` of the last sample protocol, or None.
    """

    summary: dict
    systems: list
    members: np.ndarray
    table: list
    ensemble: object = None
    samples: object = None


def size_scan(systems=THESIS_SIZES, box=(3.0, 3.0, 5.0), *, replicas: int = 3, seed=0, protocols=None,
              temperature: float = 0.0, thermal: Optional[bool] = None, max_move_fraction: float = 1.0 / 6.0,
              dtype: str = "float32", strategy: str = "sequential", out_dir: Optional[str] = None,
              progress: bool = False, trace_every: int = 100, checkpoint_every: int = 0,
              chunk_hook=None, positions=None) -> SizeScanResult:
    """Run systems of different N and diameter in one batched ensemble (padded to the largest N).

    Args:
        systems: ``[(n, diameter), ...]`` (default the thesis's five sizes).
        box: the common box.
        replicas: members per system.
        seed: the ensemble seed.
        protocols: protocol list (dicts ``{"kind": ..., options}`` or ProtocolSpecs); default a
            pour with the plateau criterion (window 500, tolerance 2e-4 d, at most 44,000
            passes, as the thesis's Sec. 4.4 runs).
        temperature, thermal, max_move_fraction, dtype, strategy: see :func:`padded_ensemble`.
        out_dir, progress, trace_every, checkpoint_every, chunk_hook: as
            :func:`hsjax.jobs.run_job` (``hsjax run --resume OUT`` continues a scan).
        positions: optional starts per system (see :func:`padded_ensemble`).

    Example:
        >>> result = size_scan([(20, 0.5), (40, 0.3)], (1.5, 1.5, 3.0), replicas=1,
        ...                    protocols=[{"kind": "pour", "max_sweeps": 200}])  # doctest: +SKIP
    """
    from . import jobs

    specs = _protocol_specs(protocols if protocols is not None else
                            [dict(kind="pour", window=POUR_DEFAULTS["window"], tolerance=POUR_DEFAULTS["tolerance"],
                                  max_sweeps=44_000)])
    t0 = time.perf_counter()
    ens, members, scene = padded_ensemble(systems, box, replicas=replicas, seed=seed, temperature=temperature,
                                          thermal=thermal, max_move_fraction=max_move_fraction, dtype=dtype,
                                          strategy=strategy, positions=positions)
    try:
        check_protocols(scene, specs)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    systems = _systems(systems)
    study = dict(kind="size_scan", systems=[list(s) for s in systems], replicas_per_system=int(replicas),
                 members=members.tolist(), max_move_fraction=float(max_move_fraction))
    recipe = _recipe(scene, seed, ens.size, specs, study, dict(method="random (per system)"))
    summary, job = jobs._run_job(ens, specs, recipe=recipe, out_dir=out_dir, progress=progress,
                                 trace_every=trace_every, checkpoint_every=checkpoint_every,
                                 chunk_hook=chunk_hook, init_seconds=time.perf_counter() - t0)
    return SizeScanResult(summary=summary, systems=systems, members=members, table=summary["size_scan"],
                          ensemble=job.ens, samples=job.samples)


def size_scan_table(summary, systems, members) -> list:
    """Per-system statistics from a scan's summary."""
    phi = summary.get("bulk_packing_fraction") or [None] * len(members)
    stats = group_statistics(phi, members, len(systems))
    pours = [p for p in summary["protocols"] if p["kind"] == "pour"]
    table = []
    for s, (n, d) in enumerate(systems):
        row = dict(n=int(n), diameter=float(d), bulk_packing_fraction=stats[s])
        if pours:
            row["passes"] = [pours[-1]["passes"][b] for b in np.nonzero(np.asarray(members) == s)[0]]
        table.append(row)
    return table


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
                   trace_every: int = 100, checkpoint_every: int = 0, chunk_hook=None) -> ScheduleSweepResult:
    """K temperature schedules x R replicas as one ensemble; per-schedule final packing fraction.

    Args:
        scene: a thermal scene (``thermal=True``).
        schedules: K schedules (:class:`~hsjax.schedules.Schedule`, dicts or strings) of equal
            length (shorter ones are extended at their last temperature).
        replicas: R members per schedule (member ``k R + r`` follows schedule k).
        seed: ensemble seed; init: initial configuration (default random insertion).
        before: protocols to run first (for example a pour), as dicts or ProtocolSpecs.
        quench: athermal sweeps appended to every schedule (T* = 0; the packing fraction is then
            that of a mechanically settled bed).
        chunk: anneal chunk length; out_dir, progress, trace_every, checkpoint_every, chunk_hook:
            as :func:`hsjax.jobs.execute`.
    """
    from . import jobs

    parsed = [schedules_lib.from_dict(s) for s in schedules]
    if not parsed:
        raise ValueError("schedules: expected at least one schedule")
    longest = max(p.num_sweeps for p in parsed)
    parsed = [p if p.num_sweeps == longest else
              schedules_lib.join([p, schedules_lib.constant(float(p.table()[-1]), longest - p.num_sweeps)])
              for p in parsed]
    if quench:
        parsed = [schedules_lib.join([p, schedules_lib.constant(0.0, int(quench))]) for p in parsed]
    specs = _protocol_specs(list(before) + [dict(kind="anneal", schedules=[p.to_dict() for p in parsed],
                                                 chunk=int(chunk))])
    spec = RunSpec(scene=scene, init=init or InitSpec("random", {}), protocols=specs, seed=seed,
                   replicas=len(parsed) * int(replicas))
    summary = jobs.execute(spec, out_dir, progress=progress, trace_every=trace_every,
                           checkpoint_every=checkpoint_every, chunk_hook=chunk_hook)
    anneal = [p for p in summary["protocols"] if p["kind"] == "anneal"][-1]
    members = np.asarray(anneal["schedule_of_member"])
    return ScheduleSweepResult(summary=summary, schedules=parsed, members=members,
                               table=summary["schedule_sweep"])


def schedule_table(summary, packing_fractions=None, region=None) -> Optional[list]:
    """Per-schedule final packing fraction of the last anneal of a run summary (None if the run
    had no anneal).

    Args:
        summary: the run summary.
        packing_fractions: (B,) values (default the summary's bulk packing fraction).
        region: description of the height region they were measured in.
    """
    anneals = [p for p in summary.get("protocols", []) if p["kind"] == "anneal"]
    if not anneals:
        return None
    anneal = anneals[-1]
    members = np.asarray(anneal["schedule_of_member"])
    phi = packing_fractions if packing_fractions is not None else summary.get("bulk_packing_fraction")
    phi = phi or [None] * len(members)
    stats = group_statistics(phi, members, len(anneal["schedules"]))
    return [dict(label=s["label"], schedule={k: v for k, v in s.items() if k != "label"},
                 bulk_packing_fraction=dict(st, region=region)) for s, st in zip(anneal["schedules"], stats)]
