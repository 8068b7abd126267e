"""Synthesis speed and memory at paper scale (60 spots x 4400 detectors x ~900 bins).

Runs ``shadowcarve synth`` in a child process per configuration and reports wall time,
peak resident memory and output size. Writes ``benchmarks/results/synth.json``.

Usage: python benchmarks/bench_synth.py [--quick] [--keep DIR]
"""

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import run_cli_measured, table, write_json  # noqa: E402

CONFIGS = [
    ("paper per-spot, Poisson", []),
    ("paper per-spot, Poisson, h5", ["--h5"]),
    ("paper fully multiplexed", ["--multiplex", "1"]),
    ("paper per-spot, noiseless float32", ["--noiseless"]),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the first configuration")
    ap.add_argument("--keep", metavar="DIR", help="keep the stacks in DIR")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or tmp
        for label, extra in CONFIGS[:1] if args.quick else CONFIGS:
            ext = ".h5" if "--h5" in extra else ".npz"
            extra = [e for e in extra if e != "--h5"]
            out = os.path.join(folder, label.replace(" ", "_").replace(",", "") + ext)
            argv = ["synth", "--scene", "mannequin", "--out", out, "--quiet"] + extra
            wall, peak, _ = run_cli_measured(argv)
            size = os.path.getsize(out) / 2**20
            rows.append({"config": label, "seconds": round(wall, 2),
                         "peak_rss_mib": round(peak), "output_mib": round(size),
                         "peak/output": round(peak / size, 2)})
    table(rows, ["config", "seconds", "peak_rss_mib", "output_mib", "peak/output"])
    print("wrote", write_json("synth", {"rows": rows}))


if __name__ == "__main__":
    main()
