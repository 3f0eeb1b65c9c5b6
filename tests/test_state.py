import numpy as np

from hsjax import initial
from hsjax import neighbours as nbr_lib
from hsjax.scene import thesis_scene
from hsjax.state import ERROR_MAX_MOVE, ERROR_NEIGHBOUR_OVERFLOW, SweepError, describe_error


def test_error_bits_are_named_flags():
    assert ERROR_NEIGHBOUR_OVERFLOW == SweepError.NEIGHBOUR_OVERFLOW and ERROR_MAX_MOVE == SweepError.MAX_MOVE
    assert len({int(f) for f in SweepError}) == len(SweepError)  # one bit each
    assert describe_error(0) == "none"
    code = SweepError.NEIGHBOUR_OVERFLOW | SweepError.MAX_MOVE
    assert describe_error(int(code)) == ("neighbour-list overflow, max_move too large for the neighbour "
                                         "skin (2 sqrt(3) delta >= skin)")
    assert describe_error(64) == "none"  # unknown bits are not invented


def test_a_real_overflow_reads_as_its_flag():
    scene = thesis_scene(n=200)
    pos = initial.random_insertion(scene, 0)
    spec = nbr_lib.allocate(scene, pos)._replace(capacity=1)
    _, error = nbr_lib.build(scene, np.asarray(pos, np.float32), np.ones(200, bool), spec)
    assert SweepError.NEIGHBOUR_OVERFLOW in SweepError(int(error))
