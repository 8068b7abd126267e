import numpy as np
import pytest

from shadowcarve import InputError
from shadowcarve.io import pattern_kind, read_points


def test_pattern_kind_names_each_multiplexing():
    eye = np.eye(3, dtype=np.uint8)
    assert pattern_kind(eye) == "identity"
    assert pattern_kind(eye[[2, 0, 1]]) == "permutation"
    assert pattern_kind(np.ones((1, 3), np.uint8)) == "multiplexed"
    assert pattern_kind(np.array([[1, 1, 0], [0, 1, 1]], np.uint8)) == "grouped"
    assert pattern_kind(np.ones((1, 1), np.uint8)) == "identity"


def test_read_points_reads_npy_and_text_and_names_the_parameter(tmp_path):
    pts = np.arange(6.0).reshape(2, 3)
    np.save(tmp_path / "p.npy", pts)
    np.savetxt(tmp_path / "p.txt", pts)
    np.testing.assert_array_equal(read_points(tmp_path / "p.npy", "wall_points"), pts)
    np.testing.assert_array_equal(read_points(tmp_path / "p.txt", "wall_points"), pts)
    with pytest.raises(InputError, match="no such file") as err:
        read_points(tmp_path / "none.npy", "wall_points")
    assert err.value.param == "wall_points"
    np.save(tmp_path / "bad.npy", np.zeros((2, 2)))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        read_points(tmp_path / "bad.npy", "wall_points")
