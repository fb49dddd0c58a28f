"""One validated configuration tree for a cell, loaded from TOML.

Every field's description names its source: a thesis section ("Thesis 5.4") where
the thesis gives the value, or "chosen:" with the reason where it does not
(``tests/core/test_config.py`` checks every field). ``flexfence config show
--comments`` prints the descriptions as TOML comments (:func:`to_toml`).
Lengths are given in the unit the thesis uses where it says so (mm for the
offset filter and goal tolerances, as the field name says); everything else SI.

>>> cfg = CellConfig()
>>> cfg.cameras[0].width_px, cfg.cameras[0].height_px
(176, 144)
>>> cfg.perception.offset_mm
120.0
"""

from __future__ import annotations

import ipaddress
import math
import re
import textwrap
import tomllib
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from flexfence.errors import ConfigError

Vec3 = tuple[float, float, float]
ModelT = TypeVar("ModelT", bound=BaseModel)


MAX_IMAGE_SIDE_PX = 2048
"""Largest image width or height (px) a camera may have. chosen: twice the largest ToF
sensors made (1024 x 1024), so every real camera fits while a mistyped size (100000 px)
is refused before the run allocates its images."""


class _Frozen(BaseModel):
    # NaN and infinity are no setting: a pose, a length or a time must be a finite number.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class ToFNoiseConfig(_Frozen):
    """The named fault parts of the simulated ToF sensor (thesis 3.2, 4.3.3, 5.5.4, 7.2)."""

    distance_error_fraction: float = Field(
        0.01,
        ge=0.0,
        description="Datasheet distance error, fraction of the distance (Thesis fig. 12, 4.3.2).",
    )
    sigma_per_error: float = Field(
        0.125,
        gt=0.0,
        description=(
            "Standard deviation as a fraction of that error for a pixel at nominal amplitude. "
            "chosen: tuned so that the empty cell shows artefacts in about every other frame "
            "at a 120 mm offset, as Thesis 4.3.3 saw; at 10 fps the camera averages internal "
            "exposures (Thesis 6.3), so the noise is well below the datasheet bound."
        ),
    )
    nominal_amplitude: float = Field(
        9000.0,
        gt=0.0,
        description="Amplitude (counts) where the nominal noise holds; noise ~ 1/sqrt(A). "
        "chosen: a scale of the simulated sensor; the thesis gives no amplitude figures.",
    )
    steep_surface_gain: float = Field(
        0.45,
        ge=0.0,
        description="Steep surfaces: sigma *= 1 + gain * tan(incidence). chosen: Thesis 4.3.3 "
        "reports more noise on steep surfaces without a number; tuned by eye to its fig. 24.",
    )
    max_incidence_deg: float = Field(
        80.0,
        gt=0.0,
        lt=90.0,
        description="Incidence angle (degrees) at which the steep-surface term saturates. "
        "chosen: keeps tan() finite at grazing incidence.",
    )
    vignetting_power: float = Field(
        4.0,
        ge=0.0,
        description="Illumination falls as cos(off-axis)^power to the corners. chosen: the "
        "cos^4 law of a point light and lens; Thesis 4.3.3 only says corners are noisier.",
    )
    amplitude_gain: float = Field(
        3.2e5,
        gt=0.0,
        description="Amplitude (counts) for reflectivity 1 at 1 m on the optical axis (falls "
        "with d^2). chosen: a scale of the simulated sensor; the thesis gives none.",
    )
    amplitude_noise_fraction: float = Field(
        0.03,
        ge=0.0,
        description="Relative noise of the amplitude image. chosen: small; no figure in the "
        "thesis.",
    )
    min_amplitude: float = Field(
        250.0,
        ge=0.0,
        description="Below this amplitude (counts) the sensor returns no value (NaN). chosen: "
        "Thesis 3.2 and 7.2 say dark surfaces give no value but give no threshold.",
    )
    flying_pixel_jump_m: float = Field(
        0.25,
        ge=0.0,
        description="A depth jump (m) to a neighbour above this makes a mixed (flying) pixel. "
        "chosen: a common ToF effect the thesis does not model; a quarter metre.",
    )
    flying_pixels: bool = Field(
        True, description="Model mixed pixels on depth edges. chosen: on, as real ToF cameras."
    )
    phase_wrap: bool = Field(
        True, description="Distances beyond the unambiguous range wrap around (Thesis eq. 2)."
    )
    border_spike_probability: float = Field(
        5e-5,
        ge=0.0,
        le=1.0,
        description="Per border pixel and frame: a spurious very short reading. chosen: "
        "Thesis 5.5.4 reports such spikes at the image border, not their rate.",
    )
    border_width_px: int = Field(
        3, ge=0, description="Width (px) of the border that shows spikes. chosen: a few pixels."
    )


class CameraTimingConfig(_Frozen):
    """When a camera's frames are taken and delivered: the named timing parts of the
    simulated camera (docs/simulation.md, "Camera timing")."""

    latency_s: float | None = Field(
        None,
        ge=0.0,
        description="Delay from a frame's capture time (mid-exposure, Frame.timestamp) to its "
        "delivery; default one frame period, the camera reaction time of thesis 6.3.",
    )
    jitter_s: float = Field(
        0.0,
        ge=0.0,
        description="Standard deviation of a random extra delivery delay (Gaussian, never "
        "before the capture, deliveries stay in order). chosen: 0, an ideal camera; set it to "
        "test timing faults.",
    )
    drop_probability: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="Chance that a frame is lost; its sequence number is skipped. chosen: 0, "
        "no losses; set it to test lost frames.",
    )


