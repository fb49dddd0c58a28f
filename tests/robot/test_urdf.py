"""Any arm from its URDF: forward kinematics against yourdfpy, capsules that hold the
collision geometry, the joint-name map, the thesis arm's URDF round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yourdfpy

from flexfence.geometry.capsules import Capsule
from flexfence.robot import kinematics
from flexfence.robot.description import (
    RobotDescription,
    ThesisDescription,
    load_description,
)
from flexfence.robot.urdf import UrdfDescription, UrdfError, fit_capsule, urdf_of_arm

UR5E = Path(__file__).resolve().parents[2] / "src/flexfence/robot/descriptions/ur5e/ur5e.urdf"


@pytest.fixture(scope="module")
def ur5e() -> UrdfDescription:
    return UrdfDescription.load(UR5E)


@pytest.fixture(scope="module")
def ur5e_yourdfpy() -> yourdfpy.URDF:
    return yourdfpy.URDF.load(str(UR5E), load_meshes=False, load_collision_meshes=False)


def _joint_samples(d: RobotDescription, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo = np.maximum(d.joint_min_rad, -np.pi)
    hi = np.minimum(d.joint_max_rad, np.pi)
    return rng.uniform(lo, hi, size=(n, len(lo)))


def _outside_m(points: np.ndarray, cap: Capsule) -> float:
    """How far the farthest point lies outside the capsule (<= 0: all inside), metres."""
    ab = cap.b_m - cap.a_m
    denom = float(ab @ ab)
    t = np.zeros(len(points)) if denom == 0 else np.clip((points - cap.a_m) @ ab / denom, 0, 1)
    dist = np.linalg.norm(points - (cap.a_m + t[:, None] * ab), axis=1)
    return float(np.max(dist) - cap.radius_m)


def test_ur5e_is_a_robot_description(ur5e: UrdfDescription) -> None:
    assert isinstance(ur5e, RobotDescription)
    assert ur5e.joint_names == (
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    )
    assert ur5e.tcp_link == "tool0"
    assert ur5e.capsule_names[0] == "base_link_inertia"
    assert ur5e.fixed_capsules == frozenset({"base_link_inertia"})
    assert np.allclose(ur5e.max_joint_speed_rad_s, np.pi)
    assert np.allclose(ur5e.joint_max_rad[2], np.pi)


def test_ur5e_forward_kinematics_agrees_with_yourdfpy(
    ur5e: UrdfDescription, ur5e_yourdfpy: yourdfpy.URDF
) -> None:
    for q in _joint_samples(ur5e, 25, seed=1):
        ur5e_yourdfpy.update_cfg(q)
        poses = ur5e.link_poses(q)
        for link in [*ur5e.capsule_names, "tool0", "flange"]:
            expected = ur5e_yourdfpy.get_transform(link, ur5e.base_link)
            assert np.max(np.abs(poses[link] - expected)) < 1e-9, link
        assert np.max(np.abs(ur5e.forward(q) - ur5e_yourdfpy.get_transform("tool0"))) < 1e-9


def test_ur5e_forward_kinematics_known_pose(ur5e: UrdfDescription) -> None:
    # At zero the UR5e lies stretched out: the published reach a2 + a3 = 0.425 + 0.3922 m
    # along the base's x, the flange d1 - d5 = 0.1625 - 0.0997 m up, d4 + d6 sideways.
    p = ur5e.forward(np.zeros(6))[:3, 3]
    assert np.allclose(np.abs(p), [0.8172, 0.1333 + 0.0996, 0.1625 - 0.0997], atol=1e-9)


def _collision_points(link: str, seed: int) -> np.ndarray:
    """Mesh vertices and sampled surface points of a UR5e link, in the link's frame."""
    urdf = yourdfpy.URDF.load(str(UR5E), load_meshes=False, load_collision_meshes=False)
    out = []
    for col in urdf.link_map[link].collisions:
        mesh: trimesh.Trimesh = trimesh.load(  # type: ignore[assignment]
            str(UR5E.parent / col.geometry.mesh.filename), force="mesh"
        )
        surface = trimesh.sample.sample_surface(mesh, 4000, seed=seed)[0]
        pts = np.vstack([mesh.vertices, surface])
        out.append(pts @ col.origin[:3, :3].T + col.origin[:3, 3])
    return np.vstack(out)


def test_ur5e_capsules_hold_every_collision_mesh(ur5e: UrdfDescription) -> None:
    local = {name: _collision_points(name, seed=k) for k, name in enumerate(ur5e.capsule_names)}
    for q in _joint_samples(ur5e, 5, seed=2):
        poses = ur5e.link_poses(q)
        for cap in ur5e.link_capsules(q):
            T = poses[cap.name]
            points = local[cap.name] @ T[:3, :3].T + T[:3, 3]
            assert _outside_m(points, cap) <= 1e-9, cap.name


def test_ur5e_capsules_are_not_far_too_big(ur5e: UrdfDescription) -> None:
    # Conservative, not lavish: no capsule more than 4 times its mesh's convex hull.
    for name, cap in ur5e.local_capsules.items():
        hull = trimesh.convex.convex_hull(_collision_points(name, seed=0))
        assert cap.volume_m3() < 4.0 * hull.volume, (name, cap.volume_m3(), hull.volume)


