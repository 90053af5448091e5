"""`PickPlaceExpert`: `On a b` / `In a b`, a grasp scored over the hand's footprint and a carry; see the
package docstring, "Grasps"."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from .goals import Goal, UnsupportedTaskError, parse_goal
from .waypoints import (
    ARM_REACH,
    DRAWER_LIFT,
    DRAWER_MARGIN,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_OPEN,
    STALL_STEPS,
    UP,
    Skill,
    Waypoint,
)

if TYPE_CHECKING:
    from .drawer import DrawerSkill


def _footprint_depth(point: np.ndarray, finger_angle: float, centre: np.ndarray, half: np.ndarray) -> float:
    """How deep (m, 0 when apart) the hand's footprint at a grasp (0.1 m either side of `point` along the fingers,
    0.03 m across) and a box (world centre (3,), world-axis half extents (3,)) overlap in the xy plane: separating
    axes (the world x and y, the box's, and the hand's two), the smallest overlap over them."""
    along = np.array([np.cos(finger_angle), np.sin(finger_angle)])
    across = np.array([-along[1], along[0]])
    axes = (np.array([1.0, 0.0]), np.array([0.0, 1.0]), along, across)
    gap = centre[:2] - point[:2]
    reach = [0.1 * abs(along @ a) + 0.03 * abs(across @ a) + np.abs(a) @ half[:2] for a in axes]
    return max(0.0, min(float(r - abs(gap @ a)) for r, a in zip(reach, axes, strict=True)))


class PickPlaceExpert(Skill):
    """Pick `goal.obj` and put it on / in `goal.target` (by default the task's single On / In goal)."""

    approach_height = 0.10
    lift_height = 0.18
    place_clearance = 0.02  # gap between the held object's bottom and the target's top at release
    max_regrasps = 2

    def __init__(self, env, goal: Goal | None = None, slot: int = 0, share: int = 1) -> None:
        super().__init__(env)
        self.goal = goal or parse_goal(env.parsed_problem["goal_state"])
        self.slot, self.share = slot, share  # this object's place among `share` going on one region
        if self.goal.obj not in env.objects_dict:
            raise UnsupportedTaskError(f"{self.goal.obj} is a fixture, not a movable object")
        self.regrasps = 0
        self.spot = np.zeros(2)  # where in the target region the object goes, from the region's centre
        self.held_offset = np.zeros(3)  # the object's position minus the grasp point, at the grasp
        # a drawer opened over the object (`_drawer_for`): grasps whose hand would meet it come last
        self.keep_off: DrawerSkill | None = None

    def _boxes(self, name: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(world centre (3,), world-axis half extents (3,)) of each collision geom of a body.

        Each geom's bounding box (`geom_aabb`, in the geom's frame) is turned into world extents with
        the geom's rotation, so a box lying flat and a standing bottle both get their true height.
        """
        model, data = self.env.sim.model._model, self.env.sim.data._data
        boxes = []
        for g in range(model.ngeom):
            if not self._owned_by(g, name) or model.geom_contype[g] == 0:
                continue
            rotation = data.geom_xmat[g].reshape(3, 3)
            centre = data.geom_xpos[g] + rotation @ model.geom_aabb[g][:3]
            boxes.append((centre, np.abs(rotation) @ model.geom_aabb[g][3:]))
        return boxes

    def _geom_extent(self, name: str) -> tuple[float, float, float]:
        """(largest horizontal distance of a collision geom's centre from the body, top z, bottom z), world frame."""
        boxes, origin = self._boxes(name), self.position(name)
        if not boxes:
            return 0.0, float(origin[2]), float(origin[2])
        radius = max(float(np.linalg.norm(c[:2] - origin[:2])) for c, _ in boxes)  # a bowl: its rim
        return radius, max(float(c[2] + h[2]) for c, h in boxes), min(float(c[2] - h[2]) for c, h in boxes)

    def _spans(self, name: str) -> tuple[float, float]:
        """World x and y spans (m) of a body's collision geoms' bounding boxes."""
        boxes = self._boxes(name)
        low = np.min([c[:2] - h[:2] for c, h in boxes], axis=0)
        high = np.max([c[:2] + h[:2] for c, h in boxes], axis=0)
        return float(high[0] - low[0]), float(high[1] - low[1])

    def _top_along(self, start: np.ndarray, end: np.ndarray, reach: float = 0.1) -> float:
        """Highest top (z) of the other objects whose collision boxes come within `reach` (the hand's half
        length along its fingers) of the segment `start` -> `end` in the xy plane; -inf when none does."""
        a, b = start[:2], end[:2]
        length = max(float(np.linalg.norm(b - a)), 1e-9)
        top = -np.inf
        for name in self.env.objects_dict:
            if name == self.goal.obj:
                continue
            for centre, half in self._boxes(name):
                t = np.clip((centre[:2] - a) @ (b - a) / length**2, 0.0, 1.0)
                gap = np.linalg.norm(centre[:2] - (a + t * (b - a))) - max(half[0], half[1])
                if gap < reach:
                    top = max(top, float(centre[2] + half[2]))
        return top

    # --- plan ----------------------------------------------------------------------------------------
    def _owned_by(self, geom: int, name: str) -> bool:
        model = self.env.sim.model._model
        root, body = self._body_id(name), model.geom_bodyid[geom]
        while body not in (0, root):
            body = model.body_parentid[body]
        return body == root

    def _blocked(self, point: np.ndarray, finger_angle: float, own: bool = False) -> int:
        """How many rays over the hand's footprint at a grasp hit something other than the picked object
        (`own`: or the picked object itself, as a mug's handle under the outer finger of a wall grasp).

        Rays are cast straight down from 0.3 m above: three across each fingertip pad (fingers 0.04 m
        either side of `point` along `finger_angle`; a hit above `point` + 1 cm blocks), and over the
        hand itself (0.1 m either side along the fingers, 0.03 m across; the palm's underside is about
        5 cm above the fingertips, so a hit above `point` + 4 cm blocks).
        """
        import mujoco  # MuJoCo: loaded with the simulator the expert drives

        model, data = self.env.sim.model._model, self.env.sim.data._data
        along = np.array([np.cos(finger_angle), np.sin(finger_angle), 0.0])
        across = np.array([-along[1], along[0], 0.0])
        rays = [(side * 0.04, off, 0.01) for side in (-1.0, 1.0) for off in (-0.01, 0.0, 0.01)]
        rays += [(a, off, 0.04) for a in (-0.1, -0.06, 0.06, 0.1) for off in (-0.03, 0.03)]
        hits, geom = 0, np.zeros(1, dtype=np.int32)
        for a, off, margin in rays:
            start = point + a * along + off * across + np.array([0, 0, 0.3])
            dist = mujoco.mj_ray(model, data, start, np.array([0, 0, -1.0]), None, 1, -1, geom)
            if dist < 0 or geom[0] < 0:
                continue
            if start[2] - dist > point[2] + margin and (own or not self._owned_by(int(geom[0]), self.goal.obj)):
                hits += 1
        return hits

    def _drawer_overlap(self, point: np.ndarray, finger_angle: float) -> float:
        """How deep (m, 0 when clear) the hand's footprint at a grasp (`_footprint_depth`) overlaps the deepest box
        of `keep_off` (the drawer) standing more than 4 cm above `point`: a box test, where `_blocked`'s rays missed
        the 6 mm side wall of goal/3's drawer. Where every grasp meets the drawer, the shallowest is taken."""
        if self.keep_off is None:
            return 0.0
        boxes = [box for box in self.keep_off._moving_geoms() if box[0][2] + box[1][2] > point[2] + 0.04]
        return max((_footprint_depth(point, finger_angle, *box) for box in boxes), default=0.0)

    def _palm_overlap(self, point: np.ndarray, finger_angle: float, names: list[str] | None = None) -> float:
        """How deep (m, 0 when clear) the hand's footprint at a grasp overlaps the deepest collision box of another
        object (or of `names`) standing more than 4 cm above `point`, where the palm's underside would land on it
        (10/1 seed 16: on the milk carton beside the cream cheese box, 6-9 cm above the grasp)."""
        names = [n for n in self.env.objects_dict if n != self.goal.obj] if names is None else names
        boxes = [box for name in names for box in self._boxes(name)]
        tall = [box for box in boxes if box[0][2] + box[1][2] > point[2] + 0.04]
        return max((_footprint_depth(point, finger_angle, *box) for box in tall), default=0.0)

    def _clearance(self, point: np.ndarray) -> float:
        """Horizontal distance from `point` to the nearest object other than the one picked."""
        others = [n for n in self.env.objects_dict if n != self.goal.obj]
        if not others:
            return np.inf
        return min(float(np.linalg.norm(self.position(n)[:2] - point[:2])) for n in others)

    def _grasp(self) -> tuple[np.ndarray, float]:
        """(eef grasp point (3,), finger angle in the xy plane): the free side with the most room."""
        obj = self.position(self.goal.obj)
        radius, top, bottom = self._geom_extent(self.goal.obj)
        if "bowl" in self.goal.obj:
            # rim grasp: on a side where the rim runs across the fingers; fingertips (1 cm below the eef) 2 cm in
            r = radius - 0.004
            candidates = [(np.array([obj[0], obj[1] + sy * r, top - 0.012]), np.pi / 2) for sy in (-1.0, 1.0)] + [
                (np.array([obj[0] + sx * r, obj[1], top - 0.012]), 0.0) for sx in (-1.0, 1.0)
            ]
            if self.keep_off is not None:  # under a drawer (goal/3) the four sides all meet it: every 15 degrees
                return self._rim_grasp_by_drawer(obj, r, top - 0.012)
        else:
            # 3 cm below the top, but for a flat object 1.4 cm above its bottom, where the fingertips reach the table
            # (2 cm up, the pads took only the top edge of the 1.8 cm cream cheese box, and it slipped out)
            point = np.array([obj[0], obj[1], max(top - 0.03, bottom + 0.014)])
            # the fingers close along the object's narrower side (world x or y span of its collision boxes)
            span_x, span_y = self._spans(self.goal.obj)
            narrow = 0.0 if span_x < span_y else np.pi / 2
            other = np.pi / 2 - narrow
            # the other side only where the open hand spans it (a cream cheese box: 8.1 cm long, no), or where it
            # spans neither (a moka pot) whichever is free; a hollow one (a mug, 9.6 x 12.5 cm) is held by its wall
            wide = min(span_x, span_y) >= HAND_OPEN - 0.01  # wider than the open hand both ways
            fits = max(span_x, span_y) < HAND_OPEN - 0.01 or wide
            walls = self._wall_grasps(point[2]) if wide else []
            if walls:
                point, angle, _ = min(
                    walls, key=lambda c: (self._drawer_overlap(*c[:2]), self._blocked(*c[:2], own=True), c[2])
                )
                return point, angle
            if not fits and self._palm_overlap(point, narrow) > 0:  # one side, and the palm would land on a neighbour
                return self._turned_grasp(point, narrow, min(span_x, span_y), max(span_x, span_y))
            sides = [(point, narrow)] + ([(point, other)] if fits else [])
            return min(sides, key=lambda c: (self._drawer_overlap(*c), self._blocked(*c), c[1] != narrow))
        # a fixture beside the bowl (spatial/6: the wooden cabinet, turned 63 degrees) can stand between `_blocked`'s
        # rays, under the hand's far end: the rim grasp facing it stalled 11 cm above the rim; and the far rim can lie
        # beyond the arm's reach (`_beyond_reach`), where the hand stopped 2 cm short of it after 80 steps
        fixtures = list(getattr(self.env, "fixtures_dict", {}))
        return min(
            candidates,
            key=lambda c: (  # no drawer here: `keep_off` took `_rim_grasp_by_drawer` above
                self._palm_overlap(*c, names=fixtures),
                self._blocked(*c),
                self._beyond_reach(c[0]),
                -self._clearance(c[0]),
                c[1] != np.pi / 2,
            ),
        )

    def _base_xy(self) -> np.ndarray:
        """(2,) the robot base's position in the table plane."""
        sim = self.env.sim
        return np.array(sim.data.body_xpos[sim.model.body_name2id("robot0_base")])[:2]

    def _beyond_reach(self, point: np.ndarray) -> float:
        """How far (m, 0 within reach) `point` lies horizontally beyond `ARM_REACH` from the robot's base."""
        return max(0.0, float(np.linalg.norm(point[:2] - self._base_xy())) - ARM_REACH)

    def _rim_grasp_by_drawer(self, obj: np.ndarray, r: float, z: float) -> tuple[np.ndarray, float]:
        """(grasp point (3,), finger angle) on a bowl's rim beside the part-opened drawer `keep_off` (goal/3): every 15
        degrees round the rim, the fingers along the radius or turned off it by up to 30 degrees (the wall still runs
        across them), wherever the hand's footprint overlaps the drawer or another object's tall box the least, then
        with the fewest `_blocked` rays, the least turn, the most room.

        The wine bottle's top stands as high over the grasp as the drawer's bottom (12 cm), so both overlaps count
        alike: the drawer's alone chose the rim next to the bottle (seeds 101, 105, 109: the hand came down on the
        bottle, 8 cm above the rim, closed on nothing, and the loss showed only at the carry, 135 steps later). Where
        the drawer's corner stands over the bowl's middle (seed 105) every radial grasp meets one or the other; a
        turned one (30 degrees) meets neither.
        """
        candidates = []
        for rim in np.radians(np.arange(0.0, 360.0, 15.0)):
            point = np.array([obj[0] + r * np.cos(rim), obj[1] + r * np.sin(rim), z])
            for turn in np.radians(np.arange(-30.0, 30.1, 15.0)):
                angle = rim + turn
                overlap = max(self._drawer_overlap(point, angle), self._palm_overlap(point, angle))
                rays, room = self._blocked(point, angle), self._clearance(point)
                candidates.append((overlap, rays, abs(turn), -room, point, angle))
        best = min(candidates, key=lambda c: c[:4])
        return best[4], float(best[5])

    def _turned_grasp(self, point: np.ndarray, narrow: float, short: float, long: float) -> tuple[np.ndarray, float]:
        """(grasp point (3,), finger angle) across the short side of an object too long for the open hand the other
        way, turned up to 30 degrees off `narrow` and moved up to 2.5 cm along the long side, wherever the palm
        overlaps the least (`_palm_overlap`), then with the fewest `_blocked` rays, the least turned and moved.

        A turn of t spans short / cos(t) between the fingers; the pads' centres, short / (2 cos t) either side of
        the grasp along the fingers, stay 5 mm inside the object's ends.
        """
        along_long = np.array([-np.sin(narrow), np.cos(narrow), 0.0])
        candidates = []
        for turn in np.radians(np.arange(-30.0, 30.1, 7.5)):
            reach = long / 2 - 0.005 - short / 2 * abs(np.tan(turn))  # the pads' room along the long side
            for shift in np.arange(-0.025, 0.0251, 0.005):
                if abs(shift) <= reach:
                    candidates.append((point + shift * along_long, narrow + turn, abs(turn), abs(shift)))
        best = min(
            candidates,
            key=lambda c: (self._drawer_overlap(*c[:2]), self._palm_overlap(*c[:2]), self._blocked(*c[:2]), *c[2:]),
        )
        return best[0], float(best[1])

    def _wall_grasps(self, z: float) -> list[tuple[np.ndarray, float, float]]:
        """(grasp point (3,), finger angle, twist from the start pose) on the wall of a hollow object wider
        than the open hand both ways (a mug): one finger inside, one outside, closing across the wall.

        The rim is the collision boxes reaching within 5 mm of the object's top (the mugs' rim boxes all reach
        it; their handles stop 1.07 and 1.7 cm lower); it is a wall when none of them lies within 2 cm of their
        mean (the cup's axis), else (a moka pot's lid knob) there is none, and the list is empty. Each rim box
        gives a grasp at its xy centre, `z` high, the fingers along the radius. A grasp at the body's origin
        instead (off the cup's axis, towards the handle) set the open fingertips on the rim (10/4 seeds 6, 8).
        """
        boxes = self._boxes(self.goal.obj)
        top = max(float(c[2] + h[2]) for c, h in boxes)
        rim = np.array([c[:2] for c, h in boxes if c[2] + h[2] > top - 0.005])
        axis = rim.mean(axis=0)
        if np.min(np.linalg.norm(rim - axis, axis=1)) < 0.02:
            return []
        grasps = []
        for xy in rim:
            dx, dy = xy - axis
            angle = float(np.arctan2(dy, dx))
            twist = abs(angle % np.pi - np.pi / 2)  # from the start pose's fingers (along y), mod pi
            grasps.append((np.array([xy[0], xy[1], z]), angle, twist))
        return grasps

    def _make_plan(self) -> list[Waypoint]:
        grasp, angle = self._grasp()
        obj = self.position(self.goal.obj)
        _, _, obj_bottom = self._geom_extent(self.goal.obj)
        offset = obj - grasp  # where the object sits relative to the fingers, kept while carried
        self.held_offset = offset
        target = self.position(self.goal.target)
        if self.goal.target in self.env.obj_body_id:
            _, target_top, _ = self._geom_extent(self.goal.target)
        else:
            target_top = target[2]
        if self.goal.relation == "in":
            target_top = target[2] + 0.02  # drop into a container from just above its floor level
        # release height: object bottom `place_clearance` above the target's top
        release_z = target_top + self.place_clearance + (grasp[2] - obj_bottom)
        # over a part-opened drawer (goal/3) lower: its far side stretches the arm, and every step counts there
        lift = self.lift_height if self.keep_off is None else DRAWER_LIFT
        close = 15 if self.keep_off is None else 12  # the fingers shut on goal/3's bowl rim in 12 steps
        carry_z = max(release_z, grasp[2]) + lift
        self.spot = self._spot() if self.keep_off is None else self._near_side(self._spot())
        place_xy = target[:2] + self.spot - offset[:2]

        def wp(position, gripper, **kw) -> Waypoint:
            # far objects stretch the arm to where the controller stalls; a hold waits for the gripper, not the hand
            kw = {"stall_steps": 0 if kw.get("hold_steps") else STALL_STEPS, **kw}
            return Waypoint(np.asarray(position, dtype=float), gripper, finger_angle=angle, **kw)

        above = grasp + np.array([0, 0, self.approach_height])
        lifted = grasp + np.array([0, 0, 0.04])
        shift = self._out_from_under()  # zeros unless a drawer stands over the object
        out = lifted + np.array([shift[0], shift[1], 0.0])
        move_out = [wp(out, GRIPPER_CLOSED, tolerance=0.01, max_steps=30)] if np.any(shift) else []
        return [
            *self._pass_over(above, wp),
            wp(above, GRIPPER_OPEN, tolerance=0.015, max_steps=80),
            wp(grasp, GRIPPER_OPEN, tolerance=0.008, max_steps=40),
            wp(grasp, GRIPPER_CLOSED, tolerance=1.0, hold_steps=close),
            wp(lifted, GRIPPER_CLOSED, tolerance=0.01, max_steps=25, speed=0.25),
            *move_out,  # from under the drawer, before rising
            wp([out[0], out[1], carry_z], GRIPPER_CLOSED, tolerance=0.02, max_steps=60),
            wp([*place_xy, carry_z], GRIPPER_CLOSED, tolerance=0.01, max_steps=80, carry=True),
            wp([*place_xy, release_z], GRIPPER_CLOSED, tolerance=0.008, max_steps=50, carry=True),
            # opened while still aiming the object at the target's live position (a carry that ran out of steps
            # short of it is finished there), then straight up
            wp([*place_xy, release_z], GRIPPER_OPEN, tolerance=1.0, hold_steps=8, carry=True),
            wp(grasp, GRIPPER_OPEN, tolerance=0.02, max_steps=40, offset=np.array([0, 0, carry_z - release_z])),
        ]

    def _out_from_under(self) -> np.ndarray:
        """(2,) the shortest shift along world x or y that takes the object's footprint (the xy bounding box of
        its collision boxes) 1 cm clear of `keep_off`'s (the drawer over it, which a straight lift would hit);
        zeros when there is none."""
        if self.keep_off is None:
            return np.zeros(2)

        def footprint(boxes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
            return np.min([c[:2] - h[:2] for c, h in boxes], axis=0), np.max([c[:2] + h[:2] for c, h in boxes], axis=0)

        (low, high), (d_low, d_high) = footprint(self._boxes(self.goal.obj)), footprint(self.keep_off._moving_geoms())
        d_low, d_high = d_low - 0.01, d_high + 0.01
        if np.any(high <= d_low) or np.any(low >= d_high):
            return np.zeros(2)
        shifts = [np.array([d_low[0] - high[0], 0.0]), np.array([d_high[0] - low[0], 0.0])]
        shifts += [np.array([0.0, d_low[1] - high[1]]), np.array([0.0, d_high[1] - low[1]])]
        return min(shifts, key=lambda shift: float(np.linalg.norm(shift)))

    def _pass_over(self, above: np.ndarray, wp: Callable[..., Waypoint]) -> list[Waypoint]:
        """[] or a waypoint over `above` high enough that the fingertips (1.4 cm below the eef) pass 4 cm over
        every other object near the way there. The hand reaches a waypoint's height before the end of its move
        (each axis is clipped alone), and the pass at `above` dragged a milk carton, lying between the start
        pose and the cream cheese box, onto the box (10/1)."""
        high = self._top_along(self.hand, above) + 0.055
        return [wp([above[0], above[1], high], GRIPPER_OPEN, tolerance=0.015, max_steps=80)] if high > above[2] else []

    def _spot(self) -> np.ndarray:
        """Offset (2,) from the target's centre to put the object at: 0; in a drawer, the middle of its
        part open to the sky; when `share` objects go on one region (LIBERO-10's two moka pots on the
        stove), the `slot`-th of `share` points spread over the middle 60 % of the region along world x
        (what LIBERO's On and In test is the object's position inside the region)."""
        site = self.env.object_sites_dict.get(self.goal.target)
        if site is None or self.goal.target in self.env.obj_body_id:
            return np.zeros(2)
        sim = self.env.sim
        site_id = sim.model.site_name2id(site.name)
        half = np.abs(sim.data.site_xmat[site_id].reshape(3, 3)) @ sim.model.site_size[site_id]
        if getattr(site, "joints", None):
            return self._open_part(np.array(sim.data.site_xpos[site_id]), half)
        if self.share < 2:
            return np.zeros(2)
        return np.array([0.6 * half[0] * (2 * self.slot / (self.share - 1) - 1), 0.0])

    def _near_side(self, spot: np.ndarray) -> np.ndarray:
        """`spot` moved across the pull of the part-opened drawer `keep_off`, towards the robot, as far as keeps the
        object's footprint `DRAWER_MARGIN` inside the drawer region's box. At the region's middle (goal/3 seed 0) the
        hand, on the bowl's far rim, stood 0.76 m out from the robot's base, where the stretched arm crept down the
        last centimetres of the descent for 14 steps."""
        sim, site = self.env.sim, self.env.object_sites_dict[self.goal.target]
        site_id = sim.model.site_name2id(site.name)
        half = np.abs(sim.data.site_xmat[site_id].reshape(3, 3)) @ sim.model.site_size[site_id]
        pull = self.keep_off._pull_direction()[:2]
        across = np.array([-pull[1], pull[0]]) / max(float(np.linalg.norm(pull)), 1e-9)
        base = self._base_xy()
        centre = np.array(sim.data.site_xpos[site_id])[:2]
        if across @ (base - centre) < 0:
            across = -across
        span_x, span_y = self._spans(self.goal.obj)
        room = float(np.abs(across) @ half[:2] - (np.abs(across) @ np.array([span_x, span_y])) / 2 - DRAWER_MARGIN)
        return spot + across * max(0.0, room - float(across @ spot))

    def _open_part(self, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
        """Offset (2,) from a drawer region's centre to the middle of its part open to the sky: rays cast
        up from a 25 x 25 grid at the region's middle height (inside the drawer); those that meet nothing
        within 0.3 m (not the drawer above, nor the cabinet's top) count. An open bottom drawer shows only its
        front part under the drawer above it, a partly opened top drawer (`_drawer_for`) the part out of the
        cabinet. (A 9 x 9 grid from the region's top, 10 cm above the top drawer, counted points under the
        cabinet's top as open and misplaced goal/3's bowl by 2 cm.)"""
        import mujoco  # MuJoCo: loaded with the simulator the expert drives

        model, data = self.env.sim.model._model, self.env.sim.data._data
        geom, free = np.zeros(1, dtype=np.int32), []
        for fx in np.linspace(-0.9, 0.9, 25):
            for fy in np.linspace(-0.9, 0.9, 25):
                start = centre + np.array([fx * half[0], fy * half[1], 0.0])
                dist = mujoco.mj_ray(model, data, start, UP, None, 1, -1, geom)
                if dist < 0 or dist > 0.3:
                    free.append(start[:2] - centre[:2])
        return np.mean(free, axis=0) if free else np.zeros(2)

    def _holding(self, eef: np.ndarray) -> bool:
        """The picked object is still about where the grasp put it relative to the fingers (within 12 cm): it
        came up with them. Relative to the grasp, not to the body's origin, which for a tall object (a wine
        bottle's lies at its base, 13 cm below the grasp) is itself farther than that."""
        return float(np.linalg.norm(self.position(self.goal.obj) - eef - self.held_offset)) < 0.12

    def _aim(self, wp: Waypoint, eef: np.ndarray) -> np.ndarray | None:
        """While carrying, the object (not the hand) is aimed at the target, as it may slip in the fingers.

        A grasp that lost the object is planned again from the object's new pose, at most `max_regrasps`
        times; then the skill gives up (`done`), and the episode fails.
        """
        goal = wp.position.copy()
        if not wp.carry:
            return goal
        if not self._holding(eef):
            if self.regrasps >= self.max_regrasps:
                self.index = len(self.plan)
            else:
                self.regrasps += 1
                self._restart(self._make_plan())
            return None
        held = self.position(self.goal.obj) - eef
        goal[:2] = self.position(self.goal.target)[:2] + self.spot - held[:2]
        return goal