class CameraConfig(_Frozen):
    """One ToF camera: optics, mount and noise (thesis 3.2, fig. 12; 3.3)."""

    id: str = Field(
        "cam0", min_length=1, description="Camera id, stored in data files. chosen: a name."
    )
    type: Literal["simulated", "replay", "realsense", "ifm", "orbbec"] = Field(
        "simulated",
        description="Source type (docs/cameras.md): simulated (the simulated cell), replay (an "
        "MCAP recording, replay_file), or a device of an optional extra: realsense, ifm, "
        "orbbec (pip install flexfence[realsense] etc.). chosen: the simulated cell by default.",
    )
    replay_file: Path | None = Field(
        None,
        description="The MCAP recording a camera of type replay plays (flexfence run --replay "
        "overrides it). chosen: none; needed with type replay.",
    )
    serial: str | None = Field(
        None,
        description="Serial number of the device a camera of a device type opens (ifm: its IP "
        "address). chosen: none, the first device found.",
    )
    width_px: int = Field(
        176,
        gt=0,
        le=MAX_IMAGE_SIDE_PX,
        description="Pixel columns (Thesis fig. 12: 176 x 144); at most MAX_IMAGE_SIDE_PX, 2048.",
    )
    height_px: int = Field(
        144,
        gt=0,
        le=MAX_IMAGE_SIDE_PX,
        description="Pixel rows (Thesis fig. 12: 176 x 144); at most MAX_IMAGE_SIDE_PX, 2048.",
    )
    fov_deg: tuple[float, float] = Field(
        (47.5, 39.6), description="Horizontal, vertical field of view, degrees (Thesis fig. 12)."
    )
    intrinsics: tuple[float, float, float, float] | None = Field(
        None,
        description="fx, fy, cx, cy in pixels; overrides fov_deg when given. chosen: for a "
        "calibrated real camera; unset in the thesis's set-up.",
    )
    unambiguous_range_m: float = Field(
        7.5, gt=0.0, description="Non-ambiguity range (m) at 20 MHz modulation (Thesis eq. 2)."
    )
    frame_rate_hz: float = Field(
        10.0, gt=0.0, description="Frames per second the thesis's camera delivered (Thesis 6.3)."
    )
    position_m: Vec3 = Field(
        (2.0, 0.0, 4.12),
        description="Camera centre (m), robot base frame: 4.12 m above the floor (Thesis 6.3); "
        "chosen: 2 m in front of the base, so the arm's reach is in view (Thesis 5.2.4.2).",
    )
    look_at_m: Vec3 = Field(
        (0.35, 0.0, 0.0),
        description="Point (m, robot base frame) the optical axis passes through. chosen: "
        "near the base, so the view is centred on the arm's workspace.",
    )
    image_up_m: Vec3 = Field(
        (-1.0, 0.0, 0.0),
        description="Direction (robot frame) that appears towards the top of the image. "
        "chosen: the robot's -x, so the base sits in the lower half of the image.",
    )
    noise: ToFNoiseConfig = ToFNoiseConfig()
    timing: CameraTimingConfig = Field(
        CameraTimingConfig(),
        description="When frames are captured and delivered: latency (thesis 6.3), jitter, drops.",
    )

    @property
    def latency_s(self) -> float:
        """Delivery latency in seconds: ``timing.latency_s`` or one frame period."""
        latency = self.timing.latency_s
        return 1.0 / self.frame_rate_hz if latency is None else latency

    @model_validator(mode="after")
    def _check_fov(self) -> CameraConfig:
        h, v = self.fov_deg
        if not (0.0 < h < 180.0 and 0.0 < v < 180.0):
            raise ValueError(f"fov_deg must be two angles in (0, 180), got {self.fov_deg}")
        return self

    @model_validator(mode="after")
    def _check_pose(self) -> CameraConfig:
        # The camera's rotation is built from these three (sim.camera): they must give one.
        axis = [b - a for a, b in zip(self.position_m, self.look_at_m, strict=True)]
        length = math.sqrt(sum(c * c for c in axis))
        if length < 1e-6:
            raise ValueError(
                f"look_at_m {self.look_at_m} is the camera's position_m: no viewing direction"
            )
        up = self.image_up_m
        cross = (
            axis[1] * up[2] - axis[2] * up[1],
            axis[2] * up[0] - axis[0] * up[2],
            axis[0] * up[1] - axis[1] * up[0],
        )
        up_length = math.sqrt(sum(c * c for c in up))
        if up_length < 1e-9 or math.sqrt(sum(c * c for c in cross)) < 1e-6 * length * up_length:
            raise ValueError(
                f"image_up_m {up} must not be zero nor along the viewing direction "
                f"(look_at_m - position_m = {tuple(round(c, 6) for c in axis)})"
            )
        return self


