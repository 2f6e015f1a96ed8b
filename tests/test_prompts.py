"""Tests of 02_prompts.py, each against an independent oracle (a numpy formula, a hand-drawn
pixel pattern, a hand-made episode, pybullet's own projection)."""

import importlib
import inspect
import subprocess
import sys

import cv2
import numpy as np
import pytest

P = importlib.import_module("02_prompts")
tasks_lib = importlib.import_module("tasks")


# --- binning ---------------------------------------------------------------------------------
def test_binning_matches_interval_search():
    size = 224
    edges = np.arange(1001) * size / 1000  # bin b covers [edges[b], edges[b+1])
    v = np.concatenate([np.linspace(-30, 260, 5001), [0, 0.2239, 0.2241, 111.9, 223, 223.99, 224, 1e6]])
    v = v[np.abs(v[:, None] - edges[1:-1]).min(1) > 1e-9]  # exactly on an edge, float rounding decides
    oracle = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, 999)
    assert np.array_equal(P.to_bin(v, size), oracle)
    assert (P.to_bin(0), P.to_bin(223), P.to_bin(224), P.to_bin(-3.0), P.to_bin(400)) == (0, 995, 999, 0, 999)
    assert isinstance(P.to_bin(5.0), int)


def test_unbinning_is_bin_centre_and_round_trips():
    b = np.arange(1000)
    edges = np.arange(1001) * 224 / 1000
    assert np.allclose(P.from_bin(b, 224), (edges[:-1] + edges[1:]) / 2)
    assert np.array_equal(P.to_bin(P.from_bin(b)), b)
    v = np.random.default_rng(0).uniform(0, 224, 1000)
    assert np.abs(P.from_bin(P.to_bin(v)) - v).max() <= 224 / 2000 + 1e-9
    assert P.from_bin(0, 64) == pytest.approx(0.032)


def test_grounding_json_is_the_papers_string():
    s = P.grounding_json((112.0, 0.0), (0, 10, 223, 300))
    assert s == (
        '[{"point_2d": [500, 0], "label": "target_object"}, '
        '{"bbox_2d": [0, 44, 995, 999], "label": "target_location"}]'
    )
    assert (
        P.grounding_json(None, (0, 0, 10, 10)) == '[{"bbox_2d": [0, 0, 44, 44], "label": "target_location"}]'
    )
    assert P.grounding_json((1, 1), None) == '[{"point_2d": [4, 4], "label": "target_object"}]'
    assert P.grounding_json() == "[]"
    point, box = P.parse_grounding_json(s)
    assert point == pytest.approx((112.112, 0.112)) and box[3] == pytest.approx(223.888)


