"""Coverage of a cell: where its cameras monitor, and where a person could be unseen.

The commissioning check behind ``flexfence coverage`` (docs/coverage.md). It
builds the monitored-space model (:mod:`flexfence.perception.monitored`) of the
configured cell from each camera's calibration and background, and reports the
possibly occupied space -- unmonitored space a person hidden in it can reach --
that lies within the protective separation distance of the robot's working
envelope: ``S_p = v_h (T_r + T_s) + C + Z_d + Z_r`` at zero robot speed
(ISO/TS 15066 eq. 1, ISO 13855; the planner's own terms,
:class:`flexfence.planning.ssm.SsmParameters`). The working envelope is the
vertical cylinder about axis 1 of the arm's largest horizontal reach (thesis
3.1). A person who can wait there unseen can be nearer to the moving arm than
S_p before any camera sees them: the check fails.

The picture shows the cell from above in height bands: per floor spot, what the
band holds (possibly occupied, unmonitored but out of a hidden person's reach,
at a surface or solid, monitored), the reach and the envelope plus S_p, and the
cameras.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.perception.monitored import MonitoredSpace
from flexfence.robot import kinematics
from flexfence.runtime.components import build_cell_space

#: Height bands of the report and the picture (m above the floor).
BANDS_M: tuple[tuple[float, float], ...] = ((0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0))


def arm_reach_m(arm: kinematics.ArmModel) -> float:
    """The arm's largest horizontal reach from axis 1 to the flange, metres (thesis 3.1):
    ``a1 + a2 + hypot(a3, d4) + d6``, plus the tool offset's length."""
    return (
        arm.dh_a_m[0]
        + arm.dh_a_m[1]
        + math.hypot(arm.dh_a_m[2], arm.dh_d_m[3])
        + arm.dh_d_m[5]
        + float(np.linalg.norm(arm.tool_offset_m))
    )


def protective_separation_at_rest_m(
    config: CellConfig, calibration: CalibrationRecord | None
) -> float:
    """S_p (m) at zero robot speed with the planner's terms for this cell (ISO/TS 15066
    eq. 1): the person's approach during the reaction and stopping time, the intrusion
    distance and both position uncertainties."""
    from flexfence.planning.planner import Planner
    from flexfence.planning.ssm import protective_separation_m

    params = Planner(config, calibration).params
    return protective_separation_m(0.0, params, params.human_speed_m_s)


@dataclass(frozen=True)
class BandFigures:
    """Possibly occupied space within S_p of the envelope, in one height band.

    Attributes
    ----------
    z_m:
        The band (low, high), metres above the floor.
    volume_m3:
        Its volume, m^3.
    x_m, y_m:
        Its extent (low, high), robot base frame, metres; None when there is none.
    nearest_m:
        Horizontal distance of its nearest voxel (less half a voxel diagonal) to the
        working envelope, metres (0: inside the reach); None when there is none.
    """

    z_m: tuple[float, float]
    volume_m3: float
    x_m: tuple[float, float] | None
    y_m: tuple[float, float] | None
    nearest_m: float | None