class PerceptionConfig(_Frozen):
    """Camera-side algorithms (thesis 4.3, 5.2-5.5)."""

    background_frames: int = Field(
        500, gt=0, description="Frames fused into the background (Thesis 4.3.2, 5.2.1.2)."
    )
    blur_kernel_px: int = Field(
        5,
        gt=0,
        description="Gaussian blur kernel (px) of the background. chosen: Thesis 5.2.1.2 asks "
        "for a small matrix without giving its size; 5 px.",
    )
    offset_mm: float = Field(
        120.0,
        ge=0.0,
        description="Offset filter (mm, Thesis 5.2.2.1); above 120 mm is not allowed in industry "
        "(Thesis 4.3.3, 6.2.1).",
    )
    spike_filter: bool = Field(
        False, description="Spike filter, off as in the thesis (Thesis 4.3.3, 5.2.2.2)."
    )
    spike_threshold: int = Field(
        4, ge=0, le=8, description="Spike filter threshold, neighbours (Thesis 5.2.2.2)."
    )
    plausibility_filter: bool = Field(
        True, description="Plausibility filter on (Thesis 4.3.3, 5.2.2.3)."
    )
    plausibility_radius_px: int = Field(
        1, ge=1, description="Plausibility filter search radius, px (Thesis 5.2.2.3)."
    )
    min_region_px: int = Field(
        12,
        ge=1,
        description="Region size filter (Thesis 5.2.4.2): smaller regions (px) are noise. "
        "chosen: the thesis gives no number; 12 px is about 50 cm^2 on the floor seen from "
        "4.12 m, a quarter of a hand.",
    )
    invalid_is_intrusion: bool = Field(
        True,
        description="Invalid pixels count as intrusions: a hole may be dark clothes (Thesis 7.2).",
    )
    min_amplitude: float = Field(
        0.0,
        ge=0.0,
        description="Pixels with amplitude (counts) below this count as invalid. chosen: 0 = "
        "off; the sensor already returns no value below its own floor.",
    )
    background_max_invalid_fraction: float = Field(
        0.5,
        ge=0.0,
        lt=1.0,
        description="A background pixel invalid in more of its frames is unusable (outside the "
        "monitored area). chosen: half; Thesis 5.2.1 does not treat invalid pixels.",
    )
    max_frame_age_s: float = Field(
        0.3,
        gt=0.0,
        description="Frames older than this (s) are stale and cause a protective stop. chosen: "
        "three frame periods at 10 fps (Thesis 6.3); the thesis has no staleness check.",
    )
    robot_method: Literal["thesis", "model"] | None = Field(
        None,
        description=(
            "How the robot is found: 'thesis' = the region holding the base circle (Thesis "
            "5.2.4.3) and region-overlap collision (5.3); 'model' = the robot's expected image "
            "from joints, capsules and the calibration (the other approach of Thesis "
            "5.4). None: 'model' whenever a calibration is present, else 'thesis'."
        ),
    )
    depth_noise_fraction: float = Field(
        0.01,
        ge=0.0,
        description="Model method: ToF distance error as a fraction of the distance, the "
        "datasheet's 1 % (thesis 3.2, fig. 12); part of the robot-pixel tolerance.",
    )
    calibration_error_m: float = Field(
        0.01,
        ge=0.0,
        description="Model method: camera-to-robot calibration error bound; part of the "
        "robot-pixel tolerance. chosen: the 10 mm limit the calibration meets "
        "(docs/calibration.md).",
    )
    pose_timing_error_s: float = Field(
        0.01,
        ge=0.0,
        description="Model method: error of the joint angles' time against the frame's "
        "capture time (interpolated robot state); times the TCP speed, part of the tolerance. "
        "chosen: 10 ms; the thesis used no joint data in perception.",
    )
    robot_margin_px: int = Field(
        1,
        ge=0,
        description="Model method: width of the robot outline ring where mixed (flying) "
        "pixels and outline shifts are taken for the robot (ToF mixed pixels, thesis 4.3.3).",
    )
    contact_distance_m: float | None = Field(
        None,
        ge=0.0,
        description="Model method: seen contact (a contact with the moving robot latches "
        "until an operator reset, Thesis 4.4.3; one with the stopped robot holds it). None "
        "(default): a visible object point is a contact point when it agrees with a moving "
        "link's capsule surface within the measured tolerances: within twice the robot-pixel "
        "tolerance at that point (depth_noise_fraction x its distance + calibration_error_m "
        "+ pose_timing_error_s x TCP speed; the point and the model each err by up to it), "
        "7-9 cm in the default cell. The fixed base does not count. A number: instead, every "
        "visible point this near (m) a moving link's capsule. chosen: twice the tolerance, "
        "nothing added; no thesis figure.",
    )
    monitored_space: bool = Field(
        True,
        description="Model method: space inside the cell that no camera monitors and where a "
        "person could wait unseen (and reach from there) is possibly occupied: each link's "
        "separation is at most its distance to it (flexfence.perception.monitored, "
        "docs/coverage.md; ARCHITECTURE.md, failing safe). Needs every camera's calibration "
        "and background. chosen: on; off only to compare.",
    )
    separation_horizon_m: float = Field(
        2.5,
        gt=0.0,
        description="Model method: each link's separation (link_separation_m) is exact below "
        "this distance (m) and reported as inf ('nothing within') at or above it; the "
        "moving robot's separation_m is exact at any distance. Choose it above the largest "
        "protective separation the planner can ask for, S_p = v_h (T_r + T_s) + v_max T_r + "
        "D_s + C + Z_d + Z_r (ISO/TS 15066 5.5.4 with the braking distance at its bound D_s "
        "and v_max the robot's fastest TCP speed). chosen: 2.5 m; the default cell asks for "
        "0.95 m at rest and about 1.1 m at 250 mm/s.",
    )
    mixed_pixel_jump_m: float = Field(
        0.5,
        gt=0.0,
        description="Model method: a pixel lying well inside a depth jump of more than this "
        "between opposite neighbours is a mixed (flying) pixel (Thesis 4.3.3) and is not used "
        "for contact: such a point may lie next to the robot while the object is half a metre "
        "above it. chosen: 0.5 m; smaller jumps are kept, as a hand rising steeply to the arm "
        "spans 0.5 m over two pixels at 176 x 144.",
    )
    contact_min_points: int = Field(
        3,
        ge=1,
        description="Model method: a contact needs this many visible object points within the "
        "contact distance, so one noisy or mixed pixel is not a contact. chosen: 3; a hand at "
        "3.5 m covers about 5 x 5 pixels at 176 x 144.",
    )
    model_mismatch_max_fraction: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="Model method: more mismatch pixels (model predicts robot, camera sees "
        "beyond it) than this fraction of the predicted pixels flag model_mismatch. chosen: "
        "5 %; no thesis figure.",
    )
    model_mismatch_min_px: int = Field(
        10,
        ge=0,
        description="Model method: mismatch below this many pixels is never flagged. chosen: "
        "10 px, below the region size filter's 12 px.",
    )
    camera_pose_tolerance_mm: float | None = Field(
        8.0,
        gt=0.0,
        lt=150.0,
        description="A camera counts as moved (a protective stop) when the background it "
        "sees reads more than this off its stored background, by a plane fitted to the "
        "median difference of image tiles, in 3 of 5 frames (docs/perception.md). None: no "
        "check. chosen: 8 mm: above the p99 of an unmoved camera of the default cell at work "
        "(single frames of the oblique camera up to 13 mm, outvoted); no thesis figure.",
    )
    shadow_far_m: float = Field(
        7.5,
        gt=0.0,
        description="Model method: a shadow without a background ends here: the "
        "non-ambiguity range at 20 MHz (thesis eq. 2).",
    )


