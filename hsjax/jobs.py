"""Execute a run: initial configurations, the protocol list, checkpoints, outputs, a summary.

:func:`execute` runs a parsed scene file (:class:`~hsjax.config.RunSpec`); :func:`run_job` runs
a protocol list on any prepared ensemble (the padded ensembles of :mod:`hsjax.studies`);
:func:`resume` continues a run from its last checkpoint, bit-identically.

The run folder's files and how they land (claimed, staged, committed when the run has finished)
are :mod:`hsjax.outputs`'s contract. ``trace.csv`` is the equivalent of the thesis's per-pass
energy file ``mc3d.erg`` (``trace_every = 1`` gives every pass).

Checkpoints are written between chunks every ``checkpoint_every`` sweeps, at the end of every
protocol, and on Ctrl-C (the last completed chunk), so a run killed hard loses at most one
checkpoint interval.

Every core: a job splits its members over the local devices (``devices``, default all of them;
:func:`hsjax.parallel.split_ensemble`), so with several CPU devices (:func:`hsjax.use_cores`;
the ``hsjax`` command sets one per core) B members run on several cores at once. The split
changes no bit of any member, trace or checkpoint, and a run may resume on another device count.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import platform
import threading
import time
import types
from typing import Callable, List, Optional

import jax
import numpy as np

from . import __version__, initial, outputs, parallel, tables
from . import checkpoint as ckpt_lib
from . import io as io_lib
from . import protocols as protocols_lib
from . import rng as rng_lib
from . import run as run_lib
from . import settings as settings_lib
from .config import ProtocolSpec, RunSpec, check_protocols, scene_from_dict, spec_to_dict

__all__ = ["initial_positions", "execute", "run_job", "resume", "bulk_summary", "TraceRecorder",
           "recipe_fingerprint", "run_fingerprint", "split_over_devices", "devices_used"]

CHECKPOINT_FOLDER = outputs.CHECKPOINT_FOLDER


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


def bulk_summary(scene, positions, active=None, diameters=None) -> dict:
    """Bulk packing fraction (3 d above the floor to 2 d below the top) and mean height per member.

    Each member is measured in its own diameter d, over its own spheres, by the rule
    ``hsjax analyze`` uses (:func:`hsjax.analysis.analysis_regions`): the bulk value is defined
    where the bulk region leaves at least 1 d of bed; elsewhere it is None, and
    ``bulk_packing_fraction_note`` says which members and why. A summary and the analysis of
    the same folder therefore agree.
    """
    from .analysis import analysis_regions, bulk_packing_fraction

    pos = np.asarray(positions, np.float64)
    diam = np.asarray(scene.diameters if diameters is None else diameters, np.float64)
    act = np.ones(pos.shape[:2], bool) if active is None else np.asarray(active, bool)
    out = dict(mean_height=[float(np.mean(p[a, 2])) for p, a in zip(pos, act)])
    if scene.has_floor:
        box, member_d = np.asarray(scene.box), np.broadcast_to(diam, pos.shape[:2])
        values, notes = [], []
        for b in range(pos.shape[0]):
            p, d = pos[b][act[b]], member_d[b][act[b]]
            regions = analysis_regions(p, d, box, scene.periodic)
            if bool(regions.bulk_fits):
                bulk = bulk_packing_fraction(p, d, box, scene.periodic,
                                             z_range=(float(regions.z_lo), float(regions.z_hi)))
                values.append(float(bulk.packing_fraction))
            else:
                unit = float(regions.reference_diameter)
                values.append(None)
                notes.append(f"member {b}: bed {float(regions.bed_top) / unit:.3g} d thick, thinner than the "
                             "3 d + 2 d margins plus 1 d of bulk region")
        if notes:
            out["bulk_packing_fraction_note"] = (
                "undefined (null) where the bed is too thin for the bulk region; " + "; ".join(notes[:4])
                + (f"; and {len(notes) - 4} more" if len(notes) > 4 else "")
                + " (hsjax analyze gives a region fitted to the bed)")
        out["bulk_packing_fraction"] = values if any(v is not None for v in values) else None
    else:
        volume = float(np.prod(np.asarray(scene.box)))
        d = np.broadcast_to(diam, pos.shape[:2])
        out["packing_fraction"] = [float(np.sum(np.pi / 6 * d[b][act[b]] ** 3) / volume)
                                   for b in range(pos.shape[0])]
        if diameters is None:
            out["packing_fraction"] = out["packing_fraction"][0]
    return out


def _check_members(scene, positions, diameters, active) -> list:
    """Overlap / wall checks per member with its own diameters, active spheres only."""
    out = []
    for p, d, a in zip(np.asarray(positions), np.asarray(diameters), np.asarray(active)):
        view = types.SimpleNamespace(diameters=d[a], box=scene.box, periodic=scene.periodic,
                                     has_ceiling=scene.has_ceiling, ceiling_height=scene.ceiling_height)
        out.append(initial.check_configuration(view, p[a]))
    return out


# ----------------------------------------------------------------------------- trace
class TraceRecorder:
    """Streams per-sweep infos into ``trace.csv`` rows (every ``every`` sweeps of a protocol,
    plus a last partial block at its end); resumable (its state goes into checkpoints)."""

    COLUMNS = ("protocol", "member", "sweep", "potential_energy", "acceptance", "z_min", "z_max")

    def __init__(self, batch: int):
        self.batch = int(batch)
        self.rows: List[np.ndarray] = []  # each (B, 7)
        self.protocol, self.every, self.offset = -1, 1, 0
        self._reset_block()
        self.in_protocol = 0  # sweeps of the current protocol

    def _reset_block(self):
        self.acc = np.zeros(self.batch, np.int64)
        self.att = np.zeros(self.batch, np.int64)
        self.count = 0
        self.last = np.zeros((3, self.batch))

    def begin(self, protocol: int, every: int, offset: int):
        self.protocol, self.every, self.offset = int(protocol), int(every), int(offset)
        self.in_protocol = 0
        self._reset_block()

    def feed(self, infos: dict):
        sweeps = infos["accepted"].shape[0]
        i = 0
        while i < sweeps:
            take = min(self.every - self.count, sweeps - i)
            sl = slice(i, i + take)
            self.acc += infos["accepted"][sl].sum(0)
            self.att += infos["attempted"][sl].sum(0)
            last = i + take - 1
            self.last = np.stack([infos["potential_energy"][last], infos["z_min"][last], infos["z_max"][last]])
            self.count += take
            self.in_protocol += take
            i += take
            if self.count == self.every:
                self._emit()

    def _emit(self):
        sweep = self.offset + self.in_protocol
        acceptance = self.acc / np.maximum(self.att, 1)
        block = np.stack([np.full(self.batch, self.protocol), np.arange(self.batch), np.full(self.batch, sweep),
                          self.last[0], acceptance, self.last[1], self.last[2]], axis=1).astype(np.float64)
        self.rows.append(block)
        self._reset_block()

    def end(self):
        if self.count:
            self._emit()

    def csv_rows(self, kinds) -> list:
        out = []
        for block in self.rows:
            for row in block:
                out.append([int(row[0]), kinds[int(row[0])], int(row[1]), int(row[2]), f"{row[3]:.9g}",
                            f"{row[4]:.6g}", f"{row[5]:.9g}", f"{row[6]:.9g}"])
        return out

    def state(self) -> dict:
        rows = np.concatenate(self.rows) if self.rows else np.zeros((0, 7))
        return dict(rows=rows, acc=self.acc, att=self.att, last=self.last,
                    scalars=np.array([self.protocol, self.every, self.offset, self.count, self.in_protocol]))

    def load(self, state: dict):
        rows = np.asarray(state["rows"], np.float64).reshape(-1, 7)
        self.rows = [rows[i : i + self.batch] for i in range(0, len(rows), self.batch)]
        self.acc = np.asarray(state["acc"], np.int64).copy()
        self.att = np.asarray(state["att"], np.int64).copy()
        self.last = np.asarray(state["last"], np.float64).copy()
        self.protocol, self.every, self.offset, self.count, self.in_protocol = (
            int(v) for v in np.asarray(state["scalars"]))


# ----------------------------------------------------------------------------- recipe
def recipe_fingerprint(recipe: dict) -> str:
    """SHA-256 of the canonical JSON of a run recipe."""
    text = json.dumps(recipe, sort_keys=True, default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()


# A recipe's keys besides the scene's (the physics at the top level, the sampler under "sampler").
RECIPE_KEYS = ("seed", "replicas", "init", "protocol", "trace_every", "study", "sampler")


def _split_recipe(recipe: dict):
    """``(rest, sampler)``: the recipe without its sampler options, and those options (from its
    ``sampler`` table, or from the top level where a recipe written before they had their own
    table holds them)."""
    fields = settings_lib.SamplerOptions.fields()
    rest = {k: v for k, v in recipe.items() if k not in fields and k != "sampler"}
    sampler = {k: recipe[k] for k in fields if k in recipe}
    sampler.update(recipe.get("sampler") or {})
    return rest, sampler


def _must_match(recipe: dict) -> dict:
    """What a resume checks: the physics, seed, replicas, init, protocols, trace interval and the
    sampler options that change a trajectory (strategy, dtype); not the trajectory-neutral ones
    (neighbour list and skin) nor a study's bookkeeping."""
    rest, sampler = _split_recipe(recipe)
    rest.pop("study", None)
    neutral = settings_lib.SamplerOptions.TRAJECTORY_NEUTRAL
    return dict(rest, sampler={k: v for k, v in sampler.items() if k not in neutral})