@dataclass(frozen=True)
class CoverageReport:
    """What ``flexfence coverage`` reports (module docstring).

    Attributes
    ----------
    cameras:
        The camera ids.
    source:
        Where the backgrounds and calibrations came from.
    voxel_m:
        The model's voxel edge, metres.
    reach_m, protective_separation_m:
        The working envelope's radius and S_p at rest, metres.
    monitored_m3, unmonitored_m3, possibly_occupied_m3:
        Volumes of the cell up to a person's height, m^3.
    within_m3:
        Possibly occupied volume within S_p of the envelope, m^3.
    bands:
        The same per height band.
    nearest_point_m:
        The possibly occupied voxel centre nearest the envelope (x, y, z) or None.
    nearest_m:
        Its horizontal distance to the envelope (less half a voxel diagonal), or None.
    passed:
        No possibly occupied space within S_p of the envelope.
    """

    cameras: tuple[str, ...]
    source: str
    voxel_m: float
    reach_m: float
    protective_separation_m: float
    monitored_m3: float
    unmonitored_m3: float
    possibly_occupied_m3: float
    within_m3: float
    bands: tuple[BandFigures, ...]
    nearest_point_m: tuple[float, float, float] | None
    nearest_m: float | None
    passed: bool

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready values."""
        return asdict(self)

    def lines(self) -> list[str]:
        """The report as text lines."""
        out = [
            f"coverage of cameras {', '.join(self.cameras)} ({self.source}), "
            f"voxels {self.voxel_m * 100:.0f} cm",
            f"working envelope: {self.reach_m:.2f} m reach about axis 1; "
            f"S_p at rest {self.protective_separation_m:.2f} m (ISO/TS 15066)",
            f"monitored {self.monitored_m3:.2f} m3, unmonitored {self.unmonitored_m3:.2f} m3, "
            f"possibly occupied (a hidden person reaches it) {self.possibly_occupied_m3:.2f} m3",
        ]
        for band in self.bands:
            lo, hi = band.z_m
            if band.x_m is None or band.y_m is None or band.nearest_m is None:
                out.append(f"  z {lo:.1f}-{hi:.1f} m: none within S_p")
                continue
            out.append(
                f"  z {lo:.1f}-{hi:.1f} m: {band.volume_m3:.2f} m3 within S_p, "
                f"x {band.x_m[0]:.2f}..{band.x_m[1]:.2f} m, y {band.y_m[0]:.2f}..{band.y_m[1]:.2f}"
                f" m, {_from_envelope(band.nearest_m)}"
            )
        if self.passed:
            out.append("PASS: no possibly occupied space within S_p of the working envelope")
        else:
            assert self.nearest_point_m is not None and self.nearest_m is not None
            x, y, z = self.nearest_point_m
            out.append(
                f"FAIL: {self.within_m3:.2f} m3 of possibly occupied space within S_p of the "
                f"working envelope; nearest at ({x:.2f}, {y:.2f}, {z:.2f}) m, "
                f"{_from_envelope(self.nearest_m)}: a person can wait there unseen"
            )
        return out


def _from_envelope(gap_m: float) -> str:
    return "inside the reach" if gap_m <= 0.0 else f"{gap_m:.2f} m beyond the reach"


def coverage_report(
    space: MonitoredSpace,
    reach_m: float,
    protective_separation_m: float,
    source: str = "",
) -> CoverageReport:
    """The report of ``space`` for an envelope of ``reach_m`` and S_p (module docstring)."""
    cell_m3 = space.voxel_m**3
    index = np.argwhere(space.unmonitored_reachable)
    centres = space.voxel_centres_m(index)
    gap = np.maximum(np.hypot(centres[:, 0], centres[:, 1]) - reach_m - space.half_diagonal_m, 0)
    within = gap <= protective_separation_m
    floor = space.origin_m[2]
    bands = []
    for lo, hi in BANDS_M:
        z = centres[:, 2] - floor
        sel = within & (z >= lo) & (z < hi)
        if not sel.any():
            bands.append(BandFigures((lo, hi), 0.0, None, None, None))
            continue
        half = 0.5 * space.voxel_m
        xs, ys = centres[sel, 0], centres[sel, 1]
        bands.append(
            BandFigures(
                (lo, hi),
                float(np.count_nonzero(sel) * cell_m3),
                (float(xs.min() - half), float(xs.max() + half)),
                (float(ys.min() - half), float(ys.max() + half)),
                float(gap[sel].min()),
            )
        )
    nearest_point: tuple[float, float, float] | None = None
    nearest: float | None = None
    if centres.shape[0]:
        k = int(np.argmin(gap))
        nearest_point = (float(centres[k, 0]), float(centres[k, 1]), float(centres[k, 2]))
        nearest = float(gap[k])
    return CoverageReport(
        cameras=space.camera_ids,
        source=source,
        voxel_m=space.voxel_m,
        reach_m=float(reach_m),
        protective_separation_m=float(protective_separation_m),
        monitored_m3=float(np.count_nonzero(space.monitored) * cell_m3),
        unmonitored_m3=float(np.count_nonzero(space.unmonitored) * cell_m3),
        possibly_occupied_m3=float(index.shape[0] * cell_m3),
        within_m3=float(np.count_nonzero(within) * cell_m3),
        bands=tuple(bands),
        nearest_point_m=nearest_point,
        nearest_m=nearest,
        passed=not bool(within.any()),
    )


# Picture colours (RGB 0..1) per floor spot and band, in rising precedence.
_COLOURS = {
    "monitored": (0.62, 0.85, 0.62),
    "surface": (0.78, 0.78, 0.78),
    "unmonitored": (1.0, 0.8, 0.35),
    "possibly occupied": (0.86, 0.2, 0.2),
}


def band_image(space: MonitoredSpace, z_m: tuple[float, float]) -> NDArray[np.float64]:
    """float64 (Nx, Ny, 3): per floor spot the colour of what the band ``z_m`` holds: possibly
    occupied space if any, else unmonitored space if any, else monitored space if any, else
    only surfaces and solids (the floor's band of the offset filter is not counted)."""
    floor = space.origin_m[2]
    z = floor + space.voxel_m * (np.arange(space.shape[2]) + 0.5)
    sel = (z - floor >= z_m[0]) & (z - floor < z_m[1])
    image = np.empty((*space.shape[:2], 3))
    image[:] = _COLOURS["surface"]
    image[space.monitored[:, :, sel].any(axis=2)] = _COLOURS["monitored"]
    image[space.unmonitored[:, :, sel].any(axis=2)] = _COLOURS["unmonitored"]
    image[space.unmonitored_reachable[:, :, sel].any(axis=2)] = _COLOURS["possibly occupied"]
    return image


def write_coverage_png(
    space: MonitoredSpace,
    report: CoverageReport,
    camera_positions_m: Sequence[tuple[float, float, float]],
    path: str | Path,
) -> Path:
    """Write the picture of the cell from above, one panel per height band (PNG)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Patch, Rectangle

    volume = space.volume
    fig = Figure(figsize=(3.2 * len(BANDS_M), 4.6), layout="constrained")
    axes = fig.subplots(1, len(BANDS_M), squeeze=False)[0]
    x0, y0 = space.origin_m[0], space.origin_m[1]
    x1 = x0 + space.voxel_m * space.shape[0]
    y1 = y0 + space.voxel_m * space.shape[1]
    for ax, band in zip(axes, BANDS_M, strict=True):
        image = band_image(space, band)
        # Seen from above: +x (the open front) up, +y to the left.
        ax.imshow(
            image[::-1, ::-1],
            extent=(y1, y0, x0, x1),
            interpolation="nearest",
            origin="upper",
        )
        ax.set_xlim(volume.y_m[1], volume.y_m[0])
        ax.set_ylim(volume.x_m[0], volume.x_m[1])
        for radius, style in (
            (report.reach_m, "-"),
            (report.reach_m + report.protective_separation_m, "--"),
        ):
            ax.add_patch(Circle((0, 0), radius, fill=False, ls=style, lw=1.0, color="black"))
        ax.add_patch(
            Rectangle(
                (volume.y_m[0], volume.x_m[0]),
                volume.y_m[1] - volume.y_m[0],
                volume.x_m[1] - volume.x_m[0],
                fill=False,
                lw=1.5,
                color="dimgray",
            )
        )
        for cid, (cx, cy, cz) in zip(space.camera_ids, camera_positions_m, strict=True):
            ax.plot([cy], [cx], marker="X", color="navy", ms=8)
            ax.annotate(
                f"{cid} ({cz:.1f} m)",
                (cy, cx),
                fontsize=7,
                color="navy",
                xytext=(4, 4),
                textcoords="offset points",
            )
        ax.set_title(f"z {band[0]:.1f}-{band[1]:.1f} m", fontsize=9)
        ax.set_xlabel("y m (left <- +y)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("x m (open front up)", fontsize=8)
    handles = [Patch(color=c, label=name) for name, c in _COLOURS.items()]
    handles.append(Patch(fill=False, ls="-", label=f"reach {report.reach_m:.2f} m"))
    handles.append(
        Patch(fill=False, ls="--", label=f"reach + S_p {report.protective_separation_m:.2f} m")
    )
    fig.legend(handles=handles, loc="outside lower center", ncol=6, fontsize=7)
    verdict = "PASS" if report.passed else "FAIL"
    fig.suptitle(
        f"coverage {verdict}: possibly occupied space within S_p of the envelope "
        f"{report.within_m3:.2f} m3 ({report.source})",
        fontsize=10,
    )
    fig.savefig(path, dpi=100)
    return Path(path)


@dataclass(frozen=True, eq=False)
class CellCoverage:
    """The model and its report for one cell, and where the data came from."""

    space: MonitoredSpace
    report: CoverageReport
    camera_positions_m: tuple[tuple[float, float, float], ...]


def cell_coverage(
    config: CellConfig,
    data_dir: Path,
    *,
    acquire: bool = False,
    seed: int = 0,
    frames: int | None = None,
) -> CellCoverage:
    """The coverage of ``config``'s cell (``flexfence coverage``).

    By default every camera's ``background-<id>.npz`` and ``calibration-<id>.json``
    are loaded from ``data_dir`` (as ``flexfence run`` saves them; a file that does not
    belong to its camera is a ``DataFileError``). With ``acquire`` the backgrounds are
    acquired in the simulated cell (``frames`` each, default
    ``perception.background_frames``) with the simulation's exact calibration.
    """
    from flexfence.errors import DataFileError
    from flexfence.geometry.calibration_file import load_calibration
    from flexfence.perception.background import load_background
    from flexfence.sim.camera import camera_model_from_config

    calibrations: list[CalibrationRecord] = []
    backgrounds: list[Background] = []
    if acquire:
        from flexfence.runtime.components import acquire_background_sim, truth_calibration
        from flexfence.sim.scenario import load_builtin
        from flexfence.sim.world import SimWorld

        scenario = load_builtin("shift")
        world = SimWorld(scenario, config, seed=seed)
        for k in range(len(config.cameras)):
            calibration = truth_calibration(world, k)
            calibrations.append(calibration)
            backgrounds.append(
                acquire_background_sim(
                    scenario,
                    config,
                    seed=seed,
                    n_frames=frames,
                    calibration=calibration,
                    camera_index=k,
                )
            )
        n = config.perception.background_frames if frames is None else frames
        source = f"simulated cell, exact calibration, {n}-frame backgrounds"
    else:
        for camera_config in config.cameras:
            camera = camera_model_from_config(camera_config)
            bg_path = data_dir / f"background-{camera.camera_id}.npz"
            cal_path = data_dir / f"calibration-{camera.camera_id}.json"
            for needed in (bg_path, cal_path):
                if not needed.exists():
                    raise DataFileError(
                        f"{needed}: missing; run `flexfence run` once to acquire the cell's "
                        f"backgrounds and calibrations, or give --acquire"
                    )
            calibrations.append(load_calibration(cal_path, camera))
            backgrounds.append(load_background(bg_path, camera))
        source = f"data files in {data_dir}"
    arm = kinematics.default_arm()
    space = build_cell_space(config, calibrations, backgrounds, arm=arm)
    s_p = protective_separation_at_rest_m(config, calibrations[0])
    report = coverage_report(space, arm_reach_m(arm), s_p, source)
    positions = tuple(
        (
            float(c.T_robot_camera[0, 3]),
            float(c.T_robot_camera[1, 3]),
            float(c.T_robot_camera[2, 3]),
        )
        for c in calibrations
    )
    return CellCoverage(space, report, positions)
