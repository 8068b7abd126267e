import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest
import trimesh

from shadowcarve.errors import InputError
from shadowcarve.report import compare, report_notes, table_cells
from shadowcarve.report_html import mesh_traces, write_html


class _Tags(HTMLParser):
    """Every start tag of a page with its attributes (script bodies are not parsed)."""

    def __init__(self):
        super().__init__()
        self.tags = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def _tags(path):
    parser = _Tags()
    parser.feed(open(path, encoding="utf-8").read())
    return parser.tags


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory, noiseless_stack_path):
    folder = tmp_path_factory.mktemp("report")
    gt = str(noiseless_stack_path).replace(".npz", ".gt.ply")
    compare(str(noiseless_stack_path), gt, str(folder), resolution=16, n_samples=2000)
    return folder


def test_report_html_is_self_contained(report_dir):
    path = report_dir / "report.html"
    text = path.read_text(encoding="utf-8")
    tags = _tags(path)
    for tag, attrs in tags:
        for key in ("src", "href"):
            value = (attrs.get(key) or "").strip().lower()
            assert not value.startswith(("http:", "https:", "//", "ftp:")), (tag, attrs)
    assert not any(tag == "script" and "src" in attrs for tag, attrs in tags)
    assert not any(tag == "link" for tag, _ in tags)
    assert 'src="http' not in text.split("<script", 1)[0]
    images = [attrs["src"] for tag, attrs in tags if tag == "img"]
    assert len(images) == 2 and all(s.startswith("data:image/png;base64,") for s in images)
    # plotly's JavaScript inline, one mesh trace for the ground truth and each method
    assert "Plotly.newPlot" in text and len(text) > 3_000_000
    report = json.loads((report_dir / "report.json").read_text())
    names = ["ground truth"] + [m["method"] for m in report["methods"] if "mesh" in m]
    assert re.findall(r'"legendgroup":"([^"]+)"', text) == names
    for word in ("Chamfer-L1 mm", "Run times", "carve-tof", "ground truth"):
        assert word in text


def test_report_text_units_and_per_spot_note(report_dir):
    md = (report_dir / "report.md").read_text()
    assert "in millimetres in this table" in md and "report.html" in md
    assert "carve-tof and carve-intensity then agree" in md       # a per-spot stack
    assert json.loads((report_dir / "report.json").read_text())["one_spot_per_measurement"]


def test_mesh_traces_decimate_and_skip_missing_meshes():
    big = trimesh.creation.icosphere(subdivisions=5)
    traces = mesh_traces({"truth": big, "none": None, "a": big}, max_faces=3000)
    assert [t.name for t in traces] == ["truth", "a"]
    assert all(len(t.i) <= 3000 for t in traces)
    assert traces[0].opacity < traces[1].opacity < 1.0       # the truth: a ghost


def test_write_html_notes_missing_meshes(tmp_path, sphere_mesh):
    report = {"stack": "s.npz", "ground_truth": "gt.ply", "grid_shape": [4, 4, 4],
              "voxel_size_m": 0.01, "taus_m": [0.01], "conventions": "c",
              "methods": [{"method": "carve-tof", "seconds": 0.5, "volume_iou": 0.5},
                          {"method": "backproject-tof", "seconds": 1.5, "volume_iou": 0.0}]}
    path = tmp_path / "r.html"
    write_html(str(path), report, {"carve-tof": sphere_mesh, "backproject-tof": None},
               sphere_mesh, [], table_cells(report), report_notes(report))
    text = path.read_text()
    assert "No surface (nothing to mesh): backproject-tof" in text
    assert "2.00" in text                                   # the total run time
    with pytest.raises(InputError, match="path"):
        write_html(str(tmp_path / "r.txt"), report, {}, sphere_mesh, [], ([], []), [])


def _net_urls(net_log):
    """http(s) URLs that Chromium's net log records."""
    text = open(net_log, encoding="utf-8", errors="replace").read()
    return set(re.findall(r'"url":"(https?://[^"]*)"', text))


def test_report_html_renders_meshes_in_chromium(report_dir, tmp_path):
    import matplotlib.image as mpimg

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium)")
    shot, net_log = tmp_path / "shot.png", tmp_path / "net.json"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader",
           "--enable-unsafe-swiftshader", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,1000",
           "--virtual-time-budget=15000", f"--log-net-log={net_log}",
           f"--screenshot={shot}", (report_dir / "report.html").resolve().as_uri()]
    subprocess.run(cmd, capture_output=True, timeout=180, check=False)
    assert shot.exists(), "Chromium wrote no screenshot"
    rgb = mpimg.imread(str(shot))[..., :3]
    # the 3D scene sits below the title, left of the legend
    scene = rgb[int(0.3 * rgb.shape[0]):int(0.9 * rgb.shape[0]),
                int(0.1 * rgb.shape[1]):int(0.7 * rgb.shape[1])]
    tones = np.unique((scene * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(tones) > 300, "the scene looks blank"
    # carve-tof (blue) under the grey, translucent ground truth: many bluish pixels
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    assert np.mean((b > r + 0.15) & (b > g + 0.05)) > 0.02, "no mesh colour in the scene"
    # nothing fetched by the page: the only traffic is Chromium's own (Google services)
    if os.path.exists(net_log):
        page = {u for u in _net_urls(net_log)
                if not re.match(r"https?://[^/]*(google\.com|googleapis\.com)/", u)}
        assert not page, page
