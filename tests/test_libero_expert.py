"""The LIBERO expert's goal sequencing and primitives: parsing without a simulator; in the simulator a drawer, a knob,
a plate slid along the table and a LIBERO-10 two-predicate goal."""

from __future__ import annotations

import numpy as np
import pytest

from retovla.suites.libero.demos import run_expert_episode
from retovla.suites.libero.env import SUITES, make_env, task_goals
from retovla.suites.libero.expert import (
    DOWN,
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    HAND_OPEN,
    STALL_STEPS,
    Goal,
    PickPlaceExpert,
    Skill,
    TaskExpert,
    UnsupportedTaskError,
    Waypoint,
    orientation_action,
    parse_goals,
    primitives_for,
)


def test_a_close_is_done_after_the_placement_it_would_shut_out():
    # libero_10/3 "put the black bowl in the bottom drawer of the cabinet and close it" lists the Close first
    goal = [["close", "white_cabinet_1_bottom_region"], ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]]
    assert parse_goals(goal) == [
        Goal("in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"),
        Goal("close", "white_cabinet_1_bottom_region"),
    ]


def test_other_predicates_keep_the_bddl_order():
    goal = [["TurnOn", "flat_stove_1"], ["On", "moka_pot_1", "flat_stove_1_cook_region"]]
    assert parse_goals(goal) == [Goal("turnon", "flat_stove_1"), Goal("on", "moka_pot_1", "flat_stove_1_cook_region")]


@pytest.mark.parametrize("goal", [[["up", "wine_bottle_1"]], [["on", "plate_1"]], [["open", "a", "b"]], []])
def test_a_predicate_without_a_primitive_is_refused_by_name(goal):
    with pytest.raises(UnsupportedTaskError, match=r"no primitive|empty"):
        parse_goals(goal)


@pytest.mark.parametrize("suite", SUITES)
def test_every_goal_of_the_four_suites_parses(suite):
    """Read from the tasks' BDDL files by LIBERO's parser (no simulator): each predicate has a primitive."""
    for goal in task_goals(suite):
        parsed = parse_goals(goal)
        assert len(parsed) == len(goal) and all(g.relation in ("on", "in", "open", "close", "turnon") for g in parsed)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_pointing_down_the_orientation_action_is_the_tilt_and_yaw_of_before():
    """The pick-and-place expert's measured rates came from the tilt/yaw rule; the general rule equals it there."""
    rng = np.random.default_rng(0)
    hand_down = np.diag([1.0, -1.0, -1.0])  # fingers along x, pointing down
    for _ in range(20):
        mat = _rotation(rng.normal(size=3), 0.2) @ _rotation(np.array([0, 0, 1.0]), rng.uniform(-3, 3)) @ hand_down
        angle = rng.uniform(-np.pi, np.pi)
        turn, _ = orientation_action(mat, DOWN, np.array([np.cos(angle), np.sin(angle), 0.0]))
        tilt = np.cross(mat[:, 2], DOWN)
        yaw = (angle - np.arctan2(mat[1, 0], mat[0, 0]) + np.pi / 2) % np.pi - np.pi / 2
        np.testing.assert_allclose(turn, [2.0 * tilt[0], 2.0 * tilt[1], 3.0 * yaw], atol=1e-9)


def test_a_stalled_hand_moves_on_before_the_step_limit_but_a_hold_is_not_cut():
    """A hand that stops short of its waypoint (the arm stretched to where the controller stalls) moves on after
    `stall_steps` still steps, not `max_steps`; a hold, reached at once, still waits its `hold_steps`."""

    class Plan(Skill):
        def __init__(self, stall_steps: int) -> None:
            super().__init__(env=None)
            self.stall_steps = stall_steps

        def _make_plan(self) -> list[Waypoint]:
            far = Waypoint(np.array([0.1, 0.0, 1.0]), GRIPPER_OPEN, max_steps=60, stall_steps=self.stall_steps)
            hold = Waypoint(np.zeros(3), GRIPPER_CLOSED, tolerance=1.0, hold_steps=15, stall_steps=self.stall_steps)
            return [far, hold]

    down = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # pointing down, fingers along y

    def steps_per_waypoint(skill: Skill) -> list[int]:
        counts = [0, 0]
        while not skill.done:
            counts[skill.index] += 1
            skill.act(np.zeros(3), down)  # the hand never moves
        return counts

    assert steps_per_waypoint(Plan(stall_steps=STALL_STEPS)) == [STALL_STEPS + 1, 16]
    assert steps_per_waypoint(Plan(stall_steps=0)) == [60, 16]  # without it the far waypoint waits its limit