PlanningMode = Literal["off", "static-zones", "speed", "ssm", "evasion", "combined"]

_DEFAULT_GOALS_MM: tuple[Vec3, ...] = (
    (800.0, 500.0, 800.0),
    (1200.0, 500.0, 800.0),
    (1200.0, -500.0, 800.0),
    (800.0, -500.0, 800.0),
)


class PlanningConfig(_Frozen):
    """Path planning control (thesis 4.4, 5.4, 5.5; ISO/TS 15066 5.5.4 for ``ssm``).

    Lengths in mm and times in ms where the thesis or the standard states them so;
    the planner converts to SI once.
    """

    mode: PlanningMode = Field(
        "combined",
        description="off | static-zones (thesis 2.1) | speed (pixel ramp, thesis 5.4) | ssm "
        "(ISO/TS 15066 5.5.4) | evasion (thesis 5.5) | combined (thesis 7.1: evasion path, "
        "ssm speed; the lower speed wins, a stop always wins).",
    )
    goals_mm: tuple[Vec3, ...] = Field(
        _DEFAULT_GOALS_MM,
        min_length=1,
        description="Work routine goal TCP positions, robot base frame, tool pointing down "
        "(thesis 4.4: four goals forming a rectangle in front of the robot; chosen: "
        "0.8-1.2 m in front, +-0.5 m to the sides, 0.8 m high: reachable with the tool down, "
        "inside the camera's view).",
    )
    goal_tolerance_mm: float = Field(
        50.0,
        gt=0.0,
        description="Next goal is activated within this distance (thesis 4.4.1, eq. 8).",
    )
    subgoal_tolerance_mm: float = Field(
        30.0,
        gt=0.0,
        description="An evasion sub-goal is reached, and path points are skipped, within this "
        "distance of the TCP (thesis 4.4.2, 5.5.5).",
    )
    speed_full_at_px: float = Field(
        15.0, gt=0.0, description="Speed 100 % at this pixel distance and more (thesis 5.4)."
    )
    speed_zero_at_px: float = Field(
        5.0, ge=0.0, description="Speed 0 % (a stop) at this pixel distance and less (thesis 5.4)."
    )
    safety_margin_mm: float | None = Field(
        None,
        ge=0.0,
        description="Radial shrink of the borderline into the safety borderline (thesis 5.5.5). "
        "None: dynamic (thesis 7.2) = tool radius + (human speed + robot TCP speed) x reaction "
        "time + the robot's stopping distance.",
    )
    tool_radius_mm: float = Field(
        80.0,
        ge=0.0,
        description="Radius of the tool around the TCP for the dynamic margin (thesis 7.2; chosen: "
        "the wrist capsule radius of the default arm, robot/kinematics.py).",
    )
    min_reach_mm: float = Field(
        400.0,
        ge=0.0,
        description="An evasion path may not come closer to axis 1 than this (chosen: base radius "
        "250 mm plus the tool radius and some room; thesis 5.5.5 assumes the robot can always "
        "evade towards its base, this bounds that assumption).",
    )
    reaction_time_ms: float | None = Field(
        None,
        ge=0.0,
        description="System reaction time T_r (ISO/TS 15066 5.5.4.2.3; thesis 6.3, fig. 81 "
        "measured 333 ms for its cell). None: this cell's own figure, the wait for the next "
        "capture (one frame period of the first camera) + the frame's delivery (its timing "
        "latency, default one period) + processing_allowance_ms + the controller's "
        "robot.stop_reaction_ms: 230 ms with the defaults. Replace by the measured figure.",
    )
    processing_allowance_ms: float = Field(
        10.0,
        ge=0.0,
        description="Perception, planning and link time from a frame's delivery to the "
        "command on the wire, part of the derived reaction time. chosen: the 10 ms bound "
        "the live run's program reaction time (p99) meets (docs/runtime.md).",
    )
    contact_latch: Literal["moving", "any"] = Field(
        "moving",
        description="moving: a contact with the moving robot latches a stop until an "
        "operator reset (thesis 4.4.3), a person at or touching the stopped robot keeps it "
        "stopped while within the protective separation and it resumes by itself once the "
        "separation has held for clear_time_s (ISO 10218-2, automatic restart after a "
        "protective stop); any: every contact latches (thesis 4.4.3).",
    )
    human_speed_mm_s: float = Field(
        1600.0,
        gt=0.0,
        description="Human approach speed v_h (ISO/TS 15066 5.5.4.2.3 via ISO 13855; "
        "thesis eq. 15).",
    )
    human_speed_near_mm_s: float = Field(
        2000.0,
        gt=0.0,
        description="Human approach speed below near_separation_mm (ISO 13855 K = 2000 mm/s "
        "for S <= 500 mm; thesis eq. 15).",
    )
    near_separation_mm: float = Field(
        500.0,
        ge=0.0,
        description="Separation below which human_speed_near_mm_s applies (ISO 13855; "
        "thesis 6.2.2).",
    )
    intrusion_distance_mm: float = Field(
        48.0,
        ge=0.0,
        description="Intrusion distance C (ISO/TS 15066 5.5.4.2.3 via ISO 13855): thesis eq. 16, "
        "C = 8 (d - 14 mm) for the camera's d = 20 mm at 4 m.",
    )
    sensor_uncertainty_mm: float | None = Field(
        None,
        ge=0.0,
        description="Position uncertainty of the person Z_d (ISO/TS 15066 5.5.4.2.3). None: the "
        "first camera's datasheet distance error fraction x its height above the floor "
        "(thesis fig. 12: 1 % of 4.12 m = 41 mm).",
    )
    robot_uncertainty_mm: float = Field(
        1.0,
        ge=0.0,
        description="Robot position uncertainty added to the calibration's largest residual "
        "for Z_r (ISO/TS 15066 5.5.4.2.3; chosen: about the absolute accuracy of an "
        "industrial arm).",
    )
    full_speed_tcp_mm_s: float | None = Field(
        None,
        gt=0.0,
        description="TCP speed bound at speed fraction 1, for scaling (ISO/TS 15066 5.5.4). None: "
        "robot.reduced_tcp_speed_mm_s, as the thesis cell ran in reduced-speed mode (thesis 3.3); "
        "set robot.max_tcp_speed_mm_s when the controller runs without it.",
    )
    protective_field_mm: float = Field(
        2250.0,
        ge=0.0,
        description="Static protective field radius around axis 1: an object inside stops the "
        "robot (thesis 2.1; chosen: the arm's 1.57 m reach plus the thesis's 664 mm safety "
        "distance of 6.3).",
    )
    warning_field_mm: float = Field(
        2750.0,
        ge=0.0,
        description="Static warning field radius around axis 1: an object inside slows the robot "
        "(thesis 2.1; chosen: 500 mm beyond the protective field).",
    )
    warning_speed_fraction: float = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="Speed in the warning field (thesis 2.1 gives none; chosen: the scenario "
        "routine's 30 %).",
    )
    clear_time_s: float = Field(
        0.5,
        ge=0.0,
        description="Speeding up waits until the cause has been clear this long ("
        "chosen: 5 frames at the thesis's 10 fps, 6.3).",
    )
    max_state_skew_ms: float = Field(
        50.0,
        gt=0.0,
        description="The robot state must be this close to the frame's capture time (chosen: "
        "two controller polls of 20 ms, thesis 4.5, plus margin).",
    )

    @field_validator("speed_zero_at_px")
    @classmethod
    def _check_speed_ramp(cls, zero_px: float, info: ValidationInfo) -> float:
        full_px = info.data.get("speed_full_at_px")
        if full_px is not None and zero_px >= full_px:
            raise ValueError(
                f"speed 0 at {zero_px:g} px must be below speed_full_at_px ({full_px:g} px)"
            )
        return zero_px

    @field_validator("warning_field_mm")
    @classmethod
    def _check_fields(cls, warning_mm: float, info: ValidationInfo) -> float:
        protective_mm = info.data.get("protective_field_mm")
        if protective_mm is not None and warning_mm < protective_mm:
            raise ValueError(
                f"the warning field ({warning_mm:g} mm) lies inside the protective field "
                f"(protective_field_mm = {protective_mm:g} mm): it must reach at least as far"
            )
        return warning_mm


