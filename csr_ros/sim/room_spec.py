"""The frozen description of a room (`RoomSpec`): textures, materials, geoms, support surfaces, receptacles,
pickupable objects and lights, all plain data (pure Python, no mujoco).

Geoms are given in their body's frame; an object's geoms have their lowest point at z = 0, so an object
stands "upright" with an identity (or pure yaw) orientation. Positions and rects are in the room (MuJoCo
world) frame, z up, floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "GeomSpec",
    "LightSpec",
    "MaterialSpec",
    "ObjectSpec",
    "ReceptacleSpec",
    "RoomSpec",
    "SurfaceSpec",
    "TextureSpec",
]


@dataclass(frozen=True)
class TextureSpec:
    """A MuJoCo builtin texture: builtin in {"checker", "gradient", "flat"}; noise > 0 adds random dots
    (MuJoCo's mark="random" with that probability). repeat: tiles per metre on 2d (floor/wall) materials."""

    builtin: str
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    noise: float = 0.0
    repeat: float = 1.0


@dataclass(frozen=True)
class MaterialSpec:
    """Colour (rgba multiplies the texture), optional texture, and lighting coefficients."""

    rgba: tuple[float, float, float, float]
    texture: TextureSpec | None = None
    specular: float = 0.3
    shininess: float = 0.3


@dataclass(frozen=True)
class GeomSpec:
    """One geom in its body's frame. kind: box|cylinder|sphere|capsule|ellipsoid|mesh; size: MuJoCo sizes;
    euler: degrees (MJCF xyz); vertices: flat (3k,) vertex list of a convex mesh; visual: render only."""

    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    material: MaterialSpec
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vertices: tuple[float, ...] | None = None
    visual: bool = False


@dataclass(frozen=True)
class SurfaceSpec:
    """A horizontal support surface: top height z, world-frame rect (x_min, y_min, x_max, y_max), and the free
    height above it (math.inf when open above)."""

    z: float
    rect: tuple[float, float, float, float]
    clearance: float

    @property
    def area(self) -> float:
        """Area of the rect in square metres."""
        return max(0.0, self.rect[2] - self.rect[0]) * max(0.0, self.rect[3] - self.rect[1])


@dataclass(frozen=True)
class ReceptacleSpec:
    """A static piece of furniture: body at (x, y, 0) yawed by yaw_deg (a multiple of 90)."""

    kind: str
    position: tuple[float, float]
    yaw_deg: float
    footprint: tuple[float, float, float, float]
    geoms: tuple[GeomSpec, ...]
    surfaces: tuple[SurfaceSpec, ...]


@dataclass(frozen=True)
class ObjectSpec:
    """A pickupable object and where it starts: dropped with its base at `position` and yaw `yaw_deg`, on
    surface `surface` of receptacle `receptacle` (indices into RoomSpec.receptacles / .surfaces)."""

    family: str
    geoms: tuple[GeomSpec, ...]
    radius: float
    height: float
    receptacle: int
    surface: int
    position: tuple[float, float, float]
    yaw_deg: float


@dataclass(frozen=True)
class LightSpec:
    """A light without shadows (shadows cost ~100 ms a frame on llvmpipe)."""

    pos: tuple[float, float, float]
    dir: tuple[float, float, float]
    diffuse: tuple[float, float, float]
    directional: bool


@dataclass(frozen=True)
class RoomSpec:
    """Everything needed to build a room; a pure function of `seed`."""

    seed: int
    width: float
    depth: float
    wall_height: float
    floor: MaterialSpec
    wall: MaterialSpec
    ambient: tuple[float, float, float]
    lights: tuple[LightSpec, ...]
    receptacles: tuple[ReceptacleSpec, ...]
    objects: tuple[ObjectSpec, ...]

    @property
    def families(self) -> set[str]:
        """The object families present."""
        return {o.family for o in self.objects}
