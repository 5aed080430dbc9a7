"""Triangle-mesh building blocks: a material-tagged mesh accumulator and instanced primitives.

Worlds hold many thousands of small objects; building each as its own ``trimesh.Trimesh`` and
concatenating is slow, so primitives are unit templates (made once with ``trimesh.creation``) that
are scaled, rotated and translated with numpy and appended to one vertex/face buffer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np
import trimesh

# Material id -> (name, albedo at normal incidence, penetration depth in m). Intensity and return
# probability derive from the albedo; porous surfaces (foliage, grass) return from a random depth
# behind the mesh surface (exponential with that mean), as real beams do inside a tree crown.
MATERIALS: dict[int, tuple[str, float, float]] = {
    0: ("asphalt", 0.32, 0.0),
    1: ("grass", 0.42, 0.03),
    2: ("concrete", 0.45, 0.0),
    3: ("facade", 0.55, 0.0),
    4: ("foliage", 0.60, 0.7),
    5: ("bark", 0.35, 0.0),
    6: ("metal", 0.70, 0.0),
    7: ("car_paint", 0.30, 0.0),
    8: ("glass", 0.08, 0.0),
    9: ("roof", 0.35, 0.0),
}
MATERIAL_IDS = {name: mid for mid, (name, _, _) in MATERIALS.items()}
ALBEDO = np.array([MATERIALS[k][1] for k in sorted(MATERIALS)], dtype=np.float32)
PENETRATION = np.array([MATERIALS[k][2] for k in sorted(MATERIALS)], dtype=np.float32)


@cache
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box spanning [-0.5, 0.5]^2 x [0, 1] (base on z = 0)."""
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    vertices = np.asarray(box.vertices) + (0.0, 0.0, 0.5)
    return vertices, np.asarray(box.faces, dtype=np.int64)


@cache
def _unit_cylinder(sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Cylinder of radius 1 from z = 0 to z = 1."""
    cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=sections)
    vertices = np.asarray(cyl.vertices) + (0.0, 0.0, 0.5)
    return vertices, np.asarray(cyl.faces, dtype=np.int64)


@cache
def _unit_sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces, dtype=np.int64)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class MeshBuilder:
    """Accumulates triangles with one material id per face; ``build`` returns the flat arrays."""

    _vertices: list = field(default_factory=list)
    _faces: list = field(default_factory=list)  # each part's faces index its own vertices
    _materials: list = field(default_factory=list)

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: str) -> None:
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._faces.append(np.asarray(faces, dtype=np.int64))
        self._materials.append(np.full(len(faces), MATERIAL_IDS[material], dtype=np.int8))

    def box(self, center_xy, base_z: float, size, yaw: float = 0.0, material: str = "facade") -> None:
        """Box of size (length along yaw, width, height) standing on base_z."""
        vertices, faces = _unit_box()
        placed = (vertices * np.asarray(size, dtype=np.float64)) @ _yaw_matrix(yaw).T
        placed += (center_xy[0], center_xy[1], base_z)
        self.add(placed, faces, material)

    def cylinder(
        self, center_xy, base_z: float, radius: float, height: float, material: str, sections: int = 6
    ) -> None:
        vertices, faces = _unit_cylinder(sections)
        placed = vertices * (radius, radius, height) + (center_xy[0], center_xy[1], base_z)
        self.add(placed, faces, material)

    def blob(
        self,
        center,
        radii,
        rng: np.random.Generator,
        material: str = "foliage",
        roughness: float = 0.25,
        subdivisions: int = 2,
    ) -> None:
        """Irregular ellipsoid (tree crowns, bushes): an icosphere with random radial displacement."""
        vertices, faces = _unit_sphere(subdivisions)
        bumps = 1.0 + roughness * rng.uniform(-1.0, 1.0, size=(len(vertices), 1))
        placed = vertices * bumps * np.asarray(radii, dtype=np.float64) + np.asarray(center, dtype=np.float64)
        self.add(placed, faces, material)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices V x 3 float64, faces F x 3 int64, materials F int8)."""
        return concat_meshes(list(zip(self._vertices, self._faces, self._materials, strict=True)))


def concat_meshes(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One (vertices, faces, materials) mesh from several."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int8)
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
    return (
        np.concatenate([v for v, _, _ in parts]),
        np.concatenate([f + o for (_, f, _), o in zip(parts, offsets, strict=True)]),
        np.concatenate([m for _, _, m in parts]),
    )
