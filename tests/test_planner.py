"""Tests for 01_planner.py: decomposition, the Eq. 2 event detector, answer parsing with retries and
fallback, the OpenAI-compatible client against a real local HTTP server, and the CLI."""

import base64
import http.server
import importlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import ROOT, load

P = importlib.import_module("01_planner")
W = load("00_world")
SCRIPT = [sys.executable, "01_planner.py"]

# --- Rule-based decomposition ----------------------------------------------------------------
PICK_PLACE = ["pick up the red cube", "place the red cube in the blue tray"]
DECOMPOSITIONS = [
    ("pick up the red cube and place it in the blue tray", PICK_PLACE),
    ("put the red cube in the blue tray", PICK_PLACE),
    ("move the red cube to the blue tray", PICK_PLACE),
    ("Pick up the red cube, and put it into the blue tray.", PICK_PLACE),
    (
        "put the red cube in the blue tray, then put the yellow cube in the green tray",
        PICK_PLACE + ["pick up the yellow cube", "place the yellow cube in the green tray"],
    ),
    (
        "move the red cube to the blue tray and then move the pink cylinder to the navy tray",
        PICK_PLACE + ["pick up the pink cylinder", "place the pink cylinder in the navy tray"],
    ),
    (
        "put the red cube in the blue tray; put the lime cube in the cyan tray. "
        "put the brown cube in the gray tray",
        PICK_PLACE
        + [
            "pick up the lime cube",
            "place the lime cube in the cyan tray",
            "pick up the brown cube",
            "place the brown cube in the gray tray",
        ],
    ),
    # colours and objects the simulator never uses
    (
        "pick up the teal dodecahedron and put it on the silver plate",
        ["pick up the teal dodecahedron", "place the teal dodecahedron on the silver plate"],
    ),
    ("please grab the mug", ["pick up the mug"]),
    (
        "pick the orange cylinder up and drop it into the magenta tray",
        ["pick up the orange cylinder", "place the orange cylinder in the magenta tray"],
    ),
    (
        "place the purple cylinder onto the lime tray",
        ["pick up the purple cylinder", "place the purple cylinder on the lime tray"],
    ),
    ("stack the red cube on the blue cube", ["pick up the red cube", "place the red cube on the blue cube"]),
    ("move the cup to the table", ["pick up the cup", "place the cup on the table"]),
    (
        "pick up the salt and pepper shaker and put it in the basket",
        ["pick up the salt and pepper shaker", "place the salt and pepper shaker in the basket"],
    ),
    # manipulation verbs: the planner is general even though our world has no drawer
    ("close the drawer", ["close the drawer"]),
    ("open the microwave", ["open the microwave"]),
    (
        "pick up the apple, open the drawer, and put the apple in the drawer",
        ["pick up the apple", "open the drawer", "place the apple in the drawer"],
    ),
    (
        "pick up the spoon, scoop the beans from the left bowl, then pour them into the right bowl",
        ["pick up the spoon", "scoop the beans from the left bowl", "pour them into the right bowl"],
    ),
]


@pytest.mark.parametrize("instruction,expected", DECOMPOSITIONS)
def test_decompose(instruction, expected):
    assert P.decompose(instruction) == expected


@pytest.mark.parametrize("bad", ["", "dance a little", "place it in the blue tray", "put the red cube"])
def test_decompose_rejects_with_the_understood_forms(bad):
    with pytest.raises(ValueError, match="put the X in the Y"):
        P.decompose(bad)


@pytest.mark.parametrize(
    "subtask,expected",
    [
        ("pick up the red cube", ("pick", "red cube", None)),
        ("place the red cube in the blue tray", ("place", "red cube", "blue tray")),
        ("close the drawer", ("other", "drawer", None)),
        ("pour them into the right bowl", ("other", "right bowl", None)),
    ],
)
def test_subtask_targets_follow_the_output_rules(subtask, expected):
    assert P.subtask_targets(subtask) == expected


# --- Eq. 2: event detector on hand-made sequences --------------------------------------------
def fires(detector, grip=None, z=None):
    n = len(grip if grip is not None else z)
    grip, z = grip or [0.0] * n, z or [0.0] * n
    return [i for i in range(n) if detector.update(grip[i], z[i])]


def test_gripper_events_fire_once_per_change_after_the_debounce():
    # new state held for 2 steps -> fires on its second step
    assert fires(P.EventDetector("gripper", debounce=2), grip=[0, 0, 1, 1, 1, 0, 0, 0]) == [3, 6]
    assert fires(P.EventDetector("gripper", debounce=1), grip=[0, 1, 1, 0]) == [1, 3]
    assert fires(P.EventDetector("gripper", debounce=3), grip=[0, 1, 1, 1, 1]) == [3]


