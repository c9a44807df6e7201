"""rtctl report writes the case studies: a table per plant, plots, honest verdicts."""

import plants
from rtctl.report import build_report


def test_report_for_a_brockett_failing_plant_says_why(tmp_path):
    path = build_report(tmp_path, names=("manipulator",), limit=False)
    text = path.read_text()
    assert "Brockett's necessary condition fails" in text
    assert "| book |" in text
    assert "achieves:" in text  # which states settle and which stall


def test_report_plots_what_it_can_run(tmp_path):
    path = build_report(tmp_path, names=("cartpole",), limit=False)
    text = path.read_text()
    assert plants.get("cartpole").title in text
    assert (tmp_path / "case-studies" / "cartpole.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "case-studies" / "cartpole-regions.png").read_bytes()[:4] == b"\x89PNG"
    assert "| 2-D region share (digital) |" in text and "| RMS input at rest (digital) |" in text
