"""The MJCF text of a room (`build_mjcf`): static walls and receptacles, one free body per object, the lights
and the agent camera, with textures, materials and meshes deduplicated in one <asset> block.

Pure Python / numpy: the text is compiled by csr_ros.sim.world (MuJoCo's world frame is the room frame, z up,
the floor at z = 0). `yaw_quat` gives the (w, x, y, z) quaternions MuJoCo uses for the bodies.
"""

from __future__ import annotations

import math

import numpy as np

from csr_ros.sim.room_spec import GeomSpec, MaterialSpec, RoomSpec, TextureSpec

__all__ = ["build_mjcf", "yaw_quat"]

# Families that can roll away on a tiny disturbance get rolling friction (condim 6).
_ROLLERS = frozenset({"sphere", "capsule", "ellipsoid", "dumbbell", "cylinder", "can", "bottle", "cone"})


def _f(v: float) -> str:
    return f"{float(v):.6g}"


def _fs(values: tuple[float, ...] | list[float] | np.ndarray) -> str:
    return " ".join(_f(v) for v in values)


def yaw_quat(yaw_deg: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by yaw_deg about +z."""
    h = math.radians(yaw_deg) / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


class _Assets:
    """Collects textures, materials and meshes for the MJCF <asset> block, deduplicated by value."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self._tex: dict[tuple[TextureSpec, str], str] = {}
        self._mat: dict[tuple[MaterialSpec, str], str] = {}
        self._mesh = 0

    def texture(self, t: TextureSpec, kind: str) -> str:
        key = (t, kind)
        if key not in self._tex:
            name = f"tex{len(self._tex)}"
            size = 'width="128" height="128"' if kind == "2d" else 'width="32" height="32"'
            extra = f' mark="random" random="{_f(t.noise)}" markrgb="{_fs(t.rgb2)}"' if t.noise > 0 else ""
            self.lines.append(
                f'<texture name="{name}" type="{kind}" builtin="{t.builtin}" rgb1="{_fs(t.rgb1)}" '
                f'rgb2="{_fs(t.rgb2)}" {size}{extra}/>'
            )
            self._tex[key] = name
        return self._tex[key]

    def material(self, m: MaterialSpec, kind: str = "cube") -> str:
        key = (m, kind)
        if key not in self._mat:
            name = f"mat{len(self._mat)}"
            tex = ""
            if m.texture is not None:
                tex = f' texture="{self.texture(m.texture, kind)}"'
                if kind == "2d":
                    tex += f' texrepeat="{_f(m.texture.repeat)} {_f(m.texture.repeat)}" texuniform="true"'
            self.lines.append(
                f'<material name="{name}" rgba="{_fs(m.rgba)}" specular="{_f(m.specular)}" '
                f'shininess="{_f(m.shininess)}"{tex}/>'
            )
            self._mat[key] = name
        return self._mat[key]

    def mesh(self, vertices: tuple[float, ...]) -> str:
        name = f"mesh{self._mesh}"
        self._mesh += 1
        self.lines.append(f'<mesh name="{name}" vertex="{_fs(vertices)}"/>')
        return name


def _geom_xml(g: GeomSpec, assets: _Assets, name: str, physical: str) -> str:
    mat = assets.material(g.material)
    shape = (
        f'type="mesh" mesh="{assets.mesh(g.vertices)}"'
        if g.kind == "mesh"
        else f'type="{g.kind}" size="{_fs(g.size)}"'
    )
    coll = ' contype="0" conaffinity="0" density="0" group="1"' if g.visual else physical
    rot = f' euler="{_fs(g.euler)}"' if any(g.euler) else ""
    return f'<geom name="{name}" {shape} pos="{_fs(g.pos)}"{rot} material="{mat}"{coll}/>'


def build_mjcf(spec: RoomSpec, image_size: int = 224, fov_deg: float = 90.0) -> str:
    """The MJCF text of a room: static walls and receptacles, one free body per object, the agent camera."""
    a = _Assets()
    w, d, h = spec.width, spec.depth, spec.wall_height
    floor_mat = a.material(spec.floor, "2d")
    wall_mat = a.material(spec.wall, "2d")
    body: list[str] = []
    for k, lt in enumerate(spec.lights):
        body.append(
            f'<light name="light{k}" pos="{_fs(lt.pos)}" dir="{_fs(lt.dir)}" diffuse="{_fs(lt.diffuse)}" '
            f'specular="0.1 0.1 0.1" directional="{str(lt.directional).lower()}" castshadow="false" '
            f'cutoff="85" exponent="1"/>'
        )
    t = 0.05
    body.append(
        f'<geom name="floor" type="plane" size="{_f(w / 2)} {_f(d / 2)} 0.1" pos="{_f(w / 2)} {_f(d / 2)} 0" '
        f'material="{floor_mat}"/>'
    )
    walls = [
        (w / 2, -t, h / 2, w / 2 + 2 * t, t, h / 2),
        (w / 2, d + t, h / 2, w / 2 + 2 * t, t, h / 2),
        (-t, d / 2, h / 2, t, d / 2 + 2 * t, h / 2),
        (w + t, d / 2, h / 2, t, d / 2 + 2 * t, h / 2),
    ]
    for k, (x, y, z, sx, sy, sz) in enumerate(walls):
        body.append(
            f'<geom name="wall{k}" type="box" pos="{_f(x)} {_f(y)} {_f(z)}" '
            f'size="{_f(sx)} {_f(sy)} {_f(sz)}" '
            f'material="{wall_mat}"/>'
        )
    body.append(
        f'<geom name="ceiling" type="box" pos="{_f(w / 2)} {_f(d / 2)} {_f(h + t)}" '
        f'size="{_f(w / 2 + 2 * t)} {_f(d / 2 + 2 * t)} {_f(t)}" rgba="0.92 0.92 0.9 1" contype="0" '
        f'conaffinity="0"/>'
    )
    for k, r in enumerate(spec.receptacles):
        geoms = "".join(_geom_xml(g, a, f"rec{k}_g{j}", "") for j, g in enumerate(r.geoms))
        body.append(
            f'<body name="rec{k}" pos="{_fs(r.position)} 0" euler="0 0 {_f(r.yaw_deg)}">{geoms}</body>'
        )
    for k, o in enumerate(spec.objects):
        physical = (
            ' condim="6" friction="1 0.02 0.002"' if o.family in _ROLLERS else ' condim="3" friction="1"'
        )
        geoms = "".join(
            _geom_xml(g, a, f"obj{k}_g{j}", physical + ' density="400"') for j, g in enumerate(o.geoms)
        )
        body.append(
            f'<body name="obj{k}" pos="{_fs(o.position)}" quat="{_fs(yaw_quat(o.yaw_deg))}">'
            f'<freejoint name="obj{k}_joint"/>{geoms}</body>'
        )
    body.append(f'<camera name="agent" pos="1 1 1.5" fovy="{_f(fov_deg)}"/>')
    amb = _fs(spec.ambient)
    return (
        f'<mujoco model="room_{spec.seed}">'
        '<compiler angle="degree" autolimits="true"/>'
        '<option timestep="0.002" integrator="implicitfast"/>'
        f'<visual><global offwidth="{image_size}" offheight="{image_size}"/>'
        '<quality shadowsize="0" offsamples="0"/>'
        f'<headlight ambient="{amb}" diffuse="0.15 0.15 0.15" specular="0 0 0"/>'
        '<map znear="0.01" zfar="10"/></visual>'
        f"<asset>{''.join(a.lines)}</asset>"
        f"<worldbody>{''.join(body)}</worldbody>"
        "</mujoco>"
    )