def run_fingerprint(recipe: dict) -> str:
    """SHA-256 of what must match for a run to resume from another's checkpoint
    (:func:`_must_match`); :func:`recipe_fingerprint` covers the whole recipe."""
    return recipe_fingerprint(_must_match(recipe))


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)


def _differences(a, b, prefix=""):
    """Human-readable differences between two JSON trees."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _differences(a.get(key, "<missing>"), b.get(key, "<missing>"), f"{prefix}{key}.")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and len(a) <= 16:
        out = []
        for i, (x, y) in enumerate(zip(a, b)):
            out += _differences(x, y, f"{prefix}{i}.")
        return out
    if a != b:
        def short(v):
            text = json.dumps(v, default=_plain)
            return text if len(text) <= 60 else text[:57] + "..."

        return [f"{prefix.rstrip('.')}: checkpoint {short(a)}, now {short(b)}"]
    return []


# ----------------------------------------------------------------------------- protocol dispatch
def _run_protocol(kind, ens, options, *, progress, resume, on_chunk):
    """Run one protocol; returns ``(ensemble, result dict, frames, extra)``; frames are
    ``(positions (B, N, 3), label, sweeps since the protocol's start)``. Keys the options do not
    give take the defaults of :mod:`hsjax.settings`."""
    opts = settings_lib.protocol_arguments(kind, options)
    if kind == "pour":
        res = protocols_lib.pour(ens, progress=progress, resume=resume, on_chunk=on_chunk, **opts)
        ens = res.run.ensemble
        result = dict(kind="pour", passes=res.passes.tolist(), converged=res.converged.tolist(),
                      sweeps=res.sweeps)
        result.update(_pour_convergence(ens, res, opts))
        return ens, result, [], None
    if kind == "shake":
        res = protocols_lib.shake(ens, progress=progress, resume=resume, on_chunk=on_chunk, **opts)
        ens = res.run.ensemble
        result = dict(kind="shake", cycles=res.cycles, amplitude=res.amplitude.tolist(),
                      sweeps=int(np.sum(res.sweeps)), stalled=res.stalled.tolist(),
                      initial_bulk_packing_fraction=[None if np.isnan(v) else float(v)
                                                     for v in res.packing_fraction[0]],
                      records=res.records())
        ends = np.cumsum(res.sweeps)
        frames = [(res.frames[c], f"shake cycle {c + 1}", int(ends[c])) for c in range(res.cycles)]
        return ens, result, frames, None
    if kind == "anneal":
        schedules = opts.pop("schedules")
        res = protocols_lib.anneal(ens, schedules, progress=progress, resume=resume, on_chunk=on_chunk, **opts)
        ens = res.run.ensemble
        result = dict(kind="anneal", sweeps=int(res.temperatures.shape[0]),
                      schedules=[dict(s.to_dict(), label=s.label) for s in res.schedules],
                      schedule_of_member=res.members.tolist(),
                      final_temperature=res.temperatures[-1].tolist())
        return ens, result, [], None
    if kind == "sample":
        run_res, samples, sample_sweeps = protocols_lib.sample(
            ens, opts["sweeps"], equilibrate=opts["equilibrate"],
            every=opts["every"], chunk=opts.get("chunk"), progress=progress, resume=resume, on_chunk=on_chunk)
        ens = run_res.ensemble
        result = dict(kind="sample", sweeps=int(opts["sweeps"] + opts["equilibrate"]),
                      samples=int(samples.shape[1]))
        frames = [(samples[:, k], "sample", int(sample_sweeps[k])) for k in range(samples.shape[1])]
        return ens, result, frames, (samples, sample_sweeps)
    raise ValueError(f"protocol kind: unsupported {kind!r}")  # pragma: no cover


def _pour_convergence(ens, res, opts) -> dict:
    """The pour result's convergence report: per member the last window's drift against the
    tolerance, what stopped it, and for a member the pass cap stopped, the expected under-read
    of its packing fraction (:func:`hsjax.estimates.pour_convergence`)."""
    from . import estimates

    settings = opts  # every pour key, defaults filled in (settings_lib.protocol_arguments)
    tolerance = None if settings["criterion"] == "passes" else float(settings["tolerance"])

    def plain(values):
        return [None if not np.isfinite(v) else float(v) for v in np.asarray(values, np.float64)]

    out = dict(criterion=settings["criterion"], window=[int(w) for w in res.window],
               tolerance=tolerance, max_sweeps=int(settings["max_sweeps"]),
               last_window_drift=plain(res.last_window_drift),
               previous_window_drift=plain(res.previous_window_drift))
    out["last_window_drift_unit"] = ("drop of the potential-energy block mean per sphere between the last two "
                                     "windows [m_ref g d_ref] (a mean centre drop in d_ref at unit gravity), "
                                     "as the plateau criterion compares with tolerance")
    if any(v is None for v in out["last_window_drift"]):
        out["last_window_drift_note"] = "null: the member ran fewer than two complete windows"
    scene = ens.scene
    bulk = bulk_summary(scene, np.asarray(ens.state.positions), np.asarray(ens.state.active), np.asarray(ens.diameters))
    gravity = float(np.mean(protocols_lib.member_gravity(ens)))
    report = estimates.pour_convergence(dict(out, passes=res.passes.tolist(), converged=res.converged.tolist(),
                                             reference_diameter=float(scene.reference_diameter)),
                                        bulk["mean_height"], bulk.get("bulk_packing_fraction"), gravity)
    out.update(stopped_by=report["stopped_by"], expected_under_read=report["expected_under_read"],
               warnings=report["warnings"], under_read_rule=report["under_read_rule"])
    if any(v is None for v in report["expected_under_read"]):
        out["expected_under_read_note"] = ("null: the criterion stopped the member (no under-read expected), or "
                                           "its drift or packing fraction is undefined")
    return out


def _trace_every(protocol, trace_every):
    if protocol.kind == "sample":
        return int(protocol.options.get("every", 100))
    return int(trace_every)


# ----------------------------------------------------------------------------- the job
def _check_devices(devices):
    if devices is not None and (isinstance(devices, bool) or not isinstance(devices, (int, np.integer))
                                or devices < 1):
        raise ValueError(f"devices: expected an integer >= 1 (local devices to split the members over) or "
                         f"None (all {jax.local_device_count()}), got {devices!r}")


def split_over_devices(ens, devices: Optional[int] = None):
    """``ens`` split over the first ``devices`` local devices (None: all of them) by
    :func:`hsjax.parallel.split_ensemble`; ``devices = 1`` keeps it on one device."""
    _check_devices(devices)
    local = jax.local_devices()
    return parallel.split_ensemble(ens, local if devices is None else local[: int(devices)])


def devices_used(ens) -> int:
    """How many devices run ``ens``'s chunks (1 when it is not split)."""
    return 1 if ens.sharding is None else int(ens.sharding.mesh.devices.size)


class _Job:
    """A resumable run of a protocol list on one ensemble (host object)."""

    def __init__(self, ens, protocols, *, recipe, folder: Optional[outputs.RunFolder], progress, trace_every,
                 checkpoint_every, chunk_hook, init_seconds=0.0, checkpoint_dir=None, devices=None):
        self.ens = split_over_devices(ens, devices)
        self.protocols = list(protocols)
        self.recipe = recipe
        self.folder = folder
        self.progress = progress
        self.trace_every = int(trace_every)
        self.checkpoint_every = int(checkpoint_every or 0)
        self.chunk_hook = chunk_hook
        self.init_seconds = float(init_seconds)
        self.index = 0
        self.position = None
        self.results: list = []
        self.recorder = TraceRecorder(ens.size)
        self.frames: list = []  # (positions (B, N, 3), sweep, label)
        self.samples = None
        self.done = 0  # sweeps recorded in the trace (all protocols)
        self.wall, self.trials = 0.0, 0
        self.timings: list = []  # per protocol: seconds and sweeps of its chunks (first chunks apart)
        self._first_chunk = True  # the next chunk is the first since a (re)start: it compiles
        self.since_save = 0
        self.saved_at = None  # (index, done) of the last checkpoint
        self.checkpointer = None
        if folder is not None and self.checkpoint_every > 0:
            self.checkpointer = ckpt_lib.Checkpointer(checkpoint_dir or folder.checkpoint_dir)

    @property
    def out_dir(self) -> Optional[str]:
        """The run's folder (None without outputs)."""
        return None if self.folder is None else self.folder.path

    # -- checkpoints
    def _snapshot(self):
        ens_tree, ens_meta = ckpt_lib.ensemble_tree(self.ens)
        tree = dict(ensemble=ens_tree, position=self.position, trace=self.recorder.state(),
                    frames=[f[0] for f in self.frames],
                    samples=None if self.samples is None else list(self.samples))
        meta = dict(hsjax_version=__version__, fingerprint=recipe_fingerprint(self.recipe), recipe=self.recipe,
                    ensemble=ens_meta, protocol=self.index, results=self.results, done=self.done,
                    wall=self.wall, trials=self.trials, init_seconds=self.init_seconds, timings=self.timings,
                    checkpoint_every=self.checkpoint_every, trace_every=self.trace_every,
                    frame_labels=[[int(f[1]), f[2]] for f in self.frames])
        return tree, meta

    def save(self):
        if self.checkpointer is None or self.saved_at == (self.index, self.done, self.position is None):
            return
        tree, meta = self._snapshot()
        step = self.checkpointer.save(tree, meta)
        self.saved_at = (self.index, self.done, self.position is None)
        self.since_save = 0
        self.folder.publish()  # the folder now holds a resumable run: its recipe goes into place
        self._write_progress(step)

    def _write_progress(self, step=None):
        """``progress.json`` beside the checkpoints, once there is one to resume from."""
        if self.checkpointer is None or self.saved_at is None:
            return
        info = dict(protocol=self.index, sweeps=self.done,
                    checkpoint=None if self.saved_at is None else dict(
                        step=step if step is not None else self.checkpointer.latest_step(),
                        protocol=self.saved_at[0], sweeps=self.saved_at[1]))
        io_lib.write_json(os.path.join(os.path.dirname(self.checkpointer.directory), "progress.json"), info)

    def load(self, tree, meta):
        self.index = int(meta["protocol"])
        self.position = tree.get("position")
        self.results = list(meta["results"])
        self.recorder.load(tree["trace"])
        labels = meta.get("frame_labels", [])
        self.frames = [(np.asarray(p), int(lab[0]), lab[1]) for p, lab in zip(tree.get("frames") or [], labels)]
        samples = tree.get("samples")
        self.samples = None if samples is None else (np.asarray(samples[0]), np.asarray(samples[1]))
        self.done, self.wall, self.trials = int(meta["done"]), float(meta["wall"]), int(meta["trials"])
        self.init_seconds = float(meta.get("init_seconds", 0.0))
        self.timings = [dict(t) for t in meta.get("timings", [])]
        self.saved_at = (self.index, self.done, self.position is None)

    # -- running
    def _on_chunk(self, ens, infos, position):
        now = time.perf_counter()
        self.wall += now - self._tick
        self.ens = ens
        self.position = position
        self.recorder.feed(infos)
        sweeps = int(infos["accepted"].shape[0])
        self._time_chunk(now - self._tick, sweeps)
        self.done += sweeps
        self.trials += int(infos["attempted"].sum())
        self.since_save += sweeps
        if self.checkpointer is not None:
            if self.since_save >= self.checkpoint_every:
                self.save()
            else:
                self._write_progress()
        if self.chunk_hook is not None:
            self.chunk_hook(self)
        self._tick = time.perf_counter()

    def _time_chunk(self, seconds, sweeps):
        """Book a chunk's seconds and sweeps to the current protocol; the first chunk after a
        (re)start includes the compilation and is kept apart (``first_seconds``)."""
        while len(self.timings) <= self.index:
            kind = self.protocols[len(self.timings)].kind
            self.timings.append(dict(kind=kind, seconds=0.0, sweeps=0, first_seconds=0.0, first_sweeps=0, chunks=0))
        entry = self.timings[self.index]
        entry["seconds"] += seconds
        entry["sweeps"] += sweeps
        entry["chunks"] += 1
        if self._first_chunk:
            entry["first_seconds"] += seconds
            entry["first_sweeps"] += sweeps
            self._first_chunk = False

    def run(self) -> dict:
        try:
            while self.index < len(self.protocols):
                protocol = self.protocols[self.index]
                resume_position, self.position = self.position, None
                if resume_position is None:
                    self.recorder.begin(self.index, _trace_every(protocol, self.trace_every), self.done)
                self._tick = time.perf_counter()
                self._first_chunk = True
                ens, result, frames, extra = _run_protocol(
                    protocol.kind, self.ens, protocol.options, progress=self.progress,
                    resume=resume_position, on_chunk=self._on_chunk)
                self.wall += time.perf_counter() - self._tick
                self.ens = ens
                self.recorder.end()
                self.results.append(result)
                first = self.recorder.offset  # sweeps done before this protocol
                self.frames += [(np.asarray(p), first + offset, label) for p, label, offset in frames]
                if extra is not None:
                    self.samples = extra
                self.frames.append((np.asarray(ens.state.positions), self.done, f"end of {protocol.kind}"))
                self.index += 1
                self.position = None
                if self.saved_at is not None or self.since_save >= max(self.checkpoint_every, 1):
                    self.save()  # a long run: also keep the protocol boundaries
        except KeyboardInterrupt:
            # Keep the last completed chunk: it is a consistent (state, position) pair.
            if self.position is not None or self.index < len(self.protocols):
                self.save()
            raise
        if self.checkpointer is not None:
            self.checkpointer.close()
        summary = self.finish()
        if self.folder is not None:
            self.folder.commit()  # a study's job commits with its study
        return summary

    # -- outputs
    def _add_estimates(self, summary, scene, final, member_d, active):
        """``cost``, ``estimates`` and ``warnings`` of the summary (reporting only)."""
        from . import estimates

        while len(self.timings) < len(self.protocols):  # a protocol that ran no chunk
            self.timings.append(dict(kind=self.protocols[len(self.timings)].kind, seconds=0.0, sweeps=0,
                                     first_seconds=0.0, first_sweeps=0, chunks=0))
        cost = estimates.cost_model(self.timings, self.ens.size)
        series = None
        if self.samples is not None and self.protocols[-1].kind == "sample":
            t0 = time.perf_counter()
            series = estimates.sample_series(scene, self.samples[0], member_d, active, np.asarray(self.ens.weights))
            cost["series_seconds"] = time.perf_counter() - t0
        summary["cost"] = cost
        bulk = summary.get("bulk_packing_fraction")
        sampled = int(self.protocols[-1].options.get("sweeps", 1000)) if series else 0

        def members_estimates(index):
            sub = None if series is None else {k: (np.asarray(v)[index], unit, extra)
                                                for k, (v, unit, extra) in series.items()}
            return estimates.run_estimates(scene, final[index], member_d[index], active[index], self.results, cost,
                                           series=sub, bulk=None if bulk is None else [bulk[i] for i in index],
                                           sampled_sweeps=sampled)

        groups, labels = _member_groups(self.recipe, dict(protocols=self.results), self.ens.size)
        if groups is not None and len(labels) > 1:
            # a study's members are different systems or schedules: a mean over all of them would
            # mix them, so every estimate is per group (and halving every group's error at once
            # takes 4x replicas of all of them: the projection of the whole run)
            blocks = [dict(group=g, label=label, members=np.nonzero(groups == g)[0].tolist(),
                           **members_estimates(np.nonzero(groups == g)[0]))
                      for g, label in enumerate(labels) if np.any(groups == g)]
            summary["estimates"] = dict(by_group=blocks, note=f"per group: the members form {len(labels)} "
                                        "groups (systems or schedules) that a mean over all would mix")
        else:
            blocks = [members_estimates(np.arange(self.ens.size))]
            summary["estimates"] = blocks[0]
        warnings = [w for r in self.results for w in r.get("warnings", [])]
        for block in blocks:
            for name, entry in block["quantities"].items():
                if entry.get("note") and entry.get("method") == "autocorrelation":
                    prefix = f"{block['label']}: " if "label" in block else ""
                    warnings.append(f"{prefix}{name}: {entry['note']}")
        summary["warnings"] = warnings

    def finish(self) -> dict:

        ens = self.ens
        scene = ens.scene
        final = np.asarray(ens.state.positions)
        active = np.asarray(ens.state.active)
        member_d = np.asarray(ens.diameters)
        check = _check_members(scene, final, member_d, active)
        padded = not bool(active.all()) or not np.allclose(member_d, np.asarray(scene.diameters)[None])
        summary = dict(
            format_version=outputs.FORMAT_VERSION,
            hsjax_version=__version__,
            scene=scene.to_dict(),
            seed=self.recipe.get("seed"),
            replicas=ens.size,
            init=dict(method=self.recipe.get("init", {}).get("method"), seconds=self.init_seconds),
            protocols=self.results,
            sweeps=self.done,
            wall_time_s=self.wall,
            trial_moves=self.trials,
            trial_moves_per_second=self.trials / self.wall if self.wall > 0 else None,
            overlaps=[c["overlaps"] for c in check],
            outside=[c["outside"] for c in check],
            machine=dict(platform=platform.platform(), processor=platform.processor(),
                         jax_backend=jax.default_backend(), cpu_count=os.cpu_count(),
                         devices=devices_used(ens)),
        )
        summary.update(bulk_summary(scene, final, active, member_d if padded else None))
        self._add_estimates(summary, scene, final, member_d, active)
        study = self.recipe.get("study")
        if study:
            summary["study"] = study
            if study.get("kind") == "size_scan":
                summary["size_scan"] = tables.size_scan_table(summary, study["systems"], study["members"])
        if any(p["kind"] == "anneal" for p in self.results):
            phi, region = summary.get("bulk_packing_fraction"), "3 d above the floor to 2 d below the top"
            if scene.has_floor and (phi is None or any(v is None for v in phi)):
                # small annealed systems (the thesis's N = 64) are too thin for the default region
                thin = protocols_lib.member_packing_fractions(ens, floor_margin=1.0, top_margin=1.0)
                phi = [None if np.isnan(v) else float(v) for v in thin]
                region = "1 d above the floor to 1 d below the top (too thin a bed for 3 d / 2 d)"
            summary["schedule_sweep"] = tables.schedule_table(summary, phi, region)
        if self.folder is None:
            return summary
        stage = self.folder.stage
        kinds = [p.kind for p in self.protocols]
        groups, labels = _member_groups(self.recipe, summary, ens.size)
        outputs.write_final(stage("final.npz"), final, member_d, np.asarray(scene.box), np.asarray(scene.periodic),
                            active, groups=groups, labels=labels)
        outputs.write_trace(stage("trace.csv"), self.recorder.csv_rows(kinds))
        cycle_rows = []
        for index, result in enumerate(self.results):
            if result["kind"] != "shake":
                continue
            for rec in result["records"]:
                for b in range(ens.size):
                    phi = rec["bulk_packing_fraction"][b]
                    lifted = rec["lifted_energy"][b]
                    cycle_rows.append([index, rec["cycle"], b, rec["passes"][b],
                                       "" if lifted is None else f"{lifted:.9g}", f"{rec['energy'][b]:.9g}",
                                       "" if phi is None else f"{phi:.6g}"])
        if cycle_rows:
            io_lib.write_csv(stage("cycles.csv"),
                             ["protocol", "cycle", "member", "passes", "lifted_energy", "energy",
                              "bulk_packing_fraction"], cycle_rows)
        if self.samples is not None:
            io_lib.write_npz(stage("samples.npz"), positions=self.samples[0],
                             sweeps=np.asarray(self.samples[1]))
        box = np.asarray(scene.box, np.float64)
        masses = np.asarray(ens.weights, np.float64) * float(scene.reference_diameter)
        energies = protocols_lib.member_energies(ens)
        outputs.write_final_frames(stage("final.gsd"), stage("final.xyz"), final, member_d, box, scene.periodic,
                                   active=active, masses=masses, sweeps=[self.done] * ens.size,
                                   members=np.arange(ens.size), energies=energies)
        if self.frames:
            folder = os.path.dirname(stage(os.path.join("trajectory", "member_000.gsd")))
            stack = np.stack([f[0] for f in self.frames], axis=1)  # (B, F, N, 3)
            sweeps = [f[1] for f in self.frames]
            for b in range(ens.size):
                base = os.path.join(folder, f"member_{b:03d}")
                outputs.write_final_frames(base + ".gsd", base + ".xyz", stack[b], member_d[b], box, scene.periodic,
                                           active=active[b], masses=masses[b], sweeps=sweeps,
                                           members=[b] * len(sweeps))
        if summary.get("size_scan") is not None:
            tables.write_size_scan_csv(stage("size_scan.csv"), summary["size_scan"])
        io_lib.write_json(stage("summary.json"), summary)
        return summary


def _member_groups(recipe, summary, batch):
    """``(groups (B,), labels)`` of a study's members for ``final.npz``: the system of each member
    of a padded size scan, the schedule of each member of an anneal; ``(None, None)`` otherwise."""
    study = recipe.get("study") or {}
    if study.get("kind") == "size_scan":
        labels = [f"N = {int(n)}, d = {float(d):g}" for n, d in study["systems"]]
        return np.asarray(study["members"], np.int64), labels
    if study.get("kind") == "size_scan_job":
        return (np.zeros(batch, np.int64),
                [f"N = {int(study['n'])}, d = {float(study['diameter']):g}"])
    anneals = [p for p in summary.get("protocols", []) if p["kind"] == "anneal"]
    if anneals:
        return np.asarray(anneals[-1]["schedule_of_member"], np.int64), [s["label"] for s in anneals[-1]["schedules"]]
    return None, None


# ----------------------------------------------------------------------------- entry points
def open_folder(out_dir, recipe: dict, *, overwrite: bool = False,
                parent: Optional[outputs.RunFolder] = None, name: Optional[str] = None):
    """Claim a run's folder (:class:`~hsjax.outputs.RunFolder`) and stage its ``run.json``;
    None without ``out_dir``. ``parent`` and ``name``: the folder of a study's job."""
    if parent is not None:
        folder = parent.child(name)
    elif out_dir is None:
        return None
    else:
        folder = outputs.RunFolder(out_dir, overwrite=overwrite).claim()
    io_lib.write_json(folder.live("run.json"), recipe)
    return folder


def run_job(ens, protocols, *, recipe: dict, out_dir: Optional[str] = None, progress: bool = True,
            trace_every: int = 100, checkpoint_every: int = 0, chunk_hook: Optional[Callable] = None,
            init_seconds: float = 0.0, overwrite: bool = False, devices: Optional[int] = None) -> dict:
    """Run ``protocols`` (a list of :class:`~hsjax.config.ProtocolSpec`) on a prepared ensemble.

    Args:
        ens: the :class:`~hsjax.run.Ensemble`.
        protocols: the protocol list (kinds pour, shake, anneal, sample), run in order.
        recipe: JSON description of the run (``run.json``; checked on resume).
        out_dir: output folder (None: no files, the summary only); one that holds another run is
            refused unless ``overwrite`` (see :class:`~hsjax.outputs.RunFolder`).
        progress: progress bars.
        trace_every: sweeps per ``trace.csv`` row (sample protocols use their ``every``).
        checkpoint_every: checkpoint every this many sweeps (0: never; needs ``out_dir``).
        chunk_hook: ``chunk_hook(job)`` after every chunk (tests, monitoring).
        overwrite: remove another run's files from ``out_dir`` first.
        devices: local devices to split the members over (None: all; 1: one; see the module
            doc); the results are the same bit for bit.

    Returns:
        the summary dict (also written to ``summary.json``).
    """
    if isinstance(trace_every, bool) or int(trace_every) < 1:
        raise ValueError(f"trace_every: expected an integer >= 1, got {trace_every!r}")
    _check_devices(devices)
    if int(checkpoint_every or 0) < 0:
        raise ValueError(f"--checkpoint-every: expected an integer >= 0, got {checkpoint_every!r}")
    return run_job_outcome(ens, protocols, recipe=recipe, out_dir=out_dir, progress=progress, trace_every=trace_every,
                    checkpoint_every=checkpoint_every, chunk_hook=chunk_hook, init_seconds=init_seconds,
                    overwrite=overwrite, devices=devices)[0]


def run_job_outcome(ens, protocols, *, recipe, out_dir, progress, trace_every, checkpoint_every, chunk_hook,
                    init_seconds, overwrite=False, parent=None, name=None, devices=None):
    """:func:`run_job`, returning ``(summary, job)``: the job keeps the final ensemble, samples
    and trace a study merges. With ``parent`` (a study's :class:`~hsjax.outputs.RunFolder`) the
    job's folder is ``parent.child(name)`` and commits with its study."""
    recipe = dict(recipe, trace_every=int(trace_every))
    folder = open_folder(out_dir, recipe, overwrite=overwrite, parent=parent, name=name)
    job = _Job(ens, protocols, recipe=recipe, folder=folder, progress=progress, trace_every=trace_every,
               checkpoint_every=checkpoint_every, chunk_hook=chunk_hook, init_seconds=init_seconds,
               devices=devices)
    with outputs.aborting(folder):
        return job.run(), job


def run_side_by_side(tasks, *, workers: int = 1, order=None, chunk_hook: Optional[Callable] = None) -> list:
    """Run jobs side by side in host threads, with one stop for all of them.

    Each task is ``task(hook)`` and runs one job (:func:`run_job_outcome` or
    :func:`resume_job_outcome`) with ``hook`` as its ``chunk_hook``. The hook calls ``chunk_hook``
    and, once any job has failed or the caller was interrupted (Ctrl-C), stops the job at its next
    chunk as Ctrl-C does: it saves its checkpoint and raises ``KeyboardInterrupt``. So an error or
    Ctrl-C anywhere leaves every started job resumable from its latest chunk.

    Args:
        tasks: the callables, one per job.
        workers: threads (1: in turn, in the calling thread).
        order: the order to start them in (default as given; a study starts its largest first,
            so that the last ones are short).
        chunk_hook: ``chunk_hook(job)`` after every chunk of every job (in the job's thread).

    Returns:
        the tasks' results, in the order of ``tasks``.

    Raises:
        the first real error of any job (else ``KeyboardInterrupt``), after every job stopped.
    """
    stop = threading.Event()

    def hook(job):
        if chunk_hook is not None:
            chunk_hook(job)
        if stop.is_set():  # another job failed, or the main thread was interrupted
            raise KeyboardInterrupt

    order = list(range(len(tasks))) if order is None else list(order)
    outcomes = [None] * len(tasks)
    if workers <= 1:
        for j in order:
            outcomes[j] = tasks[j](hook)
        return outcomes
    with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="hsjax-job") as pool:
        futures = {pool.submit(tasks[j], hook): j for j in order}
        try:
            done, _ = concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
            if any(f.exception() is not None for f in done):
                stop.set()
            concurrent.futures.wait(futures)
        except KeyboardInterrupt:
            stop.set()  # every running job saves its checkpoint at its next chunk and stops
            concurrent.futures.wait(futures)
            raise
        failures = [f.exception() for f in futures if f.exception() is not None]
        if failures:
            real = [e for e in failures if not isinstance(e, KeyboardInterrupt)]
            raise (real or failures)[0]
        for future, j in futures.items():
            outcomes[j] = future.result()
    return outcomes


