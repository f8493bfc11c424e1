"""A compiled, settled MuJoCo room with an egocentric RGB + instance-mask + depth camera.

Instance ids: receptacle k of spec.receptacles is id k (0 .. R-1); object k of spec.objects is id R + k.
Floor, walls and ceiling are -1 in masks. An object that could not be settled on a receptacle even after
re-placement is removed from the room: it is parked out of sight and its id is absent from `object_ids`.

Depth (`render_rgbd`) is MuJoCo's depth buffer linearised to metres. MuJoCo's is already PLANAR depth (the
distance along the optical axis, what REP 118 and a depth camera report), not the distance along the pixel's
ray: test_sim_depth checks both against mj_ray. Pixels at the far clip plane (nothing hit) are 0.0.
`optical_pose` is the camera's pose in the REP 103 optical convention (x right, y down, z forward).

Objects are free bodies whose frame has its origin at the centre of the object's base (the lowest point of
its geoms in the upright orientation), so `ObjectPose.position` is that point. A held or removed object is
"parked": moved far outside the walls and held there, so it hangs still and never collides (`settle` pins
it to its park pose after every physics step: MuJoCo applies body_gravcomp only to bodies that had it when the
model was compiled, so setting it afterwards does nothing, and a parked object used to fall through every
settle, which then never came to rest and ran its whole SETTLE_MAX_S while the other objects crept).
"""

from __future__ import annotations

import math

import numpy as np

from csr_ros.core.types import CROUCH_DROP_M, AgentPose, eye_height_m
from csr_ros.sim.gl import make_renderer, mujoco
from csr_ros.sim.mjcf import build_mjcf, yaw_quat
from csr_ros.sim.objects import sample_spot
from csr_ros.sim.room_spec import RoomSpec
from csr_ros.sim.rooms import DROP_GAP
from csr_ros.sim.types import ObjectPose

_GEOM_TYPE = int(mujoco.mjtObj.mjOBJ_GEOM)  # an int compare is ~30x faster than against the enum
REST_SPEED = 0.01  # m/s and rad/s: every free dof slower than this counts as at rest
SETTLE_MAX_S = 3.0  # seconds of simulated time at most per settle
PLACE_ROUNDS = 3  # re-placement rounds for objects that did not come to rest on a receptacle


