"""Typed protocol settings (one home for the defaults) and sampler options (kept out of what a
resume must match): a run checkpointed with one neighbour kernel resumes bit-identically with the
other, and a resume with another strategy or dtype is refused, naming the option."""

import inspect
import json

import numpy as np
import pytest

from hsjax import checkpoint, config, jobs, protocols, studies
from hsjax.cli import main
from hsjax.config import ConfigError, load_scene_file
from hsjax.settings import (
    SIZE_SCAN_MAX_SWEEPS,
    AnnealSettings,
    PourSettings,
    SamplerOptions,
    SampleSettings,
    ShakeSettings,
    size_scan_pour,
)

SCENE = """
n = 40
box = [1.5, 1.5, 3.0]
diameter = 0.3
seed = 7
replicas = 2
neighbour_list = "{kernel}"

[[protocol]]
kind = "pour"
window = 50
max_sweeps = 200
chunk = 50

[[protocol]]
kind = "sample"
sweeps = 100
every = 50
chunk = 50  # two chunks, so that a run can stop inside the sample
"""


# ----------------------------------------------------------------------------- settings
def test_every_default_has_one_home():
    pour = PourSettings()
    assert config.POUR_DEFAULTS == dict(criterion=pour.criterion, window=pour.window, tolerance=pour.tolerance,
                                        eps=pour.eps, max_sweeps=pour.max_sweeps)
    for function in (protocols.pour, protocols.shake, protocols.pour_monitor):
        signature = inspect.signature(function).parameters
        for key in ("criterion", "window", "tolerance", "eps", "max_sweeps", "fortran_mean"):
            assert signature[key].default == getattr(pour, key), (function.__name__, key)
    shake = inspect.signature(protocols.shake).parameters
    for key in ("amplitude", "cycles", "passes", "stop_when_stalled", "min_rise", "patience"):
        assert shake[key].default == getattr(ShakeSettings(), key)
    assert inspect.signature(protocols.anneal).parameters["chunk"].default == AnnealSettings().chunk
    sample = inspect.signature(protocols.sample).parameters
    assert (sample["equilibrate"].default, sample["every"].default) == (SampleSettings().equilibrate,
                                                                        SampleSettings().every)
    # the size scan's own pour: named, with its reason, and what a scan without protocols runs
    assert size_scan_pour().to_options() == dict(window=pour.window, tolerance=pour.tolerance,
                                                 max_sweeps=SIZE_SCAN_MAX_SWEEPS)
    assert "SIZE_SCAN_MAX_SWEEPS" in inspect.getsource(studies.size_scan)


def test_settings_validate_and_give_the_options_dict_of_before():
    pour = PourSettings.from_mapping({"window": 100, "max_sweeps": 300}, where="protocol[0]")
    assert pour.window == 100 and pour.tolerance == PourSettings().tolerance
    assert pour.to_options() == {"window": 100, "max_sweeps": 300}  # only the keys given
    assert SampleSettings.from_mapping({"sweeps": 10}).to_options() == dict(sweeps=10, equilibrate=0, every=100)
    with pytest.raises(ConfigError, match=r"^protocol\[2\]\.window: must be >= 1, got 0"):
        PourSettings.from_mapping({"window": 0}, where="protocol[2]")
    with pytest.raises(ConfigError, match=r"^--eps: only the 'thesis' criterion reads it"):
        PourSettings.from_mapping({"eps": 1e-5}, name=lambda key: f"--{key}")
    with pytest.raises(ConfigError, match="^tolerance: must be >= 0"):
        PourSettings(tolerance=-1.0)
    with pytest.raises(ConfigError, match="^patience: acts only with stop_when_stalled"):
        ShakeSettings(patience=3)
    spec = config.parse_config(dict(n=8, box=[3.0, 3.0, 5.0], diameter=0.3,
                                    protocol=[{"kind": "shake", "passes": 20, "cycles": 2}]))
    assert spec.protocols[0].options == {"cycles": 2, "passes": 20}


