"""Small shared fixtures: a two-wall setup with few spots and detectors, and scenes."""

import numpy as np
import pytest

from data_synth import TwoWallSetup, place_in_volume, synthesize
from data_synth.scenes import make_scene


@pytest.fixture(scope="session")
def small_setup():
    """The default two-wall layout with 4 x 3 spots and 16 x 12 detectors."""
    return TwoWallSetup(laser_grid=(4, 3), detector_grid=(16, 12))


@pytest.fixture(scope="session")
def small_geometry(small_setup):
    return small_setup.geometry()


@pytest.fixture(scope="session")
def sphere_mesh(small_geometry):
    """A sphere of diameter 0.3 m at the volume centre."""
    mesh = make_scene("sphere")
    return place_in_volume(mesh, small_geometry.volume_min, small_geometry.volume_max,
                           fill=0.3 / 0.8)


@pytest.fixture(scope="session")
def noiseless_stack_path(tmp_path_factory, small_geometry, sphere_mesh):
    """A noiseless per-spot float64 stack of the sphere, with its ground truth beside it."""
    path = tmp_path_factory.mktemp("stacks") / "sphere.npz"
    synthesize(sphere_mesh, small_geometry, str(path), photons=500.0, dark=0.0,
               noiseless=True, dtype=np.float64, progress=False)
    return path


def _stack_from_visibility(geometry, visibility, patterns=None, alpha=1.0, dark=0.0,
                           seed=None, bin_width=8e-12, irf_fwhm=128e-12, response=None):
    """A stack whose segments are lit exactly where ``visibility`` says (no mesh needed);
    rendered with ``response`` (a Response, not stored in the stack) where given."""
    from data_synth import expected_transient, time_window
    from shadowcarve import TransientStack, path_times, radiance_weights

    L = geometry.n_spots
    patterns = np.eye(L, dtype=np.uint8) if patterns is None else np.asarray(patterns)
    times = path_times(geometry)
    amps = alpha * radiance_weights(geometry) * visibility
    t0, T = time_window(times, bin_width, irf_fwhm, response=response)
    rng = np.random.default_rng(seed)
    out = []
    for p in patterns:
        on = np.flatnonzero(p)
        rate = expected_transient(times[on], amps[on], t0, bin_width, T, irf_fwhm,
                                  response=response) + dark
        out.append(rate if seed is None else rng.poisson(rate).astype(np.uint16))
    return TransientStack(geometry=geometry, patterns=patterns, transients=np.stack(out),
                          bin_width=bin_width, t0=t0, irf_fwhm=irf_fwhm)


@pytest.fixture(scope="session")
def stack_from_visibility():
    """Factory: ``stack_from_visibility(geometry, visibility, patterns, alpha, dark, seed)``;
    ``seed=None`` gives expected counts (float), else a Poisson draw (uint16)."""
    return _stack_from_visibility


@pytest.fixture(scope="session")
def capture(tmp_path_factory, small_geometry, sphere_mesh):
    """A Poisson stack of the sphere (4 x 3 spots, 16 x 12 detectors) and the same as
    T3 image .ptu files written by ptufile.imwrite, with their setup file (do not
    change the files: copy them)."""
    from data_synth import synthesize
    from data_synth.ptu import write_ptu_capture
    from shadowcarve import read_stack
    folder = tmp_path_factory.mktemp("ptu")
    path = str(folder / "scene.npz")
    synthesize(sphere_mesh, small_geometry, path, photons=300.0, dark=0.01, progress=False)
    stack = read_stack(path)
    return {"stack": stack, "folder": folder,
            "setup": write_ptu_capture(stack, str(folder), sync_delay=0.0)}


@pytest.fixture(scope="session")
def sphere_visibility(small_geometry, sphere_mesh):
    from data_synth import segment_visibility
    return segment_visibility(sphere_mesh, small_geometry.laser_points,
                              small_geometry.detector_points)