def execute(spec: RunSpec, out_dir: Optional[str] = None, *, replicas: Optional[int] = None,
            progress: bool = True, trace_every: int = 100, checkpoint_every: int = 0,
            chunk_hook: Optional[Callable] = None, overwrite: bool = False, devices: Optional[int] = None) -> dict:
    """Run a scene file's protocols on ``replicas`` members and write the outputs to ``out_dir``
    (refused if it holds another run, unless ``overwrite``); the members are split over
    ``devices`` local devices (None: all; see :func:`run_job`)."""
    scene = spec.scene
    batch = int(replicas or spec.replicas)
    if batch < 1:
        raise ValueError(f"--replicas: must be >= 1, got {batch}")
    _check_devices(devices)
    check_protocols(scene, spec.protocols)
    recipe = dict(spec_to_dict(spec, replicas=batch), trace_every=int(trace_every))
    # claim the folder before the (possibly long) insertion: a bad folder fails at once
    folder = open_folder(out_dir, recipe, overwrite=overwrite)
    with outputs.aborting(folder):
        order_key, member_keys, init_keys = rng_lib.ensemble_keys(spec.seed, batch)
        t0 = time.perf_counter()
        starts = np.stack([initial_positions(scene, spec.init, init_keys[b]) for b in range(batch)])
        init_time = time.perf_counter() - t0
        ens = run_lib.make_ensemble(scene, starts, order_key=order_key, member_keys=member_keys)
        job = _Job(ens, spec.protocols, recipe=recipe, folder=folder, progress=progress,
                   trace_every=trace_every, checkpoint_every=checkpoint_every, chunk_hook=chunk_hook,
                   init_seconds=init_time, devices=devices)
        return job.run()


