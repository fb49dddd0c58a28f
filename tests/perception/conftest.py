"""Small fixtures for the perception tests: a camera and a flat background."""

from __future__ import annotations

import numpy as np
import pytest

from flexfence.frames import CameraModel
from flexfence.perception.background import Background, BackgroundBuilder


@pytest.fixture
def camera() -> CameraModel:
    return CameraModel.from_fov(32, 24, 40.0, 30.0, camera_id="cam0")


def flat_background(camera: CameraModel, distance_m: float = 3.0) -> Background:
    builder = BackgroundBuilder(camera, 1)
    builder.add(
        np.full(camera.shape, distance_m, np.float32), np.full(camera.shape, 900, np.uint16)
    )
    return builder.finish(created_s=0.0)


@pytest.fixture
def background(camera: CameraModel) -> Background:
    return flat_background(camera)
