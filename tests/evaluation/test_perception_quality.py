"""Issue 3 quality figures, at the issue's own counts, on the simulated cell."""

from flexfence.evaluation.perception_quality import run_case


def test_empty_cell_shows_no_object_region_in_3000_frames() -> None:
    result = run_case(None, frames=3000, seed=0)
    assert result["frames_with_objects"] == 0  # the thesis needed 200 mm for this (4.3.3)


def test_standing_person_is_found_in_at_least_999_of_1000_frames() -> None:
    result = run_case("normal", frames=3000, seed=1)
    assert result["frames_person_found"] >= 0.999 * result["frames"]


def test_person_in_dark_clothes_is_still_found() -> None:
    result = run_case("dark", frames=3000, seed=2)
    assert result["frames_person_found"] >= 0.999 * result["frames"]
