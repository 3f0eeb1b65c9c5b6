"""One packing's sweep: the compacted kernel against the one-trial-per-step kernel, same inputs.

The thesis pour (N = 1000, d = 0.3, athermal, delta = 0.05): a sweep of one packing runs either
``hsjax.compacted.compacted_sweep`` (walls and energy test for all N visits first, the neighbour
test for the survivors only; what ``hsjax pour`` runs for one packing) or
``hsjax.sequential.ensemble_core`` (every visit one ``lax.scan`` step; the ensemble kernel at
B = 1). With ``--members B`` the same for B packings sharing each sweep's visiting order:
``hsjax.compacted.compacted_ensemble`` (the compacted kernel member after member, what an
ensemble runs) against ``ensemble_core`` stepping all members in lockstep. Both get the same random numbers and the same list and must return the same positions
(checked before timing). Timed on two states: the random-insertion start (a falling gas) and a
bed settled for ``--settle`` sweeps. The random numbers are drawn outside the timed call;
``rng`` is their own cost per sweep. Rounds are interleaved so load changes hit every variant
alike; medians are printed.

    python3 experiments/profile_kernels.py [--settle 4000] [--repeats 7] [--members 8]
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from hsjax import compacted, initial, run, sequential
from hsjax import metropolis as mp
from hsjax.scene import thesis_scene
from hsjax.state import default_params

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settle", type=int, default=4000, help="sweeps of the settled state")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=20, help="sweeps per timed round")
    parser.add_argument("--members", type=int, default=1,
                        help="packings B sharing the visiting order (B > 1: the lockstep kernel against the "
                             "compacted kernel member after member)")
    parser.add_argument("--out", default=None,
                        help="CSV (default results/profile_kernels.csv, or profile_kernels_B<members>.csv)")
    args = parser.parse_args(argv)
    if args.members < 1:
        parser.error(f"--members: expected an integer >= 1, got {args.members}")
    if args.out is None:
        name = "profile_kernels.csv" if args.members == 1 else f"profile_kernels_B{args.members}.csv"
        args.out = os.path.join(HERE, "results", name)
    scene = thesis_scene()
    members = args.members
    params = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(jnp.asarray(v), (members,)), default_params(scene))
    starts = np.stack([np.asarray(initial.random_insertion(scene, k)) for k in range(members)])
    states = {"falling start": run.make_ensemble(scene, starts, seed=0)}
    settled = run.run_sweeps(states["falling start"], args.settle, chunk=500).ensemble
    states[f"settled ({args.settle} sweeps)"] = run.make_ensemble(
        scene, np.asarray(settled.state.positions), seed=0)
    ens0 = states["falling start"]
    draw = jax.jit(lambda s: mp.ensemble_randomness(scene, ens0.order_key, ens0.member_keys, s, params.max_move))
    rows = []
    for label, ens in states.items():
        st = ens.state
        order, disp, log_u = draw(jnp.int32(0))

        @jax.jit
        def one_step(pos, order, disp, log_u, st=st, ens=ens):
            return sequential.ensemble_core(scene, order, disp, log_u, pos, st.active, st.neighbours,
                                            ens.diameters, ens.weights, params)

        @jax.jit
        def packed(pos, order, disp, log_u, st=st, ens=ens):
            return compacted.compacted_ensemble(scene, order, disp, log_u, pos, st.active, st.neighbours,
                                                ens.diameters, ens.weights, params)

        pos = st.positions
        a, acc_a = one_step(pos, order, disp, log_u)
        b, acc_b = packed(pos, order, disp, log_u)
        assert np.array_equal(np.asarray(a), np.asarray(b)) and np.array_equal(np.asarray(acc_a), np.asarray(acc_b))
        calls = {"one trial per step": lambda: one_step(pos, order, disp, log_u),
                 "compacted": lambda: packed(pos, order, disp, log_u),
                 "rng": lambda: draw(jnp.int32(0))}
        times = {k: [] for k in calls}
        for _ in range(args.repeats):
            for name, call in calls.items():
                jax.block_until_ready(call())
                tick = time.perf_counter()
                for _ in range(args.calls):
                    out = call()
                jax.block_until_ready(out)
                times[name].append((time.perf_counter() - tick) / args.calls)
        base = float(np.median(times["one trial per step"]))
        for name, values in times.items():
            med = float(np.median(values))
            rows.append({"members": members, "state": label, "kernel": name, "ms_per_sweep": round(1e3 * med, 4),
                         "speedup_vs_one_trial_per_step": round(base / med, 3) if name != "rng" else "",
                         "accepted": int(np.sum(acc_a)), "capacity": ens.spec.capacity})
            print(f"{label:28s} {name:20s} {1e3 * med:8.3f} ms/sweep"
                  + (f"  {base / med:5.2f}x" if name != "rng" else ""))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load {load}; -> {args.out}")


if __name__ == "__main__":
    main()
