"""Pour one ensemble split over several processes (one per GPU, or per node) and gather it.

Every process runs this script with the same scene file and replica count. Each builds and pours
only its own block of members (``hsjax.parallel.build_local_ensemble``: the global ensemble's keys,
sliced; its block sharded over the process's local devices), then the final packings are
gathered over JAX's distributed runtime and process 0 writes them. Member ``b`` is bit-identical
to member ``b`` of ``hsjax run SCENE --replicas B`` (the same keys and start configurations,
see ``hsjax.jobs.execute``).

    # two processes on one machine (CPU or two GPUs)
    python experiments/distributed_pour.py scene.toml --replicas 64 --out pour.npz \\
        --coordinator localhost:12355 --num-processes 2 --process-id 0 &
    python experiments/distributed_pour.py scene.toml --replicas 64 --out pour.npz \\
        --coordinator localhost:12355 --num-processes 2 --process-id 1

    # SLURM, 4 GPUs per node, one task per GPU: jax.distributed.initialize() reads SLURM_*
    # itself and gives task SLURM_LOCALID the GPU of that number (all 4 must be visible)
    srun --nodes=2 --ntasks-per-node=4 --gres=gpu:4 python experiments/distributed_pour.py \\
        scene.toml --replicas 512 --out pour.npz

The coordinator, process count and process id may also come from ``HSJAX_COORDINATOR``,
``HSJAX_NUM_PROCESSES`` and ``HSJAX_PROCESS_ID``; with none of them given (and no ``--single``),
``jax.distributed.initialize()`` auto-detects the cluster (SLURM, Open MPI, TPU).

The pour's options come from the scene file's first ``[[protocol]]`` of kind ``"pour"`` (its
criterion, window, tolerance, eps, max_sweeps, fortran_mean, chunk).

Output (``--out``, ``.npz``, written by process 0): positions (B, N, 3), active (B, N), passes,
converged, energy (B,) [m_ref g d_ref units, as ``protocols.member_energies``], process_sweeps,
process_members (P,), scene (JSON of ``Scene.to_dict``) and wall (P,) seconds per process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("scene", help="scene file (TOML, see hsjax.config)")
    p.add_argument("--replicas", type=int, default=None, help="global ensemble size B (default: the file's)")
    p.add_argument("--out", required=True, help="output .npz (written by process 0)")
    p.add_argument("--coordinator", default=os.environ.get("HSJAX_COORDINATOR"),
                   help="host:port of process 0's coordinator service")
    p.add_argument("--num-processes", type=int, default=_env_int("HSJAX_NUM_PROCESSES"))
    p.add_argument("--process-id", type=int, default=_env_int("HSJAX_PROCESS_ID"))
    p.add_argument("--local-device-ids", default=os.environ.get("HSJAX_LOCAL_DEVICE_IDS"),
                   help="comma-separated local GPU ids this process uses (default: JAX's choice; under "
                        "SLURM auto-detection that is the one GPU number SLURM_LOCALID)")
    p.add_argument("--init-timeout", type=int, default=300,
                   help="seconds to wait for every process to join (default 300)")
    p.add_argument("--single", action="store_true",
                   help="do not start the distributed runtime (one process, all local devices)")
    p.add_argument("--progress", action="store_true", help="progress bar on process 0")
    return p


def _env_int(name):
    value = os.environ.get(name)
    return None if value in (None, "") else int(value)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    if not args.single:
        given = [args.coordinator, args.num_processes, args.process_id]
        if any(v is not None for v in given) and any(v is None for v in given):
            raise SystemExit("--coordinator, --num-processes and --process-id: give all three or none "
                             "(none: auto-detect SLURM / Open MPI)")
        if args.num_processes is not None and args.num_processes < 1:
            raise SystemExit(f"--num-processes: expected >= 1, got {args.num_processes}")
        if args.process_id is not None and not 0 <= args.process_id < args.num_processes:
            raise SystemExit(f"--process-id: expected an integer in [0, {args.num_processes}), "
                             f"got {args.process_id}")
        local_ids = None
        if args.local_device_ids:
            try:
                local_ids = [int(v) for v in args.local_device_ids.split(",")]
            except ValueError:
                raise SystemExit(f"--local-device-ids: expected comma-separated integers, got "
                                 f"{args.local_device_ids!r}") from None
        # Must precede any JAX computation (it fixes the process's device list).
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                   local_device_ids=local_ids, initialization_timeout=args.init_timeout)

    import numpy as np

    from hsjax import config, jobs, parallel, protocols

    spec = config.load_scene_file(args.scene)
    batch = int(args.replicas or spec.replicas)
    if batch < 1:
        raise SystemExit(f"--replicas: expected >= 1, got {batch}")
    pours = [p for p in spec.protocols if p.kind == "pour"]
    if not pours:
        raise SystemExit(f"{args.scene}: needs a [[protocol]] of kind \"pour\"")
    options = dict(pours[0].options)
    scene = spec.scene
    rank, count = jax.process_index(), jax.process_count()

    local, members = parallel.build_local_ensemble(
        scene, batch, spec.seed, lambda b, key: jobs.initial_positions(scene, spec.init, key))
    print(f"process {rank}/{count}: members {members[:1].tolist()}..{members[-1:].tolist()} "
          f"({members.size} real, {local.size} slots) on {len(jax.local_devices())} device(s)",
          file=sys.stderr, flush=True)
    tick = time.perf_counter()
    result = protocols.pour(local, progress=args.progress and rank == 0, **options)
    wall = time.perf_counter() - tick
    ens = result.run.ensemble
    gathered = parallel.gather_members(
        dict(positions=ens.state.positions, active=ens.state.active, passes=result.passes,
             converged=result.converged, energy=protocols.member_energies(ens)), batch)
    per_process = parallel.allgather_host(np.asarray([result.sweeps, members.size, wall], np.float64))
    if rank == 0:
        np.savez(args.out, **gathered, process_sweeps=per_process[:, 0].astype(np.int64),
                 process_members=per_process[:, 1].astype(np.int64), wall=per_process[:, 2],
                 scene=json.dumps(scene.to_dict()))
        print(f"wrote {args.out}: {batch} members, {int(gathered['converged'].sum())} converged, "
              f"sweeps per process {per_process[:, 0].astype(int).tolist()}", file=sys.stderr)
    if not args.single and count > 1:
        jax.distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
