import subprocess
import sys

import numpy as np
import pytest

from shadowcarve import InputError, TransientStack, read_stack, write_stack
from shadowcarve.io import COMPRESSIONS, DEFAULT_COMPRESSION, convert, describe, read_any
from shadowcarve.io.codecs import (CHUNK_BINS, check_compression, chunk_shape, codec_text,
                                   h5py_with_filters)
from conftest import assert_same_stack


def _stack(geometry, T=300, dtype=np.uint16, seed=0):
    """A per-spot stack of sparse Poisson-like counts (mostly 0, some large peaks)."""
    rng = np.random.default_rng(seed)
    L, S = geometry.n_spots, geometry.n_detectors
    counts = rng.poisson(0.05, size=(L, S, T)).astype(np.float64)
    counts[:, :, T // 3] += rng.integers(0, 60000 if dtype == np.uint16 else 1e6, (L, S))
    if np.dtype(dtype).kind == "f":
        counts = counts * 0.37 + rng.random(counts.shape) * 1e-3
    return TransientStack(geometry=geometry, patterns=np.eye(L, dtype=np.uint8),
                          transients=counts.astype(dtype), bin_width=8e-12, t0=1.1e-8,
                          irf_fwhm=1.28e-10, extra={"note": np.array("codec")})


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_compressed_round_trip_is_bit_exact(tmp_path, small_geometry, compression, dtype):
    stack = _stack(small_geometry, dtype=dtype)
    path = tmp_path / "s.h5"
    write_stack(stack, path, compression=compression)
    with read_stack(path) as back:
        assert back.transients.dtype == np.dtype(dtype)
        assert_same_stack(stack, back)
        np.testing.assert_array_equal(np.asarray(back.transients[()]).view(np.uint8),
                                      stack.transients.view(np.uint8))
        np.testing.assert_array_equal(back.transients[2, :, 100:250],
                                      stack.transients[2, :, 100:250])


@pytest.mark.parametrize("bins", [1, 7, CHUNK_BINS, 10_000])
def test_chunk_bins_round_trip(tmp_path, small_geometry, bins):
    stack = _stack(small_geometry, T=130)
    write_stack(stack, tmp_path / "s.h5", compression=DEFAULT_COMPRESSION, chunk_bins=bins)
    with read_stack(tmp_path / "s.h5") as back:
        assert back.transients.chunks[2] == min(bins, 130)
        assert_same_stack(stack, back)


def test_chunk_shape_is_one_measurement_and_at_most_2_mib():
    assert chunk_shape((60, 4400, 896), np.uint16) == (1, 4400, 128)
    assert chunk_shape((60, 4400, 896), np.float32) == (1, 2200, 128)
    assert chunk_shape((3, 10, 40), np.uint16) == (1, 10, 40)
    assert chunk_shape((3, 10, 40), np.uint16, bins=40) == (1, 10, 40)
    for shape, dt in (((2, 100_000, 5000), np.float64), ((1, 1, 1), np.uint8)):
        c = chunk_shape(shape, dt)
        assert c[0] == 1 and np.prod(c) * np.dtype(dt).itemsize <= 2 << 20
    with pytest.raises(InputError, match="chunk_bins"):
        chunk_shape((1, 2, 3), np.uint16, bins=0)


def test_codec_names_are_checked(tmp_path, small_geometry):
    assert check_compression(None) == "none"
    with pytest.raises(InputError, match="compression: expected one of none, blosc2-lz4"):
        write_stack(_stack(small_geometry, T=20), tmp_path / "s.h5", compression="brotli")
    with pytest.raises(InputError, match="compression: a .npz stack is stored uncompressed"):
        write_stack(_stack(small_geometry, T=20), tmp_path / "s.npz", compression="gzip")
    assert not list(tmp_path.iterdir())
    write_stack(_stack(small_geometry, T=20), tmp_path / "s.npz", compression="none")


def test_codec_text_and_info_show_the_codec(tmp_path, small_geometry):
    stack = _stack(small_geometry, T=50)
    expect = {"none": "uncompressed, chunks",
              "blosc2-lz4": "blosc2 (lz4, byte shuffle, level 5)",
              "blosc2-zstd": "blosc2 (zstd, byte shuffle, level 1)", "zstd": "zstd (level 3)", "lz4": "lz4",
              "gzip": "gzip (level 4)", "lzf": "lzf"}
    for name, text in expect.items():
        path = tmp_path / f"{name}.h5"
        write_stack(stack, path, compression=name)
        line = [x for x in describe(path) if x.startswith("  storage")][0]
        assert text in line and "chunks (1, " in line
        with read_stack(path) as back:
            assert codec_text(back.transients) == line.split("storage", 1)[1].strip()
    write_stack(stack, tmp_path / "s.npz")
    assert "uncompressed, memory-mapped" in describe(tmp_path / "s.npz")[-1]


def test_convert_writes_and_reads_every_codec(tmp_path, small_geometry):
    stack = _stack(small_geometry, T=60)
    write_stack(stack, tmp_path / "s.npz")
    for name in COMPRESSIONS:
        out = tmp_path / f"{name}.h5"
        convert(tmp_path / "s.npz", out, to_fmt="stack", compression=name)
        with read_any(out) as back:
            assert_same_stack(stack, back)
    convert(tmp_path / "blosc2-zstd.h5", tmp_path / "back.npz")
    with read_stack(tmp_path / "back.npz") as back:
        assert isinstance(back.transients, np.memmap)
        assert_same_stack(stack, back)


def test_tal_output_takes_none_but_not_blosc2(tmp_path, small_geometry):
    stack = _stack(small_geometry, T=30)
    write_stack(stack, tmp_path / "s.npz")
    convert(tmp_path / "s.npz", tmp_path / "t.hdf5", to_fmt="tal", compression="none")
    with pytest.raises(InputError, match="compression"):
        convert(tmp_path / "s.npz", tmp_path / "u.hdf5", to_fmt="tal",
                compression="blosc2-lz4")


def test_old_uncompressed_and_gzip_layout_still_reads(tmp_path, small_geometry):
    """Files of the earlier layout (chunks (1, rows, T), gzip or none) read unchanged."""
    stack = _stack(small_geometry, T=40)
    write_stack(stack, tmp_path / "new.h5")
    h5py = h5py_with_filters()
    for comp in (None, "gzip"):
        path = tmp_path / f"old_{comp}.h5"
        with h5py.File(tmp_path / "new.h5", "r") as src, h5py.File(path, "w") as dst:
            for name in src:
                if name != "transients":
                    src.copy(name, dst)
            dst.attrs.update(src.attrs)
            dst.create_dataset("transients", data=stack.transients, compression=comp,
                               chunks=(1, stack.n_detectors, 40))
        with read_stack(path) as back:
            assert_same_stack(stack, back)


def test_a_fresh_process_reads_blosc2_without_importing_hdf5plugin(tmp_path, small_geometry):
    stack = _stack(small_geometry, T=40)
    write_stack(stack, tmp_path / "s.h5", compression="blosc2-zstd")
    code = ("import sys, numpy as np\n"
            "from shadowcarve import read_stack\n"
            "assert 'hdf5plugin' not in sys.modules\n"
            f"with read_stack({str(tmp_path / 's.h5')!r}) as s:\n"
            "    print(int(np.asarray(s.transients[()], np.int64).sum()))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert int(out) == int(stack.transients.astype(np.int64).sum())


def test_a_changed_byte_in_an_hdf5_stack_fails_the_read(tmp_path, capsys):
    """Every chunk of the counts carries a Fletcher-32 checksum: corruption never gives a
    result silently (the npz path checks its CRC-32)."""
    import h5py

    from shadowcarve.cli import main
    good, bad = tmp_path / "s.h5", tmp_path / "bad.h5"
    assert main(["synth", "--scene", "sphere", "--laser-grid", "3", "2", "--detector-grid",
                 "8", "6", "--out", str(good), "--quiet"]) == 0
    with h5py.File(good, "r") as f:
        assert f["transients"].fletcher32
        chunk = f["transients"].id.get_chunk_info(0)
    data = bytearray(good.read_bytes())
    data[chunk.byte_offset + chunk.size // 2] ^= 0x40
    bad.write_bytes(bytes(data))
    capsys.readouterr()
    assert main(["carve", str(bad), "--out", str(tmp_path / "m.ply"), "--resolution", "16",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "read" in err
    assert not (tmp_path / "m.ply").exists()
    assert main(["carve", str(good), "--out", str(tmp_path / "m.ply"), "--resolution", "16",
                 "--quiet"]) == 0


def _fletcher32_by_hand(data):
    """HDF5's H5_checksum_fletcher32 written out: big-endian 16-bit words, both sums
    folded every 360 words and at the end, an odd last byte as a word's high byte."""
    sum1 = sum2 = 0
    words, i = len(data) // 2, 0
    while words:
        run = min(words, 360)
        words -= run
        for _ in range(run):
            sum1 += (data[i] << 8) | data[i + 1]
            sum2 += sum1
            i += 2
        sum1, sum2 = (sum1 & 0xFFFF) + (sum1 >> 16), (sum2 & 0xFFFF) + (sum2 >> 16)
    if len(data) % 2:
        sum1 += data[-1] << 8
        sum2 += sum1
        sum1, sum2 = (sum1 & 0xFFFF) + (sum1 >> 16), (sum2 & 0xFFFF) + (sum2 >> 16)
    sum1, sum2 = (sum1 & 0xFFFF) + (sum1 >> 16), (sum2 & 0xFFFF) + (sum2 >> 16)
    return (sum2 << 16) | sum1


@pytest.mark.parametrize("n", [1, 2, 3, 719, 720, 721, 4097])
def test_fletcher32_is_hdf5s_checksum(n):
    from shadowcarve.io.codecs import fletcher32
    rng = np.random.default_rng(n)
    for data in (rng.integers(0, 256, n, dtype=np.uint8).tobytes(), b"\xff" * n):
        assert fletcher32(data) == _fletcher32_by_hand(data)


@pytest.mark.parametrize("compression", ["lz4", "none"])
@pytest.mark.parametrize("dtype", [np.uint16, np.uint32])
def test_chunks_encoded_outside_hdf5_read_back_exactly(tmp_path, small_geometry, compression,
                                                       dtype):
    """Measurements prepared (compressed and checksummed without HDF5) and written as
    they are read back bit for bit, in every chunk: rows split (more than 2 MiB of a
    transient chunk), a last chunk of 44 of 128 bins, an incompressible one stored raw;
    HDF5 checks their checksums (a flipped byte fails the read)."""
    import h5py

    from shadowcarve import Geometry
    from shadowcarve.io import StackWriter
    rng = np.random.default_rng(3)
    geometry = small_geometry
    S = 9001 if dtype == np.uint32 else geometry.n_detectors
    K, T = 3, 300
    g = Geometry(laser_origin=geometry.laser_origin, camera_origin=geometry.camera_origin,
                 laser_points=geometry.laser_points[:K],
                 detector_points=np.resize(geometry.detector_points, (S, 3)))
    counts = rng.poisson(0.3, size=(K, S, T)).astype(dtype)
    counts[1] = rng.integers(0, np.iinfo(dtype).max, (S, T), dtype=dtype)   # noise: raw
    path = tmp_path / "p.h5"
    with StackWriter(path, g, np.eye(K, dtype=np.uint8), T, 8e-12, 1e-8,
                     1.28e-10, dtype, compression=compression) as w:
        for k in range(K):
            w.write(w.prepare(counts[k]))
    with h5py_with_filters().File(path, "r") as f:
        ds = f["transients"]
        assert ds.fletcher32 and (ds.chunks[1] < S) == (dtype == np.uint32)
        np.testing.assert_array_equal(ds[()], counts)
        chunk = ds.id.get_chunk_info(ds.id.get_num_chunks() - 1)
    data = bytearray(path.read_bytes())
    data[chunk.byte_offset + chunk.size // 2] ^= 0x01
    bad = tmp_path / "bad.h5"
    bad.write_bytes(bytes(data))
    with h5py.File(bad, "r") as f, pytest.raises(OSError):
        f["transients"][()]
