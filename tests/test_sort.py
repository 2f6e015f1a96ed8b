"""The waste-sorting task (tasks/sort.py): its scenes, objects, success rule and expert, the planner's
category knowledge (01_planner), and what System 1's vocabulary can know of a novel object (03_policy)."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from conftest import ROOT, dsr, load

W = load("00_world")
tasks_lib = load("tasks")
P = load("01_planner")
policy_lib = load("03_policy")
rollout = load("05_rollout")
S = load("tasks.sort")
C = load("tasks.common")  # the failures every task shares, the expert episode


def scene(split="id", episode=0, seed=0):
    return tasks_lib.get("sort").sample(split, W.episode_rng(seed, episode))


# --- Scenes and objects ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "split, targets", [("id", S.TRAIN), ("ood_object", S.NOVEL), ("ood_position", S.TRAIN)]
)
def test_scenes_follow_the_split(split, targets):
    for i in range(40):
        s = scene(split, i)
        names = [o["name"] for o in s["objects"]]
        assert s["target_object"] in targets and 4 <= len(names) <= 6 and len(set(names)) == len(names)
        assert all(n in S.TRAIN for n in names if n != s["target_object"])  # novel objects only as targets
        assert len({S.CATEGORY[n] for n in names}) >= 2  # a cluttered scene of several categories
        assert {tuple(o["cell"]) for o in s["objects"]} <= set(S.SPLITS[split]["cells"])
        assert sorted(c["name"] for c in s["containers"]) == ["green bin", "navy bin", "red bin"]
        assert s["target_location"] == f"{S.BIN_COLORS[S.CATEGORY[s['target_object']]]} bin"
        assert (
            s["target_location"].split()[0] not in s["instruction"]
        )  # the instruction names the object, not the bin


def test_every_category_has_four_training_and_two_novel_objects_and_the_traps():
    assert all(len(S.TRAIN_OBJECTS[c]) == 4 and len(S.NOVEL_OBJECTS[c]) == 2 for c in S.BIN_COLORS)
    colour = lambda name: {p[3] for p in S.PARTS[name]}
    shape = lambda name: [(p[0], p[1], p[2]) for p in S.PARTS[name]]
    assert shape("red shoe") == shape("black shoe") and W.COLORS["red"] in colour(
        "red shoe"
    )  # the red bin's colour
    assert S.CATEGORY["red shoe"] != "kitchen waste"  # ... while the red bin takes kitchen waste
    assert shape("scrambled cube") == shape("puzzle cube") and colour("scrambled cube") != colour(
        "puzzle cube"
    )
    assert len({json.dumps(shape(n)) for n in S.PARTS}) >= 14  # shapes differ, not only colours


def test_every_object_fits_the_gripper_and_a_compound_shape(world):
    for name in S.PARTS:
        assert len(S.PARTS[name]) <= 16  # pybullet's limit for one compound shape (more crashes the process)
        body = S.build_object(world, name, (0.46, 0.04), 0.0)
        (x1, y1, z1), (x2, y2, z2) = world.pb.getAABB(body)
        world.pb.removeBody(body)
        assert y2 - y1 < 0.065 and x2 - x1 < 0.105 and z2 - z1 > 0.03, name  # the fingers open to 8 cm


def with_target(s, name, yaw=None):
    """The scene with its target object replaced by `name` (standing where the target stood),
    sent to its bin."""
    others = [o for o in s["objects"] if o["name"] not in (name, s["target_object"])]
    target = dict(next(o for o in s["objects"] if o["name"] == s["target_object"]), name=name)
    target["yaw"] = target["yaw"] if yaw is None else yaw
    bin_name = f"{S.BIN_COLORS[S.CATEGORY[name]]} bin"
    return dict(
        s,
        objects=[target] + others,
        pairs=[[name, bin_name]],
        target_object=name,
        target_location=bin_name,
        instruction=f"sort the {name}",
    )


def test_every_object_is_visible_at_the_policys_64_px(world):
    """Each object covers at least 6 pixels of the policy's 64 x 64 view
    (its mask, averaged down as the image is)."""
    for name in S.PARTS:
        obs = world.reset(with_target(scene("id", 0), name), tasks_lib.load)
        mask = (obs["seg"] == world.registry[name]).astype(np.float32)
        small = cv2.resize(mask, (64, 64), interpolation=cv2.INTER_AREA)
        assert (small >= 0.5).sum() >= 6, (name, int((small >= 0.5).sum()))


# --- The success rule on hand-made states ------------------------------------------------------------
def put(world, name, xy, z_m=0.03):
    """Set a body down at (x, y) on the table or a bin's floor, released, and remember that it was lifted."""
    world.pb.resetBasePositionAndOrientation(world.registry[name], [*xy, z_m], [0, 0, 0, 1])
    world.lifted.add(name)