class RobotConfig(_Frozen):
    """The robot, its controller and the link to it (Thesis 3.1, 3.3, 3.5, 3.6, 4.5, 6.3).

    The one source of the controller's settings: the simulated controller's
    ``MotionConfig`` and ``ControllerSimConfig`` are views built from this section
    (docs/protocol.md, "Controller settings").
    """

    reduced_tcp_speed_mm_s: float = Field(
        250.0, gt=0.0, description="TCP speed cap in reduced-speed mode (Thesis 6.3)."
    )
    max_tcp_speed_mm_s: float = Field(
        4000.0, gt=0.0, description="Robot's maximum TCP speed (Thesis 3.1)."
    )
    reduced_speed: bool = Field(
        True,
        description="The controller starts in reduced-speed mode, as the thesis's cell ran "
        "(Thesis 3.3); a controller setting, not writable over the link.",
    )
    external_mode: bool = Field(
        True,
        description="External mode set on the panel at start; without it no goal is accepted "
        "(Thesis 3.5).",
    )
    enabling: bool = Field(
        True,
        description="Enabling (hold-to-run) button held at start; releasing it stops the robot "
        "(Thesis 3.6).",
    )
    loop_period_ms: float = Field(
        20.0, gt=0.0, description="Controller cycle, the pause between commands (Thesis 4.5)."
    )
    stop_reaction_ms: float = Field(
        20.0, ge=0.0, description="Controller reaction to a stop command (Thesis 6.3)."
    )
    stop_time_s: float = Field(
        0.30,
        gt=0.0,
        description="chosen: braking time from full joint speed; the thesis gives no value "
        "for the RV30-16 (assumed, class-typical).",
    )
    stop_distance_mm: float = Field(
        500.0,
        gt=0.0,
        description="chosen: largest TCP braking distance after the reaction; not in the "
        "thesis (assumed, class-typical).",
    )
    creep_fraction: float = Field(
        0.01,
        gt=0.0,
        le=1.0,
        description="Speed a 0 % setting still moves at, fraction of the maximum (Thesis 4.5 "
        "says SPEED 0 still moves; chosen: 1 %, the slowest setting above 0).",
    )
    max_tcp_accel_m_s2: float = Field(
        5.0,
        gt=0.0,
        description="chosen: TCP acceleration of LINEAR moves at ACCEL 100 % (not in the thesis).",
    )
    max_tcp_rot_speed_rad_s: float = Field(
        3.0,
        gt=0.0,
        description="chosen: TCP rotation speed of LINEAR moves at SPEED 100 % (not in the "
        "thesis).",
    )
    max_tcp_rot_accel_rad_s2: float = Field(
        20.0,
        gt=0.0,
        description="chosen: TCP rotation acceleration of LINEAR moves at ACCEL 100 % (not in "
        "the thesis).",
    )
    linear_step_m: float = Field(
        0.005,
        gt=0.0,
        description="chosen: sample spacing of LINEAR paths, fine enough that joint "
        "interpolation between samples stays within 1 mm of the line.",
    )
    substep_s: float = Field(
        0.002,
        gt=0.0,
        le=0.02,
        description="chosen: integration step inside one controller cycle (10 per cycle).",
    )
    payload_kg: float = Field(16.0, ge=0.0, description="Rated payload (Thesis 3.1).")
    host: str = Field("127.0.0.1", description="Controller address (chosen: loopback).")
    port: int = Field(7070, ge=1, le=65535, description="chosen: controller TCP port.")
    allowed_clients: tuple[str, ...] = Field(
        ("127.0.0.1",),
        description="Addresses or CIDR networks that may control the robot (Thesis 3.5).",
    )
    monitor_clients: tuple[str, ...] = Field(
        (),
        description="chosen: further addresses or networks that may connect read-only (read "
        "and stop).",
    )
    watchdog_s: float = Field(
        0.5,
        gt=0.0,
        description="chosen: silence of the controlling client, counted from the controller's "
        "last reply to it, after which the controller stops the robot with ERROR = 1 (moving "
        "or not); not in the thesis, whose controller kept the last command.",
    )
    frame_timeout_s: float = Field(
        0.5,
        gt=0.0,
        description="chosen: a partial message without new bytes for this long is answered as "
        "truncated.",
    )
    max_connections: int = Field(
        8, ge=1, description="chosen: connections the controller serves at the same time."
    )
    model: str = Field(
        "thesis",
        description="The arm perception and the planner's separation see: 'thesis' (the "
        "thesis's arm, Thesis 3.1) or the path of a .urdf file, relative to the working "
        "directory (docs/robot.md, Any arm from its URDF; needs the [urdf] extra).",
    )
    joints: tuple[str, ...] = Field(
        (),
        description="With a URDF model: its actuated joints in the controller's axis order. "
        "chosen: empty, the URDF's own order (parents before children).",
    )

    @field_validator("model")
    @classmethod
    def _model_is_thesis_or_urdf(cls, value: str) -> str:
        if value != "thesis" and not value.lower().endswith(".urdf"):
            raise ValueError(f"must be 'thesis' or the path of a .urdf file, got {value!r}")
        return value

    @field_validator("allowed_clients", "monitor_clients")
    @classmethod
    def _addresses(cls, entries: tuple[str, ...]) -> tuple[str, ...]:
        for entry in entries:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError:
                raise ValueError(
                    f"{entry!r} is not an IP address or CIDR network (e.g. 127.0.0.1, "
                    "192.168.0.0/24)"
                ) from None
        return entries


