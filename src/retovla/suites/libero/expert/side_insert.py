"""`In` a region under its fixture's roof (the microwave's inside): the object carried in from the side by its
handle, the hand horizontal (`Opening`, `StageSkill`, `SideInsertSkill`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .goals import Goal, UnsupportedTaskError
from .hinge import HAND_HALF_THICKNESS, PALM_HALF_LENGTH
from .pick_place import PickPlaceExpert
from .waypoints import GRIPPER_CLOSED, GRIPPER_OPEN, HAND_OPEN, UP, Waypoint

PALM_FRONT, PALM_BACK = 0.025, 0.126  # m behind the pads (the end effector) along the hand's approach: its box
CLEAR = 0.01  # m: the clearance kept between the carried object and the fixture's walls
STAGE_GAP = 0.02  # m: the staged object's far side this far short of the fixture (at 6 cm the wrist met the other mug)


def _owned(model, geom: int, root: int, fixed: bool = False) -> bool:
    """Whether `geom` belongs to the body `root` or one under it (`fixed`: and to no part moved by a joint)."""
    body = model.geom_bodyid[geom]
    while body not in (0, root):
        if fixed and model.body_jntnum[body] > 0:
            return False
        body = model.body_parentid[body]
    return body == root


def _box(model, data, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """(world centre (3,), world-axis half extents (3,)) of a geom's bounding box."""
    rotation = data.geom_xmat[geom].reshape(3, 3)
    return data.geom_xpos[geom] + rotation @ model.geom_aabb[geom][:3], np.abs(rotation) @ model.geom_aabb[geom][3:]


def overlap(boxes: list[tuple[np.ndarray, np.ndarray]], low: np.ndarray, high: np.ndarray) -> bool:
    """Whether any (centre, half) box meets the world-axis box `low`..`high`."""
    return any(np.all(c - h < high) and np.all(c + h > low) for c, h in boxes)


@dataclass
class Opening:
    """A fixture region with a roof, and the fixture's one open side (world frame, m).

    `inward` (3,): the horizontal unit vector into the fixture through its open side; `side` = up x inward;
    `floor` and `roof`: the heights of the inside's floor and ceiling over the region's centre; `walls`: the
    inside's extent along `side` (low, high) and `back` along `inward`, as coordinates along those axes;
    `region_front`: the region's face on the open side along `inward`; `boxes`: the fixture's collision boxes but
    its door's (centre, half extents).
    """

    inward: np.ndarray
    side: np.ndarray
    floor: float
    roof: float
    walls: tuple[float, float]
    back: float
    region_front: float
    boxes: list[tuple[np.ndarray, np.ndarray]]

    @classmethod
    def of(cls, env, region: str) -> Opening:
        """Measured by rays cast from the region's centre against the fixture's geoms."""
        import mujoco  # MuJoCo: loaded with the simulator the expert drives

        site = env.object_sites_dict[region]
        model, data = env.sim.model._model, env.sim.data._data
        root = env.obj_body_id[site.parent_name]
        centre = np.array(env.sim.data.get_site_xpos(site.name))
        sid = env.sim.model.site_name2id(site.name)
        half = np.abs(data.site_xmat[sid].reshape(3, 3)) @ model.site_size[sid]
        geom = np.zeros(1, dtype=np.int32)

        def reach(direction: np.ndarray) -> float | None:
            """Distance from the centre to the fixture along `direction`; None where the ray leaves it."""
            dist = mujoco.mj_ray(model, data, centre, direction, None, 1, -1, geom)
            if dist < 0 or dist > 0.5 or geom[0] < 0 or not _owned(model, int(geom[0]), root, fixed=True):
                return None
            return float(dist)

        axes = [np.array(a, dtype=float) for a in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))]
        dists = [reach(a) for a in axes]
        up, down = reach(UP), reach(-UP)
        if dists.count(None) != 1 or up is None or down is None:
            raise UnsupportedTaskError(f"{region}: not an inside with a roof and one open side")
        inward = -axes[dists.index(None)]
        side = np.cross(UP, inward)

        def along(direction: np.ndarray) -> float:
            return next(d for a, d in zip(axes, dists, strict=True) if a @ direction > 0.5)

        c_in, c_side = float(inward @ centre), float(side @ centre)
        fixed = [g for g in range(model.ngeom) if model.geom_contype[g] + model.geom_conaffinity[g]]
        return cls(
            inward=inward,
            side=side,
            floor=float(centre[2] - down),
            roof=float(centre[2] + up),
            walls=(c_side - along(-side), c_side + along(side)),
            back=c_in + along(inward),
            region_front=c_in - float(np.abs(inward) @ half),
            boxes=[_box(model, data, g) for g in fixed if _owned(model, g, root, fixed=True)],
        )