@pytest.mark.parametrize(
    "case, expected",
    [
        ("right object, right bin", (True, True, "success")),
        ("right object, wrong bin", (True, False, "wrong_container")),
        ("wrong object, right bin", (True, False, "wrong_object")),
        ("dropped", "dropped"),
        ("missed grasp", "missed_grasp"),
    ],
)
def test_success_rule_on_hand_made_cases(world, case, expected):
    s = scene("id", 3)
    world.reset(s, tasks_lib.load)
    target, right = s["target_object"], s["target_location"]
    wrong = next(c["name"] for c in s["containers"] if c["name"] != right)
    other = next(o["name"] for o in s["objects"] if o["name"] != target)
    bin_xy = lambda name: world.body_pos(name)[:2]
    if case == "right object, right bin":
        put(world, target, bin_xy(right))
    elif case == "right object, wrong bin":
        put(world, target, bin_xy(wrong))
    elif case == "wrong object, right bin":
        put(world, other, bin_xy(right))
    elif case == "dropped":  # lifted once, now lying on the table away from every bin
        put(world, target, (0.38, -0.04))
    else:  # the gripper closed once and never lifted anything
        world.closings = 1
    if isinstance(expected, str):
        assert C.episode_status(world)["done"] is False and C.timeout_reason(world) == expected
    else:
        assert dsr(C.episode_status(world)) == expected


# --- The expert ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("split", list(S.SPLITS))
def test_expert_sorts_on_every_split(world, split):
    """50/50 on each split with `05_rollout.py --policy expert --task sort --split S --episodes 50 --seed 0`;
    here 4 episodes each to stay fast."""
    assert all(C.run_expert(world, scene(split, i), 120, keep_data=False)["success"] for i in range(4))


def test_a_missed_grasp_closes_on_air_beside_a_long_object(world):
    """The miss goes 8 cm past the object's centre. At one_step's 5.5 cm it lands on the end of a 10 cm
    banana: of these 6 episodes, one miss holds it and two knock it out of place (wrong_object,
    wrong_container)."""
    for i in range(6):
        result = C.run_expert(world, with_target(scene("id", i, seed=5), "banana", yaw=0.3), 120, miss=True)
        closed = result["data"]["gripper_closed"] > 0.5
        last_closed = int(
            np.argmax(closed[:-1] & ~closed[1:])
        )  # the miss's last closed step, before it reopens
        assert result["data"]["finger_width_m"][last_closed] < P.EMPTY_BELOW_M, (
            i
        )  # the fingers met: nothing held
        assert result["success"], i


# --- System 2 knows the categories; System 1 does not --------------------------------------------------
@pytest.mark.parametrize("template", S.TASK.templates)
def test_the_stub_names_the_bin_of_every_objects_category(template):
    """The task hands the planner its table (TASK.knowledge): every object, training and novel."""
    assert set(S.TASK.knowledge["category_of"]) == set(S.CATEGORY)
    for name, category in S.CATEGORY.items():
        planner = P.Planner(template.format(obj=name), knowledge=S.TASK.knowledge)
        assert planner.decomposition_source == "vlm"  # the stub answered; no rule-based fallback
        assert planner.subtasks == [
            f"pick up the {name}",
            f"place the {name} in the {S.BIN_COLORS[category]} bin",
        ]


