"""Pour, shake and anneal on a small thermal scene; schedules and their tables.

Every test reuses one scene (N = 120, d = 0.3, a 4 d x 4 d floor, thermal so that the same
compiled kernel runs T* = 0 and T* > 0), two members and chunks of 50 sweeps, so the whole
file compiles the chunk twice (with and without the pour monitor). "A member of a K-schedule batch
equals its schedule run alone" is tested in test_studies (on the padded scan's ensemble).
"""

import dataclasses

import numpy as np
import pytest

from hsjax import initial, protocols, run, schedules
from hsjax.config import ConfigError, parse_config
from hsjax.scene import Scene

N, D, BOX = 120, 0.3, (1.2, 1.2, 4.5)
CHUNK = 50


def small_scene(**kw):
    return Scene.create(N, BOX, D, thermal=True, **kw)


@pytest.fixture(scope="module")
def bed():
    """Two members poured from a random gas (plateau criterion, per member)."""
    scene = small_scene()
    starts = np.stack([initial.random_insertion(scene, s) for s in (11, 12)])
    ens = run.make_ensemble(scene, starts, seed=4)
    result = protocols.pour(ens, window=CHUNK, tolerance=5e-3, max_sweeps=3000, chunk=CHUNK)
    return result


def test_pour_settles_each_member_on_its_own(bed):
    assert bed.converged.all()
    assert bed.passes[0] != bed.passes[1]  # each member its own pass count
    energy = bed.run.infos["potential_energy"]
    assert np.all(np.diff(energy, axis=0) <= 0)  # T* = 0: the energy never rises
    early = int(np.argmin(bed.passes))
    tail = energy[bed.passes[early]:, early]
    assert len(tail) > 0 and np.all(tail == tail[0])  # a converged member is frozen
    for p in np.asarray(bed.run.ensemble.state.positions):
        assert initial.check_configuration(bed.run.ensemble.scene, p)["overlaps"] == 0


def test_pour_settings_do_not_recompile(bed):
    ens = bed.run.ensemble
    protocols.pour(ens, window=CHUNK, tolerance=5e-3, max_sweeps=60, chunk=CHUNK)
    before = run.TRACE_COUNTER["chunk"]
    # other window, tolerance and cap: traced monitor leaves, the same compiled chunk
    res = protocols.pour(ens, window=30, tolerance=1e-4, max_sweeps=75, chunk=CHUNK)
    assert run.TRACE_COUNTER["chunk"] == before
    for passes, converged in zip(res.passes, res.converged):  # the new window and cap were used
        assert (converged and passes % 30 == 0) or (not converged and passes == 75)


def test_shake_cycle_starts_exactly_one_amplitude_higher(bed):
    ens = bed.run.ensemble
    amplitude = 0.05
    before = np.asarray(ens.state.positions)
    res = protocols.shake(ens, amplitude=amplitude, cycles=1, passes=1, chunk=CHUNK)
    after = np.asarray(res.run.ensemble.state.positions)
    lifted = before[..., 2] + np.float32(amplitude)
    delta = float(ens.scene.max_move)
    assert np.all(after[..., 2] <= lifted)  # athermal: the first sweep after the lift only falls
    assert np.all(after[..., 2] >= lifted - delta * (1 + 1e-6))
    unmoved = np.all(after[..., :2] == before[..., :2], axis=-1)
    assert unmoved.mean() > 0.2  # rejected trials sit exactly one amplitude up
    assert np.array_equal(after[..., 2][unmoved], lifted[unmoved])
    # e(1): the energy right after the lift, U + A * n / d
    e_before = protocols.member_energies(ens)
    assert np.allclose(res.lifted_energy[0], e_before + amplitude * N / D, rtol=1e-9)
    assert res.passes.tolist() == [[1, 1]]


def test_shake_cycles_record_and_never_overlap(bed):
    ens = bed.run.ensemble
    amplitude = D / 6
    res = protocols.shake(ens, cycles=3, passes=100, chunk=CHUNK)
    assert res.cycles == 3 and np.allclose(res.amplitude, amplitude)
    assert res.passes.tolist() == [[100, 100]] * 3
    assert res.packing_fraction.shape == (4, 2) and np.all(np.isfinite(res.packing_fraction))
    assert np.all((res.packing_fraction > 0.3) & (res.packing_fraction < 0.74))
    e_start = protocols.member_energies(ens)
    previous = np.vstack([e_start, res.energy[:-1]])
    assert np.allclose(res.lifted_energy, previous + amplitude * N / D, rtol=1e-9)
    assert np.allclose(res.energy[-1], protocols.member_energies(res.run.ensemble))
    energy = res.run.infos["potential_energy"]
    for c in range(3):  # within a cycle, after the lifted first sweep, the energy never rises
        cycle = energy[c * 100 : (c + 1) * 100]
        assert np.all(np.diff(cycle, axis=0) <= 0)
        assert np.all(cycle[0] > previous[c])  # the lift raised it
    final = res.run.ensemble
    for p in np.asarray(final.state.positions):
        assert initial.check_configuration(final.scene, p)["overlaps"] == 0
    assert np.array_equal(res.frames[-1], np.asarray(final.state.positions))