class PlcConfig(_Frozen):
    """The safety output to a PLC over Modbus/TCP (docs/plc.md): the fence's verdict
    written into the PLC's holding registers, with a heartbeat the PLC watches."""

    enabled: bool = Field(
        False, description="Write the verdict to the PLC (needs [plc]). chosen: off."
    )
    host: str = Field(
        "127.0.0.1", description="The PLC's Modbus/TCP server address. chosen: loopback."
    )
    port: int = Field(
        502, ge=1, le=65535, description="Its port. chosen: 502, the Modbus/TCP port."
    )
    device_id: int = Field(
        1, ge=0, le=255, description="Modbus unit (device) id. chosen: 1, a common default."
    )
    address: int = Field(
        0,
        ge=0,
        le=65535 - 6,
        description="First of the six holding registers (docs/plc.md). chosen: 0.",
    )
    period_ms: float = Field(
        50.0,
        gt=0.0,
        description="chosen: time between writes; the PLC's heartbeat timeout must be a "
        "few periods longer.",
    )
    timeout_s: float = Field(0.5, gt=0.0, description="chosen: a write's reply timeout.")


class SimConfig(_Frozen):
    """The simulated cell."""

    seed: int | None = Field(
        None,
        description="Seed of the cameras' noise and timing in a run, overriding the scenario's "
        "(a --seed option overrides this); where people wander always comes from the "
        "scenario's own seed. chosen: unset, each scenario's own seed (calibrate: 0).",
    )
    wall_height_m: float = Field(
        2.7, gt=0.0, description="Walls on three sides, more than 2.70 m high (Thesis 3.3)."
    )


