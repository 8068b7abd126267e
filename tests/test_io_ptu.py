"""PicoQuant files -> stacks: image scans written by ptufile's own writer, point-mode
records and .phu histograms encoded here by hand per PicoQuant's documented layouts
(conftest: ``encode_t3``, ``encode_t2``, ``write_ptu_records``, ``write_phu``), each
checked against the counts that went in."""

import os

import numpy as np
import ptufile
import pytest
import yaml

from conftest import (assert_same_stack, encode_t2, encode_t3, write_phu,
                      write_ptu_records)
from shadowcarve import read_stack
from shadowcarve.errors import InputError
from shadowcarve.io.files import live_temps
from shadowcarve.io.capture import import_capture
from shadowcarve.io.ptu import open_tcspc, read_records
from shadowcarve.tttr import RECORD_TYPES, bin_table, t3_image

SYNTH_EXTRA = ("import_info", "synth_alpha", "synth_photons", "synth_dark", "synth_seed")


def _setup(folder, measurements, detectors=None, **keys):
    """A setup file for a 2-spot, 3-detector capture (or the given detector points)."""
    setup = {"format": "shadowcarve.setup/1",
             "laser_origin": [0.3, -1.5, 0.0], "camera_origin": [-0.3, -1.5, 0.0],
             "laser_points": [[0.6, -0.1, 0.0], [0.6, 0.1, 0.05]],
             "detector_points": detectors or [[-0.6, 0.0, 0.0], [-0.6, 0.2, 0.0],
                                              [-0.6, 0.0, 0.2]],
             "irf_fwhm": 1.28e-10, "measurements": measurements}
    setup.update(keys)
    path = os.path.join(folder, "setup.yaml")
    with open(path, "w") as fh:
        yaml.safe_dump(setup, fh)
    return path


def test_image_files_written_by_ptufile_import_to_the_synthesised_stack(capture, tmp_path):
    out = str(tmp_path / "imported.h5")
    summary = import_capture(capture["setup"], out)
    got, want = read_stack(out), capture["stack"]
    assert_same_stack(got, want, ignore=SYNTH_EXTRA)           # counts, times, geometry
    assert summary.photons == int(np.asarray(want.transients).sum())
    assert summary.outside == 0
    assert abs(got.t0 - want.t0) <= 0.5 * want.bin_width


def test_the_fast_decoder_agrees_with_ptufile_on_frames_and_channels(tmp_path):
    """Two frames, two channels: every frame and channel as ptufile decodes it."""
    rng = np.random.default_rng(1)
    h = rng.poisson(0.4, size=(2, 5, 7, 2, 64)).astype(np.uint16)   # T, Y, X, C, H
    path = str(tmp_path / "two.ptu")
    ptufile.imwrite(path, h, global_resolution=64 * 16e-12, tcspc_resolution=16e-12,
                    pixel_time=2e-6)
    f = open_tcspc(path)
    records = read_records(f)
    rows = np.arange(5 * 7).reshape(5, 7)
    with ptufile.PtuFile(path) as p:
        for channel in (0, 1):
            for frames in ([True, False], [False, True], [True, True]):
                out = np.zeros((35, 64), np.uint32)
                res = t3_image(records, f.record_type, channel, f.pixel_time, f.markers,
                               np.array(frames), rows, bin_table(4096, 1, 0, 64), out)
                ref = p.decode_image(channel=channel, dtime=64, dtype=np.uint32)[:, :, :, 0]
                want = ref[np.array(frames)].sum(axis=0).reshape(35, 64)
                np.testing.assert_array_equal(out, want)
                assert res.counted == int(want.sum()) and res.saturated == 0
    assert list(t3_image(records, f.record_type, 0, f.pixel_time, f.markers, [], rows,
                         bin_table(4096, 1, 0, 64), np.zeros((35, 64), np.uint8))
                .lines_per_frame) == [5, 5]


