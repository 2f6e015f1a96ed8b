"""The cluttered pick-and-place suite (tasks/pnp.py): its success rule on hand-made scenes, instructions that
single out their target, the expert on every variant and split, the camera's view, and the calibration rule's
seeds (tools/pnp_calibration.py)."""

import hashlib
import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, dsr, load

W = load("00_world")
C = load("tasks.common")
P = load("tasks.pnp")
K = load("tasks.kitchen")  # its objects and containers
D = load("tasks.clutter")  # its difficulty knobs
T = load("tasks")
L = load("tasks.sort")  # the object builder
planner = load("01_planner")
prompts = load("02_prompts")
sys.path.insert(0, os.path.join(ROOT, "tools"))
calibration = load("pnp_calibration")
SPLITS = ("id", "ood_object", "ood_position")


def scene(variant="plate_to_bowl", split="id", episode=0, knobs=None):
    return dict(P.sample_variant(variant, split, W.episode_rng(0, episode), knobs), split=split)


def settle(world, grip, steps=15):
    for _ in range(steps):
        world.step([0.0, 0.0, 0.0, grip])


def drop_into(world, name, xy, grip=0.0):
    """Hand-made: the object teleported 20 cm above xy (so it counts as lifted) and let fall there."""
    world.pb.resetBasePositionAndOrientation(world.registry[name], [*xy, 0.20], [0, 0, 0, 1])
    settle(world, grip)


# --- Success and failure on hand-made scenes ----------------------------------------------------------------
def test_the_target_in_the_goal_is_a_success(world):
    s = scene()
    world.reset(s, T.load)
    drop_into(world, s["target_object"], world.body_pos(s["target_location"])[:2])
    facts = P.evaluate(world)
    assert facts["success"] and facts["done"] and facts["target_in"] == s["target_location"]
    assert dsr(C.episode_status(world)) == (True, True, "success")


def test_the_target_in_a_look_alike_container_is_the_wrong_container(world):
    s = scene()
    world.reset(s, T.load)
    goal = s["target_location"]
    for other in [c["name"] for c in s["containers"] if c["role"] == "distractor"]:
        world.reset(s, T.load)
        drop_into(world, s["target_object"], world.body_pos(other)[:2])
        assert dsr(C.episode_status(world)) == (True, False, "wrong_container"), (goal, other)


def test_a_distractor_of_the_targets_colour_in_the_goal_is_the_wrong_object(world):
    s = scene()
    colour = s["target_object"].split()[0]
    twin = next(o["name"] for o in s["objects"] if o["color"] == colour and o["name"] != s["target_object"])
    world.reset(s, T.load)
    drop_into(world, twin, world.body_pos(s["target_location"])[:2])
    assert not P.evaluate(world)["done"]  # the target itself never moved
    assert dsr(C.episode_status(world)) == (True, False, "wrong_object")


def test_a_dropped_target_is_dropped_and_a_target_let_go_on_the_table_is_misplaced(world):
    s = scene()
    world.reset(s, T.load)
    drop_into(world, s["target_object"], (0.55, 0.0), grip=1.0)  # fell from a closed hand, between the rows
    assert not P.evaluate(world)["done"] and C.timeout_reason(world) == "dropped"
    settle(world, grip=0.0)  # the hand opens: the target now rests, let go, in no container
    assert dsr(C.episode_status(world)) == (True, False, "misplaced")


def test_the_target_untouched_is_not_done(world):
    s = scene()
    world.reset(s, T.load)
    settle(world, 0.0, 5)
    assert dsr(C.episode_status(world)) == (False, False, "")


def test_a_close_far_from_the_target_is_missed_target(world):
    """The hand closes at home, above the table: farther than GRASP_TOLERANCE_M from the target's centre."""
    s = scene()
    world.reset(s, T.load)
    settle(world, 1.0, 4)
    facts = P.evaluate(world)
    far = np.linalg.norm(world.ee_pos()[:2] - world.body_pos(s["target_object"])[:2])
    assert far > P.GRASP_TOLERANCE_M and facts["close_to_target_m"] == pytest.approx(far, abs=1e-3)
    assert facts["close_to_nearest_other_m"] > 0 and len(world.pnp_closes) == 1
    assert not facts["done"] and C.timeout_reason(world) == "missed_target"