def test_a_flicker_shorter_than_the_debounce_does_not_fire_twice():
    det = P.EventDetector("gripper", debounce=2)
    assert fires(det, grip=[0, 0, 1, 0, 0, 0]) == []  # a one-step flicker never counts
    det.reset()
    assert fires(det, grip=[0, 1, 1, 0, 1, 1, 1]) == [2]  # closes, flickers open once, stays closed
    det.reset()
    assert fires(det, grip=[0, 0.3, 0.3, 0.3]) == []  # |0.3 - 0| < eps = 0.5


def test_z_rise_fires_once_per_lift_and_rearms_after_a_descent():
    z = [0.20, 0.12, 0.05, 0.05, 0.08, 0.10, 0.12, 0.20, 0.30, 0.25, 0.12, 0.05, 0.07, 0.12, 0.15]
    # lowest 0.05; 0.10 is the first step > 0.04 above it, 0.12 the second -> fires at 6; the lift
    # continues to 0.30 without firing; descending re-arms; 0.12, 0.15 after the new low -> 14
    assert fires(P.EventDetector("z_rise", debounce=2), z=z) == [6, 14]
    with pytest.raises(ValueError):
        P.EventDetector("force")


def test_each_mode_keeps_its_own_named_state():
    """The gripper mode's state is the accepted state and the steps a new one is pending, the
    z_rise mode's the lowest point and (after a fire) the peak; no field means two things."""
    det = P.EventDetector("gripper", debounce=2)
    fires(det, grip=[0, 0, 1, 1, 0])
    assert (det.accepted_state, det.pending_steps) == (1.0, 1)  # closed accepted; open seen once
    det = P.EventDetector("z_rise", debounce=2)
    fires(det, z=[0.20, 0.05, 0.10, 0.12, 0.30])
    assert det.lowest_z == pytest.approx(0.05) and det.peak_z == pytest.approx(
        0.30
    )  # fired at 0.12, then rose
    fires(det, z=[0.20])  # 0.10 below the peak: re-armed from here
    assert det.peak_z is None and det.lowest_z == pytest.approx(0.20)


def test_gripper_phi_tells_holding_from_closed_on_nothing():
    assert P.gripper_phi(0.0, 0.08) == P.OPEN and P.gripper_phi(1.0, 0.045) == P.HOLDING
    assert P.gripper_phi(1.0, 0.001) == P.EMPTY  # fingers closed on air
    assert (
        P.gripper_phi(1.0) == P.HOLDING and P.gripper_phi(0.0) == P.OPEN
    )  # no width: the paper's two states
    # a held object slipping out of the closed hand is an Eq. 2 event like any gripper change
    states = [P.gripper_phi(1.0, w) for w in (0.045, 0.045, 0.045, 0.0, 0.0)]
    assert fires(P.EventDetector("gripper", debounce=2), grip=states) == [4]


# --- Prompts and the stub VLM ------------------------------------------------------------------
def grasp_prompt(**measured):
    """The completion prompt of "put the red cube in the blue tray" just after the gripper closed, during the
    pick; `measured`: completion_prompt's rise_m or finger_width_m."""
    return P.completion_prompt(
        "put the red cube in the blue tray",
        "pick up the red cube",
        "place the red cube in the blue tray",
        True,
        ("open", "closed"),
        **measured,
    )


def test_prompts_carry_the_sections_of_the_paper_tables():
    d = P.decomposition_prompt("close the drawer")
    assert "close the drawer" in d and '"subtasks"' in d and "pick" in d and "manipulation" in d
    c = P.completion_prompt(
        "put the red cube in the blue tray",
        "place the red cube in the blue tray",
        None,
        False,
        ("closed", "open"),
    )
    for part in (
        "Image A",
        "Image B",
        "None (this is the last subtask)",
        "LEFT_GRIPPER = open",
        "RIGHT_GRIPPER",
        "GRIPPER STATE CHANGE DETECTED",
        "LEFT_GRIPPER: closed -> open",
        '"decision"',
    ):
        assert part in c
    assert "GRIPPER STATE CHANGE" not in P.completion_prompt("t", "pick up the red cube", None, False)