BACK_CORNER_CAMERA: dict[str, Any] = {
    "id": "cam1",
    "position_m": (-1.45, 1.75, 2.6),
    "look_at_m": (0.25, 0.0, 0.0),
    "image_up_m": (0.0, 0.0, 1.0),
    "fov_deg": (90.0, 70.0),
}
"""The default cell's second camera: in the back left corner (on the back wall, 5 cm from
the left wall), 2.6 m up, its axis 47 degrees down onto the floor beside the robot's base,
through a wide lens (90 x 70 degrees, as the wide lenses of industrial ToF cameras; 176 x
144 pixels of about 0.5 degrees: a hand 3.5 m away covers about 3 x 6 pixels).

chosen: with the overhead camera it leaves no floor spot where a crouching person is unseen
within S_p of the arm's reach (``flexfence coverage``, docs/coverage.md): from the corner it
sees along the right wall and across the front of the cell, which the overhead camera does
not, and from beside and above the arm it sees a hand beneath it. An 80 x 60 degree lens
left hiding places within S_p in the front left or the back right corner, depending on the
aim. Its top edge lies at least 9 degrees below the horizontal, so no pixel looks over the
walls; out of the open front it sees the floor up to 16 m away, beyond the unambiguous
range: those pixels come back too weak to use (about 7 % of the image, unusable in the
background) or wrapped (thesis eq. 2), and the background holds them as they are."""


class CellConfig(_Frozen):
    """Root of the configuration tree for one cell."""

    cameras: list[CameraConfig] = Field(
        default_factory=lambda: [CameraConfig(), CameraConfig(**BACK_CORNER_CAMERA)],
        min_length=1,
        description="The cell's cameras, the primary first: the overhead camera of the "
        "thesis (its method uses it alone) and, with the robot method 'model', any others, "
        "each with its own background and calibration, fused (flexfence.perception.fusion). "
        "chosen: the thesis's overhead camera and one in the back left corner looking down "
        "across the robot towards the open front, where people come from "
        "(BACK_CORNER_CAMERA): it sees the robot's sides and undersides that face them, where "
        "a hand beneath the arm is hidden from above, and the right wall's strip and the "
        "cell's front, which the overhead camera does not, so no person can wait unseen "
        "within S_p of the arm's reach (flexfence coverage).",
    )
    perception: PerceptionConfig = PerceptionConfig()
    planning: PlanningConfig = PlanningConfig()
    robot: RobotConfig = RobotConfig()
    sim: SimConfig = SimConfig()
    plc: PlcConfig = PlcConfig()

    @model_validator(mode="after")
    def _unique_camera_ids(self) -> CellConfig:
        ids = [camera.id for camera in self.cameras]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must be unique, got {ids}")
        return self


# --- writing ------------------------------------------------------------------------


def _without_none(value: Any) -> Any:
    # TOML has no null: an unset optional value is simply left out.
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_without_none(v) for v in value]
    return value


def _comment(text: str, width: int = 96) -> list[str]:
    return ["# " + line for line in textwrap.wrap(" ".join(text.split()), width - 2)]


def _summary(model: BaseModel) -> list[str]:
    """The first paragraph of the model class's docstring, as comment lines."""
    doc = type(model).__doc__
    return _comment(doc.split("\n\n")[0]) if doc else []


