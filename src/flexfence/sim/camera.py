"""A simulated ToF camera looking into the cell: ray casting plus the sensor model.

The static part of the scene is cast once, when the camera is made, with its
noise-free amplitude, flying pixels and noise level; per frame only the
moving geoms are cast, and only inside the image window they can cover, so
rendering stays far below the camera's frame period (docs/simulation.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CameraConfig
from flexfence.frames import CameraModel, Frame
from flexfence.sim.scene import LABEL_NONE, CellScene
from flexfence.sim.tof import ToFSensorModel

F32 = NDArray[np.float32]


def camera_model_from_config(config: CameraConfig) -> CameraModel:
    """The pinhole model of a configured camera (intrinsics win over the field of view)."""
    if config.intrinsics is not None:
        fx, fy, cx, cy = config.intrinsics
        return CameraModel(config.width_px, config.height_px, fx, fy, cx, cy, config.id)
    return CameraModel.from_fov(config.width_px, config.height_px, *config.fov_deg, config.id)


def look_at(
    position_m: tuple[float, float, float],
    target_m: tuple[float, float, float],
    image_up_m: tuple[float, float, float],
) -> NDArray[np.float64]:
    """``T_world_camera`` (4, 4) for a camera at ``position_m`` looking at ``target_m``.

    Camera frame: z along the optical axis, x right and y down in the image;
    ``image_up_m`` is the world direction that appears towards the image top.

    >>> T = look_at((0, 0, 4), (0, 0, 0), (1, 0, 0))
    >>> T[:3, 2].round(6).tolist()  # optical axis points down
    [0.0, 0.0, -1.0]
    """
    position = np.asarray(position_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - position
    norm = np.linalg.norm(z)
    if norm < 1e-9:
        raise ValueError("camera position and look-at point coincide")
    z /= norm
    up = np.asarray(image_up_m, dtype=float)
    up_perp = up - z * float(up @ z)
    if np.linalg.norm(up_perp) < 1e-6:
        raise ValueError(f"image_up_m {image_up_m} is parallel to the optical axis")
    y = -up_perp / np.linalg.norm(up_perp)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, position
    return T


@dataclass(frozen=True)
class Render:
    """One rendered frame with its truth: the frame, labels (int16 H x W) and true distance."""

    frame: Frame
    labels: NDArray[np.int16]
    true_distance_m: F32


class SimCamera:
    """One simulated ToF camera in a :class:`CellScene`.

    Parameters
    ----------
    config:
        Optics, mount and noise of the camera.
    scene:
        The cell; its static part is cast here, once.
    texture_seed:
        Seed of the fixed sub-pixel coverage pattern that decides how flying
        pixels mix (a property of the scene's edges, not of a frame).
    """

    def __init__(self, config: CameraConfig, scene: CellScene, texture_seed: int = 0) -> None:
        self.config = config
        self.scene = scene
        self.model = camera_model_from_config(config)
        self.T_world_camera = look_at(config.position_m, config.look_at_m, config.image_up_m)
        self.sensor = ToFSensorModel(self.model, config.noise, config.unambiguous_range_m)
        rotation = self.T_world_camera[:3, :3]
        self.origin_m = self.T_world_camera[:3, 3].copy()
        self.rays_world = (self.model.unit_rays.reshape(-1, 3) @ rotation.T).copy()
        self._T_camera_world = np.linalg.inv(self.T_world_camera)
        self.coverage = (
            np.random.default_rng(texture_seed).uniform(0.15, 0.85, self.model.shape)
        ).astype(np.float32)
        self._cache_static()

    def _surface(
        self,
        cast_dist: NDArray[np.float64],
        gid: NDArray[np.int32],
        normal: NDArray[np.float64],
        rays: NDArray[np.float64],
    ) -> tuple[F32, F32, F32, NDArray[np.int16]]:
        distance = cast_dist.astype(np.float32)
        cos_inc = np.abs(np.einsum("ij,ij->i", normal, rays)).astype(np.float32)
        reflectivity = self.scene.geom_reflectivity[gid]
        labels = self.scene.geom_label[gid]
        return distance, reflectivity, cos_inc, labels

    def _cache_static(self) -> None:
        cast = self.scene.cast(self.origin_m, self.rays_world, dynamic=False)
        d, refl, cos_inc, labels = self._surface(
            cast.distance_m, cast.geom_id, cast.normal, self.rays_world
        )
        shape = self.model.shape
        self.static_distance = d.reshape(shape)
        self.static_reflectivity = refl.reshape(shape)
        self.static_cos = cos_inc.reshape(shape)
        self.static_labels = np.where(np.isfinite(d), labels, LABEL_NONE).reshape(shape)
        amp = self.sensor.amplitude(self.static_distance, self.static_reflectivity, self.static_cos)
        self.static_clean_amplitude = amp
        self._static_true, self._static_amp, self._static_sigma = self._finish(
            self.static_distance, amp, self.static_cos, self.coverage
        )

    def _finish(
        self, distance: F32, amplitude: F32, cos_inc: F32, coverage: F32
    ) -> tuple[F32, F32, F32]:
        if self.config.noise.flying_pixels:
            distance, amplitude = self.sensor.mix_flying_pixels(distance, amplitude, coverage)
        sigma = self.sensor.distance_sigma(distance, amplitude, cos_inc)
        return distance, amplitude, sigma

    def _rects(
        self, spheres: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    ) -> list[list[int]] | None:
        """Per moving thing its image rectangle ``[row0, row1, col0, col1]``; None when
        one reaches behind the image plane (then every pixel must be cast)."""
        m = self.model
        rects: list[list[int]] = []
        for centres, radii in spheres:
            points = centres @ self._T_camera_world[:3, :3].T + self._T_camera_world[:3, 3]
            z = points[:, 2]
            if np.any(z <= radii + 1e-3):
                return None
            # A sphere of radius r at depth z spans at most r / (z - r) in normalised coordinates.
            extent = radii / (z - radii)
            x = points[:, 0] / z
            y = points[:, 1] / z
            c0 = int(max(np.floor((x - extent) * m.fx + m.cx).min() - 1, 0))
            c1 = int(min(np.ceil((x + extent) * m.fx + m.cx).max() + 2, m.width_px))
            r0 = int(max(np.floor((y - extent) * m.fy + m.cy).min() - 1, 0))
            r1 = int(min(np.ceil((y + extent) * m.fy + m.cy).max() + 2, m.height_px))
            if c0 < c1 and r0 < r1:
                rects.append([r0, r1, c0, c1])
        return rects

    def windows(
        self, spheres: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    ) -> list[tuple[int, int, int, int]]:
        """Disjoint image windows ``(row0, row1, col0, col1)`` the moving things can cover.

        ``spheres`` holds, per moving thing, bounding sphere centres (k, 3) in
        the world frame and radii (k,). A capsule is bounded by the spheres at
        its two ends (its outline lies between theirs). Windows that touch or
        come within three pixels are merged, so the flying-pixel ring of one
        never overwrites another.
        """
        m = self.model
        found = self._rects(spheres)
        if found is None:
            return [(0, m.height_px, 0, m.width_px)]
        return _merge(found)

    def _cast_mask(
        self, spheres: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    ) -> tuple[list[tuple[int, int, int, int]], NDArray[np.bool_] | None]:
        """The merged windows and the pixels inside them that a moving thing can cover
        (None: all of them); only those rays are cast."""
        m = self.model
        found = self._rects(spheres)
        if found is None:
            return [(0, m.height_px, 0, m.width_px)], None
        mask = np.zeros(m.shape, dtype=bool)
        for r0, r1, c0, c1 in found:
            mask[r0:r1, c0:c1] = True
        return _merge(found), mask

    def render(
        self,
        rng: np.random.Generator,
        timestamp: float,
        seq: int,
        spheres: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    ) -> Render:
        """Render one frame; the scene's dynamic geoms must already be posed, and
        ``spheres`` bound them (see :meth:`windows`)."""
        height, width = self.model.shape
        true_d = self._static_true
        amp = self._static_amp
        sigma = self._static_sigma
        labels = self.static_labels
        geometric_d = self.static_distance
        copied = False
        windows, cover = self._cast_mask(spheres)
        for r0, r1, c0, c1 in windows:
            rows = np.arange(r0, r1)
            cols = np.arange(c0, c1)
            index = (rows[:, None] * width + cols[None, :]).reshape(-1)
            win_shape = (r1 - r0, c1 - c0)
            inside = None if cover is None else cover[r0:r1, c0:c1].reshape(-1)
            cast_index = index if inside is None else index[inside]
            cast = self.scene.cast(self.origin_m, self.rays_world[cast_index], dynamic=True)
            if inside is None:
                dist, gid, normal = cast.distance_m, cast.geom_id, cast.normal
            else:  # rays no moving thing can meet miss
                dist = np.full(index.size, np.inf)
                gid = np.full(index.size, -1, dtype=np.int32)
                normal = np.zeros((index.size, 3))
                dist[inside], gid[inside], normal[inside] = (
                    cast.distance_m,
                    cast.geom_id,
                    cast.normal,
                )
            d, refl, cos_inc, dyn_labels = self._surface(dist, gid, normal, self.rays_world[index])
            d = d.reshape(win_shape)
            hit = d < self.static_distance[r0:r1, c0:c1]
            if not hit.any():
                continue
            if not copied:
                true_d, amp, sigma = true_d.copy(), amp.copy(), sigma.copy()
                labels, geometric_d = labels.copy(), geometric_d.copy()
                copied = True
            geometric_d[r0:r1, c0:c1] = np.where(hit, d, geometric_d[r0:r1, c0:c1])
            # Redo the window grown by two pixels: flying pixels reach one pixel
            # out of the moved surfaces, and their own neighbours one more.
            g0, g1 = max(r0 - 2, 0), min(r1 + 2, height)
            h0, h1 = max(c0 - 2, 0), min(c1 + 2, width)
            sub = (slice(g0, g1), slice(h0, h1))
            inner = (slice(r0 - g0, r1 - g0), slice(c0 - h0, c1 - h0))
            win_d = self.static_distance[sub].copy()
            win_refl = self.static_reflectivity[sub].copy()
            win_cos = self.static_cos[sub].copy()
            win_labels = self.static_labels[sub].copy()
            win_d[inner] = np.where(hit, d, win_d[inner])
            win_refl[inner] = np.where(hit, refl.reshape(win_shape), win_refl[inner])
            win_cos[inner] = np.where(hit, cos_inc.reshape(win_shape), win_cos[inner])
            win_labels[inner] = np.where(hit, dyn_labels.reshape(win_shape), win_labels[inner])
            win_amp = self.sensor.amplitude(win_d, win_refl, win_cos, sub)
            win_true, win_amp, win_sigma = self._finish(win_d, win_amp, win_cos, self.coverage[sub])
            # The outermost ring of the grown window lacks its outside neighbours: keep one less.
            k0, k1 = max(r0 - 1, 0), min(r1 + 1, height)
            l0, l1 = max(c0 - 1, 0), min(c1 + 1, width)
            keep = (slice(k0, k1), slice(l0, l1))
            local = (slice(k0 - g0, k1 - g0), slice(l0 - h0, l1 - h0))
            true_d[keep] = win_true[local]
            amp[keep] = win_amp[local]
            sigma[keep] = win_sigma[local]
            labels[keep] = win_labels[local]
        distance, amplitude = self.sensor.measure(true_d, amp, sigma, rng)
        frame = Frame(distance, amplitude, float(timestamp), int(seq), self.config.id)
        truth_d = np.where(np.isfinite(geometric_d), geometric_d, np.float32(np.nan))
        return Render(frame, labels, truth_d.astype(np.float32, copy=False))


def _merge(rects: list[list[int]]) -> list[tuple[int, int, int, int]]:
    """Merge rectangles that overlap or come within three pixels, until none do."""
    rects = [list(r) for r in rects]
    merged = True
    while merged:
        merged = False
        for i in range(len(rects)):
            for j in range(i + 1, len(rects)):
                a, b = rects[i], rects[j]
                if a[0] <= b[1] + 3 and b[0] <= a[1] + 3 and a[2] <= b[3] + 3 and b[2] <= a[3] + 3:
                    rects[i] = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                    del rects[j]
                    merged = True
                    break
            if merged:
                break
    return [(r[0], r[1], r[2], r[3]) for r in rects]