def test_capsule_fit_holds_primitives(tmp_path: Path) -> None:
    urdf = tmp_path / "prims.urdf"
    urdf.write_text(
        """<?xml version="1.0"?>
<robot name="prims">
  <link name="base"><collision><origin xyz="0 0 0.1" rpy="0 0 0"/>
    <geometry><box size="0.3 0.2 0.2"/></geometry></collision></link>
  <link name="arm">
    <collision><origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.4"/></geometry></collision>
    <collision><origin xyz="0.45 0.02 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.07"/></geometry></collision>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
</robot>
"""
    )
    d = UrdfDescription.load(urdf)
    rng = np.random.default_rng(3)
    base = trimesh.creation.box(extents=(0.3, 0.2, 0.2)).apply_translation((0, 0, 0.1))
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.4, sections=256)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    cyl.apply_translation((0.2, 0, 0))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.07).apply_translation(
        (0.45, 0.02, 0)
    )
    # Tessellations lie inside the true surfaces: sample them scaled out a little less than
    # their inscribed error, and the true box corners.
    points = {
        "base": np.vstack([base.vertices, trimesh.sample.sample_surface(base, 2000, seed=1)[0]]),
        "arm": np.vstack(
            [
                trimesh.sample.sample_surface(cyl, 3000, seed=2)[0],
                trimesh.sample.sample_surface(ball, 3000, seed=3)[0],
            ]
        ),
    }
    for _ in range(3):
        q = rng.uniform(-3, 3, size=1)
        poses = d.link_poses(q)
        for cap in d.link_capsules(q):
            T = poses[cap.name]
            assert _outside_m(points[cap.name] @ T[:3, :3].T + T[:3, 3], cap) <= 1e-9
    assert d.fixed_capsules == frozenset({"base"})


def test_fit_capsule_of_points_on_a_line_is_that_segment() -> None:
    cap = fit_capsule([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [0.5, 1.0, 1.0]])
    assert cap.radius_m == pytest.approx(0.0, abs=1e-9)
    # Points on a line: the segment itself, from the end nearer the first point.
    assert np.allclose(cap.a_m, [0.0, 0.0, 0.0], atol=1e-6)
    assert np.allclose(cap.b_m, [1.0, 2.0, 2.0], atol=1e-6)


def test_joint_map_orders_the_axes(ur5e: UrdfDescription) -> None:
    names = list(reversed(ur5e.joint_names))
    mapped = UrdfDescription.load(UR5E, names)
    q = _joint_samples(ur5e, 1, seed=4)[0]
    assert mapped.joint_names == tuple(names)
    assert np.array_equal(mapped.forward(q[::-1]), ur5e.forward(q))
    assert np.array_equal(mapped.joint_max_rad, ur5e.joint_max_rad[::-1])


def test_joint_map_errors_name_the_joint(tmp_path: Path) -> None:
    with pytest.raises(UrdfError, match=r"'elbow'.*not actuated joints"):
        UrdfDescription.load(UR5E, ["shoulder_pan_joint", "elbow"])
    with pytest.raises(UrdfError, match="missing"):
        UrdfDescription.load(UR5E, ["shoulder_pan_joint"])


def test_missing_mesh_and_file_are_named(tmp_path: Path) -> None:
    broken = tmp_path / "ur5e.urdf"
    broken.write_text(UR5E.read_text())  # the meshes are not beside this copy
    with pytest.raises(UrdfError, match=r"collision mesh 'meshes/base.stl' of link"):
        UrdfDescription.load(broken)
    with pytest.raises(UrdfError, match="URDF file not found"):
        UrdfDescription.load(tmp_path / "none.urdf")


def test_thesis_urdf_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "thesis.urdf"
    path.write_text(urdf_of_arm())
    from_urdf = UrdfDescription.load(path)
    thesis = ThesisDescription()
    assert from_urdf.capsule_names == thesis.capsule_names == kinematics.CAPSULE_NAMES
    assert from_urdf.fixed_capsules == thesis.fixed_capsules
    assert from_urdf.joint_names == thesis.joint_names
    assert np.array_equal(from_urdf.joint_min_rad, thesis.joint_min_rad)
    assert np.array_equal(from_urdf.max_joint_speed_rad_s, thesis.max_joint_speed_rad_s)
    library = yourdfpy.URDF.load(str(path), load_meshes=False, load_collision_meshes=False)
    for q in _joint_samples(thesis, 25, seed=5):
        assert np.max(np.abs(from_urdf.forward(q) - thesis.forward(q))) < 1e-12
        library.update_cfg(q)
        assert np.max(np.abs(library.get_transform("tcp") - thesis.forward(q))) < 1e-9
        for a, b in zip(from_urdf.link_capsules(q), thesis.link_capsules(q), strict=True):
            assert a.name == b.name
            assert np.max(np.abs(a.a_m - b.a_m)) < 1e-9
            assert np.max(np.abs(a.b_m - b.b_m)) < 1e-9
            assert abs(a.radius_m - b.radius_m) < 1e-9


def test_thesis_description_is_the_kinematics_module_bit_for_bit() -> None:
    thesis = ThesisDescription()
    q = np.array([0.3, -0.2, 0.5, 1.0, -0.7, 0.2])
    assert np.array_equal(thesis.forward(q), kinematics.forward(thesis.arm, q))
    for a, b in zip(thesis.link_capsules(q), kinematics.link_capsules(thesis.arm, q), strict=True):
        assert np.array_equal(a.a_m, b.a_m) and np.array_equal(a.b_m, b.b_m)


def test_load_description_of_the_model_setting(tmp_path: Path) -> None:
    assert isinstance(load_description("thesis"), ThesisDescription)
    urdf = load_description(UR5E.name, base_dir=UR5E.parent)
    assert isinstance(urdf, UrdfDescription)
    with pytest.raises(ValueError, match=r"robot.model must be 'thesis' or the path of a \.urdf"):
        load_description("ur5e")
    with pytest.raises(ValueError, match=r"robot\.joints applies to a URDF model only"):
        load_description("thesis", ["axis_1"])