def test_image_counts_beyond_the_dtype_saturate_and_are_counted_apart(tmp_path):
    """A bin of 300 photons decoded into uint8: 255 kept, 45 reported saturated; every
    other bin exact."""
    h = np.zeros((1, 2, 3, 1, 16), np.uint16)
    h[0, 1, 2, 0, 7] = 300
    h[0, 0, 1, 0, 3] = 17
    path = str(tmp_path / "full.ptu")
    ptufile.imwrite(path, h, global_resolution=16 * 8e-12, tcspc_resolution=8e-12,
                    pixel_time=1e-6)
    f = open_tcspc(path)
    out = np.zeros((6, 16), np.uint8)
    res = t3_image(read_records(f), f.record_type, 0, f.pixel_time, f.markers,
                   np.ones(1, bool), np.arange(6).reshape(2, 3), bin_table(4096, 1, 0, 16),
                   out)
    want = np.minimum(h[0, :, :, 0].reshape(6, 16), 255)
    np.testing.assert_array_equal(out, want)
    assert (res.counted, res.saturated) == (255 + 17, 45)


@pytest.mark.parametrize("image_x", ["u", "v"])
def test_image_pixels_map_to_the_documented_detector_index(tmp_path, image_x):
    """Pixel (line y, column x) is grid point (x, y) with image_x u, (y, x) with v: the
    photon count of each pixel encodes its (y, x)."""
    nu, nv = 4, 3
    ny, nx = (nv, nu) if image_x == "u" else (nu, nv)
    h = np.zeros((1, ny, nx, 1, 16), np.uint16)
    for y in range(ny):
        for x in range(nx):
            h[0, y, x, 0, 5] = 1 + 10 * y + x
    ptufile.imwrite(str(tmp_path / "a.ptu"), h, global_resolution=16 * 8e-12,
                    tcspc_resolution=8e-12, pixel_time=1e-6)
    grid = {"shape": [nu, nv], "corner_00": [-0.6, -0.3, -0.2],
            "corner_10": [-0.6, 0.3, -0.2], "corner_01": [-0.6, -0.3, 0.2]}
    setup = _setup(str(tmp_path), [{"file": "a.ptu", "spots": [0, 1]}], grid,
                   image_x=image_x)
    import_capture(setup, str(tmp_path / "s.npz"))
    counts = read_stack(str(tmp_path / "s.npz")).measurement(0)[:, 5]
    for iu in range(nu):
        for iv in range(nv):
            y, x = (iv, iu) if image_x == "u" else (iu, iv)
            assert counts[iu * nv + iv] == 1 + 10 * y + x


@pytest.mark.parametrize("rtype, channel", [("PicoHarpT3", 0), ("PicoHarpT3", 2),
                                            ("HydraHarpT3", 1), ("HydraHarp2T3", 5),
                                            ("GenericT3", 63)])
def test_image_records_encoded_by_hand_histogram_by_pixel_and_delay(rtype, channel):
    """Lines of 6 pixels of 50 syncs (line start 1, stop 2, frame 4) over 300000 syncs
    (overflow records): each photon of the channel inside a line adds one to its pixel's
    row at its delay; photons of another channel, between lines or before a line's
    marker add nothing, and the other channel's are counted apart."""
    from conftest import encode_t3
    from shadowcarve.tttr import MAX_FRAMES
    rng = np.random.default_rng(channel)
    ny, nx, pixel_time, n_dtime = 4, 6, 50, RECORD_TYPES_BY_NAME[rtype].dtime_bins
    other = 3 if channel != 3 else 0
    rows = rng.permutation(ny * nx).reshape(ny, nx)
    want = np.zeros((ny * nx, 40), np.uint16)
    events, others, sync = [(0, "marker", 0, 0, 4)], 0, 10
    for y in range(ny):
        events.append((sync, "photon", channel, 7, 0))             # before the marker:
        events.append((sync + 1, "marker", 0, 0, 1))               # not in the line
        start = sync + 1
        for x in range(nx):
            for t in np.sort(rng.integers(0, pixel_time, 5)):
                ch = channel if rng.random() < 0.8 else other
                d = int(rng.integers(0, 40))
                events.append((start + x * pixel_time + int(t), "photon", ch, d, 0))
                if ch == channel:
                    want[rows[y, x], d] += 1
                else:
                    others += 1
        stop = start + nx * pixel_time
        events.append((stop, "marker", 0, 0, 2))
        events.append((stop + 5, "photon", channel, 3, 0))          # between lines
        sync = stop + 60_000 + int(rng.integers(0, 9000))           # overflows between
    events.sort(key=lambda e: (e[0], e[1] == "photon"))
    records = encode_t3(rtype, events)
    assert (records >> 28 == 15).any() or rtype != "PicoHarpT3"
    out = np.zeros((ny * nx, 40), np.uint16)
    res = t3_image(records, RECORD_TYPES_BY_NAME[rtype], channel, pixel_time, (1, 2, 4),
                   np.ones(MAX_FRAMES, bool), rows, bin_table(n_dtime, 1, 0, 40), out)
    np.testing.assert_array_equal(out, want)
    assert (res.counted, res.outside, res.others) == (want.sum(), 0, others)
    assert list(res.lines_per_frame) == [ny]