def camera_axes(pose: AgentPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, right, up) unit vectors of the agent camera in the room frame."""
    yaw, pitch = math.radians(pose.yaw_deg), math.radians(pose.horizon_deg)
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    up = np.cross(right, fwd)
    return fwd, right, up


def optical_pose(pose: AgentPose, eye_height: float) -> np.ndarray:
    """(4, 4) float64 T_room_camera of the camera's optical frame (REP 103: x right, y down, z forward).

    Rotation columns: right, down (= -up), forward from `camera_axes`; translation: the eye (x, y, and
    `eye_height`, the standing eye's height, CROUCH_DROP_M lower when the pose crouches).
    p_room = T[:3, :3] @ p_cam + T[:3, 3]; a p_cam = (x, y, z) projects to u = cx + fx * x / z,
    v = cy + fy * y / z, exactly as `RoomWorld.project`.
    """
    fwd, right, up = camera_axes(pose)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2] = right, -up, fwd
    t[:3, 3] = (pose.x, pose.y, eye_height_m(pose.crouching, float(eye_height)))
    return t


class RoomWorld:
    """A room compiled into MuJoCo and settled: object poses, physics, and the agent's camera.

    The constructor settles the objects (dropped DROP_GAP above their spot), then checks each one: an object
    below the floor, outside the walls, not at rest or not resting on a receptacle is re-placed on a random
    free spot (rng seeded by the room seed and the round, so deterministic) and everything is settled again,
    up to PLACE_ROUNDS rounds; objects that still fail are removed (parked, absent from object_ids).
    """

    def __init__(
        self,
        spec: RoomSpec,
        image_size: int = 224,
        fov_deg: float = 90.0,
        eye_height: float = 1.5,
        settle: bool = True,
    ) -> None:
        if not isinstance(image_size, int) or not 16 <= image_size <= 2048:
            raise ValueError(f"image_size must be an int in [16, 2048], got {image_size!r}")
        if not 10.0 <= float(fov_deg) <= 170.0:
            raise ValueError(f"fov_deg must be in [10, 170], got {fov_deg!r}")
        if not 0.1 + CROUCH_DROP_M <= float(eye_height) < spec.wall_height:
            raise ValueError(
                f"eye_height (standing) must be in [{0.1 + CROUCH_DROP_M:g}, wall height "
                f"{spec.wall_height}), got {eye_height!r}"
            )
        self.spec = spec
        self.image_size = image_size
        self.fov_deg = float(fov_deg)
        self.eye_height = float(eye_height)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(spec, image_size, fov_deg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        n_rec = len(spec.receptacles)
        self._n_rec = n_rec
        self._body_of: dict[int, int] = {}
        for k in range(n_rec):
            self._body_of[k] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"rec{k}")
        for k in range(len(spec.objects)):
            self._body_of[n_rec + k] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{k}")
        body_to_inst = np.full(m.nbody, -1, np.int64)
        for inst, b in self._body_of.items():
            body_to_inst[b] = inst
        # geom id -> instance id; one extra slot at the end so that a background id of -1 maps to -1.
        self.geom_to_instance = np.append(body_to_inst[m.geom_bodyid], -1).astype(np.int32)
        self._qadr = {
            inst: int(m.jnt_qposadr[m.body_jntadr[b]]) for inst, b in self._body_of.items() if inst >= n_rec
        }
        self._dadr = {
            inst: int(m.jnt_dofadr[m.body_jntadr[b]]) for inst, b in self._body_of.items() if inst >= n_rec
        }
        self._local_box = {inst: self._body_aabb(b) for inst, b in self._body_of.items()}
        self._parked: set[int] = set()
        self._removed: set[int] = set()
        self._renderer: mujoco.Renderer | None = None
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = 0
        mujoco.mj_forward(m, self.data)
        if settle:
            self._settle_and_check()

    # ------------------------------------------------------------------------------------------ identity

    @property
    def object_ids(self) -> list[int]:
        """Ids of the pickupable objects present in the room (removed ones excluded), ascending."""
        return [i for i in range(self._n_rec, self._n_rec + len(self.spec.objects)) if i not in self._removed]

    @property
    def receptacle_ids(self) -> list[int]:
        """Ids of the receptacles, ascending (0 .. R-1)."""
        return list(range(self._n_rec))

    def is_pickupable(self, instance_id: int) -> bool:
        """True for object ids, False for receptacles; ValueError for an unknown id."""
        self._check_id(instance_id)
        return instance_id >= self._n_rec

    def family(self, instance_id: int) -> str:
        """Object family, or the receptacle kind."""
        self._check_id(instance_id)
        if instance_id < self._n_rec:
            return self.spec.receptacles[instance_id].kind
        return self.spec.objects[instance_id - self._n_rec].family

    def _check_id(self, instance_id: int) -> None:
        if int(instance_id) not in self._body_of:
            raise ValueError(f"unknown instance id {instance_id!r}; ids are 0..{len(self._body_of) - 1}")

    # ------------------------------------------------------------------------------------------- poses

    def _body_aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Body-frame (min, max) corners of the box around all of the body's geoms."""
        m = self.model
        pts = []
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        for g in np.nonzero(m.geom_bodyid == body)[0]:
            centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            rot = np.empty(9)
            mujoco.mju_quat2Mat(rot, m.geom_quat[g])
            local = centre + signs * half
            pts.append(local @ rot.reshape(3, 3).T + m.geom_pos[g])
        allp = np.concatenate(pts)
        return allp.min(axis=0), allp.max(axis=0)

    def object_pose(self, instance_id: int) -> ObjectPose:
        """Pose of an object or receptacle: body origin, quaternion (w, x, y, z) and 8 OBB corners."""
        self._check_id(instance_id)
        b = self._body_of[int(instance_id)]
        pos = self.data.xpos[b].copy()
        rot = self.data.xmat[b].reshape(3, 3)
        lo, hi = self._local_box[int(instance_id)]
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        return ObjectPose(pos, self.data.xquat[b].copy(), corners @ rot.T + pos)

    def object_poses(self) -> dict[int, ObjectPose]:
        """Poses of all present pickupable objects, keyed by id."""
        return {i: self.object_pose(i) for i in self.object_ids}

    def set_object_pose(
        self,
        instance_id: int,
        position: np.ndarray | tuple[float, float, float],
        quaternion: np.ndarray | tuple[float, float, float, float],
    ) -> None:
        """Teleport a pickupable object (velocity zeroed, unparked); no physics step is taken."""
        if not self.is_pickupable(instance_id):
            raise ValueError(f"instance {instance_id} is a receptacle; only objects can be moved")
        q = np.asarray(quaternion, float)
        if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"quaternion must be 4 finite numbers (w, x, y, z), got {quaternion!r}")
        p = np.asarray(position, float)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"position must be 3 finite numbers, got {position!r}")
        a = self._qadr[int(instance_id)]
        self.data.qpos[a : a + 3] = p
        self.data.qpos[a + 3 : a + 7] = q / np.linalg.norm(q)
        dof = self._dadr[int(instance_id)]
        self.data.qvel[dof : dof + 6] = 0.0
        self._set_parked(int(instance_id), False)
        mujoco.mj_forward(self.model, self.data)

    def set_object_poses(self, poses: dict[int, ObjectPose]) -> None:
        """Teleport several objects at once (one forward pass)."""
        for inst, pose in poses.items():
            a = self._qadr[int(inst)]
            self.data.qpos[a : a + 3] = pose.position
            self.data.qpos[a + 3 : a + 7] = pose.quaternion
            self.data.qvel[self._dadr[int(inst)] : self._dadr[int(inst)] + 6] = 0.0
            self._set_parked(int(inst), False)
        mujoco.mj_forward(self.model, self.data)

    def arrange_objects(self, poses: dict[int, ObjectPose]) -> None:
        """Put the room in one arrangement (an episode phase): these objects at these poses, every other
        object parked."""
        self.set_object_poses(poses)
        for inst in self.object_ids:
            if inst not in poses:
                self.park(inst)

    def park(self, instance_id: int) -> None:
        """Take an object out of the scene (held or removed): far outside the walls, floating, no contacts."""
        if not self.is_pickupable(instance_id):
            raise ValueError(f"instance {instance_id} is a receptacle and cannot be parked")
        self._pin(int(instance_id))
        self._set_parked(int(instance_id), True)
        mujoco.mj_forward(self.model, self.data)

    def _pin(self, inst: int) -> None:
        """Put a parked object at its park pose, at rest (one spot per object, 3 m apart)."""
        a, dof = self._qadr[inst], self._dadr[inst]
        self.data.qpos[a : a + 3] = (-100.0 - 3.0 * (inst - self._n_rec), -100.0, 5.0)
        self.data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        self.data.qvel[dof : dof + 6] = 0.0

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, frozenset[int]]:
        """The physical state (qpos, qvel, parked objects), for `restore`."""
        return self.data.qpos.copy(), self.data.qvel.copy(), frozenset(self._parked)

    def restore(self, state: tuple[np.ndarray, np.ndarray, frozenset[int]]) -> None:
        """Go back to a `snapshot`."""
        qpos, qvel, parked = state
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        for inst in list(self._parked | parked):
            self._set_parked(inst, inst in parked)
        mujoco.mj_forward(self.model, self.data)

    def is_parked(self, instance_id: int) -> bool:
        """True while an object is out of the scene."""
        return int(instance_id) in self._parked

    def _set_parked(self, inst: int, parked: bool) -> None:
        (self._parked.add if parked else self._parked.discard)(inst)

    # ----------------------------------------------------------------------------------------- physics

    def settle(self, max_time: float = SETTLE_MAX_S) -> bool:
        """Step physics until every free object is at rest (at most max_time simulated s); True if at rest."""
        m, d = self.model, self.data
        free = [a for inst, a in self._dadr.items() if inst not in self._parked]
        if not free:
            return True
        dofs = np.concatenate([np.arange(a, a + 6) for a in free])
        parked = sorted(self._parked)
        steps = int(max_time / m.opt.timestep)
        for k in range(1, steps + 1):
            mujoco.mj_step(m, d)
            for inst in parked:
                self._pin(inst)
            if k % 25 == 0 and k * m.opt.timestep >= 0.2 and np.abs(d.qvel[dofs]).max() < REST_SPEED:
                d.qvel[dofs] = 0.0
                mujoco.mj_forward(m, d)
                return True
        mujoco.mj_forward(m, d)
        return False

    def supporting_receptacle(self, instance_id: int) -> int | None:
        """The receptacle an object rests on (directly or through objects under it), or None.

        From contacts first: a receptacle geom in contact with the object through a mostly vertical normal.
        If there is no such contact (e.g. before physics ran), from geometry: the surface whose rect holds the
        object's centre and whose height is within 3 cm of the object's lowest point.
        """
        if not self.is_pickupable(instance_id) or int(instance_id) in self._parked:
            return None
        seen: set[int] = set()
        frontier = [int(instance_id)]
        while frontier:
            inst = frontier.pop()
            seen.add(inst)
            below = self._touching(inst)
            recs = sorted(o for o in below if 0 <= o < self._n_rec)
            if recs:
                return recs[0]
            frontier += [o for o in sorted(below) if o >= self._n_rec and o not in seen]
        return self._support_by_geometry(int(instance_id))

    def _touching(self, inst: int) -> set[int]:
        """Instances in contact with `inst` from below (the contact point is under the object's centre)."""
        d = self.data
        out: set[int] = set()
        if d.ncon == 0:
            return out
        g1 = d.contact.geom1[: d.ncon]
        g2 = d.contact.geom2[: d.ncon]
        i1, i2 = self.geom_to_instance[g1], self.geom_to_instance[g2]
        normal_z = np.abs(d.contact.frame[: d.ncon, 2])
        centre_z = self.object_pose(inst).box_corners[:, 2].mean()
        for k in np.nonzero(((i1 == inst) | (i2 == inst)) & (normal_z > 0.5))[0]:
            other = int(i2[k] if i1[k] == inst else i1[k])
            if other >= 0 and d.contact.pos[k, 2] < centre_z:
                out.add(other)
        return out

    def _support_by_geometry(self, inst: int) -> int | None:
        corners = self.object_pose(inst).box_corners
        cx, cy = corners[:, 0].mean(), corners[:, 1].mean()
        bottom = corners[:, 2].min()
        for k, r in enumerate(self.spec.receptacles):
            for s in r.surfaces:
                x0, y0, x1, y1 = s.rect
                if x0 <= cx <= x1 and y0 <= cy <= y1 and -0.02 <= bottom - s.z <= 0.03:
                    return k
        return None

    def object_ok(self, inst: int) -> bool:
        """Resting on a receptacle, above the floor and inside the walls."""
        corners = self.object_pose(inst).box_corners
        if corners[:, 2].min() < -0.01:
            return False
        cx, cy = corners[:, 0].mean(), corners[:, 1].mean()
        if not (0.0 < cx < self.spec.width and 0.0 < cy < self.spec.depth):
            return False
        return self.supporting_receptacle(inst) is not None

    def occupied_circles(self, exclude: int | None = None) -> list[tuple[float, float, float, float]]:
        """(x, y, radius, base z) of every present, unparked object except `exclude`."""
        out = []
        for inst in self.object_ids:
            if inst == exclude or inst in self._parked:
                continue
            corners = self.object_pose(inst).box_corners
            o = self.spec.objects[inst - self._n_rec]
            out.append(
                (
                    float(corners[:, 0].mean()),
                    float(corners[:, 1].mean()),
                    o.radius,
                    float(corners[:, 2].min()),
                )
            )
        return out

    def free_spot(
        self,
        inst: int,
        rng: np.random.Generator,
        surfaces: list[tuple[int, int]] | None = None,
        avoid: tuple[float, float, float] | None = None,
    ) -> tuple[int, np.ndarray] | None:
        """A random free spot for object `inst` on one of `surfaces` ((receptacle, surface) pairs; all by
        default): (receptacle id, base position DROP_GAP above the surface), or None."""
        o = self.spec.objects[inst - self._n_rec]
        if surfaces is None:
            surfaces = [
                (ri, si) for ri, r in enumerate(self.spec.receptacles) for si in range(len(r.surfaces))
            ]
        order = [surfaces[k] for k in rng.permutation(len(surfaces))]
        circles = self.occupied_circles(exclude=inst)
        for ri, si in order:
            s = self.spec.receptacles[ri].surfaces[si]
            here = [(x, y, r) for x, y, r, z in circles if s.z - 0.05 <= z <= s.z + 0.3]
            spot = sample_spot(s, o.radius, o.height, here, rng, avoid=avoid)
            if spot is not None:
                return ri, np.array([spot[0], spot[1], s.z + DROP_GAP])
        return None

    def _settle_and_check(self) -> None:
        at_rest = self.settle()
        for rnd in range(PLACE_ROUNDS):
            bad = [i for i in self.object_ids if not self.object_ok(i)]
            if at_rest and not bad:
                return
            if not bad:  # still moving but all supported: give physics one more settle
                at_rest = self.settle()
                continue
            rng = np.random.default_rng([self.spec.seed, 7919, rnd])
            for inst in bad:
                self.park(inst)
            for inst in bad:
                spot = self.free_spot(inst, rng)
                if spot is not None:
                    self.set_object_pose(inst, spot[1], yaw_quat(float(rng.uniform(0, 360))))
            at_rest = self.settle()
        for inst in self.object_ids:
            if not self.object_ok(inst):
                self.park(inst)
                self._removed.add(inst)
        self.settle()

    # ------------------------------------------------------------------------------------------ camera

    def eye(self, pose: AgentPose) -> np.ndarray:
        """Camera position for an agent pose (lower when it crouches)."""
        return np.array([pose.x, pose.y, eye_height_m(pose.crouching, self.eye_height)])

    def project(self, pose: AgentPose, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (n, 2) (x right, y down) of world points and whether each is in front."""
        fwd, right, up = camera_axes(pose)
        rel = np.atleast_2d(points) - self.eye(pose)
        zc = rel @ fwd
        f = (self.image_size / 2) / math.tan(math.radians(self.fov_deg) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.image_size / 2 + f * (rel @ right) / zc
            v = self.image_size / 2 - f * (rel @ up) / zc
        return np.stack([u, v], axis=1), zc > 1e-6

    def pixel_ray(self, pose: AgentPose, px: float, py: float) -> np.ndarray:
        """Unit direction in the room frame of the ray through pixel coordinates (px, py)."""
        fwd, right, up = camera_axes(pose)
        f = (self.image_size / 2) / math.tan(math.radians(self.fov_deg) / 2)
        d = fwd * f + right * (px - self.image_size / 2) - up * (py - self.image_size / 2)
        return d / np.linalg.norm(d)

    def _place_camera(self, pose: AgentPose) -> None:
        fwd, right, up = camera_axes(pose)
        # MuJoCo cameras look along their -z axis with +y up: columns of the frame are (right, up, -forward).
        mat = np.stack([right, up, -fwd], axis=1)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, mat.ravel())
        eye = self.eye(pose)
        self.model.cam_pos[0] = eye
        self.model.cam_quat[0] = quat
        self.data.cam_xpos[0] = eye
        self.data.cam_xmat[0] = mat.ravel()

    @property
    def renderer(self) -> mujoco.Renderer:
        """The one Renderer of this world, created on first use (its GL context costs ~0.3-0.8 s)."""
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.image_size, self.image_size)
        return self._renderer

    def render(self, pose: AgentPose) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and instance mask (H, W) int32 (-1 for floor, walls, ceiling) from `pose`."""
        rgb, mask, _ = self._render(pose, depth=False)
        return rgb, mask

    def render_rgbd(self, pose: AgentPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`render` plus planar depth (H, W) float32 metres aligned with the RGB (0.0 where nothing is hit).

        One extra depth pass of the same scene (~3-8 ms at 224 x 224 on llvmpipe)."""
        rgb, mask, depth = self._render(pose, depth=True)
        assert depth is not None
        return rgb, mask, depth

    def camera_pose(self, pose: AgentPose) -> np.ndarray:
        """(4, 4) T_room_camera of the optical frame for an agent pose (see `optical_pose`)."""
        return optical_pose(pose, self.eye_height)

    def _render(self, pose: AgentPose, depth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        r = self.renderer
        self._place_camera(pose)
        r.update_scene(self.data, camera=self._camera)
        rgb = r.render()
        r.enable_segmentation_rendering()
        try:
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        ids = np.where(seg[..., 1] == _GEOM_TYPE, seg[..., 0], -1)
        z = None
        if depth:
            r.enable_depth_rendering()
            try:
                z = np.asarray(r.render(), dtype=np.float32)
            finally:
                r.disable_depth_rendering()
            # The far clip plane (zfar x extent) means "nothing there"; keep 0.0 for it, as a sensor would.
            far = float(self.model.vis.map.zfar * self.model.stat.extent)
            z = np.where(np.isfinite(z) & (z < 0.999 * far), z, np.float32(0.0)).astype(np.float32)
        return rgb, self.geom_to_instance[ids], z

    def close(self) -> None:
        """Free the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


__all__ = ["RoomWorld", "camera_axes", "optical_pose"]
