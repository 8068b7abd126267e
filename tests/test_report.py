"""shadowcarve.report: scoring against a ground truth, and what the report says of it."""

import json
import shutil

import numpy as np

from shadowcarve.report import compare

CARVE_ONLY = (("carve-tof", "carve", True),)


def test_without_a_visibility_file_the_exact_hull_comes_from_the_truth(tmp_path,
                                                                       noiseless_stack_path):
    """The hull of the ground truth's own ray-cast visibility is the hull of the file synth
    wrote beside the stack (both exact ray casting): the same IoU, the source named."""
    gt = str(noiseless_stack_path).replace(".npz", ".gt.ply")
    alone = tmp_path / "alone.npz"
    shutil.copy(noiseless_stack_path, alone)
    reports = {}
    for name, path in (("file", noiseless_stack_path), ("cast", alone)):
        compare(str(path), gt, str(tmp_path / name), resolution=20, n_samples=2000,
                methods=CARVE_ONLY)
        reports[name] = json.loads((tmp_path / name / "report.json").read_text())
    with_file, cast = reports["file"], reports["cast"]
    assert with_file["true_visibility"].startswith("file ")
    assert cast["true_visibility"] == "ray cast from the ground-truth mesh"
    assert 0.05 < cast["exact_hull_iou_to_truth"] < 1.0
    assert cast["exact_hull_iou_to_truth"] == with_file["exact_hull_iou_to_truth"]
    assert (cast["methods"][0]["iou_to_exact_hull"]
            == with_file["methods"][0]["iou_to_exact_hull"])
    assert "ray cast from the ground-truth mesh" in (tmp_path / "cast" / "report.md").read_text()
    # a truth moved aside gives another hull
    import trimesh
    moved = trimesh.load(gt)
    moved.apply_translation((0.0, 0.5 * moved.extents[1], 0.0))
    moved.export(tmp_path / "moved.ply")
    compare(str(alone), str(tmp_path / "moved.ply"), str(tmp_path / "moved"), resolution=20,
            n_samples=2000, methods=CARVE_ONLY)
    moved_report = json.loads((tmp_path / "moved" / "report.json").read_text())
    assert not np.isclose(moved_report["methods"][0]["iou_to_exact_hull"],
                          cast["methods"][0]["iou_to_exact_hull"])