RECORD_TYPES_BY_NAME = {t.name: t for t in RECORD_TYPES.values()}


def _t3_events(rng, n, period_bins, channels=(0,), markers=False):
    """Time-ordered T3 photons (several per sync at most 1), some markers."""
    syncs = np.sort(rng.choice(400_000, size=n, replace=False))
    events = []
    for s in syncs:
        events.append((int(s), "photon", int(rng.choice(channels)),
                       int(rng.integers(0, period_bins)), 0))
        if markers and rng.random() < 0.01:
            events.append((int(s), "marker", 0, 0, 2))
    return events


@pytest.mark.parametrize("rtype", ["PicoHarpT3", "HydraHarpT3", "HydraHarp2T3",
                                   "GenericT3"])
def test_point_t3_records_encoded_by_hand_import_exactly(tmp_path, rtype):
    """Per detector a file of T3 records (overflows, markers, a second channel); the
    histogram of the SPAD channel is the bincount of the encoded delays."""
    rng = np.random.default_rng(2)
    period, res = 200, 16e-12
    tags = {"MeasDesc_GlobalResolution": period * res, "MeasDesc_Resolution": res}
    entries, want = [], np.zeros((2, 3, period), np.int64)
    for k in range(2):
        for d in range(3):
            ev = _t3_events(rng, 3000, period, channels=(1, 1, 1, 3), markers=True)
            name = f"k{k}d{d}.ptu"
            write_ptu_records(str(tmp_path / name), rtype, encode_t3(rtype, ev), tags)
            for _, kind, ch, dt, _ in ev:
                if kind == "photon" and ch == 1:
                    want[k, d, dt] += 1
            entries.append({"file": name, "spots": [k], "detector": d})
    setup = _setup(str(tmp_path), entries, channel=1)
    summary = import_capture(setup, str(tmp_path / "s.h5"))
    stack = read_stack(str(tmp_path / "s.h5"))
    np.testing.assert_array_equal(np.asarray(stack.transients), want)
    assert stack.bin_width == res and stack.t0 == 0.0
    assert summary.photons == int(want.sum())


def test_several_spads_on_channels_of_one_file(tmp_path):
    """One file, channels 1 and 3 for detectors 0 and 1, a second file's channel 0 for
    detector 2: no setup channel needed, each histogram the bincount of its channel."""
    rng = np.random.default_rng(7)
    tags = {"MeasDesc_GlobalResolution": 100 * 8e-12, "MeasDesc_Resolution": 8e-12}
    ev = {"a.ptu": _t3_events(rng, 2000, 100, channels=(1, 3)),
          "b.ptu": _t3_events(rng, 500, 100, channels=(0,))}
    for name, e in ev.items():
        write_ptu_records(str(tmp_path / name), "HydraHarp2T3", encode_t3("HydraHarp2T3", e),
                          tags)
    setup = _setup(str(tmp_path), [{"file": "a.ptu", "spots": [0, 1], "detector": {1: 0, 3: 1}},
                                   {"file": "b.ptu", "spots": [0, 1], "detector": {0: 2}}])
    import_capture(setup, str(tmp_path / "s.npz"))
    got = read_stack(str(tmp_path / "s.npz")).measurement(0)
    for det, (name, ch) in enumerate((("a.ptu", 1), ("a.ptu", 3), ("b.ptu", 0))):
        want = np.bincount([dt for _, _, c, dt, _ in ev[name] if c == ch], minlength=100)
        np.testing.assert_array_equal(got[det], want)