def _is_table(value: Any) -> bool:
    return isinstance(value, dict)


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _table_lines(model: BaseModel, data: dict[str, Any], path: str, comments: bool) -> list[str]:
    """TOML lines of one table: its plain keys, then its sub-tables (TOML needs that order)."""
    import tomli_w

    lines: list[str] = []
    fields = type(model).model_fields
    for key, value in data.items():
        if _is_table(value) or _is_table_array(value):
            continue
        description = fields[key].description if key in fields else None
        if comments and description:
            lines.extend(_comment(description))
        lines.append(tomli_w.dumps({key: value}).rstrip("\n"))
    if comments:  # optional values left unset: TOML has no null, so say it in a comment
        for key, field in fields.items():
            if key not in data and field.description:
                lines.extend(_comment(field.description))
                lines.append(f"# {key} is not set")
    for key, value in data.items():
        child_path = f"{path}.{key}" if path else key
        if _is_table(value):
            child = getattr(model, key)
            lines.append("")
            if comments:
                lines.extend(_summary(child))
            lines.append(f"[{child_path}]")
            lines.extend(_table_lines(child, value, child_path, comments))
        elif _is_table_array(value):
            for element, element_data in zip(getattr(model, key), value, strict=True):
                lines.append("")
                if comments:
                    lines.extend(_summary(element))
                lines.append(f"[[{child_path}]]")
                lines.extend(_table_lines(element, element_data, child_path, comments))
    return lines


def to_toml(config: BaseModel, comments: bool = False) -> str:
    """The config as TOML text that :func:`load_config` reads back to an equal config.

    With ``comments`` every key is preceded by its field description (its source:
    a thesis section or "chosen:" with the reason) and every table by its class's
    summary, as ``#`` comments.

    >>> text = to_toml(CellConfig(), comments=True)
    >>> tomllib.loads(text) == tomllib.loads(to_toml(CellConfig()))
    True
    >>> lines = text.splitlines()
    >>> lines[lines.index("offset_mm = 120.0") - 2]
    '# Offset filter (mm, Thesis 5.2.2.1); above 120 mm is not allowed in industry (Thesis 4.3.3,'
    """
    data = _without_none(config.model_dump(mode="json"))
    return "\n".join(_table_lines(config, data, "", comments)).lstrip("\n") + "\n"


# --- loading with errors that name key path and line --------------------------------

_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+|\"[^\"]*\")\s*=")


def _key_lines(text: str) -> dict[tuple[str | int, ...], int]:
    """Map key paths (with array-of-table indices) to their 1-based line in a TOML text."""
    lines: dict[tuple[str | int, ...], int] = {}
    counters: dict[tuple[str | int, ...], int] = {}
    table: tuple[str | int, ...] = ()
    for number, line in enumerate(text.splitlines(), start=1):
        header = _HEADER.match(line)
        if header:
            parts = [p.strip().strip('"') for p in header.group(2).split(".")]
            path: tuple[str | int, ...] = ()
            for i, part in enumerate(parts):
                path = (*path, part)
                if header.group(1) == "[[" and i == len(parts) - 1:
                    counters[path] = counters.get(path, -1) + 1
                    path = (*path, counters[path])
                elif path in counters:  # a parent array of tables: its current element
                    path = (*path, counters[path])
            table = path
            lines.setdefault(table, number)
            continue
        key = _KEY.match(line)
        if key:
            lines.setdefault((*table, key.group(1).strip('"')), number)
    return lines


def _clean_loc(
    loc: tuple[str | int, ...], lines: dict[tuple[str | int, ...], int]
) -> tuple[str | int, ...]:
    """Drop the parts pydantic adds that are not keys (union member tags such as ``walk``)."""
    prefixes = {key[:n] for key in lines for n in range(1, len(key) + 1)}
    cleaned: tuple[str | int, ...] = ()
    for i, part in enumerate(loc):
        candidate = (*cleaned, part)
        if isinstance(part, str) and candidate not in prefixes and i + 1 < len(loc):
            if (*cleaned, loc[i + 1]) in prefixes or part.startswith("function"):
                continue
        cleaned = candidate
    return cleaned


def format_validation_error(error: ValidationError, text: str, source: str) -> str:
    """One line per problem: ``source:line: key.path: message``."""
    lines = _key_lines(text)
    messages = []
    for problem in error.errors():
        key_path = _clean_loc(tuple(problem["loc"]), lines)
        line = None
        for end in range(len(key_path), 0, -1):
            line = lines.get(tuple(key_path[:end]))
            if line is not None:
                break
        where = f"{source}:{line}" if line is not None else source
        dotted = ".".join(str(p) for p in key_path) or "(top level)"
        messages.append(f"{where}: {dotted}: {problem['msg']}")
    return "\n".join(messages)


def read_toml(path: Path) -> tuple[dict[str, Any], str]:
    """Parse a TOML file, raising :class:`ConfigError` with file and line on a syntax error."""
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a TOML file")
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read file: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not a TOML text file: byte {exc.start} is not UTF-8 text"
        ) from exc
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def load_toml_model(path: str | Path, model: type[ModelT], what: str) -> ModelT:
    """Load a TOML file into ``model``; every problem is reported with key path and line.

    ``what`` names the kind of file in the message ("invalid value(s)" of a config,
    "problem(s) in scenario", ...).
    """
    path = Path(path)
    data, text = read_toml(path)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(
            f"{path}: {exc.error_count()} {what}:\n" + format_validation_error(exc, text, str(path))
        ) from exc


def load_config(path: str | Path) -> CellConfig:
    """Load and validate a cell config; every problem is reported with key path and line."""
    return load_toml_model(path, CellConfig, "invalid value(s)")