@pytest.mark.parametrize(
    "current,nxt,change,decision,obj,loc",
    [
        (
            "pick up the red cube",
            "place the red cube in the blue tray",
            ("open", "closed"),
            "proceed",
            "red cube",
            "blue tray",
        ),
        (
            "pick up the red cube",
            "place the red cube in the blue tray",
            ("closed", "open"),
            "continue",
            "red cube",
            None,
        ),
        ("pick up the red cube", "place the red cube in the blue tray", None, "continue", "red cube", None),
        (
            "place the red cube in the blue tray",
            "pick up the yellow cube",
            ("closed", "open"),
            "proceed",
            "yellow cube",
            None,
        ),
        ("place the red cube in the blue tray", None, ("closed", "open"), "proceed", "red cube", "blue tray"),
        ("close the drawer", None, ("closed", "open"), "proceed", "drawer", None),
    ],
)
def test_stub_reads_the_prompt_and_answers_in_the_paper_format(current, nxt, change, decision, obj, loc):
    prompt = P.completion_prompt(
        "some task", current, nxt, change is not None and change[1] == "closed", change
    )
    answer = json.loads(P.StubVLM()(prompt, []))
    assert set(answer) == {"reasoning", "decision", "target_object", "target_location"}
    assert (answer["decision"], answer["target_object"], answer["target_location"]) == (decision, obj, loc)
    instruction = "put the red cube in the blue tray, then close the drawer"
    assert json.loads(P.StubVLM()(P.decomposition_prompt(instruction), [])) == {
        "subtasks": P.decompose(instruction)
    }


# --- The planner loop ---------------------------------------------------------------------------
FRAME = np.zeros((224, 224, 3), np.uint8)


def run(planner, grips, zs=None):
    zs = zs or [0.1] * len(grips)
    return [planner.step(np.full_like(FRAME, t), g, z) for t, (g, z) in enumerate(zip(grips, zs))]


def summary(out):
    return (
        None
        if out is None
        else (out.subtask_index, out.target_object, out.target_location, out.advanced, out.done)
    )


def test_single_step_task_invokes_the_planner_at_start_and_on_each_event():
    planner = P.Planner("pick up the red cube and place it in the blue tray")
    outs = run(planner, [0, 0, 1, 1, 1, 0, 1, 1, 0, 0, 0, 1, 1])
    assert [summary(o) for o in outs] == [
        (0, "red cube", None, False, False),
        None,
        None,
        (1, "red cube", "blue tray", True, False),
        None,
        None,
        None,
        None,
        None,
        (1, "red cube", "blue tray", True, True),
        None,
        None,
        None,
    ]  # done: later events are ignored
    assert planner.calls == 3 and planner.current.done
    planner.reset()
    assert planner.calls == 0 and planner.current is None
    assert [summary(o) for o in run(planner, [0, 0, 1, 1, 1, 0, 1, 1, 0, 0, 0])] == [
        summary(o) for o in outs[:11]
    ]


def test_two_step_chain_walks_through_four_subtasks():
    planner = P.Planner("put the red cube in the blue tray, then put the yellow cube in the green tray")
    outs = [o for o in run(planner, [0, 1, 1, 0, 0, 1, 1, 0, 0]) if o is not None]
    assert [summary(o) for o in outs] == [
        (0, "red cube", None, False, False),
        (1, "red cube", "blue tray", True, False),
        (2, "yellow cube", None, True, False),
        (3, "yellow cube", "green tray", True, False),
        (3, "yellow cube", "green tray", True, True),
    ]
    assert [o.subtask for o in outs[:4]] == planner.subtasks


def test_a_change_that_does_not_end_the_subtask_continues():
    planner = P.Planner("put the red cube in the blue tray")
    outs = run(planner, [1, 1, 0, 0])  # starts closed; opening does not complete a pick
    assert summary(outs[3]) == (0, "red cube", None, False, False) and planner.calls == 2


class RecordingVLM:
    """Answers like the stub (or from a script) and records what the planner sent."""

    def __init__(self, answers=()):
        self.answers, self.prompts, self.images = list(answers), [], []

    def __call__(self, prompt, images):
        if prompt.startswith("Task description:"):
            return P.StubVLM()(prompt, images)
        self.prompts.append(prompt)
        self.images.append([int(im[0, 0, 0]) for im in images])
        answer = self.answers.pop(0) if self.answers else P.StubVLM()(prompt, images)
        if isinstance(answer, Exception):
            raise answer
        return answer


def test_image_a_is_the_frame_where_the_subtask_started():
    vlm = RecordingVLM()
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    run(planner, [0, 0, 0, 1, 1, 1, 0, 0])  # frame t is filled with the value t
    assert vlm.images == [[0, 0], [0, 4], [4, 7]]  # (Image A, Image B) per call
    assert "LEFT_GRIPPER: open -> closed" in vlm.prompts[1]


