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


def test_a_registered_format_is_detected_read_and_described(tmp_path, monkeypatch,
                                                            noiseless_stack_path):
    # formats.py keeps no list of formats: one registered here is used everywhere
    from shadowcarve.io import describe, detect_format, read_any, read_stack, registry

    def claims(path, h5):
        with open(path, "rb") as fh:
            return fh.read(4) == b"TOY1"

    def read(path, verify, options):            # the file names a stack file
        with open(path) as fh:
            return read_stack(fh.read()[4:], verify=verify)

    toy = registry.Format(name="toy", family="toy", label="a toy format", noun="toy file",
                          extensions=(".toy",), claims=claims, read=read,
                          header=lambda path: ["  toy header"])
    monkeypatch.setitem(registry._REGISTRY, "toy", toy)
    path = tmp_path / "a.toy"
    path.write_text("TOY1" + str(noiseless_stack_path))
    assert detect_format(path) == "toy"
    with read_any(path) as stack, read_stack(noiseless_stack_path) as direct:
        np.testing.assert_array_equal(stack.measurement(3), direct.measurement(3))
    lines = describe(str(path))
    assert lines[0].startswith(f"{path}: a toy format") and "  toy header" in lines
    with pytest.raises(InputError, match=r"\.toy \(toy file\)"):
        detect_format(tmp_path / "x.bin")
    (tmp_path / "b.toy").write_text("TOY2")
    with pytest.raises(InputError, match="not a file of format toy"):
        detect_format(tmp_path / "b.toy")