def test_shake_stops_members_whose_packing_fraction_stalls(bed):
    res = protocols.shake(bed.run.ensemble, cycles=4, passes=50, chunk=CHUNK, stop_when_stalled=True,
                          min_rise=1.0)  # no cycle can raise phi by 1: both stall after one cycle
    assert res.cycles == 1 and res.stalled.all()
    res = protocols.shake(bed.run.ensemble, cycles=2, passes=50, chunk=CHUNK, stop_when_stalled=True,
                          min_rise=-1.0)  # every change counts as a rise: nothing stalls
    assert res.cycles == 2 and not res.stalled.any() and res.shaken.all()


def test_shake_refuses_a_ceiling_and_bad_amplitudes(bed):
    lidded = Scene.create(N, BOX, D, thermal=True, ceiling=4.5)
    ens = dataclasses.replace(bed.run.ensemble, scene=lidded)
    with pytest.raises(ValueError, match="^shake: the scene has a ceiling"):
        protocols.shake(ens, cycles=1, passes=1)
    with pytest.raises(ValueError, match="amplitude"):
        protocols.shake(bed.run.ensemble, amplitude=-0.1, cycles=1, passes=1)
    base = dict(n=N, box=list(BOX), diameter=D, ceiling=4.5, protocol=[{"kind": "shake"}])
    with pytest.raises(ConfigError, match="free top"):
        parse_config(base)


def test_anneal_follows_its_table(bed):
    ens = bed.run.ensemble
    staged = schedules.stages([1.0, 0.0], [50, 50])
    smooth = schedules.exponential(1.0, 0.01, 100)
    res = protocols.anneal(ens, [staged, smooth], chunk=CHUNK)
    t = np.arange(100)
    expected = np.stack([np.where(t < 50, 1.0, 0.0), 0.01 ** (t / 99)], axis=1)
    assert res.temperatures.shape == (100, 2)
    assert np.array_equal(res.temperatures[:, 0], expected[:, 0])
    assert np.allclose(res.temperatures[:, 1], expected[:, 1], rtol=1e-5)
    # the kernel ran exactly that table: the same sweeps from an explicit params table
    manual = run.run_sweeps(ens, 100, chunk=CHUNK, table_fn=lambda first, length: run.params_table(
        ens.scene, 2, length, temperature=res.temperatures[first:first + length]))
    assert np.array_equal(np.asarray(manual.ensemble.state.positions),
                          np.asarray(res.run.ensemble.state.positions))
    energy = res.run.infos["potential_energy"][:, 0]
    assert np.any(np.diff(energy[:50]) > 0)  # T* = 1: uphill moves accepted
    assert np.all(np.diff(energy[50:]) <= 0)  # T* = 0: never uphill


def test_anneal_needs_a_thermal_scene(bed):
    athermal = Scene.create(N, BOX, D)
    ens = dataclasses.replace(bed.run.ensemble, scene=athermal)
    with pytest.raises(ValueError, match="athermal"):
        protocols.anneal(ens, schedules.constant(0.5, 10))
    with pytest.raises(ValueError, match="multiple of 3"):
        protocols.anneal(bed.run.ensemble, [schedules.constant(0.5, 10)] * 3)
    with pytest.raises(ValueError, match="equal length"):
        protocols.anneal(bed.run.ensemble, [schedules.constant(0.5, 10), schedules.constant(0.5, 20)])


