"""rtctl report writes the case studies: a table per plant, plots, honest verdicts."""

import pytest

import plants
from rtctl.report import build_report


@pytest.mark.heavy
def test_report_for_a_brockett_failing_plant_says_why(tmp_path, cheap_certificates):
    path = build_report(tmp_path, names=("manipulator",), limit=False)
    text = path.read_text()
    assert "Brockett's necessary condition fails" in text
    assert "| book |" in text
    assert "achieves:" in text  # which states settle and which stall


@pytest.mark.heavy
def test_report_plots_what_it_can_run(tmp_path, cheap_certificates):
    path = build_report(tmp_path, names=("cartpole",), limit=False)
    text = path.read_text()
    assert plants.get("cartpole").title in text
    assert (tmp_path / "case-studies" / "cartpole.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "case-studies" / "cartpole-regions.png").read_bytes()[:4] == b"\x89PNG"
    assert "| 2-D region share (digital) |" in text and "| RMS input at rest (digital) |" in text


@pytest.mark.heavy
def test_a_report_on_some_plants_replaces_their_sections_and_keeps_the_others(tmp_path, cheap_certificates):
    """`rtctl report --plants X` into an existing case-studies.md: X's section is new, every
    other plant's stays where it was (it once wrote a file with X alone)."""
    path = tmp_path / "case-studies.md"
    path.write_text("# Case studies\n\nold header\n\n## Planar VTOL aircraft (section 5.1, A.7)\n\nvtol, kept\n\n"
                    f"## {plants.get('manipulator').title}\n\nmanipulator, stale\n\n## Last\n\nlast, kept\n")
    build_report(tmp_path, names=("manipulator",), limit=False)
    text = path.read_text()
    assert "vtol, kept" in text and "last, kept" in text and "manipulator, stale" not in text
    assert "Brockett's necessary condition fails" in text and "old header" not in text
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    assert headings == ["## Planar VTOL aircraft (section 5.1, A.7)", f"## {plants.get('manipulator').title}", "## Last"]


def test_merging_appends_a_section_the_old_file_lacks():
    from rtctl.report import merge_sections

    merged = merge_sections("# H\n\nold\n\n## A\n\na\n", "# H\n\nnew\n\n## B\n\nb\n\n## A\n\na2\n")
    assert merged == "# H\n\nnew\n\n## A\n\na2\n\n## B\n\nb\n"


@pytest.mark.heavy
def test_the_report_writes_each_plant_as_it_finishes_and_says_how_far_it_is(tmp_path, cheap_certificates):
    seen = []

    def progress(what: str) -> None:
        if " of 2 plants written" in what:
            seen.append((what, (tmp_path / "case-studies.md").read_text()))

    build_report(tmp_path, names=("manipulator", "usv"), limit=False, progress=progress)
    assert [what.split(" plants")[0] for what, _ in seen] == ["1 of 2", "2 of 2"]
    first, text = seen[0]
    assert "about" in first and "s to go" in first  # an estimate of the time left
    assert plants.get("manipulator").title in text and plants.get("usv").title not in text
    assert plants.get("usv").title in seen[1][1]


def test_the_report_writes_outside_the_repository_unless_told():
    from pathlib import Path

    from rtctl.cli import build_parser

    args = build_parser().parse_args(["report"])
    assert Path(args.out) == Path.home() / "rtctl-report"
    assert build_parser().parse_args(["report", "--out", "docs"]).out == "docs"