def _resumed_scene(recipe, meta, spec, sampler, where):
    """``(scene, recipe)`` a resumed run continues with: the checkpoint's physics, strategy and
    dtype, with the trajectory-neutral sampler options of the scene file (``spec``) and of
    ``sampler`` (in that order) put in; the recipe then records them."""
    neutral = settings_lib.SamplerOptions.TRAJECTORY_NEUTRAL
    rest, options = _split_recipe(recipe)
    changes = {}
    if spec is not None:
        changes.update({k: getattr(spec.scene, k) for k in neutral})
    for key, value in (sampler or {}).items():
        if key not in neutral:
            raise ckpt_lib.CheckpointError(
                f"{where}: {key} changes the trajectory, so a resumed run keeps its checkpoint's "
                f"({options.get(key)!r}); only {', '.join(neutral)} may change on resume")
        if value is not None:
            changes[key] = value
    physics = {k: v for k, v in rest.items() if k not in RECIPE_KEYS}
    scene = scene_from_dict(dict(physics, **options))
    stored = {k: v for k, v in meta["ensemble"]["scene"].items() if k not in neutral}
    if {k: v for k, v in scene.to_dict().items() if k not in neutral} != stored:
        diff = _differences(stored, {k: v for k, v in scene.to_dict().items() if k not in neutral})
        raise ckpt_lib.CheckpointError(f"{where}: the checkpoint's ensemble belongs to another scene: "
                                       + "; ".join(diff[:6]))
    changes = {k: v for k, v in changes.items() if v != options.get(k)}
    if not changes:
        return scene, recipe
    scene = scene.with_options(changes)
    return scene, dict(rest, sampler=scene.sampler_options().to_dict())