def test_thesis_schedule_and_beta():
    s = schedules.thesis()
    table = s.table()
    assert s.num_sweeps == table.size == 680_000
    counts = [int(np.sum(table == t)) for t in schedules.THESIS_TEMPERATURES]
    assert counts == [60_000, 60_000, 160_000, 160_000, 120_000, 120_000]
    # the thesis's cumulative pass numbers end each stage
    for t, end in zip(schedules.THESIS_TEMPERATURES[1:], (120_000, 280_000, 440_000, 560_000, 680_000)):
        assert table[end - 1] == t and (end == 680_000 or table[end] != t)
    short = schedules.thesis(scale=0.01, hot_fraction=0.25)
    assert short.num_sweeps == 6800 and int(np.sum(short.table() == 15.81)) == 300
    custom = schedules.thesis(stage_lengths=(10, 20, 30, 40, 50), scale=1.0)
    assert custom.num_sweeps == 150
    # T* = 1 / (beta m g d): beta0 = 75.9 J^-1 at d = 0.75 in, 1.2334 g/cm^3
    assert abs(float(schedules.temperature_from_beta(75.9)) - 15.81) < 0.01
    assert np.isclose(schedules.beta_from_temperature(schedules.temperature_from_beta(1e4, 0.3), 0.3), 1e4)


def test_optax_schedules_tables_and_parsing():
    import jax.numpy as jnp

    for s in (schedules.exponential(15.81, 0.00211, 200), schedules.cosine(2.0, 0.1, 100),
              schedules.linear(1.0, 0.0, 11), schedules.piecewise(1.0, 100, [10, 50], [0.5, 0.1]),
              schedules.join([schedules.constant(1.0, 10), schedules.linear(1.0, 0.0, 11)])):
        table = s.table()
        assert table.shape == (s.num_sweeps,)
        values = np.broadcast_to(np.asarray(s.fn()(jnp.arange(s.num_sweeps))), table.shape)
        assert np.allclose(values, table, rtol=1e-5, atol=1e-7)
        assert schedules.from_dict(s.to_dict()) == s
    assert np.allclose(schedules.exponential(15.81, 0.00211, 200).table()[[0, -1]], [15.81, 0.00211], rtol=1e-5)
    assert schedules.piecewise(1.0, 100, [10, 50], [0.5, 0.1]).table()[[0, 10, 60]].tolist() == pytest.approx(
        [1.0, 0.5, 0.05])
    parsed = schedules.parse("stages:temperatures=1;0.1,lengths=10;20")
    assert parsed.table().tolist() == [1.0] * 10 + [0.1] * 20
    assert schedules.parse("thesis:scale=0.001").num_sweeps == 680
    assert schedules.parse('{"kind": "constant", "value": 2, "sweeps": 5}').table().tolist() == [2.0] * 5
    table = schedules.member_table([schedules.constant(1.0, 4), schedules.constant(2.0, 4)], [1, 0, 1])
    assert table.shape == (4, 3) and table[0].tolist() == [2.0, 1.0, 2.0]
    for bad, needle in (("warm", "kind"), ("linear:start=1,end=0", "sweeps"), ("constant:value=-1,sweeps=3", "value"),
                        ("stages:temperatures=1;2,lengths=5", "lengths")):
        with pytest.raises(schedules.ScheduleError, match=needle):
            schedules.parse(bad)


def test_scene_file_protocol_kinds():
    base = dict(n=N, box=list(BOX), diameter=D, thermal=True)
    spec = parse_config(dict(base, protocol=[
        {"kind": "pour", "criterion": "passes", "max_sweeps": 10},
        {"kind": "shake", "cycles": 3, "amplitude": 0.05, "passes": 100},
        {"kind": "anneal", "schedule": "thesis:scale=0.01"},
        {"kind": "anneal", "schedules": [{"kind": "linear", "start": 1.0, "end": 0.0, "sweeps": 1e3},
                                         "cosine:start=1,end=0,sweeps=1000"]},
        {"kind": "sample", "sweeps": 10}]))
    assert [p.kind for p in spec.protocols] == ["pour", "shake", "anneal", "anneal", "sample"]
    assert spec.protocols[2].options["schedules"][0]["kind"] == "thesis"
    assert len(spec.protocols[3].options["schedules"]) == 2
    for protocol, needle in (
            ({"kind": "shake", "lift": 1}, "unknown key"),
            ({"kind": "shake", "amplitude": 0}, "amplitude"),
            ({"kind": "anneal", "schedule": "cold"}, "schedules\\[0\\]"),
            ({"kind": "anneal", "schedules": ["constant:value=1,sweeps=10", "constant:value=1,sweeps=20"]},
             "equal lengths")):
        with pytest.raises(ConfigError, match=needle):
            parse_config(dict(base, protocol=[protocol]))
    with pytest.raises(ConfigError, match="athermal"):
        parse_config(dict(n=N, box=list(BOX), diameter=D, protocol=[{"kind": "anneal"}]))
