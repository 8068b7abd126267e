import subprocess
import sys

import numpy as np
import pytest

from shadowcarve import read_stack
from shadowcarve.cli import main


def test_synth_then_info(tmp_path, capsys):
    out = tmp_path / "s.h5"
    rc = main(["synth", "--scene", "sphere", "--out", str(out), "--laser-grid", "3", "2",
               "--detector-grid", "8", "6", "--multiplex", "2", "--photons", "200",
               "--quiet"])
    assert rc == 0
    s = read_stack(out)
    assert s.transients.shape[:2] == (2, 48) and s.patterns.sum() == 6
    assert (tmp_path / "s.gt.ply").exists() and (tmp_path / "s.visibility.npy").exists()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "K = 2 (grouped" in text and "S = 48 (grid 8 x 6)" in text


@pytest.mark.parametrize("argv, words", [
    (["info", "missing.npz"], "no such file"),
    (["info", "x.txt"], "extension"),
    (["synth", "--out", "o.npz", "--scene", "nope"], "--scene"),
    (["synth", "--out", "o.npz", "--photons", "-1"], "--photons"),
    (["synth", "--out", "o.npz", "--dark", "nan"], "--dark"),
    (["synth", "--out", "o.npz", "--multiplex", "0"], "--multiplex"),
    (["synth", "--out", "o.npz", "--laser-grid", "0", "3"], "--laser-grid"),
    (["synth", "--out", "nofolder/o.npz", "--laser-grid", "2", "2",
      "--detector-grid", "2", "2"], "does not exist"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err and "Traceback" not in err
    assert not (tmp_path / "o.npz").exists()


def test_unreadable_stack_from_a_subprocess(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    proc = subprocess.run([sys.executable, "-m", "shadowcarve.cli", "info", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("shadowcarve info: error:")
    assert "Traceback" not in proc.stderr


def test_help_lists_subcommands():
    proc = subprocess.run([sys.executable, "-m", "shadowcarve.cli", "--help"],
                          capture_output=True, text=True)
    assert proc.returncode == 0
    for word in ("synth", "info", "demo"):
        assert word in proc.stdout
