import math

import numpy as np
import pytest

from hsjax.config import ConfigError, parse_config
from hsjax.scene import Scene, SceneError, thesis_scene


def test_thesis_scene_defaults():
    scene = thesis_scene()
    assert scene.num_spheres == 1000
    assert np.allclose(np.asarray(scene.box), [3.0, 3.0, 5.0])
    assert scene.periodic == (True, True, False)
    assert scene.monodisperse and scene.has_gravity and not scene.thermal and not scene.has_ceiling
    assert math.isclose(float(scene.max_move), 0.05, rel_tol=1e-6)
    # skin must cover two trial reaches within one sweep
    assert scene.neighbour_skin > 2 * math.sqrt(3) * 0.05


def test_masses_default_to_cube_of_diameter():
    scene = Scene.create(3, (5.0, 5.0, 5.0), diameters=[1.0, 0.5, 1.0])
    assert np.allclose(np.asarray(scene.masses), [1.0, 0.125, 1.0])
    assert not scene.monodisperse
    assert float(scene.reference_diameter) == 1.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(n=0), "n"),
        (dict(n=2.5), "n"),
        (dict(n=True), "n"),
        (dict(box=(3.0, 3.0)), "box"),
        (dict(box=(3.0, -1.0, 5.0)), "box[1]"),
        (dict(box=(3.0, float("nan"), 5.0)), "box[1]"),
        (dict(box=(3.0, 3.0, float("inf"))), "box[2]"),
        (dict(box=(0.0, 3.0, 5.0)), "box[0]"),
        (dict(diameter=-0.3), "diameter"),
        (dict(diameter=float("nan")), "diameter"),
        (dict(diameter="big"), "diameter"),
        (dict(box=(0.2, 3.0, 5.0)), "box"),
        (dict(n=10**6), "n"),
        (dict(temperature=-1.0), "temperature"),
        (dict(temperature=float("inf")), "temperature"),
        (dict(max_move=0.0), "max_move"),
        (dict(max_move=0.2), "max_move"),
        (dict(gravity_strength=-2.0), "gravity_strength"),
        (dict(dtype="float16"), "dtype"),
        (dict(strategy="random"), "strategy"),
        (dict(periodic=(True, True)), "periodic"),
        (dict(periodic=(True, "yes", False)), "periodic"),
        (dict(periodic=(True, True, True)), "gravity"),
        (dict(periodic=(True, True, True), gravity=False, ceiling=4.0), "ceiling"),
        (dict(ceiling=0.1), "ceiling"),
        (dict(neighbour_skin=0.01), "neighbour_skin"),
        (dict(thermal=False, temperature=1.0), "thermal"),
    ],
)
def test_invalid_scene_names_the_field(kwargs, field):
    args = dict(n=10, box=(3.0, 3.0, 5.0), diameter=0.3)
    args.update(kwargs)
    n, box = args.pop("n"), args.pop("box")
    with pytest.raises(SceneError) as info:
        Scene.create(n, box, **args)
    assert str(info.value).startswith(field), str(info.value)


def test_diameters_shape_and_sign_checked():
    with pytest.raises(SceneError, match=r"^diameters: expected shape \(3,\)"):
        Scene.create(3, (3.0, 3.0, 3.0), diameters=[0.3, 0.3])
    with pytest.raises(SceneError, match="^diameters: every entry must be > 0"):
        Scene.create(2, (3.0, 3.0, 3.0), diameters=[0.3, -0.3])
    with pytest.raises(SceneError, match="^diameter: give either"):
        Scene.create(2, (3.0, 3.0, 3.0), 0.3, diameters=[0.3, 0.3])


def test_float64_needs_x64():
    import jax

    previous = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(SceneError, match="^dtype: float64 needs 64-bit JAX"):
            Scene.create(10, (3.0, 3.0, 5.0), 0.3, dtype="float64")
    finally:
        jax.config.update("jax_enable_x64", previous)


def test_small_periodic_box_allowed_down_to_one_diameter():
    scene = Scene.create(1, (0.3, 0.3, 5.0), 0.3, max_move=0.05)
    assert scene.neighbour_skin > 2 * np.sqrt(3) * 0.05
    with pytest.raises(SceneError, match="^box: Lx = 0.29 is narrower"):
        Scene.create(1, (0.29, 0.3, 5.0), 0.3, max_move=0.05)
    with pytest.raises(SceneError, match="^strategy: checkerboard needs"):
        Scene.create(1, (0.5, 0.6, 5.0), 0.3, max_move=0.05, strategy="checkerboard")


def test_replace_revalidates():
    scene = thesis_scene()
    hot = scene.replace(temperature=2.0)
    assert hot.thermal and float(hot.temperature) == 2.0
    with pytest.raises(SceneError, match="^max_move"):
        scene.replace(max_move=1.0)


def _toml(**extra):
    data = dict(n=20, box=[3.0, 3.0, 5.0], diameter=0.3)
    data.update(extra)
    return data


