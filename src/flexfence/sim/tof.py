"""The ToF sensor model: from true geometry to the distance and amplitude a real
time-of-flight camera would report (thesis 3.2, 4.3.3, 5.5.4, 7.2).

Each fault of a real sensor is a named, configurable part
(:class:`flexfence.config.ToFNoiseConfig`) applied in the order the physics
suggests:

1. ``amplitude``: returned signal, falling with distance squared, with the
   cosine of the incidence angle and towards the image corners where the
   active illumination is weaker (thesis 4.3.3).
2. ``flying pixels``: a pixel on a depth edge sees both surfaces and reports
   an amplitude-weighted mix of the two distances.
3. ``distance noise``: Gaussian, 1 % of the distance (thesis fig. 12) scaled by
   ``sigma_per_error`` at nominal amplitude, growing as 1/sqrt(amplitude)
   (photon noise) and on steep surfaces (thesis 4.3.3).
4. ``low reflectivity``: below ``min_amplitude`` no value is returned (NaN);
   just above it the value is very noisy (grey jeans, black shirt, thesis 3.2).
5. ``phase wrap``: distances beyond the unambiguous range come back modulo it
   (thesis eq. 2).
6. ``border spikes``: occasional spurious very short readings in the outer
   pixels of the image (thesis 5.5.4).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from flexfence.config import ToFNoiseConfig
from flexfence.frames import CameraModel

F32 = NDArray[np.float32]


class ToFSensorModel:
    """Fault model of one ToF camera; pure apart from the ``rng`` it is given.

    Parameters
    ----------
    camera:
        Resolution and intrinsics (the rays decide the illumination fall-off).
    noise:
        The configured fault parts.
    unambiguous_range_m:
        Range after which the phase wraps (thesis eq. 2: 7.5 m at 20 MHz).
    """

    def __init__(
        self, camera: CameraModel, noise: ToFNoiseConfig, unambiguous_range_m: float
    ) -> None:
        self.camera = camera
        self.noise = noise
        self.unambiguous_range_m = unambiguous_range_m
        cos_off_axis = camera.unit_rays[..., 2]
        self.illumination = (cos_off_axis**noise.vignetting_power).astype(np.float32)
        border = np.zeros(camera.shape, dtype=bool)
        b = noise.border_width_px
        if b > 0:
            border[:b, :] = border[-b:, :] = True
            border[:, :b] = border[:, -b:] = True
        self.border_index = np.flatnonzero(border)
        self._tan_max = math.tan(math.radians(noise.max_incidence_deg))

    # --- the named parts -----------------------------------------------------

    def amplitude(
        self,
        distance_m: F32,
        reflectivity: F32,
        cos_incidence: F32,
        window: tuple[slice, slice] = (slice(None), slice(None)),
    ) -> F32:
        """Noise-free returned amplitude in counts (float32); 0 where nothing is hit.

        The arrays cover ``window`` of the image (default: all of it).
        """
        illumination = self.illumination[window]
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = self.noise.amplitude_gain * reflectivity * cos_incidence * illumination
            a = gain / np.square(distance_m)
        return np.nan_to_num(a, nan=0.0, posinf=0.0).astype(np.float32)

    def mix_flying_pixels(self, distance_m: F32, amplitude: F32, coverage: F32) -> tuple[F32, F32]:
        """Mix each depth-edge pixel with its farthest-differing 4-neighbour.

        ``coverage`` (H x W, in (0, 1)) is the part of the pixel's footprint that
        falls on the neighbouring surface.
        """
        jump = self.noise.flying_pixel_jump_m
        d = np.where(np.isfinite(distance_m), distance_m, np.float32(1e3))
        best = np.zeros_like(d)
        neighbour_d = d.copy()
        neighbour_a = amplitude.copy()
        for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
            rolled_d = np.roll(d, shift, axis=axis)
            diff = np.abs(rolled_d - d)
            take = diff > best
            best = np.where(take, diff, best)
            neighbour_d = np.where(take, rolled_d, neighbour_d)
            neighbour_a = np.where(take, np.roll(amplitude, shift, axis=axis), neighbour_a)
        # np.roll wraps around the image; the outermost pixels have no neighbour there.
        best[0, :] = best[-1, :] = best[:, 0] = best[:, -1] = 0.0
        edge = (best > jump) & (neighbour_d < 1e2) & np.isfinite(distance_m)
        if not edge.any():
            return distance_m, amplitude
        w_self = (1.0 - coverage[edge]) * amplitude[edge]
        w_other = coverage[edge] * neighbour_a[edge]
        total = np.maximum(w_self + w_other, 1e-6)
        mixed_d = distance_m.copy()
        mixed_a = amplitude.copy()
        mixed_d[edge] = (w_self * distance_m[edge] + w_other * neighbour_d[edge]) / total
        mixed_a[edge] = w_self + w_other
        return mixed_d, mixed_a

    def distance_sigma(self, distance_m: F32, amplitude: F32, cos_incidence: F32) -> F32:
        """Standard deviation (m, float32 H x W) of the distance measurement."""
        n = self.noise
        with np.errstate(divide="ignore", invalid="ignore"):
            photon = np.sqrt(n.nominal_amplitude / np.maximum(amplitude, 1.0))
            cos_i = np.clip(cos_incidence, 1e-3, 1.0)
            tan_i = np.minimum(np.sqrt(1.0 - cos_i * cos_i) / cos_i, self._tan_max)
        steep = 1.0 + n.steep_surface_gain * tan_i
        sigma = n.distance_error_fraction * n.sigma_per_error * distance_m * photon * steep
        return np.nan_to_num(sigma, nan=0.0, posinf=0.0).astype(np.float32)

    def wrap_phase(self, distance_m: F32) -> F32:
        """Distances beyond the unambiguous range come back modulo it (thesis eq. 2)."""
        if not self.noise.phase_wrap:
            return distance_m
        over = distance_m >= self.unambiguous_range_m
        if over.any():
            distance_m = distance_m.copy()
            distance_m[over] = np.mod(distance_m[over], np.float32(self.unambiguous_range_m))
        return distance_m

    def border_spikes(self, distance_m: F32, rng: np.random.Generator) -> None:
        """In place: rare spurious very short readings in the outer pixels (thesis 5.5.4)."""
        p = self.noise.border_spike_probability
        if p <= 0 or self.border_index.size == 0:
            return
        count = rng.binomial(self.border_index.size, p)
        if count:
            where = rng.choice(self.border_index, size=count, replace=False)
            distance_m.reshape(-1)[where] = rng.uniform(0.3, 1.5, size=count).astype(np.float32)

    # --- all together ----------------------------------------------------------

    def measure(
        self,
        true_distance_m: F32,
        clean_amplitude: F32,
        sigma_m: F32,
        rng: np.random.Generator,
    ) -> tuple[F32, NDArray[np.uint16]]:
        """One noisy measurement from precomputed noise-free amplitude and sigma (H x W).

        Returns distance (float32, m, NaN = no value) and amplitude (uint16).
        """
        n = self.noise
        shape = true_distance_m.shape
        gauss = rng.standard_normal(size=shape, dtype=np.float32)
        distance = true_distance_m + sigma_m * gauss
        distance = self.wrap_phase(distance)
        amp = clean_amplitude
        if n.amplitude_noise_fraction > 0:
            gauss_a = rng.standard_normal(size=shape, dtype=np.float32)
            amp = amp * (1.0 + n.amplitude_noise_fraction * gauss_a)
        distance[~(amp >= n.min_amplitude)] = np.nan
        self.border_spikes(distance, rng)
        amplitude = np.clip(amp, 0.0, 65535.0).astype(np.uint16)
        return distance.astype(np.float32, copy=False), amplitude
