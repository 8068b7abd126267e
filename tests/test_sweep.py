import json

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