GOOD = '{"reasoning": "r", "decision": "continue", "target_object": "red cube", "target_location": null}'


@pytest.mark.parametrize(
    "messy",
    [
        "Sure! Here is my answer: " + GOOD + " Hope this helps.",
        "```json\n" + GOOD + "\n```",
        "<think>is {this} done?</think>" + GOOD,
        GOOD.replace('"continue"', '"Continue"').replace('"red cube"', '"The Red Cube"'),
        GOOD.replace("null", '"blue tray"'),  # a location on a pick subtask is dropped, not an error
    ],
)
def test_messy_but_valid_answers_are_accepted_first_time(messy):
    vlm = RecordingVLM([messy])
    out = P.Planner("put the red cube in the blue tray", vlm=vlm).step(FRAME, 0.0, 0.1)
    assert summary(out) == (0, "red cube", None, False, False) and len(vlm.prompts) == 1


@pytest.mark.parametrize(
    "invalid",
    [
        '{"reasoning": "r", "target_object": "red cube", "target_location": null}',  # no decision
        '{"decision": "continue", "target_location": null}',  # no target_object
        '{"decision": "continue", "target_object": "red cube"}',  # no target_location
        GOOD.replace('"continue"', '"maybe"'),  # wrong decision word
        '{"decision": continue, "target_object": red cube}',  # invalid JSON
        "I cannot tell from these images.",
        # place without a location
        '{"decision": "proceed", "target_object": "red cube", "target_location": null}',
    ],
)
def test_invalid_answers_are_retried(invalid):
    vlm = RecordingVLM([invalid, GOOD])
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    assert summary(planner.step(FRAME, 0.0, 0.1)) == (0, "red cube", None, False, False)
    assert len(vlm.prompts) == 2 and planner.log[-1]["source"] == "vlm"


def test_after_bounded_retries_the_rule_based_answer_is_used():
    vlm = RecordingVLM(["nonsense"] * 3 + [P.VLMError("server down")])
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm, retries=2)
    with pytest.warns(UserWarning, match="rule-based"):
        first = planner.step(FRAME, 0.0, 0.1)
    assert len(vlm.prompts) == 3 and summary(first) == (0, "red cube", None, False, False)
    planner.step(FRAME, 1.0, 0.1)
    with pytest.warns(UserWarning, match="server down"):  # a VLM error falls back at once
        out = planner.step(FRAME, 1.0, 0.1)
    assert len(vlm.prompts) == 4 and summary(out) == (1, "red cube", "blue tray", True, False)
    assert [entry["source"] for entry in planner.log] == ["rule", "rule"]


# --- A grasp is judged by the finger opening, not by "closed" alone -----------------------
OPEN_M, CUBE_M, AIR_M = 0.08, 0.045, 0.0  # the finger openings 00_world measures


def run_with_widths(planner, rows):
    """rows of (gripper_closed, finger_width_m) -> the planner output of each step."""
    return [planner.step(np.full_like(FRAME, t), g, 0.1, w) for t, (g, w) in enumerate(rows)]


def test_a_grasp_that_closes_on_air_continues_and_keeps_the_pick():
    vlm = RecordingVLM()
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    rows = [(0, OPEN_M)] * 2 + [(1, AIR_M)] * 3 + [(0, OPEN_M)] * 3 + [(1, CUBE_M)] * 3 + [(0, OPEN_M)] * 2
    outs = [summary(o) for o in run_with_widths(planner, rows) if o is not None]
    assert outs == [
        (0, "red cube", None, False, False),  # t = 0
        (0, "red cube", None, False, False),  # closed on air: the pick goes on (the crosshair stays)
        (0, "red cube", None, False, False),  # reopened: still picking
        (1, "red cube", "blue tray", True, False),  # closed on the cube: proceed
        (1, "red cube", "blue tray", True, True),
    ]
    assert [e["decision"] for e in planner.log] == ["continue", "continue", "continue", "proceed", "proceed"]
    assert (
        "LEFT_FINGER_OPENING = 0.000 m" in vlm.prompts[1] and "LEFT_GRIPPER: open -> closed" in vlm.prompts[1]
    )
    assert "LEFT_FINGER_OPENING = 0.045 m" in vlm.prompts[3]
    # the judgement from "closed" alone, for contrast: the same trace without widths proceeds on air
    blind = P.Planner("put the red cube in the blue tray")
    assert summary(run(blind, [g for g, _ in rows])[3]) == (1, "red cube", "blue tray", True, False)