def assert_same_stack(a, b, ignore=()):
    """Two stacks hold the same geometry, patterns, timing, counts (values and dtype)
    and extra fields (those named in ``ignore`` aside), bit for bit."""
    ga, gb = a.geometry, b.geometry
    for name in ("laser_origin", "camera_origin", "laser_points", "detector_points",
                 "volume_min", "volume_max", "laser_normals", "detector_normals"):
        va, vb = getattr(ga, name), getattr(gb, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            np.testing.assert_array_equal(va, vb, err_msg=name)
    assert ga.detector_grid == gb.detector_grid
    assert ga.radiance_model == gb.radiance_model
    np.testing.assert_array_equal(a.patterns, b.patterns)
    assert (a.bin_width, a.t0, a.irf_fwhm) == (b.bin_width, b.t0, b.irf_fwhm)
    assert a.transients.dtype == b.transients.dtype
    np.testing.assert_array_equal(np.asarray(a.transients), np.asarray(b.transients))
    ka = {k for k in a.extra if k not in ignore}
    assert ka == {k for k in b.extra if k not in ignore}
    for key in ka:
        va, vb = np.asarray(a.extra[key]), np.asarray(b.extra[key])
        assert va.dtype == vb.dtype, key
        np.testing.assert_array_equal(va, vb, err_msg=key)


def segment_in_boxes(a, d, lo, hi):
    """Entry and exit parameters of segments ``a + t d`` (t in [0, 1]) in the half-open
    boxes ``[lo, hi)``, by the slab method (a segment parallel to an axis is inside only
    where ``lo <= a < hi``). Broadcasts over leading axes: (..., 3) -> (...,), (...,).
    The segment meets a box over a positive length where ``leave > enter``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - a) / d, (hi - a) / d
    par = d == 0
    inside = (a >= lo) & (a < hi)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return np.maximum(tmin.max(axis=-1), 0.0), np.minimum(tmax.min(axis=-1), 1.0)


# ---------------------------------------------------------------------------------------
# PicoQuant files written by hand, per PicoQuant's documented layouts
# (PicoQuant-Time-Tagged-File-Format-Demos: doc/apx_tttrrecords.html, the tag dictionary)

#: tag type codes
TY_EMPTY8, TY_BOOL8, TY_INT8, TY_FLOAT8, TY_ANSI = (0xFFFF0008, 0x00000008, 0x10000008,
                                                    0x20000008, 0x4001FFFF)
#: record-type codes
RT = {"PicoHarpT3": 0x00010303, "PicoHarpT2": 0x00010203, "HydraHarpT3": 0x00010304,
      "HydraHarp2T3": 0x01010304, "HydraHarpT2": 0x00010204, "HydraHarp2T2": 0x01010204,
      "GenericT3": 0x00010307}


def pq_tags(tags):
    """Unified tags as bytes: 32-byte name, int32 index, uint32 type, 8-byte value
    (strings: their length, then the text padded to 8 bytes), and Header_End."""
    import struct
    out = []
    for name, value in list(tags.items()) + [("Header_End", None)]:
        values = value if isinstance(value, list) else [value]
        for i, v in enumerate(values):
            index = i if isinstance(value, list) else -1
            head = struct.pack("<32si", name.encode(), index)
            if v is None:
                out.append(head + struct.pack("<I", TY_EMPTY8) + bytes(8))
            elif isinstance(v, bool):
                out.append(head + struct.pack("<Iq", TY_BOOL8, int(v)))
            elif isinstance(v, int):
                out.append(head + struct.pack("<Iq", TY_INT8, v))
            elif isinstance(v, float):
                out.append(head + struct.pack("<Id", TY_FLOAT8, v))
            else:
                text = v.encode() + b"\0"
                text += bytes(-len(text) % 8)
                out.append(head + struct.pack("<Iq", TY_ANSI, len(text)) + text)
    return b"".join(out)


def write_ptu_records(path, rtype, records, tags):
    """A .ptu file of raw 32-bit ``records`` with the mandatory tags and ``tags``."""
    records = np.asarray(records, dtype="<u4")
    mode = 2 if rtype.endswith("T2") else 3
    head = {"File_GUID": "{4a1b2c3d-0000-4000-8000-000000000001}",
            "Measurement_Mode": mode, "Measurement_SubMode": 0,
            "TTResultFormat_TTTRRecType": RT[rtype], "TTResultFormat_BitsPerRecord": 32,
            "TTResult_NumberOfRecords": int(records.size)}
    head.update(tags)
    with open(path, "wb") as fh:
        fh.write(b"PQTTTR\0\0" + b"1.0.00\0\0" + pq_tags(head) + records.tobytes())


def write_phu(path, curves, resolution, offset_ns=0):
    """A .phu file of ``curves`` (list of uint32 histograms) at ``resolution`` seconds."""
    n = len(curves)
    tags = {"File_GUID": "{4a1b2c3d-0000-4000-8000-000000000002}",
            "Measurement_Mode": 0, "Measurement_SubMode": 1,
            "HistoResult_NumberOfCurves": n, "HistoResult_BitsPerBin": 32,
            "HistResDscr_CurveIndex": list(range(n)),
            "HistResDscr_HistogramBins": [len(c) for c in curves],
            "HistResDscr_MDescResolution": [float(resolution)] * n,
            "HistResDscr_MDescOffset": [int(offset_ns)] * n,
            "HistResDscr_DataOffset": [0] * n}
    head = b"PQHISTO\0" + b"1.0.00\0\0"
    start = len(head) + len(pq_tags(tags))        # the offsets do not change the size
    offsets, pos = [], start
    for c in curves:
        offsets.append(pos)
        pos += 4 * len(c)
    tags["HistResDscr_DataOffset"] = offsets
    with open(path, "wb") as fh:
        fh.write(head + pq_tags(tags))
        for c in curves:
            fh.write(np.asarray(c, dtype="<u4").tobytes())


def encode_t3(rtype, events, nsync_bits=None):
    """Raw T3 records of time-ordered events ``(sync, kind, channel, dtime, marker)``
    (kind 'photon' or 'marker'), with the overflow records their syncs need."""
    pico = rtype == "PicoHarpT3"
    wrap = 65536 if pico else 1024
    out, base = [], 0
    for sync, kind, ch, dtime, marker in events:
        while sync - base >= wrap:                 # one overflow record per wrap
            out.append((15 << 28) if pico else (1 << 31) | (63 << 25) | 1)
            base += wrap
        nsync = sync - base
        if pico:
            word = (15 << 28) | (marker << 16) | nsync if kind == "marker" else \
                ((ch + 1) << 28) | (dtime << 16) | nsync
        else:
            word = (1 << 31) | (marker << 25) | nsync if kind == "marker" else \
                (ch << 25) | (dtime << 10) | nsync
        out.append(word)
    return np.array(out, dtype=np.uint32)


def encode_t2(rtype, events, multi_overflow=True):
    """Raw T2 records of time-ordered events ``(tick, kind, channel)`` (kind 'photon'
    or 'sync'): PicoHarp's sync is channel code 0, its detector channel c code c + 1;
    HydraHarp's sync a special record of channel 0. HydraHarp V2 overflow records
    carry their count (``multi_overflow``), V1 and PicoHarp one each."""
    pico = rtype == "PicoHarpT2"
    wrap = 210698240 if pico else (33552000 if rtype == "HydraHarpT2" else 33554432)
    out, base = [], 0
    for tick, kind, ch in events:
        n = (tick - base) // wrap
        if n and multi_overflow and rtype == "HydraHarp2T2":
            out.append((1 << 31) | (63 << 25) | n)
            base += n * wrap
        for _ in range((tick - base) // wrap):
            out.append((15 << 28) if pico else (1 << 31) | (63 << 25) | 1)
            base += wrap
        tag = tick - base
        if pico:
            out.append(((0 if kind == "sync" else ch + 1) << 28) | tag)
        else:
            out.append((1 << 31) | tag if kind == "sync" else (ch << 25) | tag)
    return np.array(out, dtype=np.uint32)
