"""The static layout of the simulated cell (thesis 3.3, fig. 13-14).

World frame = robot base frame: origin at the base centre on the floor, z up,
x towards the open front of the cell, y to the left when facing the front.
Walls stand on three sides (back, left, right), more than 2.70 m high.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Reflectivity (fraction of the emitted near-infrared light returned) of the
# cell's materials; thesis 3.2: only grey jeans and a black shirt were found
# to reflect too little, and the reference balls are highly reflective.
REFLECTIVITY = {
    "floor": 0.45,
    "wall": 0.6,
    "furniture": 0.5,
    "robot": 0.55,
    "skin": 0.4,
    "clothes": 0.5,
    "dark": 0.03,
    "cardboard": 0.5,
    "marker": 4.0,
}


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre and half sizes in metres (world frame)."""

    name: str
    centre_m: tuple[float, float, float]
    half_size_m: tuple[float, float, float]
    material: str = "furniture"


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder standing on ``base_z_m`` with radius and height in metres."""

    name: str
    centre_xy_m: tuple[float, float]
    radius_m: float
    height_m: float
    base_z_m: float = 0.0
    material: str = "furniture"


@dataclass(frozen=True)
class Sphere:
    """A sphere: centre and radius in metres."""

    name: str
    centre_m: tuple[float, float, float]
    radius_m: float
    material: str = "marker"


def _walls(
    back_x_m: float, left_y_m: float, right_y_m: float, front_x_m: float, height_m: float
) -> list[Box]:
    thick = 0.05
    depth = (front_x_m - back_x_m) / 2.0
    mid_x = (front_x_m + back_x_m) / 2.0
    width = (left_y_m - right_y_m) / 2.0
    mid_y = (left_y_m + right_y_m) / 2.0
    half_h = height_m / 2.0
    return [
        Box(
            "wall_back",
            (back_x_m - thick, mid_y, half_h),
            (thick, width + 2 * thick, half_h),
            "wall",
        ),
        Box("wall_left", (mid_x, left_y_m + thick, half_h), (depth, thick, half_h), "wall"),
        Box("wall_right", (mid_x, right_y_m - thick, half_h), (depth, thick, half_h), "wall"),
    ]


# The three reference balls of thesis 3.3 / 4.3.5, on marked floor positions.
REFERENCE_MARKERS = (
    Sphere("marker_1", (1.05, 0.75, 0.06), 0.06),
    Sphere("marker_2", (1.05, -0.75, 0.06), 0.06),
    Sphere("marker_3", (0.35, 0.95, 0.06), 0.06),
)


@dataclass(frozen=True)
class CellLayout:
    """Everything in the cell that does not move.

    The wall at positive y (on the left when facing the front) appears on the
    right of the default camera's image, close enough to be in view, so its
    steep surface shows the noise the thesis saw there (4.3.3).
    """

    wall_height_m: float = 2.7
    back_x_m: float = -1.5
    left_y_m: float = 1.8
    right_y_m: float = -2.6
    front_x_m: float = 4.0
    boxes: tuple[Box, ...] = (
        # table: top and four legs
        Box("table_top", (1.2, -1.45, 0.73), (0.4, 0.3, 0.02)),
        Box("table_leg_1", (0.85, -1.2, 0.355), (0.025, 0.025, 0.355)),
        Box("table_leg_2", (1.55, -1.2, 0.355), (0.025, 0.025, 0.355)),
        Box("table_leg_3", (0.85, -1.7, 0.355), (0.025, 0.025, 0.355)),
        Box("table_leg_4", (1.55, -1.7, 0.355), (0.025, 0.025, 0.355)),
    )
    cylinders: tuple[Cylinder, ...] = (
        Cylinder("stool_seat", (-0.7, 1.25), 0.18, 0.05, base_z_m=0.42),
        Cylinder("stool_leg", (-0.7, 1.25), 0.03, 0.42),
    )
    markers: tuple[Sphere, ...] = field(default=())

    @property
    def walls(self) -> list[Box]:
        return _walls(
            self.back_x_m, self.left_y_m, self.right_y_m, self.front_x_m, self.wall_height_m
        )