def test_a_drop_while_placing_goes_back_to_the_pick():
    vlm = RecordingVLM()
    planner = P.Planner(
        "put the red cube in the blue tray, then put the yellow cube in the green tray", vlm=vlm
    )
    rows = [(0, OPEN_M)] * 2 + [(1, CUBE_M)] * 3 + [(1, AIR_M)] * 3 + [(0, OPEN_M)] * 2 + [(1, CUBE_M)] * 2
    outs = run_with_widths(planner, rows)
    assert summary(outs[3]) == (1, "red cube", "blue tray", True, False)  # grasped: placing
    assert summary(outs[6]) == (
        0,
        "red cube",
        None,
        False,
        False,
    )  # it fell out of the closed hand: pick again
    # the VLM is asked again whether the pick is finished, and sees the hand close on nothing
    assert (
        "Current subtask: pick up the red cube" in vlm.prompts[2]
        and "LEFT_GRIPPER: closed -> closed" in vlm.prompts[2]
    )
    assert vlm.images[2] == [3, 6]  # Image A: the frame where placing began (the cube still in the hand)
    assert summary(outs[9]) == (0, "red cube", None, False, False)  # reopening does not finish a pick
    assert summary(outs[11]) == (1, "red cube", "blue tray", True, False)  # grasped again
    assert planner.calls == 5 and [o is not None for o in outs].count(True) == 5


def test_after_done_a_dropped_pick_is_taken_up_again():
    planner = P.Planner("pick up the red cube")
    rows = [(0, OPEN_M)] * 2 + [(1, CUBE_M)] * 3 + [(1, AIR_M)] * 2 + [(0, OPEN_M)] * 2 + [(1, CUBE_M)] * 2
    outs = run_with_widths(planner, rows)
    assert summary(outs[3]) == (0, "red cube", None, True, True)  # the only subtask: done on the grasp
    assert summary(outs[6]) == (0, "red cube", None, False, False)  # dropped: not done any more
    assert summary(outs[8]) == (0, "red cube", None, False, False) and summary(outs[10]) == (
        0,
        "red cube",
        None,
        True,
        True,
    )
    assert planner.current.done and planner.calls == 5


def test_after_done_a_place_ignores_later_events_that_lose_nothing():
    planner = P.Planner("put the red cube in the blue tray")
    rows = [(0, OPEN_M)] * 2 + [(1, CUBE_M)] * 2 + [(0, OPEN_M)] * 2 + [(1, AIR_M)] * 2 + [(0, OPEN_M)] * 2
    outs = run_with_widths(planner, rows)
    assert outs[5].done and all(o is None for o in outs[6:])  # closing on air after the task is no failure
    assert planner.calls == 3


@pytest.mark.parametrize("width,decision", [(0.001, "continue"), (0.045, "proceed"), (None, "proceed")])
def test_stub_judges_a_grasp_by_the_finger_opening(width, decision):
    prompt = grasp_prompt(finger_width_m=width)
    assert ("LEFT_FINGER_OPENING = " in prompt) == (width is not None)
    assert json.loads(P.StubVLM()(prompt, []))["decision"] == decision


# --- Fallbacks are counted; only what a VLM call can raise is caught --------------------
@pytest.mark.parametrize(
    "error",
    [
        urllib.error.URLError("refused"),
        TimeoutError("slow"),
        socket.timeout("slow"),
        ConnectionResetError("reset"),
        json.JSONDecodeError("bad", "x", 0),
        P.VLMError("server down"),
    ],
)
def test_a_failed_vlm_call_falls_back_and_is_counted(error):
    vlm = RecordingVLM([error, error])
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    assert planner.fallbacks == 0  # the decomposition came from the stub
    with pytest.warns(UserWarning, match="rule-based"):
        planner.step(FRAME, 0.0, 0.1)
        planner.step(FRAME, 1.0, 0.1)
        out = planner.step(FRAME, 1.0, 0.1)
    assert summary(out) == (1, "red cube", "blue tray", True, False) and planner.fallbacks == 2
    planner.step(FRAME, 1.0, 0.1)
    assert planner.fallbacks == 2  # no call, no fallback


def test_a_failed_decomposition_counts_as_a_fallback():
    def dead(prompt, images):
        raise urllib.error.URLError("refused")

    with pytest.warns(UserWarning, match="rule-based"):
        planner = P.Planner("put the red cube in the blue tray", vlm=dead)
        planner.step(FRAME, 0.0, 0.1)
    assert planner.decomposition_source == "rule" and planner.fallbacks == 2


@pytest.mark.parametrize("bug", [TypeError("bad argument"), AttributeError("no such field"), KeyError("x")])
def test_a_bug_in_our_code_is_not_swallowed(bug):
    vlm = RecordingVLM([bug])
    planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    with pytest.raises(type(bug)):
        planner.step(FRAME, 0.0, 0.1)