def test_a_close_on_the_target_that_never_lifts_it_is_missed_grasp(world):
    """The hand goes to 1 cm beside the target's centre, high above it, and closes there: the grasp failed."""
    s = scene()
    world.reset(s, T.load)
    aim = world.body_pos(s["target_object"])[:2] + [0.01, 0.0]
    for _ in range(80):
        world.step([*np.clip(aim - world.ee_target[:2], -W.MAX_STEP_M, W.MAX_STEP_M), 0.0, 0.0])
    settle(world, 1.0, 4)
    facts = P.evaluate(world)
    assert facts["close_to_target_m"] < P.GRASP_TOLERANCE_M and not facts["target_lifted"]
    assert C.timeout_reason(world) == "missed_grasp"
    world.reset(s, T.load)  # a new episode forgets the last one's closes
    assert P.evaluate(world)["close_to_target_m"] is None and world.pnp_closes == []


@pytest.mark.parametrize("task", ["one_step", "sort"])
def test_other_tasks_still_call_a_close_on_air_missed_grasp(world, task):
    world.reset(T.get(task).sample("id", W.episode_rng(0, 0)), T.load)
    settle(world, 1.0, 4)  # at home, far from every object
    assert C.timeout_reason(world) == "missed_grasp"


# --- Scenes: look-alikes, unique names, instructions that single out the target -----------------------------
def test_every_instruction_singles_out_its_target_and_needs_both_words():
    for split in SPLITS:
        for variant in P.VARIANTS:
            for episode in range(15):
                s = scene(variant, split, episode)
                subtasks = planner.decompose(s["instruction"])
                (_, picked, _), (kind, placed_obj, loc) = map(planner.subtask_targets, subtasks)
                assert (
                    picked == placed_obj == s["target_object"]
                    and kind == "place"
                    and loc == s["target_location"]
                )
                names = [o["name"] for o in s["objects"]] + [c["name"] for c in s["containers"]]
                assert len(set(names)) == len(names)  # a name means one body
                assert s["source"] in s["instruction"] and K.spoken(P.VARIANTS[variant][0]) == s["source"]
                target = next(o for o in s["objects"] if o["name"] == s["target_object"])
                others = [o for o in s["objects"] if o is not target]
                assert any(o["color"] == target["color"] for o in others)  # the colour alone is not enough
                assert any(o["shape"] == target["shape"] for o in others)  # nor the shape alone
                goal = next(c for c in s["containers"] if c["name"] == s["target_location"])
                rest = [c for c in s["containers"] if c["role"] == "distractor"]
                assert any(c["kind"] == goal["kind"] for c in rest) and any(
                    c["color"] == goal["color"] for c in rest
                )
                assert goal["kind"] == P.VARIANTS[variant][1] and 5 <= len(s["objects"]) <= 8
                source_slots = [o for o in s["objects"] if o["on"] == P.VARIANTS[variant][0]]
                assert target in source_slots  # picked *from* its source


def test_splits_hold_their_pools_apart():
    for episode in range(40):
        shapes = {
            split: {o["shape"] for o in scene("tray_to_bowl", split, episode)["objects"]} for split in SPLITS
        }
        target = {
            split: scene("tray_to_bowl", split, episode)["target_object"].split(" ", 1)[1] for split in SPLITS
        }
        assert shapes["id"] <= set(K.TRAIN_SHAPES) and target["ood_object"] in K.NOVEL_SHAPES
        rows = {round(o["xy"][0], 1) for o in scene("tray_to_bowl", "ood_position", episode)["objects"]}
        ids = [o["xy"] for o in scene("tray_to_bowl", "id", episode)["objects"]]
        oods = [o["xy"] for o in scene("tray_to_bowl", "ood_position", episode)["objects"]]
        # no ood_position object stands within 4 cm of an id slot
        id_slots = [(r, c) for r in P.ID_ROWS_M for c in P.ID_COLS_M]
        assert all(min(np.hypot(x - r, y - c) for r, c in id_slots) > 0.04 for x, y in oods), rows
        assert all(min(np.hypot(x - r, y - c) for r, c in id_slots) < 0.02 for x, y in ids)
    assert {P.sample(v, W.episode_rng(0, i))["variant"] for v in P.VARIANTS for i in range(3)} == set(
        P.VARIANTS
    )  # each variant's split samples that variant


def test_every_shape_fits_the_open_fingers(world):
    for shape in K.SHAPE_PARTS:
        body = L.build_object(world, f"red {shape}", (0.45, 0.0), K.YAW_RAD, K.object_parts(f"red {shape}"))
        (x1, y1, z1), (x2, y2, z2) = world.pb.getAABB(body)
        world.pb.removeBody(body)
        assert y2 - y1 < 0.07 and x2 - x1 < 0.10 and z2 - z1 < 0.08, shape  # 8 cm fingers; lower than a lift