def test_a_horizontal_target_tilts_the_hand_towards_it_and_twists_about_it():
    hand_down = np.diag([1.0, -1.0, -1.0])  # fingers closing along x
    into_cabinet = np.array([0.0, -1.0, 0.0])
    # turning the approach axis (-z) onto -y is a negative rotation about +x; the fingers stay along x
    turn, twist = orientation_action(hand_down, into_cabinet, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(turn, [-2.0, 0.0, 0.0], atol=1e-9)
    assert twist == 0.0
    # fingers wanted 0.3 rad further about the approach axis: the twist is about that axis
    wanted = _rotation(into_cabinet, 0.3) @ np.array([1.0, 0.0, 0.0])
    turn, twist = orientation_action(hand_down, into_cabinet, wanted)
    assert twist == pytest.approx(0.3)
    np.testing.assert_allclose(turn, [-2.0, 0.0, 0.0] + 3.0 * 0.3 * into_cabinet, atol=1e-9)


def test_drawer_primitive_opens_the_middle_drawer_by_libero_predicate():
    """libero_goal/0 "open the middle drawer of the cabinet", from LIBERO's random placement (training seed 3)."""
    env = make_env("libero_goal", 0, image_size=48, init_states=False, fast_render=True)
    try:
        _, _, success, _ = run_expert_episode(env, seed=3)  # the generator's own episode loop (TaskExpert)
        assert success and env.problem._check_success()  # LIBERO's own predicate, asked directly
    finally:
        env.close()


@pytest.mark.parametrize(
    "suite, task, seed, primitives",
    [
        ("libero_goal", 7, 0, ["KnobSkill"]),  # "turn on the stove": the knob primitive alone
        # a LIBERO-10 two-predicate goal end to end: the knob, then a pick-and-place onto the stove it lit
        ("libero_10", 2, 1, ["KnobSkill", "PickPlaceExpert"]),
        # a tall object (the wine bottle: its body's origin 13 cm below the grasp) carried without a false regrasp
        ("libero_goal", 2, 0, ["PickPlaceExpert"]),
        # "put the black bowl in the bottom drawer and close it": open, in, then the drawer pushed shut
        ("libero_10", 3, 0, ["DrawerSkill", "HomeSkill", "PickPlaceExpert", "DrawerSkill"]),
        # "put both the cream cheese box and the butter in the basket": a milk carton stands where the palm would
        # land over the box's centre (the hand stopped on it three times); the grasp is turned and moved along it
        ("libero_10", 1, 16, ["PickPlaceExpert", "PickPlaceExpert"]),
        # a bowl far from the robot: the stretched arm stalls on the lift and the carry; waiting each waypoint's
        # step limit out ended the episode at LIBERO's 280 steps, one step short of the release
        ("libero_spatial", 6, 5, ["PickPlaceExpert"]),
        # "open the top drawer and put the bowl inside": the bowl stands in front of the drawer, which opened
        # fully would reach over it; opened part way, the rim grasp that keeps the hand off it
        ("libero_goal", 3, 0, ["DrawerSkill", "HomeSkill", "PickPlaceExpert"]),
        # two mugs onto two plates: a mug is wider than the open hand both ways and is held across its wall (at
        # the body's origin, the fingertips landed on the rim or the handle)
        ("libero_10", 4, 0, ["PickPlaceExpert", "PickPlaceExpert"]),
        # "put the yellow and white mug in the microwave and close it": the inside is under the microwave's roof; the
        # mug is staged in front of it, carried in by its handle (the hand horizontal), and the door pushed shut along
        # its arc (the first primitive, the door opened wider, has nothing to do at seed 0)
        ("libero_10", 9, 0, ["HingeDoorSkill", "StageSkill", "SideInsertSkill", "HomeSkill", "HingeDoorSkill"]),
    ],
)
def test_expert_does_each_goal_in_sequence_by_libero_predicate(suite, task, seed, primitives):
    """From LIBERO's random placement (a training seed); success is LIBERO's own predicate, all goals at once."""
    env = make_env(suite, task, image_size=48, init_states=False, fast_render=True)
    try:
        _, _, success, _ = run_expert_episode(env, seed=seed)
        assert success and env.problem._check_success()
        assert [type(p).__name__ for p in TaskExpert(env.problem).primitives] == primitives  # the plan it ran
    finally:
        env.close()


def test_a_plate_is_slid_along_the_table_by_its_rim_not_carried():
    """goal/5 "push the plate to the front of the stove", seed 4 (the open-hand push of fcb3589 met the cabinet's
    top behind the plate and failed): the hand closes on the rim that faces the region and the plate moves only
    while it is held, its body never 1.5 cm above where it stood on this seed (a carry lifts it the lift height,
    18 cm; seed 0, whose plate caught on the way and slipped out, rose 1.7 cm), and reaches the region by
    LIBERO's predicate."""
    env = make_env("libero_goal", 5, image_size=48, init_states=False, fast_render=True)
    try:
        obs, _ = env.reset(seed=4)
        expert, problem = TaskExpert(env.problem), env.problem
        (slide,) = expert.primitives
        assert type(slide).__name__ == "SlideSkill"
        plate, towards = problem.obj_body_id["plate_1"], slide._direction()
        start, highest, success = problem.sim.data.body_xpos[plate].copy(), 0.0, False
        for _ in range(env._max_episode_steps):
            eef, before = obs["robot_state"]["eef"], problem.sim.data.body_xpos[plate].copy()
            action = expert.act(eef["pos"], eef["mat"])
            obs, _, terminated, _, info = env.step(action)
            now = problem.sim.data.body_xpos[plate]
            highest = max(highest, float(now[2] - start[2]))
            if np.linalg.norm(now[:2] - before[:2]) > 0.002:  # the plate slides only in the closed hand
                assert action[6] == GRIPPER_CLOSED
            if info.get("is_success") or terminated or expert.done:
                success = bool(info.get("is_success"))
                break
        assert success and problem._check_success()
        assert -slide.held_offset[:2] @ towards > 0.035  # on the rim (its boxes 4.8 cm out) on the region's side
        assert highest < 0.015
        assert np.linalg.norm(problem.sim.data.body_xpos[plate][:2] - start[:2]) > 0.1  # 23 cm on this seed
    finally:
        env.close()


def test_a_mug_is_held_across_its_wall_and_a_moka_pot_is_not():
    """libero_10/4 seed 6: both mugs are wider than the open hand both ways. At the body's origin (off the cup's
    axis, towards the handle) the fingertip rays meet the mug itself above the grasp (the rim or the handle)
    closing along x and along y; the wall grasp's fingers (one in the cup, one outside) meet nothing there. A moka
    pot (10/2 seed 1), as wide but with its lid knob on the axis, has no wall."""
    for suite, task, seed, walls in (("libero_10", 4, 6, True), ("libero_10", 2, 1, False)):
        env = make_env(suite, task, image_size=48, init_states=False, fast_render=True)
        try:
            env.reset(seed=seed)
            picks = [p for p in TaskExpert(env.problem).primitives if type(p) is PickPlaceExpert]
            assert len(picks) == (2 if walls else 1)  # two mugs; one moka pot (after the stove)
            for pick in picks:
                point, angle = pick._grasp()
                origin = np.array([*pick.position(pick.goal.obj)[:2], point[2]])
                assert min(pick._spans(pick.goal.obj)) >= HAND_OPEN - 0.01
                grasps = pick._wall_grasps(point[2])
                assert bool(grasps) == walls, pick.goal.obj
                if not walls:
                    assert np.allclose(point[:2], origin[:2])  # held about its body, as before
                    continue
                assert pick._blocked(point, angle, own=True) == 0
                assert min(pick._blocked(origin, a, own=True) for a in (0.0, np.pi / 2)) > 0
                axis = np.mean([g[0][:2] for g in grasps], axis=0)
                assert 0.03 < np.linalg.norm(point[:2] - axis) < 0.06  # on the wall, a cup's radius from its axis
        finally:
            env.close()


def test_a_long_flat_box_whose_neighbour_stands_under_the_palm_is_grasped_turned_and_moved_along_it():
    """libero_10/1 seed 18: the cream cheese box (8.1 x 4.3 cm) is held only across its short side; held at its
    centre the hand's footprint overlaps the milk carton standing beside it by more than 3 cm, above the palm's
    underside. The grasp taken is turned at most 30 degrees and moved along the box, the pads still on it, where
    the footprint meets nothing tall; the butter, with nothing under the palm, keeps the centred grasp."""
    env = make_env("libero_10", 1, image_size=48, init_states=False, fast_render=True)
    try:
        env.reset(seed=18)
        box, butter = [p for p in TaskExpert(env.problem).primitives if type(p) is PickPlaceExpert]
        assert (box.goal.obj, butter.goal.obj) == ("cream_cheese_1", "butter_1")
        for pick in (box, butter):
            spans = pick._spans(pick.goal.obj)
            assert min(spans) < HAND_OPEN - 0.01 <= max(spans)  # one grasp side
        centre, (span_x, span_y) = box.position(box.goal.obj), box._spans(box.goal.obj)
        point, angle = box._grasp()
        narrow = np.pi / 2 if span_x > span_y else 0.0
        assert box._palm_overlap(np.array([*centre[:2], point[2]]), narrow) > 0.03
        assert box._palm_overlap(point, angle) == 0.0
        turn = (angle - narrow + np.pi / 2) % np.pi - np.pi / 2
        assert 0 < abs(turn) <= np.radians(30.0) + 1e-9
        along_long = np.array([-np.sin(narrow), np.cos(narrow)])
        short, long = sorted((span_x, span_y))
        pads_reach = abs((point[:2] - centre[:2]) @ along_long) + short / 2 * abs(np.tan(turn))
        assert pads_reach <= long / 2 - 0.005 + 1e-6
        b_point, b_angle = butter._grasp()
        assert np.allclose(b_point[:2], butter.position(butter.goal.obj)[:2])
        assert butter._palm_overlap(b_point, b_angle) == 0.0
    finally:
        env.close()


def test_a_grasp_footprint_over_a_thin_drawer_wall_is_found_and_the_shallowest_ranks_first():
    """PickPlaceExpert._drawer_overlap without a simulator: the hand's footprint (0.1 m either side along the
    fingers, 0.03 m across) against a 6 mm wall 5 cm off the grasp, which falls between `_blocked`'s rays: the
    overlap depth along the fingers, none with the fingers turned across it, none for a box no higher than 4 cm
    above the grasp, and the depth grows as the wall comes nearer."""

    class Drawer:
        def __init__(self, boxes):
            self.boxes = boxes

        def _moving_geoms(self):
            return self.boxes

    def wall(x, top=0.2):
        return (np.array([x, 0.0, top - 0.03]), np.array([0.003, 0.08, 0.03]))

    pick = object.__new__(PickPlaceExpert)  # only `keep_off` is read
    point = np.zeros(3)
    pick.keep_off = Drawer([wall(0.05)])
    assert pick._drawer_overlap(point, 0.0) == pytest.approx(0.1 + 0.003 - 0.05)  # fingers along x, towards it
    assert pick._drawer_overlap(point, np.pi / 2) == 0.0  # fingers along y: 0.03 m across, the wall 5 cm off
    pick.keep_off = Drawer([wall(0.05, top=0.035)])
    assert pick._drawer_overlap(point, 0.0) == 0.0  # under the palm (5 cm above the fingertips): no obstacle
    pick.keep_off = Drawer([wall(0.05), wall(0.02)])
    assert pick._drawer_overlap(point, 0.0) == pytest.approx(0.1 + 0.003 - 0.02)  # the deepest box counts
    pick.keep_off = None
    assert pick._drawer_overlap(point, 0.0) == 0.0


@pytest.mark.parametrize("suite, task, part_way", [("libero_goal", 3, True), ("libero_10", 3, False)])
def test_a_drawer_that_would_stand_over_the_object_opens_only_as_far_as_the_object_needs(suite, task, part_way):
    """goal/3: LIBERO places the bowl in front of the top drawer, which fully open would reach over it (10 cm above
    its rim): the drawer is pulled the bowl's span along the pull and 1.5 cm, and the grasp keeps the hand's
    footprint off the drawer; 10/3's bowl stands clear of its drawer, which opens fully (its plan is empty: LIBERO
    starts it open)."""
    env = make_env(suite, task, image_size=48, init_states=False, fast_render=True)
    try:
        env.reset(seed=0)
        drawer, _, pick = TaskExpert(env.problem).primitives[:3]
        assert (drawer.opening is not None) == part_way and (pick.keep_off is drawer) == part_way
        if part_way:
            span_x, span_y = pick._spans(pick.goal.obj)
            pull = np.abs(drawer._pull_direction())
            assert drawer.opening == pytest.approx(pull[0] * span_x + pull[1] * span_y + 0.015)
            assert 0.10 < drawer.opening < 0.14  # the bowl's 10.7 cm, short of LIBERO's "open" (0.14-0.16 m)
            assert drawer.over(pick._boxes(pick.goal.obj))  # fully open, it would stand over the bowl
            # the bowl goes across the drawer towards the robot (-x here, the pull is along y), its footprint
            # DRAWER_MARGIN inside the region's box: at the middle the stretched arm crept down the last centimetres
            site = env.problem.object_sites_dict[pick.goal.target]
            sim = env.problem.sim
            site_id = sim.model.site_name2id(site.name)
            half_x = (np.abs(sim.data.site_xmat[site_id].reshape(3, 3)) @ sim.model.site_size[site_id])[0]
            moved = pick._near_side(np.array([0.0, 0.01]))
            assert moved[1] == pytest.approx(0.01, abs=1e-4)
            assert moved[0] == pytest.approx(-(half_x - span_x / 2 - 0.015), abs=1e-4)
            assert pick._near_side(moved) == pytest.approx(moved, abs=1e-9)  # there already: unchanged
    finally:
        env.close()


def test_goal3_rim_grasp_keeps_the_hand_off_both_the_drawer_and_the_wine_bottle():
    """goal/3 seed 105 (a seed first held out): the part-opened drawer's corner stands over the bowl's middle and the
    wine bottle, whose top is as high over the rim as the drawer's bottom, stands beside it. Every radial rim grasp's
    footprint meets one or the other by 1 cm or more (the drawer's overlap alone chose the side by the bottle, where
    the hand came down on it); the grasp taken, its fingers turned off the radius by 30 degrees at most, meets
    neither."""
    env = make_env("libero_goal", 3, image_size=48, init_states=False, fast_render=True)
    try:
        obs, _ = env.reset(seed=105)
        expert = TaskExpert(env.problem)
        while not isinstance(expert.primitives[expert.current], PickPlaceExpert):  # the drawer opened, the hand home
            obs, *_ = env.step(expert.act(obs["robot_state"]["eef"]["pos"], obs["robot_state"]["eef"]["mat"]))
        pick = expert.primitives[expert.current]
        bowl = pick.position(pick.goal.obj)
        radius, top, _ = pick._geom_extent(pick.goal.obj)

        def overlap(point, angle):
            return max(pick._drawer_overlap(point, angle), pick._palm_overlap(point, angle))

        rims = np.radians(np.arange(0.0, 360.0, 15.0))
        radial = [(bowl + (radius - 0.004) * np.array([np.cos(a), np.sin(a), 0.0]), a) for a in rims]
        radial = [(np.array([p[0], p[1], top - 0.012]), a) for p, a in radial]
        assert min(overlap(p, a) for p, a in radial) > 0.01
        point, angle = pick._grasp()
        assert overlap(point, angle) == 0.0
        assert np.linalg.norm(point[:2] - bowl[:2]) == pytest.approx(radius - 0.004)  # on the rim
        rim = np.arctan2(*(point[:2] - bowl[:2])[::-1])
        assert abs((angle - rim + np.pi) % (2 * np.pi) - np.pi) <= np.radians(30.0) + 1e-9
    finally:
        env.close()


def test_spatial6_rim_grasp_keeps_off_the_turned_cabinet_and_within_the_arms_reach():
    """spatial/6 seed 100 (a held-out seed, the first reset of its env): the bowl stands 4 cm from the wooden cabinet,
    turned 63 degrees, whose corner lies between `_blocked`'s rays. Of the four rim grasps, the one facing the cabinet
    has the hand's footprint over it (the hand stalled 11 cm above the rim there) and the far one lies beyond the
    arm's reach (the hand stopped 2 cm short after 80 steps); the one taken is neither, and is the near one."""
    env = make_env("libero_spatial", 6, image_size=48, init_states=False, fast_render=True)
    try:
        env.reset(seed=100)
        pick = TaskExpert(env.problem).primitives[0]
        bowl = pick.position(pick.goal.obj)
        radius, top, _ = pick._geom_extent(pick.goal.obj)
        fixtures = list(env.problem.fixtures_dict)
        r, z = radius - 0.004, top - 0.012
        towards_cabinet = (np.array([bowl[0], bowl[1] - r, z]), np.pi / 2)
        far, near = (np.array([bowl[0] + r, bowl[1], z]), 0.0), (np.array([bowl[0] - r, bowl[1], z]), 0.0)
        assert pick._blocked(*towards_cabinet) == 0 and pick._palm_overlap(*towards_cabinet, names=fixtures) > 0.01
        assert pick._palm_overlap(*far, names=fixtures) == 0.0 and pick._beyond_reach(far[0]) > 0.0
        point, angle = pick._grasp()
        assert pick._palm_overlap(point, angle, names=fixtures) == 0.0 and pick._beyond_reach(point) == 0.0
        assert np.allclose(point, near[0]) and angle == near[1]
    finally:
        env.close()


def test_the_approach_passes_over_an_object_on_the_way():
    """libero_10/1 seed 0: a milk carton lies on its side between the start pose and the cream cheese box. The
    hand reaches a waypoint's height before the end of its move, so it first passes over the box high enough to
    clear the carton (fingertips 1.4 cm below the eef, 4 cm above the carton's top), then goes down to the usual
    10 cm above the grasp, which alone would not clear it."""
    env = make_env("libero_10", 1, image_size=48, init_states=False, fast_render=True)
    try:
        obs, _ = env.reset(seed=0)
        pick = TaskExpert(env.problem).primitives[0]
        pick.act(obs["robot_state"]["eef"]["pos"], obs["robot_state"]["eef"]["mat"])  # plans from the hand's pose
        _, milk_top, _ = pick._geom_extent("milk_1")
        over, above, grasp = (w.position for w in pick.plan[:3])
        assert np.allclose(above, grasp + np.array([0, 0, pick.approach_height]))  # the descent starts 10 cm up
        assert above[2] - 0.014 < milk_top + 0.04  # a pass at that height would sweep the carton
        assert over[2] - 0.014 >= milk_top + 0.04 - 1e-6 and np.allclose(over[:2], grasp[:2])
    finally:
        env.close()


def _rates_script():
    """benchmarks/libero_expert_rates.py as a module (benchmarks/ is not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "libero_expert_rates.py"
    spec = importlib.util.spec_from_file_location("libero_expert_rates", path)
    rates = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rates)
    return rates


def test_the_rate_table_counts_each_seed_once_and_names_failures_and_refusals(tmp_path):
    """benchmarks/libero_expert_rates.py --table on known lines: LIBERO's own stdout lines and a half line
    skipped, a rerun seed counted once (its last line), the Wilson interval, the 90% mark, a refusal."""
    import json

    rates = _rates_script()

    def row(task, seed, success, steps=100):
        return {"suite": "libero_goal", "task": task, "seed": seed, "success": success, "steps": steps, "language": "x"}

    lines = ["[info] using task orders [0, 1]", *(json.dumps(row(0, s, s != 3)) for s in range(10))]
    lines += [json.dumps(row(0, 3, True, 300)), '{"suite": "libero_goal", "ta']  # seed 3 again; a killed run
    refused = {"suite": "libero_10", "task": 9, "seed": 0, "refused": "under its fixture's roof", "language": "y"}
    (tmp_path / "a.jsonl").write_text("\n".join(lines) + "\n")
    (tmp_path / "b.jsonl").write_text(json.dumps(refused) + "\n" + json.dumps(row(1, 0, False)) + "\n")
    table = rates.rate_table(rates.read_rows([str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl")])).splitlines()
    assert table[2] == "| 10/9 | y | refused | | no | | under its fixture's roof |"
    assert table[3] == "| goal/0 | x | 10/10 | [72%, 100%] | yes | none | 120 |"  # seed 3's rerun: 300 steps
    assert table[4] == "| goal/1 | x | 0/1 | [0%, 79%] | no | 0 |  |"


def test_the_rates_script_reads_its_arguments_and_names_a_malformed_one():
    """benchmarks/libero_expert_rates.py: `suite:task:seeds` arguments parsed, or --table files; a malformed
    argument or neither kind is an error that shows the form expected."""
    rates = _rates_script()
    assert rates.parse_args(["libero_goal:0:0,1,2", "libero_10:3:4"]).specs == [
        ("libero_goal", 0, [0, 1, 2]),
        ("libero_10", 3, [4]),
    ]
    assert rates.parse_args(["--table", "a.jsonl", "b.jsonl"]).table == ["a.jsonl", "b.jsonl"]
    for bad in (["libero_goal:0"], ["libero_goal:x:0"], []):
        with pytest.raises(SystemExit):
            rates.parse_args(bad)
    with pytest.raises(Exception, match="suite:task:seeds"):
        rates.task_spec("libero_goal:0")
    assert rates.task_spec("libero_goal:5:0-3,7") == [("libero_goal", 5, [0, 1, 2, 3, 7])]
    # --seeds: the seeds of the arguments that name none, a whole suite one task after another; own seeds win
    args = rates.parse_args(["--seeds", "100-102", "libero_goal:3", "libero_10:9:5", "libero_object"])
    assert args.specs[:2] == [("libero_goal", 3, [100, 101, 102]), ("libero_10", 9, [5])]
    assert args.specs[2:] == [("libero_object", task, [100, 101, 102]) for task in range(10)]


def test_the_rates_script_resumes_a_folder_without_rerunning_its_seeds(tmp_path, monkeypatch):
    """--out DIR: a second call with more seeds runs only those the task's file lacks (a half line, left by a
    killed run, is not a seed done) and appends them; nothing already written is lost."""

    rates = _rates_script()
    ran = []

    def fake_episodes(suite, task, seeds):
        ran.append(list(seeds))
        for seed in seeds:
            yield {"suite": suite, "task": task, "seed": seed, "success": True, "steps": 1, "language": "x"}

    monkeypatch.setattr(rates, "episodes", fake_episodes)
    rates.run_to_folder(tmp_path, "libero_goal", 5, [0, 1])
    with (tmp_path / "libero_goal_5.jsonl").open("a") as file:
        file.write('{"suite": "libero_goal", "task": 5, "se')
    rates.run_to_folder(tmp_path, "libero_goal", 5, [0, 1, 2, 3])
    rates.run_to_folder(tmp_path, "libero_goal", 5, [0, 1, 2, 3])
    assert ran == [[0, 1], [2, 3]]
    seeds = [row["seed"] for row in rates.read_rows([str(tmp_path / "libero_goal_5.jsonl")])]
    assert seeds == [0, 1, 2, 3]


def test_a_shut_hinged_door_is_not_opened_by_a_push_but_refused_by_name():
    env = make_env("libero_10", 9, image_size=48, init_states=False, fast_render=True)
    try:
        env.reset(seed=0)
        with pytest.raises(UnsupportedTaskError, match="no primitive to open microwave_1"):
            primitives_for(env.problem, Goal("open", "microwave_1"))
        (close,) = primitives_for(env.problem, Goal("close", "microwave_1"))
        assert type(close).__name__ == "HingeDoorSkill"
    finally:
        env.close()


def test_the_microwave_door_is_opened_wider_only_where_it_leans_into_the_hands_way():
    """LIBERO-10/9 at the first reset of a new env: seed 15 draws the door 78 degrees open, its free edge in the way of
    the hand that carries the mug in; seed 0, 84 degrees, clear of it. The opening is measured from the microwave."""
    from retovla.suites.libero.expert.side_insert import Opening

    leaning = {}
    for seed in (15, 0):
        env = make_env("libero_10", 9, image_size=48, init_states=False, fast_render=True)
        try:
            env.reset(seed=seed)
            widen = TaskExpert(env.problem).primitives[0]
            assert type(widen).__name__ == "HingeDoorSkill" and widen.relation == "open"
            leaning[seed] = widen.needed()
            opening = Opening.of(env.problem, "microwave_1_heating_region")
        finally:
            env.close()
        np.testing.assert_allclose(opening.inward, [0.0, 1.0, 0.0], atol=1e-9)  # in through the front, along +y
        assert opening.floor < opening.roof and opening.walls[0] < opening.walls[1]
    assert leaning == {15: True, 0: False}