def test_a_failed_png_encoding_is_an_error_not_an_empty_image(monkeypatch):
    monkeypatch.setattr(P.cv2, "imencode", lambda *args, **kwargs: (False, None))
    with pytest.raises(RuntimeError, match="imencode"):
        P.OpenAIVLM.png_data_url(FRAME)


def test_first_json_object():
    assert P.first_json_object('a {"x": {"y": 1}} b {"z": 2}') == {"x": {"y": 1}}
    assert P.first_json_object('{not json} [1, 2] {"ok": true}') == {"ok": True}
    assert P.first_json_object("no json here") is None and P.first_json_object(None) is None


def test_z_rise_planner_on_a_tool_use_trace():
    planner = P.Planner(
        "pick up the spoon, scoop the beans from the left bowl, then pour them into the right bowl",
        event="z_rise",
    )
    rows = P.simulated_trace(planner.subtasks)
    outs = [o for o in run(planner, [r[0] for r in rows], [r[1] for r in rows]) if o is not None]
    assert [o.subtask_index for o in outs] == [0, 1, 2, 2] and outs[-1].done


def test_a_rise_prompt_tells_the_vlm_that_a_held_tool_keeps_the_gripper_closed():
    """Tool use: with a rise as the notice, a real VLM is told to judge progress from the images and the rise,
    since the gripper stays closed on the tool; the paper's sections stay, and a gripper-event prompt says
    nothing of it."""
    rise = P.completion_prompt(
        "t",
        "pick up the yellow basket",
        "place the yellow basket in the red bin",
        True,
        None,
        rise_m=0.061,
        finger_width_m=0.022,
    )
    for part in (
        "Image A",
        "Image B",
        "LEFT_GRIPPER = closed",
        "LEFT_FINGER_OPENING = 0.022 m",
        '"decision"',
        "END EFFECTOR RISE DETECTED: the gripper rose 0.061 m",
        "stays closed on a held tool",
        "judge progress from the images and this rise, not from the gripper state",
    ):
        assert part in rise
    grip = P.completion_prompt(
        "t", "pick up the red cube", "place the red cube in the blue tray", True, ("open", "closed")
    )
    assert "RISE" not in grip and "held tool" not in grip


HOOK_PICK, BASKET_PICK = "pick up the hook", "pick up the yellow basket"
BASKET_PLACE = "place the yellow basket in the red bin"


@pytest.mark.parametrize(
    "current, nxt, change, width, decision, obj, loc",
    [
        (
            HOOK_PICK,
            BASKET_PICK,
            ("open", "closed"),
            0.022,
            "proceed",
            "yellow basket",
            None,
        ),  # the lift: the hook held
        (
            HOOK_PICK,
            BASKET_PICK,
            ("open", "closed"),
            0.0,
            "continue",
            "hook",
            None,
        ),  # a miss: closed on air, then rose
        (
            HOOK_PICK,
            BASKET_PICK,
            ("closed", "closed"),
            0.022,
            "proceed",
            "yellow basket",
            None,
        ),  # the retry after a miss
        (
            BASKET_PICK,
            BASKET_PLACE,
            None,
            0.022,
            "proceed",
            "yellow basket",
            "red bin",
        ),  # the hook lifted the basket
        (
            BASKET_PLACE,
            None,
            None,
            0.022,
            "proceed",
            "yellow basket",
            "red bin",
        ),  # set down, the hook drawn out, risen
    ],
)
def test_the_stub_judges_a_held_tools_rises(current, nxt, change, width, decision, obj, loc):
    """z_rise events on the hook task (tasks/hook.py): the first rise ends the hook's pick if the hand holds
    it (the gripper closed since the last call, on the hook, not on air); later rises, with the gripper closed
    on the hook all along (no change), each end a subtask."""
    prompt = P.completion_prompt("some task", current, nxt, True, change, rise_m=0.06, finger_width_m=width)
    answer = json.loads(P.StubVLM()(prompt, []))
    assert (answer["decision"], answer["target_object"], answer["target_location"]) == (decision, obj, loc)


def test_a_step_without_an_event_never_asks_the_vlm_nor_renders_the_frame():
    asked, rendered = [], []
    stub = P.StubVLM()
    planner = P.Planner(
        "put the red cube in the blue tray", lambda prompt, images: asked.append(1) or stub(prompt, images)
    )
    asked.clear()  # the decomposition at construction
    frame = lambda: (
        rendered.append(1) or FRAME
    )  # a closed loop passes the frame as a function (00_world renders on read)
    planner.step(frame, 0.0, 0.2)  # t = 0: always a call, on Image A
    for _ in range(50):
        planner.step(frame, 0.0, 0.2)  # the gripper stays open: no event
    assert planner.calls == 1 and len(asked) == 1 and len(rendered) == 1


