"""The config tree: thesis defaults, and errors with key path and line."""

import re
from collections.abc import Iterator
from pathlib import Path
from typing import get_args, get_origin

import pytest
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from flexfence.config import CellConfig, load_config
from flexfence.errors import ConfigError


def test_defaults_are_the_thesis_values() -> None:
    cfg = CellConfig()
    camera = cfg.cameras[0]
    assert (camera.width_px, camera.height_px) == (176, 144)
    assert camera.fov_deg == (47.5, 39.6)
    assert camera.unambiguous_range_m == 7.5
    assert camera.noise.distance_error_fraction == 0.01
    assert camera.frame_rate_hz == 10.0
    assert camera.position_m[2] == 4.12
    p = cfg.perception
    assert (p.offset_mm, p.background_frames, p.plausibility_radius_px) == (120.0, 500, 1)
    assert (cfg.planning.speed_full_at_px, cfg.planning.speed_zero_at_px) == (15.0, 5.0)
    assert (cfg.planning.goal_tolerance_mm, cfg.planning.subgoal_tolerance_mm) == (50.0, 30.0)
    assert cfg.robot.reduced_tcp_speed_mm_s == 250.0
    assert cfg.robot.loop_period_ms == 20.0


_THESIS = re.compile(r"\bthesis (\d+(\.\d+)*|eq\. \d+|fig\. \d+)", re.IGNORECASE)


def _leaf_fields(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, FieldInfo]]:
    """Every field of the tree that holds a value (not a sub-table), with its dotted path."""
    for name, field in model.model_fields.items():
        annotation = field.annotation
        inner = get_args(annotation)[0] if get_origin(annotation) is list else annotation
        if isinstance(inner, type) and issubclass(inner, BaseModel):
            yield from _leaf_fields(inner, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", field


def test_every_field_names_its_source() -> None:
    # A thesis section (equation, figure) or "chosen:" with a reason after it.
    fields = dict(_leaf_fields(CellConfig))
    assert (
        len(fields) > 50
        and "perception.offset_mm" in fields
        and "cameras.noise.phase_wrap" in fields
    )
    missing = [
        f"{path}: {field.description!r}"
        for path, field in fields.items()
        if not (_THESIS.search(field.description or "") or "chosen: " in (field.description or ""))
    ]
    assert not missing, "fields without a source:\n" + "\n".join(missing)


@pytest.mark.parametrize(
    "path", ["planning.safety_margin_mm", "perception.min_region_px", "perception.max_frame_age_s"]
)
def test_values_the_thesis_does_not_give_say_chosen(path: str) -> None:
    # The thesis gives no number for these (5.5.5 and 5.2.4.2 name a margin and a size filter
    # only); a numeric default must say it was chosen.
    field = dict(_leaf_fields(CellConfig))[path]
    if field.default is not None:
        assert "chosen:" in (field.description or "")


def test_load_reports_every_error_with_key_path_and_line(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text(
        "[perception]\n"
        "offset_mm = -5\n"
        "background_frames = 500\n"
        "\n"
        "[[cameras]]\n"
        'id = "left"\n'
        "width_px = 0\n"
        "\n"
        "[robot]\n"
        "colour = 'red'\n"
    )
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert f"{path}:2: perception.offset_mm" in message
    assert f"{path}:7: cameras.0.width_px" in message
    assert f"{path}:10: robot.colour" in message
    assert "3 invalid value(s)" in message


def test_syntax_error_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("[perception]\noffset_mm = = 3\n")
    with pytest.raises(ConfigError, match=r"line 2"):
        load_config(path)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_speed_ramp_must_rise(tmp_path: Path) -> None:
    path = tmp_path / "ramp.toml"
    path.write_text("[planning]\nspeed_full_at_px = 5\nspeed_zero_at_px = 15\n")
    with pytest.raises(
        ConfigError, match=r"planning.speed_zero_at_px: .*must be below speed_full_at_px"
    ):
        load_config(path)


def test_duplicate_camera_ids_are_refused() -> None:
    with pytest.raises(ValueError, match="unique"):
        CellConfig.model_validate({"cameras": [{"id": "a"}, {"id": "a"}]})
