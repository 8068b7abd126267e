import json

import numpy as np
import pytest

from shadowcarve.bounds import spectrum_task
from shadowcarve.cli import main
from shadowcarve.sweep import run_sweep, task_seeds


def test_task_seeds_are_reproducible_and_distinct():
    a, b = task_seeds(7, 20), task_seeds(7, 20)
    assert a == b and len(set(a)) == 20 and task_seeds(8, 20) != a


def test_results_do_not_depend_on_the_scheduler():
    tasks = [dict(sensor=s, n_detectors=n, grid=3, n_rows=600)
             for s in ("spad", "pmd") for n in (3, 5)]
    sync = run_sweep(spectrum_task, tasks, scheduler="sync", seed=3, progress=False)
    threads = run_sweep(spectrum_task, tasks, scheduler="threads", seed=3, progress=False)
    local = run_sweep(spectrum_task, tasks, scheduler="local", seed=3, progress=False,
                      n_workers=2)
    assert json.dumps(sync) == json.dumps(threads) == json.dumps(local)
    assert [r["n_detectors"] for r in sync] == [3, 5, 3, 5]   # task order kept
    assert sync[0]["seed"] != sync[2]["seed"]


def test_bounds_command_writes_json(tmp_path, capsys):
    out = tmp_path / "spectrum.json"
    assert main(["bounds", "--experiment", "spectrum", "--json", str(out), "--quick",
                 "--scheduler", "sync", "--repeats", "1", "--quiet", "--png",
                 str(tmp_path / "s.png")]) == 0
    result = json.loads(out.read_text())
    assert len(result["runs"]) == 8 and (tmp_path / "s.png").exists()
    coh = {(r["sensor"], r["n_detectors"]): r["coherence"] for r in result["summary"]}
    # the paper's Fig. 2: finer time resolution and more detectors lower the coherence
    assert coh[("streak", 16)] < coh[("spad", 16)] < coh[("iccd", 16)] < coh[("pmd", 16)]
    assert coh[("spad", 16)] < coh[("spad", 4)]
    assert "coherence" in capsys.readouterr().out
    assert main(["bounds", "--experiment", "spectrum", "--json", str(tmp_path / "x.txt")]) == 2


@pytest.mark.parametrize("bad", [["--repeats", "0"]])
def test_bounds_bad_arguments(tmp_path, bad):
    assert main(["bounds", "--experiment", "spectrum", "--json", str(tmp_path / "o.json")]
                + bad) == 2


@pytest.mark.parametrize("experiment", ["localization", "detectors"])
def test_localization_experiments_run(tmp_path, experiment):
    out = tmp_path / "o.json"
    assert main(["bounds", "--experiment", experiment, "--json", str(out), "--quick",
                 "--scheduler", "sync", "--repeats", "1", "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert all(r["error_m"] >= 0 for r in result["runs"]) and result["paper_claim"]


def test_two_bounce_experiment_with_custom_placement_options(tmp_path, capsys):
    out = tmp_path / "tb.json"
    assert main(["bounds", "--experiment", "two-bounce", "--json", str(out), "--quick",
                 "--scheduler", "sync", "--quiet", "--sensors", "spad", "intensity",
                 "--measurements", "12", "1"]) == 0
    result = json.loads(out.read_text())
    assert result["repeats"] == 1 and len(result["runs"]) == 4
    assert {c["agrees"] for c in result["checks"]} <= {True, False, None}
    rows = {(r["sensor"], r["n_measurements"]): r for r in result["summary"]}
    assert rows[("intensity", 1)]["min_rank"] < rows[("spad", 1)]["min_rank"]
    assert "agrees" in capsys.readouterr().out
    # a relay wall given as points, detectors on a grid of them
    wall = tmp_path / "wall.txt"
    xs = np.linspace(-0.5, 0.5, 5)
    np.savetxt(wall, [[x, y, 0.1 * x * x] for x in xs for y in xs])
    out2 = tmp_path / "sp.json"
    assert main(["bounds", "--experiment", "spectrum", "--json", str(out2), "--quick",
                 "--scheduler", "sync", "--quiet", "--sensors", "spad", "--detectors", "25",
                 "--wall-points", str(wall), "--placement", "grid", "--repeats", "1"]) == 0
    assert json.loads(out2.read_text())["options"]["placement"] == "grid"


@pytest.mark.parametrize("bad", [["--sensors", "webcam"], ["--wall-points", "nope.npy"],
                                 ["--grid", "0"], ["--geometry", "x.npz"]])
def test_bounds_bad_options(tmp_path, bad, capsys):
    assert main(["bounds", "--experiment", "spectrum", "--json", str(tmp_path / "o.json"),
                 "--quick", "--scheduler", "sync"] + bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1


def test_two_bounce_experiment_on_a_stack_geometry(tmp_path, noiseless_stack_path):
    from shadowcarve.io import read_stack
    out = tmp_path / "own.json"
    assert main(["bounds", "--experiment", "two-bounce", "--json", str(out), "--scheduler",
                 "sync", "--quiet", "--sensors", "spad", "--measurements", "1", "--grid",
                 "3", "--geometry", str(noiseless_stack_path)]) == 0
    result = json.loads(out.read_text())
    with read_stack(noiseless_stack_path) as st:
        g = st.geometry
    # the rays are the (spot, detector) segments that meet the analysed cube (the
    # stack's volume centre +- 0.2 m): count them by the slab method
    c = 0.5 * (g.volume_min + g.volume_max)
    lo, hi = c - 0.2, c + 0.2
    a = np.repeat(g.laser_points, g.n_detectors, axis=0)
    d = np.tile(g.detector_points, (g.n_spots, 1)) - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - a) / d, (hi - a) / d
    t_in = np.nanmax(np.where(d != 0, np.minimum(t1, t2), -np.inf), axis=1)
    t_out = np.nanmin(np.where(d != 0, np.maximum(t1, t2), np.inf), axis=1)
    inside = np.all((d != 0) | ((a >= lo) & (a <= hi)), axis=1)
    meets = inside & (np.maximum(t_in, 0) < np.minimum(t_out, 1))
    assert result["runs"][0]["rays"] == np.count_nonzero(meets) > 0
    assert result["runs"][0]["voxels"] == 27


def test_bounds_json_is_identical_on_a_local_cluster_and_dask_default(tmp_path):
    files = []
    for scheduler in ("local", "threads"):       # threads: dask.delayed's default scheduler
        out = tmp_path / f"{scheduler}.json"
        assert main(["bounds", "--experiment", "photometric", "--json", str(out), "--quick",
                     "--scheduler", scheduler, "--quiet", "--repeats", "2"]) == 0
        files.append(out.read_bytes())
    assert files[0] == files[1]


def test_quick_two_bounce_on_a_stack_geometry_subsamples_it(tmp_path, noiseless_stack_path,
                                                            capsys):
    out = tmp_path / "quick.json"
    assert main(["bounds", "--experiment", "two-bounce", "--json", str(out), "--quick",
                 "--scheduler", "sync", "--quiet", "--sensors", "spad", "--measurements",
                 "12", "1", "--geometry", str(noiseless_stack_path)]) == 0
    result = json.loads(out.read_text())
    # the stack's 12 spots and 16 x 12 detectors, cut to the quick 12 spots, 12 x 8 grid
    assert result["quick_geometry"] == {"spots": [12, 12], "detectors": [96, 192],
                                        "detector_grid": [12, 8]}
    assert all(r["rays"] <= 12 * 96 and r["voxels"] == 125 for r in result["runs"])
    assert "subsampled evenly to 12 spots and 96 detectors" in capsys.readouterr().out