@pytest.mark.parametrize("rtype", ["PicoHarpT2", "HydraHarpT2", "HydraHarp2T2"])
def test_point_t2_records_are_histogrammed_at_any_bin_width(tmp_path, rtype):
    """T2 time tags: each photon's delay after the latest sync, in bins of 10.5 ticks;
    the events span many overflow periods (HydraHarp V2: a record of several), some
    photons come after an overflow that follows their sync."""
    rng = np.random.default_rng(3)
    period, tick = 5000, 4e-12 if rtype == "PicoHarpT2" else 1e-12
    bw = 10.5 * tick
    wrap = {"PicoHarpT2": 210698240, "HydraHarpT2": 33552000}.get(rtype, 33554432)
    events, delays, t = [], [], 0
    for i in range(4000):
        t += period * (1 if rng.random() > 0.002 else 40_000)      # long pauses
        if i % 100 == 50:                                          # photons across a wrap
            t = (t // wrap + 1) * wrap - 60
        events.append((t, "sync", 0))
        for d in np.sort(rng.integers(0, period, size=rng.integers(0, 3))):
            events.append((t + int(d), "photon", 0))
            delays.append(int(d))
    events.append((t + 10, "photon", 1))                          # another channel
    write_ptu_records(str(tmp_path / "a.ptu"), rtype, encode_t2(rtype, events),
                      {"MeasDesc_GlobalResolution": tick,
                       "TTResult_SyncRate": int(round(1 / (period * tick)))})
    setup = _setup(str(tmp_path), [{"file": "a.ptu", "spots": [0, 1], "detector": 0}],
                   [[-0.6, 0.0, 0.0]], channel=0, bin_width=bw)
    import_capture(setup, str(tmp_path / "s.npz"))
    stack = read_stack(str(tmp_path / "s.npz"))
    want = np.bincount(np.floor(np.array(delays) / 10.5).astype(int),
                       minlength=stack.n_bins)
    assert stack.n_bins == int(np.ceil(period / 10.5))
    np.testing.assert_array_equal(stack.measurement(0)[0], want)
    assert stack.bin_width == pytest.approx(bw, rel=1e-12)


def test_phu_histograms_import_with_rebinning_and_the_offset(tmp_path):
    """A .phu of two curves written per the documented layout; 2 raw bins per stack bin,
    the curves' 3 ns offset in t0, the sync delay subtracted."""
    rng = np.random.default_rng(4)
    curves = [[rng.integers(0, 50, size=301) for _ in range(3)] for _ in range(2)]
    entries = []
    for k in range(2):
        write_phu(str(tmp_path / f"a{k}.phu"), curves[k][:2], 8e-12, offset_ns=3)
        write_phu(str(tmp_path / f"b{k}.phu"), curves[k][2:], 8e-12, offset_ns=3)
        entries += [{"file": f"a{k}.phu", "spots": [k], "detector": {0: 0, 1: 2}},
                    {"file": f"b{k}.phu", "spots": [k], "detector": 1}]
    setup = _setup(str(tmp_path), entries, sync_delay=1e-9, bin_width=16e-12, curve=0)
    import_capture(setup, str(tmp_path / "s.npz"))
    stack = read_stack(str(tmp_path / "s.npz"))
    assert stack.n_bins == 151 and stack.bin_width == 16e-12
    assert stack.t0 == pytest.approx(3e-9 - 1e-9, abs=1e-18)

    def binned(c):
        return np.add.reduceat(np.asarray(c, np.int64), np.arange(0, 301, 2))
    for k in range(2):
        for det, curve in ((0, 0), (2, 1), (1, 2)):
            np.testing.assert_array_equal(stack.measurement(k)[det], binned(curves[k][curve]))


def test_a_bin_width_that_is_no_multiple_of_the_resolution_is_refused(capture, tmp_path):
    with pytest.raises(InputError) as err:
        import_capture(capture["setup"], str(tmp_path / "x.h5"), bin_width=12e-12)
    assert err.value.param == "bin_width" and "multiple" in err.value.detail
    summary = import_capture(capture["setup"], str(tmp_path / "y.h5"), bin_width=16e-12)
    got, want = read_stack(str(tmp_path / "y.h5")), capture["stack"]
    a = np.asarray(want.transients, np.int64)
    pairs = a[..., : a.shape[2] // 2 * 2].reshape(*a.shape[:2], -1, 2).sum(-1)
    np.testing.assert_array_equal(np.asarray(got.transients)[..., :pairs.shape[2]], pairs)
    assert got.t0 == want.t0 and summary.plan.factor == 2


def _copy_setup_with(capture, tmp_path, damage):
    """The capture's files in ``tmp_path`` with the first file passed to ``damage``."""
    import shutil
    for name in os.listdir(capture["folder"]):
        shutil.copy(os.path.join(capture["folder"], name), tmp_path / name)
    first = sorted(n for n in os.listdir(tmp_path) if n.endswith(".ptu"))[0]
    damage(str(tmp_path / first))
    return str(tmp_path / "setup.yaml"), first


@pytest.mark.parametrize("damage", ["truncated", "header", "garbage", "empty"])
def test_a_damaged_ptu_is_refused_in_one_line(capture, tmp_path, damage):
    from test_hostile import assert_refused

    def cut(path):
        data = open(path, "rb").read()
        keep = {"truncated": len(data) - 4000, "header": 300, "empty": 0}.get(damage)
        new = data[:keep] if keep is not None else \
            np.random.default_rng(5).bytes(len(data))
        open(path, "wb").write(new)
    setup, first = _copy_setup_with(capture, tmp_path, cut)
    out = tmp_path / "out.h5"
    line = assert_refused(["import", setup, "--out", out, "--quiet"], first,
                          "measurements[0].file")
    assert not out.exists() and not live_temps()
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".")]    # no temporaries
    if damage == "truncated":
        assert "truncated" in line


