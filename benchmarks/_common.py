"""Helpers shared by the benchmark scripts: machine description, tables, JSON output."""

import json
import os
import platform
import subprocess
import sys
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def machine():
    """A short description of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem, 1),
            "python": platform.python_version(), "platform": platform.platform()}


def table(rows, columns):
    """Print ``rows`` (list of dicts) as a fixed-width table of ``columns``."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.rjust(w) for c, w in zip(columns, widths))
    print(line)
    print("-" * len(line))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))


def write_json(name, payload):
    """Write ``payload`` with the machine description to ``results/NAME.json``."""
    os.makedirs(RESULTS, exist_ok=True)
    payload = dict(payload, machine=machine(), date=time.strftime("%Y-%m-%d %H:%M:%S"))
    path = os.path.join(RESULTS, name + ".json")
    with open(path + ".tmp", "w") as fh:
        json.dump(payload, fh, indent=2)
    os.replace(path + ".tmp", path)
    return path


# VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork + exec, so a child started by
# a large parent would report the parent's size.
_CHILD = ("import sys\n"
          "from shadowcarve.cli import main\n"
          "rc = main(sys.argv[1:])\n"
          "hwm = open('/proc/self/status').read().split('VmHWM:')[1].split()[0]\n"
          "print('__MAXRSS__', hwm)\n"
          "sys.exit(rc)\n")


def run_cli_measured(argv):
    """Run ``shadowcarve ARGV`` in a child process.

    Returns
    -------
    wall : float
        Seconds, including interpreter start and imports.
    peak_mib : float
        Peak resident memory of that child alone (VmHWM), MiB; file pages of a
    memory-mapped stack that were read count in it.
    stdout : str
    """
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _CHILD] + list(argv), capture_output=True,
                          text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"benchmark command failed: shadowcarve {' '.join(argv)}")
    lines = proc.stdout.splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("__MAXRSS__")][0] / 1024.0
    return wall, peak, "\n".join(x for x in lines if not x.startswith("__MAXRSS__"))