def test_the_bench_charges_the_vlm_to_each_call_and_nothing_to_a_quiet_step(root):
    """tools/bench.py's planner timing against a VLM whose cost is known: every answer takes 20 ms."""
    sys.path.insert(0, os.path.join(root, "tools"))
    bench = importlib.import_module("bench")
    stub = P.StubVLM()
    slow_vlm = lambda prompt, images: time.sleep(0.02) or stub(prompt, images)
    per_call_s, per_step_s = bench.time_planner(
        P.Planner("put the red cube in the blue tray", slow_vlm), FRAME, 5
    )
    assert (
        0.02 <= per_call_s < 0.2
    )  # one VLM answer per call (t = 0 after each reset), plus the planner's own work
    assert per_step_s < 0.005  # without an event the VLM is never asked


# --- OpenAIVLM against a real HTTP server on 127.0.0.1 ----------------------------------------
@pytest.fixture
def server():
    """Records every request; answers from `script` (an HTTP status, or "sleep"), else like a chatty
    VLM: the stub's answer to the prompt it received, wrapped in prose and a code fence."""
    state = SimpleNamespace(requests=[], script=[])

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            state.requests.append(
                {"path": self.path, "auth": self.headers.get("Authorization"), "body": body}
            )
            action = state.script.pop(0) if state.script else None
            if action == "sleep":
                time.sleep(1.0)  # longer than the client's timeout
            if action == "junk":  # valid JSON, but not a chat completion
                data = b'{"result": "ok"}'
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)
                return
            if isinstance(action, int):
                self.send_error(action)
                return
            parts = body["messages"][0]["content"]
            reply = "Here you go:\n```json\n" + P.StubVLM()(parts[0]["text"], parts[1:]) + "\n```"
            data = json.dumps({"choices": [{"message": {"role": "assistant", "content": reply}}]}).encode()
            try:
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)
            except OSError:
                pass  # the client gave up (timeout test)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    state.url = f"http://127.0.0.1:{httpd.server_address[1]}/v1"
    yield state
    httpd.shutdown()
    httpd.server_close()


def decode_png(url):
    assert url.startswith("data:image/png;base64,")
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def test_openai_request_has_the_chat_completions_shape(server, monkeypatch):
    monkeypatch.setenv("VP_VLA_API_KEY", "sk-test")
    rng = np.random.default_rng(0)
    image_a, image_b = (rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2))
    prompt = grasp_prompt()
    answer = P.OpenAIVLM(server.url, model="test-model", retries=0)(prompt, [image_a, image_b])
    assert (
        P.parse_completion(answer, {"continue": "pick", "proceed": "place"})["target_location"] == "blue tray"
    )
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions" and request["auth"] == "Bearer sk-test"
    assert request["body"]["model"] == "test-model"
    text, *images = request["body"]["messages"][0]["content"]
    assert text == {"type": "text", "text": prompt} and [p["type"] for p in images] == ["image_url"] * 2
    assert np.array_equal(decode_png(images[0]["image_url"]["url"]), image_a)  # PNG is lossless, RGB kept
    assert np.array_equal(decode_png(images[1]["image_url"]["url"]), image_b)