def test_difficulty_knobs_come_from_the_environment(monkeypatch):
    monkeypatch.setenv(
        D.DIFFICULTY_ENV, json.dumps(dict(objects=[8, 8], goal_distractors=3, container_gap_m=0.01))
    )
    s = P.sample("id", W.episode_rng(0, 0))
    assert len(s["objects"]) == 8 and len(s["containers"]) == 4 + 1 + D.DIFFICULTY["other_sources"]
    assert s["knobs"]["objects"] == (8, 8)
    for bad in (
        '{"objekts": 3}',
        '{"goal_distractors": 9}',
        '{"goal_distractors": 3, "container_gap_m": 0.06}',
        "hard",
    ):
        monkeypatch.setenv(D.DIFFICULTY_ENV, bad)
        with pytest.raises(W.UserError):
            P.sample("id", W.episode_rng(0, 0))


# --- object_scale: the default changes nothing; smaller objects still fit ----------------------------------
# tasks/clutter.py's DIFFICULTY when the first walk was written (K2), before the rule froze K8
PRE_FREEZE_DEFAULT = dict(
    objects=(5, 8), lookalike_share=0.5, goal_distractors=2, container_gap_m=0.03, other_sources=1
)
DEFAULT_SCENES_SHA256 = (
    "d951143ba8fddb57949f63a0011dfa9f0c0fe6a35133379eb6bafb4ac4bc722a"  # before the knob, at K2
)


def test_the_default_object_scale_leaves_every_scene_as_it_was(monkeypatch):
    monkeypatch.setenv(D.DIFFICULTY_ENV, json.dumps(PRE_FREEZE_DEFAULT))  # the knobs the digest was taken at
    digest = hashlib.sha256()
    for split in SPLITS:
        for variant in P.VARIANTS:
            for i in range(3):
                drawn = P.sample_variant(variant, split, W.episode_rng(0, i))
                digest.update(json.dumps(drawn, sort_keys=True).encode())
    assert digest.hexdigest() == DEFAULT_SCENES_SHA256
    unset = P.sample("id", W.episode_rng(0, 1))
    said_out_loud = dict(PRE_FREEZE_DEFAULT, object_scale=1.0)
    monkeypatch.setenv(D.DIFFICULTY_ENV, json.dumps(said_out_loud))  # the same scene
    assert P.sample("id", W.episode_rng(0, 1)) == unset and "object_scale" not in unset["knobs"]
    monkeypatch.setenv(D.DIFFICULTY_ENV, json.dumps(dict(object_scale=0.7)))
    assert P.sample("id", W.episode_rng(0, 1))["knobs"]["object_scale"] == 0.7  # a scene says what it holds


def test_object_scale_scales_every_shape(world):
    """The bounding box at scale 0.7 is 0.7 times the box at 1 (the collision box is the parts' box)."""
    for shape in K.SHAPE_PARTS:
        sizes = []
        for scale in (1.0, 0.7):
            parts = K.object_parts(f"red {shape}", scale)
            body = L.build_object(world, f"red {shape}", (0.45, 0.0), 0.0, parts)
            sizes.append(np.subtract(*world.pb.getAABB(body)[::-1]))
            world.pb.removeBody(body)
        assert np.allclose(sizes[1], 0.7 * sizes[0], atol=2e-4), (shape, sizes)