# --- tokenizer ---------------------------------------------------------------------------------
def random_targets(n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        point = tuple(rng.uniform(-10, 234, 2)) if rng.random() < 0.7 else None
        box = (
            tuple(np.sort(rng.uniform(-10, 234, (2, 2)), axis=0).T.reshape(-1)[[0, 2, 1, 3]])
            if rng.random() < 0.7
            else None
        )
        yield point, box


def test_tokenizer_round_trip_on_random_targets():
    tok = P.GroundingTokenizer()
    assert tok.vocab_size == 1010 and len({tok.pad_id, tok.bos_id, tok.eos_id}) == 3
    for point, box in random_targets(200):
        s = P.grounding_json(point, box)
        ids = tok.encode(s)
        assert ids[0] == tok.bos_id and ids[-1] == tok.eos_id and len(ids) <= tok.max_len
        assert all(0 <= i < tok.vocab_size for i in ids)
        assert tok.decode(ids) == s
        assert tok.decode(ids + [tok.pad_id] * 5) == s  # padding after <eos> is ignored
        if point is not None:  # one token per coordinate: the point's bins are ids 3 and 5
            assert [ids[3] - tok.first_bin_id, ids[5] - tok.first_bin_id] == P.to_bin(point).tolist()
    assert len(tok.encode(P.grounding_json((1, 1), (1, 1, 2, 2)))) == 19


def test_tokenizer_malformed_ids_give_none():
    tok = P.GroundingTokenizer()
    ids = tok.encode(P.grounding_json((50, 60), (10, 20, 30, 40)))
    body = ids[1:-1]
    for k in range(len(body)):  # every truncation
        assert tok.decode([tok.bos_id] + body[:k] + [tok.eos_id]) is None
    bad = [
        [],
        [tok.bos_id, tok.eos_id],
        [tok.bos_id, 5000, tok.eos_id],
        [-1],
        ids[:4] + [tok.pad_id] + ids[4:],  # pad inside
        ids[:4] + [ids[3]] + ids[4:],  # two bin tokens in a row spell "223223"-like numbers
        ids[:1] + body[8:-1] + [ids[2]] + body[1:7] + body[-1:] + ids[-1:],  # box before point
        [tok.bos_id] + body[:8] + body[:8][1:] + body[-1:] + [tok.eos_id],
    ]  # two points
    for b in bad:
        assert tok.decode(b) is None, b
    rng = np.random.default_rng(1)
    for _ in range(500):  # random ids never raise
        tok.decode(rng.integers(-5, tok.vocab_size + 5, rng.integers(0, 25)).tolist())
    with pytest.raises(ValueError):
        tok.encode('[{"point_2d": [07, 1], "label": "target_object"}]')  # a spelling decode cannot give back


# --- grounding -----------------------------------------------------------------------------------
def test_ground_sim_on_a_synthetic_segmentation():
    seg = np.full((224, 224), -1, np.int32)
    seg[50:60, 100:120] = 7
    seg[0:5, 0:5] = 2  # another body
    mask, score = P.ground_sim("red cube", seg, {"red cube": 7, "blue tray": 9})
    assert np.array_equal(mask, seg == 7) and score == 1.0
    assert P.mask_centroid(mask) == (109.5, 54.5) and P.mask_box(mask) == (100, 50, 119, 59)
    assert P.ground_sim("blue tray", seg, {"blue tray": 9}) == (None, 0.0)  # not visible
    assert P.ground_sim("green cube", seg, {"red cube": 7}) == (None, 0.0)  # not in the scene


COLORS = {  # the shape of 00_world.COLORS; copied so this test needs no simulator
    "red": (220, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 220),
    "yellow": (235, 210, 40),
    "orange": (245, 130, 30),
    "purple": (130, 50, 180),
    "pink": (245, 130, 190),
    "cyan": (40, 200, 220),
    "brown": (130, 80, 40),
    "magenta": (220, 40, 200),
    "lime": (150, 230, 40),
    "navy": (20, 30, 110),
    "teal": (20, 130, 130),
    "olive": (120, 120, 30),
}


def shaded_scene():
    """A beige table with shaded squares of every colour (brightness 0.6..0.94 left to right, as the renderer
    shades faces), and a small red decoy: the grounder must keep the big red square, as SAM3's best mask."""
    rgb = np.empty((224, 224, 3), np.float32)
    rgb[:] = (175, 160, 140)
    squares = {}
    for i, (name, c) in enumerate(COLORS.items()):
        x, y = 10 + (i % 5) * 42, 10 + (i // 5) * 60
        shade = np.linspace(0.6, 0.94, 24)[None, :, None]  # (1, 24, 1): Lambertian-like falloff
        rgb[y : y + 24, x : x + 24] = np.array(c, np.float32) * shade
        squares[name] = (x, y)
    rgb[200:204, 200:204] = COLORS["red"]
    return np.clip(rgb, 0, 255).astype(np.uint8), squares


def test_ground_color_finds_every_shaded_square():
    rgb, squares = shaded_scene()
    for name, (x, y) in squares.items():
        mask, score = P.ground_color(f"{name} cube", rgb, COLORS)
        assert mask is not None, name
        assert P.mask_box(mask) == (x, y, x + 23, y + 23), name  # not its neighbour, not the decoy
        assert mask.sum() >= 0.97 * 24 * 24 and 0 < score <= 1, name


def test_ground_color_absent_or_unknown_colour_gives_none():
    rgb = np.full((64, 64, 3), (175, 160, 140), np.uint8)
    assert P.ground_color("red cube", rgb, COLORS) == (None, 0.0)
    assert P.ground_color("white cube", rgb, COLORS) == (None, 0.0)


# --- drawing -------------------------------------------------------------------------------------
CROSSHAIR_64 = """
. . . . . # # # . . . . .
. . . . . # o # . . . . .
. . . . . # o # . . . . .
. . . . . # o # . . . . .
. . . . . # # # . . . . .
# # # # # . . . # # # # #
# o o o # . . . # o o o #
# # # # # . . . # # # # #
. . . . . # # # . . . . .
. . . . . # o # . . . . .
. . . . . # o # . . . . .
. . . . . # o # . . . . .
. . . . . # # # . . . . .
"""
POINT_64 = """
. . # # # . .
. # # o # # .
# # o o o # #
# o o o o o #
# # o o o # #
. # # o # # .
. . # # # . .
"""


def art_masks(art, shape, cx, cy):
    """ASCII art centred on (cx, cy) -> (white, black) boolean masks of an image of this shape."""
    rows = [r.split() for r in art.strip().splitlines()]
    white, black = np.zeros(shape, bool), np.zeros(shape, bool)
    r0, c0 = cy - len(rows) // 2, cx - len(rows[0]) // 2
    for i, row in enumerate(rows):
        for j, ch in enumerate(row):
            if 0 <= r0 + i < shape[0] and 0 <= c0 + j < shape[1]:
                white[r0 + i, c0 + j], black[r0 + i, c0 + j] = ch == "o", ch == "#"
    return white, black


def check_drawn(before, after, white, black):
    assert np.all(after[white] == 255) and np.all(after[black] == 0)
    untouched = ~(white | black)
    assert np.array_equal(after[untouched], before[untouched])


def background(size, seed=0):
    """Mid-range colours only, so every white or black pixel was drawn."""
    return np.random.default_rng(seed).integers(20, 230, (size, size, 3)).astype(np.uint8)


@pytest.mark.parametrize("style,art", [("crosshair", CROSSHAIR_64), ("point", POINT_64)])
def test_drawing_at_64px_matches_the_hand_drawn_pattern(style, art):
    img = background(64)
    before = img.copy()
    for (cx, cy), scale in [((20, 30), 1.0), ((0, 63), 1.0), ((112, 112), None)]:
        out = P.draw_prompts(img, crosshair_xy=(cx, cy), style=style, scale=scale)
        px = (cx, cy) if scale else (round(cx * 64 / 224), round(cy * 64 / 224))  # 224-px geometry
        check_drawn(img, out, *art_masks(art, (64, 64), *px))
    assert np.array_equal(img, before)  # the input is never drawn on


def test_box_edges_lie_on_the_mask_extent():
    mask = np.zeros((64, 64), np.uint8)
    cv2.ellipse(mask, (30, 35), (12, 7), 20, 0, 360, 1, -1)
    mask = mask.astype(bool)
    cols, rows = np.nonzero(mask.any(0))[0], np.nonzero(mask.any(1))[0]
    x1, x2, y1, y2 = cols[0], cols[-1], rows[0], rows[-1]
    assert P.mask_box(mask) == (x1, y1, x2, y2)
    img = background(64, seed=1)
    out = P.draw_prompts(img, box=P.mask_box(mask), scale=1.0)
    yy, xx = np.mgrid[:64, :64]
    inside = lambda g: (xx >= x1 - g) & (xx <= x2 + g) & (yy >= y1 - g) & (yy <= y2 + g)
    white = inside(0) & ~inside(-1)  # the one-pixel ring on the extent
    check_drawn(img, out, white, (inside(1) & ~inside(0)) | (inside(-1) & ~inside(-2)))
    # at 224 px the white line is 3 px wide and centred on the extent
    big = P.draw_prompts(background(224), box=(40, 50, 150, 120))
    assert np.all(big[50, 40:151] == 255) and np.all(big[49:52, 90] == 255) and np.all(big[48, 90] == 0)


def test_prompt_image_follows_the_phase_and_views_switch_overlay():
    img = background(224, seed=2)
    frame = {"crosshair": (60.0, 70.0), "box": (120, 100, 200, 180), "phase": "pick"}
    pick = P.prompt_image(img, frame)
    assert pick[70, 60 + 12].tolist() == [255] * 3 and not np.any(pick[100, 120:200] == 255)
    place = P.prompt_image(img, dict(frame, phase="place"))
    assert np.all(place[100, 120:201] == 255) and pick[70, 72].tolist() != place[70, 72].tolist()
    both = P.prompt_image(img, frame, decomposition=False)
    assert np.all(both[100, 120:201] == 255) and both[70, 72].tolist() == [255] * 3
    small = P.prompt_image(img, frame, size=64)
    assert small.shape == (64, 64, 3)
    separate = P.prompt_views(img, frame, overlay="separate", size=64)
    direct = P.prompt_views(img, frame, overlay="direct", size=64)
    assert len(separate) == 2 and len(direct) == 1 and np.array_equal(direct[0], separate[1])
    assert np.array_equal(separate[0], cv2.resize(img, (64, 64), interpolation=cv2.INTER_AREA))
    assert P.frame_json(frame) == P.grounding_json((60.0, 70.0), None)
    assert P.frame_json(frame, decomposition=False) == P.grounding_json((60.0, 70.0), (120, 100, 200, 180))


@pytest.mark.parametrize("phase", ["pick", "place", None])
@pytest.mark.parametrize("decomposition", [True, False])
def test_one_phase_gate_decides_what_is_drawn_and_what_is_targeted(phase, decomposition):
    """Which prompt a phase shows is written once (shown_prompts); the drawing and the JSON
    target both follow it."""
    frame = {"crosshair": (60.0, 70.0), "box": (120, 100, 200, 180), "phase": phase}
    expected = {
        (True, "pick"): ((60.0, 70.0), None),
        (True, "place"): (None, (120, 100, 200, 180)),
        (True, None): (None, None),
    }.get((decomposition, phase), ((60.0, 70.0), (120, 100, 200, 180)))
    assert P.shown_prompts(frame, decomposition) == expected
    img = background(224, seed=3)
    assert np.array_equal(
        P.prompt_image(img, frame, decomposition=decomposition), P.draw_prompts(img, *expected)
    )
    assert P.frame_json(frame, decomposition) == P.grounding_json(*expected)


def test_sections_follow_the_pipeline_names_masks_prompts_json():
    """The chapter reads in its own pipeline order (names -> masks -> prompts -> JSON targets)."""
    source = inspect.getsource(P)
    order = [
        source.index(f"def {name}(")
        for name in (
            "ground_sim",
            "mask_box",
            "draw_prompts",
            "prompt_image",
            "to_bin",
            "grounding_json",
            "frame_json",
            "annotate",
        )
    ]
    assert order == sorted(order)


def test_the_drawing_and_the_json_target_ask_the_one_phase_gate(monkeypatch):
    """A gate that shows the box even while picking: the prompt image and the JSON target both follow
    it, so neither decides on its own which prompt a phase shows."""
    frame = {"crosshair": (60.0, 70.0), "box": (120, 100, 200, 180), "phase": "pick"}
    monkeypatch.setattr(
        P, "shown_prompts", lambda frame_prompts, decomposition=True: (None, frame_prompts["box"])
    )
    img = background(224, seed=4)
    assert np.array_equal(P.prompt_image(img, frame), P.draw_prompts(img, None, (120, 100, 200, 180)))
    assert P.frame_json(frame) == P.grounding_json(None, (120, 100, 200, 180))


def test_user_box_validates():
    assert P.user_box(10, 20, 30, 40) == (10, 20, 30, 40)
    for bad in [(30, 20, 10, 40), (10, 40, 30, 20), (-1, 0, 5, 5), (0, 0, 224, 5)]:
        with pytest.raises(ValueError, match="user box"):
            P.user_box(*bad)


# --- annotation of a hand-made episode -----------------------------------------------------------
def hand_made_episode():
    """16 frames: the gripper closes at t=5 and opens at t=11; the cube (body 3) rides 2 px right per
    frame once grasped; the tray (body 4) stands still."""
    T, gripper = 16, np.array([0] * 5 + [1] * 6 + [0] * 5, np.float32)
    seg = np.full((T, 224, 224), -1, np.int16)
    for t in range(T):
        dx = 2 * max(0, t - 5)
        seg[t, 100:110, 40 + dx : 50 + dx] = 3  # centroid (44.5 + dx, 104.5)
        seg[t, 150:180, 120:170] = 4  # box (120, 150, 169, 179)
    return dict(
        third=np.full((T, 224, 224, 3), 128, np.uint8),
        wrist=np.zeros((T, 224, 224, 3), np.uint8),
        seg=seg,
        actions=np.zeros((T, 4), np.float32),
        ee_pos=np.full((T, 3), 0.1, np.float32),
        gripper_closed=gripper,
        instruction="pick up the red cube and place it in the blue tray",
        registry={"red cube": 3, "blue tray": 4},
        target_object="red cube",
        target_location="blue tray",
    )


def test_annotate_key_frames_and_phases():
    frames = P.annotate(hand_made_episode())
    # the planner's detector (debounce 2) fires on the second frame of a new gripper state: 5+1, 11+1
    assert [t for t, f in enumerate(frames) if f["key_frame"]] == [0, 6, 12]
    for t, f in enumerate(frames):
        assert f["crosshair"] == pytest.approx((44.5 + 2 * max(0, t - 5), 104.5))  # grounded every frame
        assert f["box"] == (120, 150, 169, 179)
        if t < 6:  # before the grasp is registered: pick, crosshair only
            assert (f["phase"], f["subtask_index"], f["target_location"]) == ("pick", 0, None)
            assert f["json"] == P.grounding_json(f["crosshair"], None)
        else:  # after: place, box only (the task is done at t=12 and the last targets stay)
            assert (f["phase"], f["subtask_index"], f["target_location"]) == ("place", 1, "blue tray")
            assert f["json"] == P.grounding_json(None, f["box"])
        assert f["target_object"] == "red cube"


def test_annotate_keeps_the_pick_through_a_grasp_on_air():
    """The expert's retry demos close on air, reopen and grasp again. With the recorded finger
    opening the planner answers "continue" at the miss, so the crosshair stays on the object; from
    "closed" alone (no widths) the miss would read as a grasp and draw the tray's box too early."""
    episode = hand_made_episode()
    gripper = np.array([0] * 3 + [1] * 3 + [0] * 3 + [1] * 4 + [0] * 3, np.float32)  # miss 3-5, grasp 9-12
    widths = np.where(gripper > 0, 0.0, 0.08).astype(np.float32)
    widths[9:13] = 0.045  # the second grasp holds the cube
    episode.update(gripper_closed=gripper, finger_width_m=widths)
    frames = P.annotate(episode)
    assert [t for t, f in enumerate(frames) if f["key_frame"]] == [0, 4, 7, 10, 14]
    assert [f["phase"] for f in frames] == ["pick"] * 10 + ["place"] * 6
    assert all('"point_2d"' in f["json"] and f["subtask_index"] == 0 for f in frames[:10])
    blind = P.annotate(dict(episode, finger_width_m=None))  # the judgement from "closed" alone, for contrast
    assert blind[4]["phase"] == "place"


def test_annotate_warns_once_for_a_name_it_cannot_ground():
    episode = hand_made_episode()
    episode["registry"] = {"red cube": 3}
    with pytest.warns(UserWarning, match="blue tray") as record:
        frames = P.annotate(episode)
    assert len([w for w in record if "blue tray" in str(w.message)]) == 1
    assert all(f["box"] is None for f in frames) and frames[8]["json"] == "[]"


# --- in the simulator: centroids against pybullet's projection ------------------------------------
@pytest.mark.slow
def test_grounders_land_on_the_projected_object_centre():
    rollout = importlib.import_module("00_world")
    world = rollout.World()
    for seed in range(5):
        scene = tasks_lib.get("one_step").sample("id", rollout.episode_rng(seed, 0))
        obs = world.reset(scene, tasks_lib.load)
        for obj in world.scene["objects"]:  # all unoccluded at the start of an episode
            # project(): pixel j spans [j, j+1); our convention puts the centre of pixel j at j
            uv = rollout.project(world.body_pos(obj["name"]), world.third_view, world.third_proj) - 0.5
            sim, _ = P.ground_sim(obj["name"], obs["seg"], world.registry)
            color, score = P.ground_color(obj["name"], obs["third"], rollout.COLORS)
            assert np.linalg.norm(np.subtract(P.mask_centroid(sim), uv)) < 2.0
            assert color is not None and np.linalg.norm(np.subtract(P.mask_centroid(color), uv)) < 4.0
            assert score > 0.5


# --- the script --------------------------------------------------------------------------------------
def run(root, *args):
    return subprocess.run(
        [sys.executable, "02_prompts.py", *args], cwd=root, capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow
def test_cli_figure_bench_and_bad_flags(root, tmp_path):
    out = tmp_path / "prompts.png"  # --out is a folder: the figure is prompts.png in it
    r = run(root, "--seed", "1", "--out", str(tmp_path), "--style", "point", "--grounder", "color")
    assert r.returncode == 0, r.stderr
    figure = cv2.imread(str(out))
    assert figure is not None and figure.shape[1] == 5 * 224 and '"point_2d"' in r.stdout
    r = run(root, "--bench", "2")
    assert r.returncode == 0 and "color, jpeg q90" in r.stdout and "centroid error mean" in r.stdout, r.stderr
    for bad in (["--style", "star"], ["--colour", "red"], ["--seed"]):
        r = run(root, *bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (bad, r.stderr)


@pytest.mark.slow
def test_annotate_a_miss_and_retry_expert_episode():
    """The real thing: 00_world's expert misses its first grasp on purpose (miss=True), and the demo's
    annotation keeps the pick subtask, and the crosshair, until the grasp that holds the cube."""
    world_lib = importlib.import_module("00_world")
    common_lib = importlib.import_module("tasks.common")
    world = world_lib.World()
    scene = tasks_lib.get("one_step").sample("id", world_lib.episode_rng(3, 0))
    result = common_lib.run_expert(world, scene, 120, miss=True)
    assert result["success"], result["reason"]
    episode = dict(result["data"], instruction=scene["instruction"], registry=dict(world.registry))
    frames = P.annotate(episode)
    g, w = episode["gripper_closed"], episode["finger_width_m"]
    holding = [t for t in range(1, len(g)) if g[t] and g[t - 1] and w[t] > 0.02]  # oracle from the widths
    grasp = holding[0]  # the second closed frame on the cube: the debounced key frame
    closes = [t for t in range(1, len(g)) if g[t] and not g[t - 1]]
    assert len(closes) == 2 and w[closes[0] + 1] < 0.01  # the miss closed on air, the retry on the cube
    assert frames[grasp]["key_frame"] and frames[grasp]["phase"] == "place"
    assert all(f["phase"] == "pick" and '"point_2d"' in f["json"] for f in frames[:grasp])
    assert sum(f["key_frame"] for f in frames[:grasp]) == 3  # t = 0, the miss, the reopening


@pytest.mark.slow
def test_annotate_a_recorded_expert_episode():
    world_lib, common_lib = importlib.import_module("00_world"), importlib.import_module("tasks.common")
    world = world_lib.World()
    scene = tasks_lib.get("one_step").sample("id", world_lib.episode_rng(3, 0))
    result = common_lib.run_expert(world, scene, 120)
    episode = dict(result["data"], instruction=scene["instruction"], registry=dict(world.registry))
    frames = P.annotate(episode)
    g = episode["gripper_closed"]
    # oracle from the gripper trace alone: a new state counts on its second frame (debounce 2)
    changes = [t for t in range(1, len(g)) if g[t] != g[t - 1]]
    expected = [0] + [c + 1 for c in changes if c + 1 < len(g) and g[c + 1] == g[c]]
    assert len(expected) >= 2 and [t for t, f in enumerate(frames) if f["key_frame"]] == expected
    grasp = expected[1]
    assert all(f["phase"] == "pick" and '"point_2d"' in f["json"] for f in frames[:grasp])
    assert all(f["phase"] == "place" and '"bbox_2d"' in f["json"] for f in frames[grasp:])
    assert frames[0]["target_object"] == scene["target_object"]
    assert frames[-1]["target_location"] == scene["target_location"]
    tray = P.mask_box(episode["seg"][0] == world.registry[scene["target_location"]])
    assert frames[0]["box"] == tray  # stored in the pick phase too, for no_decomposition
    carried = [f["crosshair"][1] for f in frames[grasp:] if f["crosshair"] is not None]
    assert max(carried) - min(carried) > 5  # the crosshair follows the lifted object