def checkpoint_folder(run_dir) -> str:
    """The checkpoint folder of a run folder (or the folder itself if it holds checkpoints)."""
    run_dir = os.fspath(run_dir)
    inner = os.path.join(run_dir, CHECKPOINT_FOLDER)
    if os.path.isdir(inner) or not ckpt_lib.Checkpointer(run_dir).steps():
        return inner
    return run_dir


def resume(run_dir, spec: Optional[RunSpec] = None, *, replicas: Optional[int] = None,
           out_dir: Optional[str] = None, progress: bool = True, checkpoint_every: Optional[int] = None,
           chunk_hook: Optional[Callable] = None, overwrite: bool = False, sampler: Optional[dict] = None,
           devices: Optional[int] = None) -> dict:
    """Continue a run from its latest checkpoint (bit-identical to an uninterrupted run).

    Args:
        run_dir: the run's output folder (holding ``checkpoints/``); the top folder of a size
            scan in the grouped layout resumes with :func:`hsjax.studies.resume_size_scan`.
        spec: optional scene file; it must describe the same run (physics, seed, replicas, init,
            protocols, strategy and dtype) as the checkpoint; its neighbour list and skin may differ
            (the run continues with the file's, bit-identically).
        replicas: optional, checked against the checkpoint like ``spec``.
        out_dir: where to write the outputs (default ``run_dir``; another folder must not
            hold another run, unless ``overwrite``).
        checkpoint_every: override the interval (default: the checkpoint's).
        sampler: trajectory-neutral sampler options to continue with (``neighbour_list``,
            ``neighbour_skin``; see :class:`~hsjax.settings.SamplerOptions`): the ensemble's
            neighbour structure is rebuilt for them from the restored positions.
        devices: local devices to split the members over (None: all); any count continues the
            run bit-identically, whatever count it was started with.

    Raises:
        CheckpointError: no checkpoint, a corrupt one, or one that belongs to another run.
    """
    _check_devices(devices)
    if outputs.is_grouped_scan(run_dir):
        # a grouped scan's jobs are built by hsjax.studies (which builds on this module)
        raise ckpt_lib.CheckpointError(
            f"--resume {os.fspath(run_dir)!r}: a size scan in the grouped layout; resume it with "
            "hsjax.studies.resume_size_scan (or hsjax run --resume), which resumes every job's folder")
    return resume_job_outcome(run_dir, spec, replicas=replicas, out_dir=out_dir, progress=progress,
                              checkpoint_every=checkpoint_every, chunk_hook=chunk_hook, overwrite=overwrite,
                              sampler=sampler, devices=devices)[0]