def test_object_scale_out_of_range_is_one_line(monkeypatch):
    for bad in (0.3, 1.2, [0.7, 0.8]):
        monkeypatch.setenv(D.DIFFICULTY_ENV, json.dumps(dict(object_scale=bad)))
        with pytest.raises(W.UserError, match="object_scale must be"):
            P.sample("id", W.episode_rng(0, 0))
    command = [sys.executable, "tools/pnp_calibration.py", "grasp-tolerance", "--scales", "0.7,2"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "--scales" in done.stderr, done.stderr


def test_the_grasp_tolerance_report_is_written_from_its_records():
    with open(os.path.join(ROOT, "results/pnp/grasp_tolerance.json")) as f:
        found = json.load(f)
    with open(os.path.join(ROOT, "results/pnp/GRASP_TOLERANCE.md")) as f:
        assert f.read() == "\n".join(calibration.tolerance_report(found)) + "\n"


@pytest.mark.parametrize("scale", [0.7, D.KNOB_RANGES["object_scale"][0]])
def test_smaller_objects_fit_apart_and_on_their_sources(world, scale):
    """At the most cluttered point: no two objects' collision boxes come within 5 mm, no object touches a
    destination, and an object on a tray stands inside its walls. (At scale 1, a pot's handle touches an
    ood_position object in about one scene in 60.)"""
    knobs = {**D.DIFFICULTY, **calibration.LADDER[-1], "object_scale": scale}
    near = lambda a, b, mm: world.pb.getClosestPoints(world.registry[a], world.registry[b], mm / 1000)
    for episode in range(24):
        s = scene(list(P.VARIANTS)[episode % 6], SPLITS[episode % 3], episode, knobs)
        world.reset(s, T.load)
        for a, b in itertools.combinations([o["name"] for o in s["objects"]], 2):
            assert not near(a, b, 5), (scale, episode, a, b)
        for c, o in itertools.product(s["containers"], s["objects"]):
            if c["role"] != "source":
                assert not near(o["name"], c["name"], 0), (scale, episode, o["name"], c["name"])
            elif c["kind"] == "tray" and o["on"] == "tray":
                lo, hi = np.array(world.pb.getAABB(world.registry[o["name"]]))[:, :2]
                inside = 0.063 - 0.002  # the walls' inner faces (tasks/kitchen.py's source_parts)
                assert np.all(np.abs([lo, hi] - world.body_pos(c["name"])[:2]) < inside), (scale, episode)


# --- The camera sees everything, and the destination's box lies inside the image ----------------------------
def corners_px(world, name):
    lo, hi = world.pb.getAABB(world.registry[name])
    points = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    return np.array([W.project(p, world.third_view, world.third_proj) for p in points])


@pytest.mark.parametrize("knobs", [D.DIFFICULTY, calibration.LADDER[0], calibration.LADDER[-1]])
def test_every_body_is_in_view_and_the_goal_box_inside_the_image(world, knobs):
    for episode in range(10):
        for split in SPLITS:
            s = scene(list(P.VARIANTS)[episode % len(P.VARIANTS)], split, episode, dict(knobs))
            obs = world.reset(s, T.load)
            for name in [o["name"] for o in s["objects"]] + [c["name"] for c in s["containers"]]:
                px = corners_px(world, name)
                assert px.min() >= 0 and px.max() < W.IMAGE_SIZE, (
                    name,
                    split,
                    episode,
                )  # whole body in frame
                assert (obs["seg"] == world.registry[name]).sum() >= 20, (name, split, episode)  # not hidden
            box = prompts.mask_box(obs["seg"] == world.registry[s["target_location"]])
            assert 0 <= box[0] < box[2] < W.IMAGE_SIZE and 0 <= box[1] < box[3] < W.IMAGE_SIZE


# --- The expert ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("split", SPLITS)
def test_the_expert_on_every_variant_and_split(world, split):
    """5 episodes per cell here (~10 s a split); 40 per cell: tasks/pnp.py's docstring."""
    outcomes = {}
    for variant in P.VARIANTS:
        results = [
            C.run_expert(world, scene(variant, split, 100 + i), 120, keep_data=False) for i in range(5)
        ]
        outcomes[variant] = [r["reason"] for r in results]
        assert sum(r["success"] for r in results) >= 4, (split, variant, outcomes[variant])
    everything = [reason for reasons in outcomes.values() for reason in reasons]
    assert everything.count("success") >= 0.95 * len(everything), outcomes


def test_the_expert_recovers_from_a_missed_grasp(world):
    for i, variant in enumerate(P.VARIANTS):
        result = C.run_expert(world, scene(variant, "id", 200 + i), 120, miss=True, keep_data=False)
        assert result["success"] and world.closings == 2, (variant, result["reason"])
        # its first close is MISS_OFFSET_M off the target, its second on it
        facts = P.evaluate(world)
        first = facts["close_to_target_m"]
        assert facts["success"] and first == pytest.approx(P.Expert.MISS_OFFSET_M, abs=0.01), facts
        assert facts["nearest_close_to_target_m"] < P.GRASP_TOLERANCE_M / 2, facts


def test_the_closed_loop_runs_it_from_the_command_line():
    done = subprocess.run(
        [
            sys.executable,
            "05_rollout.py",
            "--policy",
            "expert",
            "--task",
            "pnp",
            "--split",
            "cutting_board_to_tray",
            "--episodes",
            "3",
            "--seed",
            "0",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    result = json.loads(done.stdout.strip().splitlines()[-1])
    # its speed is measured in docs/world.md, not asserted here: numbers never go in timed unit tests
    assert done.returncode == 0 and result["success_rate"] == 1.0


# --- The calibration rule -----------------------------------------------------------------------------------
def test_the_calibration_refuses_evaluation_and_demo_seeds():
    for seed in (0, 1, 999, W.DEMO_SEED, P.TASK.demo_seed, W.DEMO_SEED + 99):
        with pytest.raises(W.UserError):
            calibration.check_calibration_seed(seed)
    assert calibration.check_calibration_seed(calibration.CALIBRATION["seed"]) == calibration.CALIBRATION_SEED
    rule = dict(calibration.CALIBRATION, seed=0)
    with pytest.raises(W.UserError):
        calibration.jobs(rule, 2, "full", ["id"])
    commands = [job["command"] for job in calibration.jobs(calibration.CALIBRATION, 2, "full", P.EVAL_SPLITS)]
    assert all(c[c.index("--seed") + 1] == str(calibration.CALIBRATION_SEED) for c in commands[1:])
    assert commands[0][commands[0].index("--demos") + 1] == f"pnp={calibration.CALIBRATION['demos'][2]}"
    fewer = calibration.jobs(calibration.CALIBRATION, 6, "full", ["id"])[0]["command"]  # the data axis
    assert fewer[fewer.index("--demos") + 1] == "pnp=100" and len(calibration.DEMOS) == len(
        calibration.LADDER
    )
    for index in range(len(calibration.LADDER)):  # every point, the second walk's too
        with pytest.raises(W.UserError):
            calibration.jobs(rule, index, "full", ["id"])
        evals = calibration.jobs(calibration.CALIBRATION, index, "full", P.EVAL_SPLITS)[1:]
        assert all(
            e["command"][e["command"].index("--seed") + 1] == str(calibration.CALIBRATION_SEED) for e in evals
        )


def test_the_ladder_is_valid_and_each_walk_runs_easy_to_hard(monkeypatch):
    ladder, demos, walks = calibration.LADDER, calibration.DEMOS, calibration.CALIBRATION["walks"]
    for point in ladder:
        monkeypatch.setenv(D.DIFFICULTY_ENV, json.dumps(point))
        assert D.difficulty() == {**D.DIFFICULTY, **point}
    assert ladder[walks[0][1]] == PRE_FREEZE_DEFAULT  # the first walk starts at the default of its time
    assert calibration.choice() == ("chosen", 8)  # the committed records' verdict: K8 ...
    assert D.DIFFICULTY == {**D.DIFFICULTY, **ladder[8]}  # ... which tasks/clutter.py now holds
    every = sorted(i for points, _ in walks for i in points)
    assert every == list(range(len(ladder))) == list(range(len(demos)))  # each point in one walk
    for points, start in walks:
        assert start in points
        for easy, hard in zip(points, points[1:]):
            a, b = {**D.DIFFICULTY, **ladder[easy]}, {**D.DIFFICULTY, **ladder[hard]}
            assert demos[hard] <= demos[easy] and b["container_gap_m"] <= a["container_gap_m"], (easy, hard)
            assert b["objects"][0] >= a["objects"][0] and b["lookalike_share"] >= a["lookalike_share"]


def test_the_calibration_walk():
    rule = calibration.CALIBRATION
    s = lambda where, grasp_ok=True: dict(where=where, grasp_ok=grasp_ok, grasp_share=0.5)
    assert calibration.next_step({}, rule) == ("train", 2)
    assert calibration.next_step({2: s("above")}, rule) == ("train", 3)  # too easy: one step harder
    assert calibration.next_step({2: s("below")}, rule) == ("train", 1)
    # a point in the band is chosen once the baseline passes there; a failed check ends the walk
    assert calibration.next_step({2: s("above"), 3: s("in")}, rule) == ("check", 3)
    assert calibration.next_step({2: s("above"), 3: s("in")}, rule, {3: 0.25}) == ("chosen", 3)
    assert calibration.next_step({2: s("above"), 3: s("in")}, rule, {3: 0.2}) == ("train", 8)
    # the first walk ends with no point (the band between two points, or hard by grasp physics): the second
    # walk begins at its start, and walks as the first did
    first = {2: s("above"), 3: s("below")}
    assert calibration.next_step(first, rule) == ("train", 8)
    assert calibration.next_step({2: s("in", grasp_ok=False)}, rule) == ("train", 8)
    assert calibration.next_step({**first, 8: s("in")}, rule) == ("check", 8)
    assert calibration.next_step({**first, 8: s("in")}, rule, {8: 0.0}) == ("train", 10)
    assert calibration.next_step({**first, 8: s("above")}, rule) == ("train", 10)
    third = {**first, 8: s("in"), 10: s("above"), 11: s("in")}
    assert calibration.next_step(third, rule, {8: 0.0}) == ("check", 11)
    assert calibration.next_step(third, rule, {8: 0.0, 11: 0.3}) == ("chosen", 11)
    # every walk ended: the last chosen point stands, its failed check reported; with none chosen, none
    assert calibration.next_step(third, rule, {8: 0.0, 11: 0.1}) == ("chosen", 11)
    assert calibration.next_step({**third, 8: s("above")}, rule, {11: 0.1}) == ("chosen", 11)
    last = {**first, 8: s("above"), 10: s("above"), 11: s("above"), 12: s("above")}
    verdict, why = calibration.next_step(last, rule)
    assert verdict == "none" and "K2 and K3" in why and "beyond the walk" in why
    # a longer second walk steps as the first does
    longer = dict(rule, walks=(rule["walks"][0], (range(8, 12), 9)))
    assert calibration.next_step({**first, 9: s("above")}, longer) == ("train", 10)
    assert calibration.next_step({**first, 9: s("below")}, longer) == ("train", 8)
    verdict, why = calibration.next_step({**first, 9: s("above"), 10: s("below")}, longer)
    assert verdict == "none" and "K9 and K10" in why
    records = [dict(episodes=20, successes=10, failures={"missed_grasp": 4, "wrong_object": 6})]
    summary = calibration.point_summary(records, rule)
    assert summary["where"] == "in" and summary["grasp_share"] == 0.4 and not summary["grasp_ok"]


def test_the_planner_reads_a_source_after_from():
    for template in P.TASK.templates:
        text = template.format(obj="red mug", src="cutting board", loc="teal bowl")
        assert planner.decompose(text) == ["pick up the red mug", "place the red mug in the teal bowl"], text


def test_a_calibration_record_of_other_knobs_or_demos_is_refused(tmp_path, monkeypatch):
    """A ladder edited after a point ran must not borrow that point's records."""
    monkeypatch.chdir(tmp_path)
    records = tmp_path / calibration.OUT / "records"
    records.mkdir(parents=True)
    rule = calibration.CALIBRATION
    record = dict(
        point="K5",
        variant="full",
        train_seed=0,
        cell="id",
        knobs=rule["ladder"][5],
        provenance=dict(checkpoint=dict(train_config=dict(demos=f"pnp={rule['demos'][5]}"))),
    )
    (records / "K5_full_s0_id.json").write_text(json.dumps(record))
    assert list(calibration.records_of(5)) == [("full", 0, "id")]
    (records / "K5_full_s0_id.json").write_text(json.dumps(dict(record, knobs=rule["ladder"][2])))
    with pytest.raises(W.UserError):
        calibration.records_of(5)
    other_demos = dict(record, provenance=dict(checkpoint=dict(train_config=dict(demos="pnp=400"))))
    (records / "K5_full_s0_id.json").write_text(json.dumps(other_demos))
    with pytest.raises(W.UserError):
        calibration.records_of(5)


def test_a_record_keeps_each_episodes_reason_and_where_the_hand_closed():
    """05_rollout's record: per episode, the reason and the task's facts, so that a report can tell a close
    beside the target from one on another object."""
    rollout = load("05_rollout")
    cfg = rollout.parse_config(
        ["--policy", "expert", "--task", "pnp", "--episodes", "2", "--max-steps", "120"]
    )
    result = rollout.evaluate(cfg, rollout.make_agent(cfg))
    assert result["reasons"] == [
        "success" if o else result["reasons"][i] for i, o in enumerate(result["outcomes"])
    ]
    assert len(result["episode_facts"]) == 2
    for facts, reason in zip(result["episode_facts"], result["reasons"]):
        assert facts["target_lifted"] == (reason == "success")
        assert 0 <= facts["close_to_target_m"] < P.GRASP_TOLERANCE_M  # the expert closes on its target
        assert facts["close_to_nearest_other_m"] > facts["close_to_target_m"]
    json.dumps(result)  # every fact as JSON keeps it