def test_record_types_cover_picoquant_documented_codes():
    names = {r.name for r in RECORD_TYPES.values()}
    assert {"PicoHarpT3", "PicoHarpT2", "HydraHarpT3", "HydraHarpT2", "HydraHarp2T3",
            "HydraHarp2T2", "TimeHarp260NT3", "TimeHarp260PT3", "GenericT3",
            "GenericT2"} <= names
    for code, r in RECORD_TYPES.items():         # ptufile's codes, and PicoQuant's for
        if not r.name.startswith("TimeHarp"):     # the TimeHarp 260 (they differ)
            assert getattr(ptufile.PtuRecordType, r.name) == code


def test_randomly_damaged_ptu_files_import_or_give_one_line(tmp_path):
    """Bytes of a small image file changed at random (header and records), 30 times:
    each import either writes a stack or is refused with one line, never a traceback."""
    from test_hostile import run_cli
    rng = np.random.default_rng(8)
    h = rng.poisson(2.0, size=(1, 2, 3, 1, 32)).astype(np.uint16)
    ptufile.imwrite(str(tmp_path / "good.ptu"), h, global_resolution=32 * 8e-12,
                    tcspc_resolution=8e-12, pixel_time=1e-6)
    good = open(tmp_path / "good.ptu", "rb").read()
    grid = {"shape": [3, 2], "corner_00": [-0.6, -0.3, -0.2],
            "corner_10": [-0.6, 0.3, -0.2], "corner_01": [-0.6, -0.3, 0.2]}
    setup = _setup(str(tmp_path), [{"file": "bad.ptu", "spots": [0, 1]}], grid)
    outcomes = set()
    for i in range(30):
        data = bytearray(good)
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 6))):
            data[pos] = int(rng.integers(0, 256))
        (tmp_path / "bad.ptu").write_bytes(bytes(data))
        out = tmp_path / f"o{i}.npz"
        status, _, err = run_cli(["import", setup, "--out", out, "--quiet"])
        assert status in (0, 2) and "Traceback" not in err, err
        assert status == 0 or (len(err.strip().splitlines()) == 1 and not out.exists()), err
        outcomes.add(status)
    assert outcomes == {0, 2}