def test_openai_retries_a_500_but_not_a_404(server, monkeypatch):
    monkeypatch.delenv("VP_VLA_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    vlm = P.OpenAIVLM(server.url.removesuffix("/v1"), retries=2, backoff_s=0.0)  # "/v1" is added
    server.script = [500]
    assert P.parse_subtasks(vlm(P.decomposition_prompt("close the drawer"), [])) == ["close the drawer"]
    assert len(server.requests) == 2 and server.requests[0]["auth"] is None
    assert server.requests[1]["path"] == "/v1/chat/completions"
    server.script = [404]
    with pytest.raises(RuntimeError, match="HTTP 404"):
        vlm("x", [])
    assert len(server.requests) == 3


def test_openai_reply_of_another_shape_is_a_vlm_error_and_falls_back(server):
    server.script = ["junk"] * 4
    vlm = P.OpenAIVLM(server.url, retries=1, backoff_s=0.0)
    with pytest.raises(P.VLMError, match="KeyError"):
        vlm("x", [])
    with pytest.warns(UserWarning, match="rule-based"):
        planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
    assert planner.decomposition_source == "rule" and planner.fallbacks == 1 and len(server.requests) == 4


def test_a_png_that_cannot_be_encoded_surfaces_from_the_planner(server, monkeypatch):
    planner = P.Planner("put the red cube in the blue tray", vlm=P.OpenAIVLM(server.url, retries=0))
    monkeypatch.setattr(P.cv2, "imencode", lambda *args, **kwargs: (False, None))
    with pytest.raises(RuntimeError, match="imencode"):  # a bug of ours, not a dead server: no fallback
        planner.step(FRAME, 0.0, 0.1)


def test_openai_timeout_falls_back_to_the_rule_based_answer(server):
    server.script = ["sleep"] * 4  # 2 attempts for the decomposition, 2 for the first step
    vlm = P.OpenAIVLM(server.url, timeout_s=0.2, retries=1, backoff_s=0.0)
    with pytest.warns(UserWarning, match="rule-based"):
        planner = P.Planner("put the red cube in the blue tray", vlm=vlm)
        out = planner.step(FRAME, 0.0, 0.1)
    assert planner.subtasks == PICK_PLACE and summary(out) == (0, "red cube", None, False, False)
    assert len(server.requests) == 4 and planner.log[-1]["source"] == "rule"


def test_planner_closed_loop_over_http_matches_the_stub(server):
    instruction = "put the red cube in the blue tray, then put the yellow cube in the green tray"
    grips = [0, 1, 1, 0, 0, 1, 1, 0, 0]
    remote = P.Planner(instruction, vlm=P.OpenAIVLM(server.url, retries=0))
    assert [summary(o) for o in run(remote, grips)] == [
        summary(o) for o in run(P.Planner(instruction), grips)
    ]
    assert remote.decomposition_source == "vlm" and {e["source"] for e in remote.log} == {"vlm"}


# --- CLI -----------------------------------------------------------------------------------------
def cli(root, *args):
    return subprocess.run(SCRIPT + list(args), cwd=root, capture_output=True, text=True, timeout=60)


def subtasks_of(stdout):
    return json.loads(stdout[: stdout.index("trace")])["subtasks"]


def test_cli_single_and_two_step(root):
    single = cli(root, "pick up the red cube and place it in the blue tray")
    assert single.returncode == 0 and subtasks_of(single.stdout) == PICK_PLACE
    assert "planner invoked 3 times" in single.stdout and "DONE" in single.stdout
    double = cli(root, "put the red cube in the blue tray, then put the yellow cube in the green tray")
    assert double.returncode == 0 and len(subtasks_of(double.stdout)) == 4
    assert "planner invoked 5 times" in double.stdout


def test_cli_bad_input_exits_2_with_one_line(root):
    bad = cli(root, "dance a little")
    assert bad.returncode == 2 and bad.stdout == "" and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "put the X in the Y" in bad.stderr
    assert cli(root, "--event", "force").returncode == 2


def test_cli_with_the_openai_client(server, root):
    out = cli(
        root,
        "move the red cube to the blue tray",
        "--vlm",
        "openai",
        "--base-url",
        server.url,
        "--model",
        "served-model",
        "--event",
        "z_rise",
    )
    assert out.returncode == 0 and "DONE" in out.stdout, out.stderr
    assert {r["body"]["model"] for r in server.requests} == {"served-model"}


# --- World knowledge comes from the task: the planner itself knows no categories ----------------------------
def test_the_planner_of_a_task_without_categories_knows_none_and_its_prompt_says_nothing_of_them():
    """Sorting's table reaches the stub only through the task (tasks/sort.py's TASK.knowledge): planning any
    other task, the planner has no category table and its decomposition prompt no rule about categories."""
    tasks_lib = load("tasks")
    for name in tasks_lib.TASKS:
        knowledge = tasks_lib.get(name).TASK.knowledge
        scene = tasks_lib.get(name).sample("id", load("00_world").episode_rng(0, 0))
        prompt = P.decomposition_prompt(scene["instruction"], knowledge)
        planner = P.Planner(scene["instruction"], knowledge=knowledge)
        assert planner.decomposition_source == "vlm"
        if name == "sort":
            assert "category" in prompt and planner.vlm.knowledge["category_of"]
            continue
        assert "categor" not in prompt.lower() and "sort" not in prompt.lower(), name
        assert not planner.vlm.knowledge, name
    source = open(os.path.join(ROOT, "01_planner.py")).read()
    assert "banana" not in source and "recyclables" not in source  # no category table of its own
    with pytest.raises(W.UserError, match="cannot sort 'banana'"):  # with no task's knowledge: no category
        P.Planner("sort the banana")