def test_a_real_vlm_is_asked_for_the_bin_of_the_objects_category():
    """The decomposition prompt names each category's bin, in the colours of the task's bins."""
    prompt = P.decomposition_prompt("sort the pear", S.TASK.knowledge)
    rule = next(line for line in prompt.splitlines() if line.startswith("- To sort an object"))
    categories = [c.split()[0].rstrip("s") for c in S.BIN_COLORS]  # "recyclable", "kitchen", "other"
    assert all(f"{S.BIN_COLORS[c]} for {word}" in rule for c, word in zip(S.BIN_COLORS, categories))
    assert {f"{color} bin" for color in S.BIN_COLORS.values()} == set(S.TASK.knowledge["bins"].values())


def test_an_object_outside_the_table_is_a_clear_planner_error():
    with pytest.raises(W.UserError, match="cannot sort 'widget': the stub VLM's category table has bottle, "):
        P.Planner("sort the widget", knowledge=S.TASK.knowledge)
    proc = subprocess.run(
        [sys.executable, "01_planner.py", "sort the widget"], capture_output=True, text=True, cwd=ROOT
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr  # no task given: no category known
    assert proc.stderr.strip().splitlines()[-1].startswith("error: cannot sort 'widget'")


def test_no_novel_objects_word_is_in_system_1s_vocabulary():
    """The vocabulary of training on id demos (03_policy.Vocab.build over their instructions) lacks every word
    that makes a novel object novel: "pear", "carrot", "sponge", and "red", "blue", "scrambled" of the shoe,
    cup and cube whose kind ("shoe", "cup", "cube") the training objects share, as the paper's traps do."""
    vocab = policy_lib.Vocab.build([scene("id", i, seed=1000)["instruction"] for i in range(300)])
    training_words = {w for name in S.TRAIN for w in policy_lib.Vocab.split(name)}
    assert training_words <= set(vocab.words)  # 300 demos saw every training object
    for name in S.NOVEL:
        novel_words = [w for w in policy_lib.Vocab.split(name) if w not in training_words]
        assert novel_words, name  # a novel name never reads as a training name
        assert not set(novel_words) & set(vocab.words), name
        assert vocab.unk_id in vocab.encode(f"sort the {name}", 8)


# --- The closed loop's per-object table ----------------------------------------------------------------
def test_the_result_counts_successes_and_trials_per_object(world):
    cfg = rollout.Config(task="sort", split="ood_object", episodes=3, seed=0)
    result = rollout.evaluate(cfg, rollout.ExpertAgent(), world)
    targets = [scene("ood_object", i)["target_object"] for i in range(3)]
    assert result["per_object"] == {
        n: {"successes": targets.count(n), "trials": targets.count(n)} for n in set(targets)
    }


def test_sort_demos_train_a_policy_that_never_saw_a_novel_word_and_the_loop_runs(tmp_path):
    """04_train.py on sort demos alone (--demos sort=2), then 05_rollout.py on ood_object with it."""
    run = lambda *args: subprocess.run(
        [sys.executable, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    done = run(
        "04_train.py",
        "--demos",
        "sort=2",
        "--steps",
        "2",
        "--log-every",
        "1",
        "--demos-dir",
        str(tmp_path / "demos"),
        "--out",
        str(tmp_path / "run"),
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (
        len(list((tmp_path / "demos_sort").glob("episode_*.npz"))) == 2 and not (tmp_path / "demos").exists()
    )
    policy, extra = policy_lib.load_checkpoint(str(tmp_path / "run" / "policy.pt"))
    novel_words = {w for n in S.NOVEL for w in policy_lib.Vocab.split(n)} - {
        w for n in S.TRAIN for w in n.split()
    }
    assert novel_words and not novel_words & set(policy.vocab.words)
    assert extra["demo_families"] == [dict(task="sort", count=2, seed=W.DEMO_SEED + 5)]  # its own seed family
    done = run(
        "05_rollout.py",
        "--policy",
        str(tmp_path / "run" / "policy.pt"),
        "--task",
        "sort",
        "--split",
        "ood_object",
        "--episodes",
        "1",
        "--max-steps",
        "10",
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert sum(t["trials"] for t in result["per_object"].values()) == 1 and result["planner_fallbacks"] == 0