def palm_box(pads: np.ndarray, approach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) world corners of the box of a horizontal hand whose pads are at `pads`, pointing along the world
    axis `approach`, its fingers closing across it in the horizontal plane."""
    across = np.abs(np.cross(UP, approach))
    behind = [pads - approach * PALM_FRONT, pads - approach * PALM_BACK]
    low, high = np.minimum(*behind), np.maximum(*behind)
    reach = across * PALM_HALF_LENGTH + UP * HAND_HALF_THICKNESS
    return low - reach, high + reach


@dataclass
class Insertion:
    """Where the held part (a handle, facing out of the opening) goes, as coordinates along `opening.side`
    (`lateral`) and `opening.inward` (`depth`, the pads' centre), and the object's extents about that part."""

    opening: Opening
    lateral: float
    depth: float
    handle: np.ndarray  # (3,) the pads' point on the handle now (world)
    extents: tuple[float, float, float, float]  # the object about `handle`: side low, side high, inward far, height
    z_carry: float  # the pads' height while the object is carried in, its bottom 1.2 cm over the inside's floor

    @classmethod
    def of(cls, skill: PickPlaceExpert, region: str, away: np.ndarray | None = None) -> Insertion:
        """For `skill.goal.obj` in its pose now; `away`: a point (the door's hinge) the hand keeps far from.

        The handle: the object's collision boxes reaching within 1 cm of its outermost point (along -inward); the
        pads go on the outermost of them, 6 mm in from its outer face, at the middle height of them all. Depth: the
        object's outer face at the region's face (its origin, which LIBERO's `In` tests, well inside; the palm's
        front 5 mm short of the fixture). Lateral: of the places where the object is `CLEAR` inside
        the walls and the hand's box at the end meets no box of the fixture (by 3 mm), the one farthest from `away`
        (else the middle one): the microwave's door, open, leans towards the opening from its hinge.
        """
        opening = Opening.of(skill.env, region)
        inward, side = opening.inward, opening.side
        boxes = skill._boxes(skill.goal.obj)
        outer = [float(inward @ c - np.abs(inward) @ h) for c, h in boxes]
        near = min(outer)
        parts = [box for box, o in zip(boxes, outer, strict=True) if o < near + 0.01]
        bar = min(parts, key=lambda box: float(inward @ box[0]))
        if 2 * float(np.abs(side) @ bar[1]) > HAND_OPEN - 0.02:
            raise UnsupportedTaskError(f"{skill.goal.obj}: no part facing out of {region} thin enough to hold")
        z = (min(float(c[2] - h[2]) for c, h in parts) + max(float(c[2] + h[2]) for c, h in parts)) / 2
        handle = np.array(bar[0], dtype=float)
        handle += inward * (near + 0.006 - float(inward @ handle))
        handle[2] = z
        corners = [c + h * (2 * np.array(s) - 1) for c, h in boxes for s in np.ndindex(2, 2, 2)]
        rel = np.array([[side @ (p - handle), inward @ (p - handle)] for p in corners])
        bottom = min(float(p[2]) for p in corners)
        height = max(float(p[2]) for p in corners) - bottom
        extents = (float(rel[:, 0].min()), float(rel[:, 0].max()), float(rel[:, 1].max()), height)
        depth = opening.region_front + (float(inward @ handle) - near)
        if depth + extents[2] > opening.back - CLEAR:
            raise UnsupportedTaskError(f"{skill.goal.obj} is too deep for {region}")
        if opening.floor + 0.012 + height > opening.roof - 0.005:
            raise UnsupportedTaskError(f"{skill.goal.obj} is too tall for {region}")
        low, high = opening.walls[0] - extents[0] + CLEAR, opening.walls[1] - extents[1] - CLEAR
        z_carry = opening.floor + 0.012 + (z - bottom)
        free = []
        for lateral in np.linspace(low, high, 61):
            box = palm_box(inward * depth + side * lateral + UP * z_carry, inward)
            if not overlap(opening.boxes, box[0] - 0.003, box[1] + 0.003):
                free.append(float(lateral))
        if not free:
            raise UnsupportedTaskError(f"the hand can not carry {skill.goal.obj} into {region} clear of its fixture")
        lateral = float(np.median(free)) if away is None else max(free, key=lambda x: abs(x - float(side @ away)))
        return cls(opening, lateral, depth, handle, extents, z_carry)

    def stage_depth(self) -> float:
        """The handle's depth (along `inward`) where the object is staged: its far side `STAGE_GAP` short of the
        fixture's front-most box."""
        inward = self.opening.inward
        front = min(float(inward @ c - np.abs(inward) @ h) for c, h in self.opening.boxes)
        return front - STAGE_GAP - self.extents[2]

    def swept(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the box the hand sweeps from above the staged handle to the end of the insertion."""
        at = [
            self.point(self.lateral, d, z)
            for d in (self.stage_depth(), self.depth)
            for z in (self.z_carry, self.z_carry + 0.12)
        ]
        boxes = [palm_box(p, self.opening.inward) for p in at]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def point(self, lateral: float, depth: float, z: float) -> np.ndarray:
        return self.opening.inward * depth + self.opening.side * lateral + UP * z


class StageSkill(PickPlaceExpert):
    """Put `goal.obj` on the table in front of the opening of `goal.target` (a region under a roof), its handle
    facing the hand that will carry it in: where `SideInsertSkill`'s horizontal hand, behind the handle, meets no
    other object (LIBERO-10/9: the porcelain mug stands 10 cm behind the yellow and white one's handle, and the hand
    reaches 12.6 cm behind its pads). Held across its wall from above, the fingers along `opening.side` (so the hand
    is thin towards the fixture), and carried there level (`Insertion.stage_depth`). `away`: as for `Insertion`."""

    def __init__(self, env, goal: Goal, away: np.ndarray | None = None, door_boxes=lambda: []) -> None:
        super().__init__(env, goal)
        self.away, self.door_boxes = away, door_boxes  # door_boxes: () -> the door's (centre, half) boxes now

    def insertion(self) -> Insertion:
        return Insertion.of(self, self.goal.target, self.away)

    def _make_plan(self) -> list[Waypoint]:
        plan = self.insertion()
        side = plan.opening.side
        handle_to = plan.point(plan.lateral, plan.stage_depth(), 0.0)
        obj = self.position(self.goal.obj)
        _, top, _ = self._geom_extent(self.goal.obj)
        walls = self._wall_grasps(top - 0.03) or [(np.array([obj[0], obj[1], top - 0.03]), 0.0, 0.0)]
        angle_of = float(np.arctan2(side[1], side[0]))
        # across the wall on the side farthest from `away`: on the other, the palm (10.4 cm out along the fingers)
        # came down on the open door's free edge beside the mug (seed 0) and pushed the door half shut
        far = (lambda w: -float(np.linalg.norm(w[0][:2] - self.away[:2]))) if self.away is not None else (lambda w: 0.0)
        grasp, angle, _ = min(
            walls, key=lambda w: (round(abs(np.sin(w[1] - angle_of)), 1), far(w), self._blocked(w[0], w[1], own=True))
        )
        move = handle_to[:2] - plan.handle[:2]  # the object moves as the handle does: its yaw is kept
        place = np.array([grasp[0] + move[0], grasp[1] + move[1], grasp[2] + 0.005])
        self.held_offset = obj - grasp
        carry_z = grasp[2] + 0.06

        def wp(position, gripper, **kw) -> Waypoint:
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        above = grasp + UP * self.approach_height
        # the pads 3 cm over the fixture's door all the way (seed 0: on the way above the mug they came down on the
        # open door's top edge, 3.5 cm lower than the mug's top + 10 cm, and swung the door half shut)
        over = max([float(c[2] + h[2]) + 0.03 for c, h in self.door_boxes()], default=-np.inf)
        high = [wp([*above[:2], over], GRIPPER_OPEN, tolerance=0.015, max_steps=80)] if over > above[2] else []
        return [
            *self._pass_over(above, wp),
            *high,
            wp(above, GRIPPER_OPEN, tolerance=0.015, max_steps=80),
            wp(grasp, GRIPPER_OPEN, tolerance=0.008, max_steps=40),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=12),
            wp([*grasp[:2], carry_z], GRIPPER_CLOSED, tolerance=0.01, max_steps=30, speed=0.5),
            wp([*place[:2], carry_z], GRIPPER_CLOSED, tolerance=0.01, max_steps=60),
            wp(place, GRIPPER_CLOSED, tolerance=0.006, max_steps=30),
            wp(place, GRIPPER_OPEN, tolerance=1.0, hold_steps=6),
            wp(place, GRIPPER_OPEN, tolerance=0.02, max_steps=30, offset=UP * 0.08),
        ]


class SideInsertSkill(PickPlaceExpert):
    """`In` a region under its fixture's roof, through the fixture's open side (`Opening`): the hand, horizontal
    and pointing in, the fingers closing across (so that the hand is 6.9 cm tall), comes down behind the object's
    handle (`Insertion`), in onto it, closes, lifts the object over the inside's floor, carries it in level until
    its outer face is inside the region (the hand itself stays outside: it is 20.8 cm wide, the opening of the
    microwave 20.7), lowers it onto the floor, lets go and backs out."""

    def __init__(self, env, goal: Goal, away: np.ndarray | None = None) -> None:
        super().__init__(env, goal)
        self.away = away

    def _make_plan(self) -> list[Waypoint]:
        plan = Insertion.of(self, self.goal.target, self.away)
        inward, side = plan.opening.inward, plan.opening.side
        angle = float(np.arctan2(side[1], side[0]))
        handle = plan.handle
        bottom = self._geom_extent(self.goal.obj)[2]
        lift = plan.opening.floor + 0.012 - bottom
        lateral, depth = plan.lateral, plan.depth
        carry = plan.point(lateral, float(inward @ handle), handle[2] + lift)  # at the staged depth, lifted
        inside = plan.point(lateral, depth, handle[2] + lift)
        release = inside - UP * (lift - (plan.opening.floor + 0.004 - bottom))

        def wp(position, gripper, **kw) -> Waypoint:
            position = np.asarray(position, dtype=float)
            return Waypoint(position, gripper, finger_angle=angle, approach=inward, level_fingers=True, **kw)

        behind = handle - inward * 0.005  # the pads straddle the handle from above: the hand comes straight down
        return [
            wp(behind + UP * 0.12, GRIPPER_OPEN, tolerance=0.015, max_steps=100),  # above, turned horizontal
            wp(behind, GRIPPER_OPEN, tolerance=0.006, max_steps=60),
            wp(handle, GRIPPER_OPEN, tolerance=0.004, max_steps=20),
            wp(handle, GRIPPER_CLOSED, tolerance=1.0, hold_steps=12),
            wp(handle + UP * lift, GRIPPER_CLOSED, tolerance=0.006, max_steps=30, speed=0.5),
            wp(carry, GRIPPER_CLOSED, tolerance=0.006, max_steps=40),
            wp(inside, GRIPPER_CLOSED, tolerance=0.004, max_steps=80, speed=0.5),
            wp(release, GRIPPER_CLOSED, tolerance=0.004, max_steps=30),
            wp(release, GRIPPER_OPEN, tolerance=1.0, hold_steps=8),
            wp(release, GRIPPER_OPEN, tolerance=0.01, max_steps=40, offset=-inward * 0.08),
            wp(release, GRIPPER_OPEN, tolerance=0.02, max_steps=30, offset=UP * 0.08),
        ]
