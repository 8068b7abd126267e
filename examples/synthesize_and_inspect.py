"""Synthesise a small stack of a torus and print what a detector sees.

Usage: python examples/synthesize_and_inspect.py [OUT.npz]
"""

import sys

import numpy as np

from data_synth import TwoWallSetup, make_scene, place_in_volume, synthesize
from shadowcarve import read_stack

out = sys.argv[1] if len(sys.argv) > 1 else "torus.npz"
setup = TwoWallSetup(laser_grid=(5, 3), detector_grid=(40, 28))
geometry = setup.geometry()
mesh = place_in_volume(make_scene("torus"), geometry.volume_min, geometry.volume_max)
info = synthesize(mesh, geometry, out, photons=1000, dark=0.002, progress=False)
stack = read_stack(out)
times = stack.arrival_times()
counts = stack.measurement(0)
s = int(np.argmax(counts.sum(axis=1)))
peak = int(np.argmax(counts[s]))
print(f"{out}: K={stack.n_measurements} S={stack.n_detectors} T={stack.n_bins}, "
      f"{100 * info['lit_fraction']:.1f}% of segments lit")
print(f"spot 0 -> detector {s}: arrival {times[0, s] * 1e9:.4f} ns, peak bin at "
      f"{(stack.t0 + (peak + 0.5) * stack.bin_width) * 1e9:.4f} ns, "
      f"{int(counts[s].sum())} photons")