def test_sampler_options_are_apart_from_the_physics():
    scene = config.parse_config(dict(n=8, box=[3.0, 3.0, 5.0], diameter=0.3, neighbour_list="verlet")).scene
    options = scene.sampler_options()
    assert options == SamplerOptions(neighbour_list="verlet", neighbour_skin=scene.neighbour_skin)
    assert not set(scene.physics_dict()) & set(SamplerOptions.fields())
    other = scene.with_options(dict(neighbour_list="all_pairs"))
    assert other.physics_dict() == scene.physics_dict() and other.neighbour_list == "all_pairs"
    recipe = config.spec_to_dict(config.parse_config(dict(n=8, box=[3.0, 3.0, 5.0], diameter=0.3)))
    assert recipe["sampler"] == scene.with_options(dict(neighbour_list="auto")).sampler_options().to_dict()
    # the fingerprint a resume checks ignores the neighbour list and skin, not strategy or dtype
    for key, value in (("neighbour_list", "all_pairs"), ("neighbour_skin", 1.0)):
        changed = dict(recipe, sampler=dict(recipe["sampler"], **{key: value}))
        assert jobs.run_fingerprint(changed) == jobs.run_fingerprint(recipe)
        assert jobs.recipe_fingerprint(changed) != jobs.recipe_fingerprint(recipe)
    for key, value in (("strategy", "checkerboard"), ("dtype", "float64")):
        changed = dict(recipe, sampler=dict(recipe["sampler"], **{key: value}))
        assert jobs.run_fingerprint(changed) != jobs.run_fingerprint(recipe)
    # a recipe written before the sampler had its own table keeps its options at the top level
    old = dict({k: v for k, v in recipe.items() if k != "sampler"}, **recipe["sampler"])
    assert jobs.run_fingerprint(old) == jobs.run_fingerprint(recipe)


# ----------------------------------------------------------------------------- resume across kernels
@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("settings")


def _scene_file(folder, kernel):
    path = folder / f"{kernel}.toml"
    path.write_text(SCENE.format(kernel=kernel))
    return path


@pytest.fixture(scope="module")
def uninterrupted(folder):
    out = folder / "uninterrupted"
    jobs.execute(load_scene_file(_scene_file(folder, "verlet")), str(out), progress=False)
    return out


def _interrupted(folder, kernel, stop_at, name="interrupted"):
    out = folder / f"{name}-{kernel}"
    chunks = []

    def hook(job):
        chunks.append(job.done)
        if len(chunks) == stop_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jobs.execute(load_scene_file(_scene_file(folder, kernel)), str(out), progress=False,
                     checkpoint_every=50, chunk_hook=hook)
    assert not (out / "final.npz").exists()
    return out


def _same_run(a, b):
    with np.load(a / "final.npz") as x, np.load(b / "final.npz") as y:
        assert np.array_equal(x["positions"], y["positions"])
    assert (a / "trace.csv").read_text() == (b / "trace.csv").read_text()
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["protocols"] == sb["protocols"] and sa["trial_moves"] == sb["trial_moves"]


def test_verlet_checkpoint_resumes_with_all_pairs_bit_identically(folder, uninterrupted):
    out = _interrupted(folder, "verlet", stop_at=2)  # inside the pour
    assert main(["run", "--resume", str(out), "--neighbour-list", "all_pairs", "--no-progress", "--json"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"]["neighbour_list"] == "all_pairs"
    _, meta = checkpoint.Checkpointer(str(out / "checkpoints")).restore()
    assert meta["ensemble"]["spec"]["capacity"] == 0  # rebuilt for the list-free kernel
    assert meta["recipe"]["sampler"]["neighbour_list"] == "all_pairs"
    _same_run(out, uninterrupted)


def test_all_pairs_checkpoint_resumes_with_verlet_bit_identically(folder, uninterrupted):
    out = _interrupted(folder, "all_pairs", stop_at=5)  # inside the sample
    # a scene file may differ from the checkpoint in the neighbour kernel only
    spec = load_scene_file(_scene_file(folder, "verlet"))
    capacities = []
    jobs.resume(out, spec, progress=False, chunk_hook=lambda job: capacities.append(job.ens.spec.capacity))
    assert capacities and min(capacities) > 0  # the ensemble was rebuilt with a Verlet list
    assert json.loads((out / "summary.json").read_text())["scene"]["neighbour_list"] == "verlet"
    _same_run(out, uninterrupted)


def test_resume_with_another_strategy_or_dtype_is_refused(folder, capsys):
    out = _interrupted(folder, "verlet", stop_at=1, name="refused")
    other = folder / "checkerboard.toml"
    other.write_text(SCENE.format(kernel="auto").replace('neighbour_list = "auto"', 'strategy = "checkerboard"'))
    assert main(["run", str(other), "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "another scene or run" in err and 'sampler.strategy: checkpoint "sequential", now "checkerboard"' in err
    for key, value in (("dtype", "float64"), ("strategy", "checkerboard")):
        with pytest.raises(checkpoint.CheckpointError, match=f"{key} changes the trajectory"):
            jobs.resume(out, progress=False, sampler={key: value})
    assert main(["run", str(_scene_file(folder, "verlet")), "--out", str(folder / "new"),
                 "--neighbour-list", "all_pairs", "--no-progress"]) == 2
    assert "--neighbour-list: picks what a resumed run" in capsys.readouterr().err