@pytest.mark.parametrize(
    "data, message",
    [
        (dict(n=20, box=[3.0, 3.0, 5.0], diameter=0.3, colour="red"), "unknown key"),
        (dict(box=[3.0, 3.0, 5.0], diameter=0.3), "^n: missing"),
        (_toml(seed=-1), "^seed"),
        (_toml(seed=1.5), "^seed"),
        (_toml(replicas=0), "^replicas"),
        (_toml(periodic="yes"), "^periodic"),
        (_toml(dtype=64), "^dtype"),
        (_toml(init={"method": "magic"}), "^init.method"),
        (_toml(init={"method": "random", "spacing": 1.0}), "^init: unknown key"),
        (_toml(init={"method": "file"}), "^init.path"),
        (_toml(init={"method": "file", "path": "/nonexistent/positions.npz"}), "^init.path: no such file"),
        (_toml(init={"method": "layered", "layers": [1, 2]}), "^init.layers"),
        (_toml(init={"method": "lattice", "spacing": -1.0}), "^init.spacing"),
        (_toml(init="random"), "^init: expected a table"),
        (_toml(protocol=[]), "^protocol"),
        (_toml(protocol=[{"sweeps": 10}]), r"^protocol\[0\].kind: missing"),
        (_toml(protocol=[{"kind": "dance"}]), r"^protocol\[0\].kind: must be one of"),
        (_toml(protocol=[{"kind": "sample", "sweeps": -5}]), r"^protocol\[0\].sweeps"),
        (_toml(protocol=[{"kind": "sample", "every": 0}]), r"^protocol\[0\].every"),
        (_toml(protocol=[{"kind": "sample", "sweeps": 10, "speed": 2}]), r"^protocol\[0\]: unknown key"),
        (_toml(protocol=[{"kind": "pour", "criterion": "vibes"}]), r"^protocol\[0\].criterion"),
        (_toml(protocol=[{"kind": "pour", "tolerance": -1.0}]), r"^protocol\[0\].tolerance"),
        (_toml(protocol=[{"kind": "pour", "window": 0}]), r"^protocol\[0\].window"),
        (_toml(periodic=[True, True, True], gravity=False, protocol=[{"kind": "pour"}]), r"^protocol\[0\].kind: 'pour' needs"),
        (_toml(temperature=-3.0), "^temperature"),
        (_toml(box=[3.0, 3.0]), "^box"),
    ],
)
def test_invalid_scene_file(data, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(data)


def test_valid_scene_file_round_trip():
    spec = parse_config(_toml(seed=3, temperature=0.5, protocol=[{"kind": "pour", "window": 100},
                                                                 {"kind": "sample", "sweeps": 50, "every": 10}]))
    assert spec.seed == 3 and spec.scene.thermal
    assert [p.kind for p in spec.protocols] == ["pour", "sample"]
    assert spec.protocols[1].options == dict(sweeps=50, equilibrate=0, every=10)


def test_neighbour_list_choice_is_validated_and_picks_the_kernel():
    from hsjax import initial, neighbours

    with pytest.raises(SceneError, match="^neighbour_list: must be one of"):
        Scene.create(10, (3.0, 3.0, 5.0), 0.3, neighbour_list="cells")
    with pytest.raises(SceneError, match="^neighbour_list: 'all_pairs' exists for strategy 'sequential' only"):
        Scene.create(10, (3.0, 3.0, 5.0), 0.3, neighbour_list="all_pairs", strategy="checkerboard")
    small = Scene.create(64, (3.0, 3.0, 5.0), 0.3, temperature=1.0)
    pos = initial.random_insertion(small, 0)
    assert neighbours.allocate(small, pos).capacity == 0  # auto: small and thermal
    assert neighbours.allocate(small.replace(neighbour_list="verlet"), pos).capacity > 0
    assert neighbours.allocate(small.replace(strategy="checkerboard"), pos).capacity > 0
    cold = small.replace(temperature=0.0)  # a settled athermal bed: the list, unless batched
    assert neighbours.allocate(cold, pos).capacity > 0
    assert neighbours.allocate(cold, np.stack([pos] * 8)).capacity == 0
    assert neighbours.allocate(cold, np.stack([pos] * 128)).capacity > 0  # N B > 4096
    large = Scene.create(neighbours.ALL_PAIRS_MAX_SPHERES + 1, (3.0, 3.0, 5.0), 0.3, temperature=1.0)
    big_pos = initial.random_insertion(large, 0)
    assert neighbours.allocate(large, big_pos).capacity > 0
    assert neighbours.allocate(large.replace(neighbour_list="all_pairs"), big_pos).capacity == 0
    spec = parse_config(dict(n=64, box=[3.0, 3.0, 5.0], diameter=0.3, neighbour_list="verlet"))
    assert spec.scene.neighbour_list == "verlet"
    with pytest.raises(ConfigError, match="^neighbour_list: expected a string"):
        parse_config(dict(n=64, box=[3.0, 3.0, 5.0], diameter=0.3, neighbour_list=1))