def resume_job_outcome(run_dir, spec=None, *, replicas=None, out_dir=None, progress=True, checkpoint_every=None,
                       chunk_hook=None, overwrite=False, parent=None, name=None, sampler=None, devices=None):
    """:func:`resume` of one job's folder, returning ``(summary, job)``. With ``parent`` (a
    resumed study's folder) the job's folder is ``parent.child(name)``."""
    folder = checkpoint_folder(run_dir)
    checkpointer = ckpt_lib.Checkpointer(folder)
    tree, meta = checkpointer.restore()
    recipe = meta["recipe"]
    where = f"--resume {os.fspath(run_dir)!r}"
    if recipe_fingerprint(recipe) != meta.get("fingerprint"):
        raise ckpt_lib.CheckpointError(f"{where}: the checkpoint's recipe does not match its fingerprint (corrupt)")
    if spec is not None:
        mine = dict(spec_to_dict(spec, replicas=replicas or recipe.get("replicas")),
                    trace_every=recipe.get("trace_every"))
        if run_fingerprint(mine) != run_fingerprint(recipe):
            diff = _differences(json.loads(json.dumps(_must_match(recipe), default=_plain)),
                                json.loads(json.dumps(_must_match(mine), default=_plain)))
            raise ckpt_lib.CheckpointError(
                f"{where}: the checkpoint belongs to another scene or run; it differs in "
                + "; ".join(diff[:6]) + (" ..." if len(diff) > 6 else ""))
    elif replicas is not None and int(replicas) != int(recipe.get("replicas", replicas)):
        raise ckpt_lib.CheckpointError(f"{where}: the checkpoint has {recipe.get('replicas')} replicas, "
                                       f"not {replicas}")
    scene, recipe = _resumed_scene(recipe, meta, spec, sampler, where)
    ens = ckpt_lib.ensemble_from_tree(scene, tree["ensemble"], meta["ensemble"])
    neutral = settings_lib.SamplerOptions.TRAJECTORY_NEUTRAL
    if any(meta["ensemble"]["scene"].get(k) != scene.to_dict()[k] for k in neutral):
        ens = run_lib.reallocate(ens)  # another kernel: its neighbour structure, from the restored state
    protocols = []
    for entry in recipe["protocol"]:
        entry = dict(entry)
        protocols.append(ProtocolSpec(kind=entry.pop("kind"), options=entry))
    if parent is not None:
        out_folder = parent.child(name)
    elif out_dir is None or os.path.abspath(out_dir) == os.path.abspath(run_dir):
        out_folder = outputs.RunFolder(run_dir, option="--resume", resuming=True).claim()
    else:  # the outputs go elsewhere; the checkpoints stay where they are
        out_folder = outputs.RunFolder(out_dir, overwrite=overwrite).claim()
    every = meta.get("checkpoint_every", 0) if checkpoint_every is None else checkpoint_every
    job = _Job(ens, protocols, recipe=recipe, folder=out_folder, progress=progress,
               trace_every=int(meta.get("trace_every", recipe.get("trace_every", 100))),
               checkpoint_every=every, chunk_hook=chunk_hook, checkpoint_dir=folder, devices=devices)
    job.load(tree, meta)
    with outputs.aborting(out_folder):
        return job.run(), job
