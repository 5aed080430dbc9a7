"""Embree ray casting of a sensor model into a triangle mesh, with the sensor's return model.

``Raycaster`` owns one Embree scene (via ``embreex``, the backend of ``trimesh.ray.ray_pyembree``);
``scan(sensor, pose, rng)`` returns a KITTI-style N x 4 float32 cloud in the sensor frame.
"""

from __future__ import annotations

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from scipy.spatial.transform import Rotation, Slerp

from findernet.errors import InvalidScanError
from findernet.sim.meshes import ALBEDO, PENETRATION
from findernet.sim.sensors import Sensor


class Raycaster:
    """Nearest-hit queries against one static mesh (vertices V x 3, faces F x 3, materials F)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, materials: np.ndarray, albedo_seed: int = 0):
        if len(faces) == 0:
            raise InvalidScanError("cannot ray-cast an empty mesh")
        vertices = np.asarray(vertices, dtype=np.float64)
        # Embree works in float32: cast relative to the mesh centre to keep millimetre precision.
        self.origin = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self.scene,
            vertices=(vertices - self.origin).astype(np.float32),
            indices=np.asarray(faces, dtype=np.int32),
        )
        tri = vertices[np.asarray(faces)]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = (normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12)).astype(np.float32)
        # per-face albedo: the material's, varied +-25 % (paint, dirt, foliage density)
        rng = np.random.default_rng([albedo_seed, 0xA1BED0])
        self.albedo = ALBEDO[np.asarray(materials)] * rng.uniform(0.75, 1.25, len(faces)).astype(np.float32)
        self.penetration = PENETRATION[np.asarray(materials)]

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range: float):
        """(range, face id) per ray, float32 / int32; face id -1 and range inf where nothing is hit."""
        o = np.ascontiguousarray(np.broadcast_to((origins - self.origin).astype(np.float32), directions.shape))
        d = np.ascontiguousarray(directions, dtype=np.float32)
        out = self.scene.run(o, d, dists=np.full(len(d), max_range, np.float32), output=1)
        face = out["primID"]
        return np.where(face >= 0, out["tfar"], np.float32(np.inf)), face

    def scan(
        self,
        sensor: Sensor,
        pose: np.ndarray,
        rng: np.random.Generator,
        previous_pose: np.ndarray | None = None,
        frame: int = 0,
    ) -> np.ndarray:
        """One sweep from ``pose`` (4 x 4 sensor -> world): N x 4 float32 (x, y, z, intensity).

        The rays are ``sensor.rays(frame)``: the same every sweep for a spinning LiDAR, the frame's part
        of the rosette for a solid-state one. With ``sensor.motion_distortion`` and a ``previous_pose``,
        every ray is fired from the pose interpolated along the sweep (previous pose -> pose) at its
        firing time but reported in its own firing frame as if all were taken at ``pose``: the
        uncompensated scan a LiDAR on a moving vehicle gives.
        """
        rays = sensor.rays(frame)
        dirs_sensor = rays.directions
        distorted = sensor.motion_distortion and previous_pose is not None
        if distorted:
            frac = rays.fraction
            rotations = Slerp([0.0, 1.0], Rotation.from_matrix([previous_pose[:3, :3], pose[:3, :3]]))(frac)
            origins = previous_pose[:3, 3] + frac[:, None] * (pose[:3, 3] - previous_pose[:3, 3])
            dirs_world = rotations.apply(dirs_sensor)
        else:
            origins = pose[:3, 3]
            r = pose[:3, :3].astype(np.float32)  # rotate without BLAS: cheaper than a threaded matmul here
            dirs_world = dirs_sensor[:, :1] * r[:, 0] + dirs_sensor[:, 1:2] * r[:, 1] + dirs_sensor[:, 2:] * r[:, 2]
        ranges, face = self.cast(origins, dirs_world, sensor.max_range)
        hit = np.flatnonzero(np.isfinite(ranges) & (ranges >= sensor.min_range))
        ranges, face = ranges[hit], face[hit]
        cos_inc = np.abs(np.einsum("ij,ij->i", self.face_normals[face], dirs_world[hit].astype(np.float32)))
        np.clip(cos_inc, 1e-3, 1.0, out=cos_inc)
        albedo = self.albedo[face]
        # soft detection threshold on log received power, relative to a white target at power_range
        log_power = np.log(
            albedo * cos_inc ** np.float32(sensor.incidence_exponent) * (np.float32(sensor.power_range) / ranges) ** 2
        )
        p_detect = np.float32(1.0 - sensor.dropout) / (1.0 + np.exp(-log_power / np.float32(sensor.power_softness)))
        n = len(ranges)
        detected = np.flatnonzero(rng.random(n, dtype=np.float32) < p_detect)
        noise = rng.standard_normal((2, n), dtype=np.float32)[:, detected]
        depth = self.penetration[face[detected]] * rng.standard_exponential(len(detected), dtype=np.float32)
        kept = hit[detected]
        noisy = ranges[detected] + depth + rays.offsets[kept] + np.float32(sensor.range_noise) * noise[0]
        intensity = albedo[detected] * (0.5 + 0.5 * cos_inc[detected]) + np.float32(sensor.intensity_noise) * noise[1]
        points = np.empty((len(detected), 4), dtype=np.float32)
        points[:, :3] = dirs_sensor[kept] * noisy[:, None]
        points[:, 3] = np.round(np.clip(intensity, 0.0, 0.99), 2)
        return points
