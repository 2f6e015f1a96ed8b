"""Tests of the closed loop in 05_rollout.py: the CLI with a tiny checkpoint trained here,
a random policy that cannot succeed, the planner called only at t = 0 and on gripper events, grounding
failures that end an episode with a reason, checkpoint errors, --user-box (parsing, the box that
replaces the planner's, scoring inside the user's region), and the GIF layout; a grasp on
air keeps the pick prompt, a drop goes back to the pick, --grounder color, counted planner fallbacks,
every flag validated, no evaluation on the checkpoint's own demo seeds, and the same checkpoint run twice
giving the same episodes.

The checkpoint comes from `04_train.py --demos one_step=2,pick=2 --steps 6` run once per module on the
session's demos (tests/conftest.py); it does not pick anything up, which is fine: these tests check the
loop, not the learning (make demo's success table does)."""

import json
import urllib.error

import numpy as np
import pybullet as pb
import pytest
import torch
from conftest import load, one_thread_env, run_script
from PIL import Image

rollout = load("05_rollout")
W = load("00_world")
cli = load("support.cli")
tasks_lib = load("tasks")
C = load("tasks.common")
policy_lib = load("03_policy")
planner_lib = load("01_planner")
prompts_lib = load("02_prompts")


def exit_code(argv):
    """What `python 05_rollout.py ARGV` exits with, in this process (00_world.run, as the script runs it)."""
    return cli.run(rollout.main, rollout.parse_config, argv)


RESULT_KEYS = {
    "policy",
    "variant",
    "split",
    "episodes",
    "successes",
    "success_rate",
    "ci95",
    "planner_calls_per_episode",
    "policy_ms_per_chunk",
    "control_steps_per_s",
    "failures",
    "grounder",
    "planner_fallbacks",
}


# the failure reasons of tasks/common.py (episode_status, timeout_reason) and the agent's own (run_episode)
FAILURE_REASONS = {
    "wrong_object",
    "wrong_container",
    "wrong_cell",
    "misplaced",
    "dropped_off_table",
    "arm_stuck",
    "dropped",
    "missed_grasp",
    "missed_target",
    "timeout",
    "grounding_failed",
}


def run_rollout(*args):
    return run_script("05_rollout.py", *args, env=one_thread_env())


@pytest.fixture(scope="module")
def trained(session_demos, tmp_path_factory):
    """A tiny `full` checkpoint and the session's demos it was trained on (tests/conftest.py)."""
    base = tmp_path_factory.mktemp("closed_loop")
    done = run_script(
        "04_train.py",
        "--variant",
        "full",
        "--demos",
        session_demos["demos"],
        "--steps",
        "6",
        "--log-every",
        "3",
        "--demos-dir",
        str(session_demos["dir"]),
        "--out",
        str(base / "run"),
        env=one_thread_env(),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    one_step = sorted(session_demos["dir"].glob("*.npz"))
    return dict(base=base, ckpt=str(base / "run" / "policy.pt"), demos=one_step)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Chunks of one observation are tiny: a second thread only fights pybullet for the 2 cores
    (3x slower episodes on a busy machine). Restored for the other test files."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_agent(trained, **overrides):
    cfg = rollout.parse_config(["--policy", trained["ckpt"], *overrides.get("argv", [])])
    return rollout.make_agent(cfg)


class ExpertSystem1:
    """Stands in for a trained System 1: each "chunk" is the scripted expert's next action. With it the
    agent's loop (planner events, grounding, prompt images, chunks) must solve the task, and the
    gripper really opens and closes, so the planner has events to answer. miss=True: the expert's first
    grasp closes on air beside the object, then it reopens and retries (as its retry demos do)."""

    def __init__(self, world, miss=False):
        self.world, self.variant, self.resolution, self.miss = world, policy_lib.VARIANTS["full"], 64, miss
        self.prompt_images = []

    def reset(self):
        self.expert = C.expert(self.world, miss=self.miss)

    def predict_chunk(self, obs, instruction, prompt_image=None):
        self.prompt_images.append(prompt_image)
        return self.expert.act(obs)[None]  # (1, 4): one action per chunk


def debounced_gripper_changes(closed, debounce=2):
    """Independent of 01_planner: the steps where a new measured gripper state has been seen for
    `debounce` consecutive observations (a run-length view of the sequence; shorter runs are flicker)."""
    runs, start = [], 0  # (value, first step, length)
    for t in range(1, len(closed) + 1):
        if t == len(closed) or closed[t] != closed[start]:
            runs.append((closed[start], start, t - start))
            start = t
    accepted, fires = runs[0][0], []
    for value, first, length in runs[1:]:
        if value != accepted and length >= debounce:
            fires.append(first + debounce - 1)
            accepted = value
    return fires


def hand_state(obs):
    """Independent of 01_planner: what the fingers report, open / holding / closed on nothing (< 1 cm)."""
    return "open" if not obs["gripper_closed"] else "empty" if obs["finger_width_m"] < 0.01 else "holding"


def run_counting_planner_calls(world, scene, agent, max_steps=120, grip_schedule=None, states=None):
    """One episode; returns the result, the measured gripper state of each step the agent saw, and the
    steps at which the agent invoked the planner. grip_schedule(t) -> (dx, dy, dz, grip) | None replaces
    the agent's action at step t; `states` (a list) collects hand_state of every step."""
    act, closed, call_steps = agent.act, [], []

    def counting_act(obs):
        before = agent.planner_calls
        action, info = act(obs)
        closed.append(obs["gripper_closed"])
        if states is not None:
            states.append(hand_state(obs))
        if agent.planner_calls > before:
            call_steps.append(len(closed) - 1)
        forced = grip_schedule(len(closed) - 1) if grip_schedule else None
        return (action if forced is None else np.asarray(forced, np.float32)), info

    agent.act = counting_act
    result = rollout.run_episode(world, scene, agent, max_steps)
    return result, closed, call_steps


class IdleOnOddEpisodes(rollout.ExpertAgent):
    """The expert on episodes 0, 2, ...; on episodes 1, 3, ... the arm holds still until the timeout."""

    def __init__(self):
        self.episodes_begun = 0

    def reset(self, world):
        super().reset(world)
        self.idle, self.episodes_begun = self.episodes_begun % 2 == 1, self.episodes_begun + 1

    def act(self, obs):
        action, info = super().act(obs)
        return (np.zeros(4, np.float32) if self.idle else action), info


def test_evaluate_counts_the_episodes_the_world_scored_a_success():
    """Outcomes known in advance (success, timeout, success): the rate, the per-episode list and the failure
    breakdown must say so, whatever the formulas inside evaluate()."""
    cfg = rollout.parse_config(["--policy", "expert", "--episodes", "3", "--seed", "0", "--max-steps", "60"])
    result = rollout.evaluate(cfg, IdleOnOddEpisodes())
    assert result["outcomes"] == [1, 0, 1] and result["successes"] == 2
    assert result["reasons"] == ["success", "timeout", "success"]
    assert result["success_rate"] == 0.6667 and result["failures"] == {"timeout": 1}
    lo, hi = result["ci95"]
    assert lo == pytest.approx(0.2077, abs=1e-3) and hi == pytest.approx(0.9385, abs=1e-3)  # Wilson, by hand


# --- the CLI end to end -----------------------------------------------------------------------------
def test_cli_with_a_tiny_checkpoint_prints_the_json_line_and_writes_the_gif(trained, tmp_path):
    gif = tmp_path / "rollout.gif"
    done = run_rollout(
        "--policy",
        trained["ckpt"],
        "--episodes",
        "2",
        "--split",
        "id",
        "--max-steps",
        "30",
        "--gif",
        str(gif),
        "--gif-episodes",
        "1",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])  # the last stdout line is the JSON
    assert RESULT_KEYS <= set(result)
    assert result["policy"] == trained["ckpt"] and result["variant"] == "full"  # variant from the checkpoint
    assert result["split"] == "id" and result["episodes"] == 2
    lo, hi = result["ci95"]
    assert 0 <= lo <= result["success_rate"] <= hi <= 1
    assert sum(result["failures"].values()) == 2 - result["successes"]
    assert result["planner_calls_per_episode"] >= 1  # t = 0 at least
    assert result["grounder"] == "sim" and result["planner_fallbacks"] == 0  # the stub VLM never fails
    assert result["policy_ms_per_chunk"] > 0 and result["control_steps_per_s"] > 0
    # GIF: third-person | prompt image | wrist, 224 px each (the cameras' resolution) plus a 36 px caption
    with Image.open(gif) as image:
        assert image.size == (3 * 224, 224 + 36)
        assert getattr(image, "n_frames", 1) >= 1


def test_gif_frame_has_one_panel_per_view(world):
    obs = world.reset(tasks_lib.get("one_step").sample("id", W.episode_rng(0, 0)), tasks_lib.load)
    prompt = np.zeros((64, 64, 3), np.uint8)  # the policy's own low-resolution copy: scaled up to 224
    with_prompt = rollout.gif_frame(obs, {"prompt_image": prompt, "phase": "1/2 pick"}, "instr")
    without = rollout.gif_frame(obs, {"prompt_image": None}, "instr")  # no_prompt and the expert
    assert with_prompt.shape == (224 + 36, 3 * 224, 3) and without.shape == (224 + 36, 2 * 224, 3)
    np.testing.assert_array_equal(with_prompt[:224, :224], obs["third"])
    np.testing.assert_array_equal(with_prompt[:224, 224:448], 0)  # the prompt panel
    np.testing.assert_array_equal(with_prompt[:224, 448:], obs["wrist"])


def test_missing_checkpoint_exits_2_saying_how_to_make_one(tmp_path):
    done = run_rollout("--policy", str(tmp_path / "none.pt"), "--episodes", "1")
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert "04_train.py" in done.stderr.strip().splitlines()[-1]


def test_incompatible_checkpoint_exits_2_saying_how_to_make_one(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert exit_code(["--policy", str(junk), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "04_train.py" in err.strip().splitlines()[-1]


def test_incompatible_checkpoint_error_is_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert exit_code(["--policy", str(junk), "--episodes", "1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# --- success must come from the learned policy --------------------------------------------------------
def test_random_weights_succeed_on_at_most_one_of_five_episodes(trained, world, tmp_path):
    episodes = [W.load_episode(str(path)) for path in trained["demos"]]
    vocab = policy_lib.Vocab.build([e["instruction"] for e in episodes])
    torch.manual_seed(123)
    policy = policy_lib.VPPolicy(policy_lib.Config(variant="full"), vocab)  # never trained
    actions = np.concatenate([e["actions"] for e in episodes])  # (T, 4)
    proprio = np.concatenate([np.column_stack([e["ee_pos"], e["gripper_closed"]]) for e in episodes])
    policy.set_normalization(actions.mean(0), actions.std(0), proprio.mean(0), proprio.std(0))
    path = str(tmp_path / "random.pt")
    policy_lib.save_checkpoint(path, policy)
    # 60 steps: the expert needs ~35, so a policy that could succeed has the time to
    cfg = rollout.parse_config(
        ["--policy", path, "--episodes", "5", "--split", "id", "--seed", "0", "--max-steps", "60"]
    )
    result = rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    assert result["episodes"] == 5 and result["variant"] == "full"
    assert result["successes"] <= 1, result
    assert sum(result["failures"].values()) == 5 - result["successes"]
    assert set(result["failures"]) <= FAILURE_REASONS, result["failures"]  # each one a reason 00_world names


# --- The same checkpoint, run twice, gives the same episodes ------------------------------------------
class ExpertNudgedByCheckpoint:
    """System 1 whose actions depend on a checkpoint's numbers and still succeed sometimes: the expert's next
    action plus GAINS[episode] times the motion of the checkpoint's chunk (its first action, from the real
    prompt image). A tiny checkpoint alone fails every episode, so its runs would agree even if they did not
    repeat; small gains succeed, large ones push the arm off its path, and between them the outcome turns on
    the checkpoint's numbers (measured on three tiny checkpoints: 3 to 5 of the 6 succeed). Every action is
    kept."""

    GAINS = (0.5, 1.0, 2.0, 3.0, 4.5, 6.0)

    def __init__(self, world, policy):
        self.world, self.policy, self.episode, self.actions = world, policy, -1, []
        self.cfg, self.variant, self.resolution = policy.cfg, policy.variant, policy.resolution

    def reset(self):
        self.expert, self.episode = C.expert(self.world), self.episode + 1

    def predict_chunk(self, obs, instruction, prompt_image=None):
        learned = self.policy.predict_chunk(obs, instruction, prompt_image)[:1]  # (1, 4)
        action = self.expert.act(obs)[None].copy()  # (1, 4): one action per chunk
        action[:, :3] += self.GAINS[self.episode] * learned[:, :3]
        self.actions.append(action)
        return action


def test_the_same_checkpoint_run_twice_gives_the_same_episodes(trained):
    """Two whole runs (each its own World, as each `05_rollout.py` has; pybullet's state carries over from
    one episode to the next, so runs are compared whole and in order): the same outcomes, failure reasons
    and every action alike, with outcomes that are mixed, so a run that repeated nothing could not agree."""
    runs = []
    for _ in range(2):
        episodes = str(len(ExpertNudgedByCheckpoint.GAINS))
        cfg = rollout.parse_config(
            ["--policy", trained["ckpt"], "--episodes", episodes, "--seed", "0", "--max-steps", "50"]
        )
        agent, world = rollout.make_agent(cfg), W.World()
        agent.policy = ExpertNudgedByCheckpoint(world, agent.policy)
        result = rollout.evaluate(cfg, agent, world)
        runs.append((result, np.concatenate(agent.policy.actions)))
        pb.disconnect(physicsClientId=world.client)
    (first, first_actions), (second, second_actions) = runs
    assert 0 < first["successes"] < first["episodes"], first["outcomes"]  # mixed: some succeed, some fail
    assert second["outcomes"] == first["outcomes"] and second["failures"] == first["failures"]
    assert second["per_object"] == first["per_object"]
    np.testing.assert_array_equal(second_actions, first_actions)


# --- Eq. (2)-(3): the planner runs at t = 0 and on gripper events only ---------------------------------
@pytest.mark.parametrize("task", ["one_step", "two_step"])
def test_planner_is_called_at_t0_and_on_each_gripper_event_only(world, task):
    """With the expert as System 1 the gripper closes and opens for real (two-step: three events
    inside the episode); the planner calls must sit exactly at t = 0 and at the debounced changes."""
    system1 = ExpertSystem1(world)
    agent = rollout.VPVLAAgent(system1)
    scene = tasks_lib.get(task).sample("id", W.episode_rng(0, 1))
    result, closed, call_steps = run_counting_planner_calls(world, scene, agent)
    events = debounced_gripper_changes(closed)
    assert result["success"], result["reason"]  # the loop itself loses nothing the expert does right
    assert len(events) == (1 if task == "one_step" else 3)  # the final release ends the episode first
    assert call_steps == [0] + events
    assert agent.planner.calls == agent.planner_calls == len(call_steps)
    # every chunk got a prompt image drawn at the policy's resolution
    assert all(p is not None and p.shape == (64, 64, 3) for p in system1.prompt_images)


def test_planner_calls_follow_gripper_events_with_the_tiny_policy(trained, world):
    """The tiny policy's chunks run the loop; its arm is held still and its gripper closes at step 8 and
    opens at step 20, so there are real events: both on air, high above the table. The planner is
    called exactly at t = 0 and at the two debounced changes, and a grasp on air never proceeds."""
    agent = tiny_agent(trained)
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 0))
    states = []
    schedule = lambda t: (0.0, 0.0, 0.0, 1.0 if 8 <= t < 20 else 0.0)
    _, closed, call_steps = run_counting_planner_calls(world, scene, agent, 30, schedule, states)
    events = debounced_gripper_changes(states)
    assert len(events) == 2 and "empty" in states  # closed on air, then reopened
    assert call_steps == [0] + events
    assert [e["decision"] for e in agent.planner.log] == ["continue"] * 3
    assert agent.planner.current.subtask_index == 0 and agent.planner.current.target_location is None


def test_debounced_gripper_changes_oracle():
    assert debounced_gripper_changes([0, 0, 1, 1, 1, 0, 0]) == [3, 6]
    assert debounced_gripper_changes([0, 1, 0, 0, 1, 1]) == [5]  # a one-step flicker is not an event
    assert debounced_gripper_changes([0, 0, 0]) == []


# --- a grounder that finds nothing ends the episode with that reason --------------------------------
def test_grounding_nothing_ends_the_episode_as_grounding_failed(trained, world, monkeypatch):
    monkeypatch.setattr(rollout.prompts_lib, "ground_sim", lambda name, seg, registry: (None, 0.0))
    cfg = rollout.parse_config(["--policy", trained["ckpt"], "--episodes", "2", "--split", "id"])
    result = rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    assert result["successes"] == 0
    assert result["failures"] == {"grounding_failed": 2}


def test_instruction_naming_an_absent_object_fails_grounding_not_crashes(trained, world):
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 2))
    present = {o["name"] for o in scene["objects"]}
    absent = next(f"{c} cylinder" for c in W.COLORS if f"{c} cylinder" not in present)
    scene["instruction"] = f"put the {absent} in the {scene['target_location']}"
    result = rollout.run_episode(world, scene, tiny_agent(trained), 120)
    assert not result["success"]
    assert result["reason"] == "grounding_failed" and result["steps"] == 0


# --- --user-box ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["1,2,3", "a,b,c,d", "80,80,20,20", "0,0,300,300"])
def test_bad_user_box_exits_2_with_one_line(trained, bad, capsys):
    assert exit_code(["--policy", trained["ckpt"], "--episodes", "1", "--user-box", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--user-box" in err[0]


def test_user_box_replaces_the_planners_box(trained, world):
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 3))
    obs = world.reset(scene, tasks_lib.load)
    with_box, without = tiny_agent(trained, argv=["--user-box", "20,30,80,90"]), tiny_agent(trained)
    assert with_box.user_box == (20, 30, 80, 90)
    frames = {}
    for name, agent in (("user", with_box), ("planner", without)):
        agent.reset(world)
        agent.planner.step(obs["third"], obs["gripper_closed"], float(obs["ee_pos"][2]))
        pick = agent.ground(agent.planner.current, obs)
        place_subtask = agent.planner.subtasks[1]
        _, obj, loc = planner_lib.subtask_targets(place_subtask)
        place = agent.ground(planner_lib.PlannerOutput(1, place_subtask, obj, loc, True, False), obs)
        frames[name] = (pick, place)
    for frame in frames["user"]:
        assert frame["box"] == (20, 30, 80, 90)
    tray_box = prompts_lib.mask_box(obs["seg"] == world.registry[scene["target_location"]])
    assert tuple(frames["planner"][1]["box"]) == tuple(tray_box)  # without it: the grounded tray
    assert frames["user"][0]["crosshair"] == frames["planner"][0]["crosshair"]  # the object is untouched


def user_region_of(world, obs, name):
    """The table region under the pixel box of a tray, as a user drawing around it would give."""
    box = prompts_lib.mask_box(obs["seg"] == world.registry[name])
    return rollout.table_region(box, world.third_view, world.third_proj)


def test_user_box_scores_placement_inside_the_users_region(world):
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 4))
    obs = world.reset(scene, tasks_lib.load)
    scene["user_region"] = user_region_of(world, obs, scene["target_location"])
    result = rollout.run_episode(world, scene, rollout.ExpertAgent(), 60)  # the expert needs ~37 steps
    assert result["success"], result["reason"]


def test_user_box_placement_outside_the_users_region_is_no_success(world):
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 4))
    obs = world.reset(scene, tasks_lib.load)
    other = next(c["name"] for c in scene["containers"] if c["name"] != scene["target_location"])
    scene["user_region"] = user_region_of(world, obs, other)  # the user wants it in the other tray
    result = rollout.run_episode(world, scene, rollout.ExpertAgent(), 45)  # the expert still uses its tray
    assert not result["success"], "placed in the named tray, outside the user's box"
    assert C.placed(world, scene["target_object"], scene["target_location"])  # resting in its own tray


def test_user_box_placement_outside_the_users_region_says_wrong_region(world):
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 4))
    obs = world.reset(scene, tasks_lib.load)
    other = next(c["name"] for c in scene["containers"] if c["name"] != scene["target_location"])
    scene["user_region"] = user_region_of(world, obs, other)
    result = rollout.run_episode(world, scene, rollout.ExpertAgent(), 45)
    assert result["reason"] == "wrong_region", result[
        "reason"
    ]  # released outside the region, like wrong_cell


# --- A grasp is judged by the finger opening in the closed loop ------------------------------
def test_a_grasp_on_air_keeps_the_pick_prompt_and_the_retry_succeeds(world):
    """The expert as System 1 misses its first grasp (closes on air beside the cube), reopens and retries.
    The planner answers "continue" to the miss and to the reopening, so every chunk until the real grasp
    gets the pick prompt (crosshair), and the episode succeeds."""
    system1 = ExpertSystem1(world, miss=True)
    agent = rollout.VPVLAAgent(system1)
    ground, phases = agent.ground, []
    agent.ground = lambda plan, obs: phases.append(ground(plan, obs)) or phases[-1]
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 1))
    states = []
    result, _, call_steps = run_counting_planner_calls(world, scene, agent, states=states)
    assert result["success"], result["reason"]
    assert call_steps == [0] + debounced_gripper_changes(states)  # the final release ends the episode first
    assert [e["decision"] for e in agent.planner.log] == ["continue", "continue", "continue", "proceed"]
    miss_t, reopen_t, grasp_t = call_steps[1:]
    assert states[miss_t] == "empty" and states[reopen_t] == "open" and states[grasp_t] == "holding"
    assert [f["phase"] for f in phases] == ["pick"] * grasp_t + ["place"] * (
        len(phases) - grasp_t
    )  # one chunk a step
    assert all(f["crosshair"] is not None for f in phases[:grasp_t])


def test_a_drop_while_carrying_sends_the_planner_back_to_the_pick(world):
    """Mid-carry the cube is taken out of the closed hand and put back on the table: the fingers close on
    nothing, the planner is asked again and goes back to the pick, and the crosshair finds the cube where
    it now lies."""
    agent = rollout.VPVLAAgent(ExpertSystem1(world))
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 1))
    obs = world.reset(scene, tasks_lib.load)
    agent.reset(world)
    target = scene["target_object"]
    spot = next(o["xy"] for o in scene["objects"] if o["name"] == target)  # where it stood
    dropped_at = None
    for t in range(80):
        action, _ = agent.act(obs)
        obs = world.step(action)
        if dropped_at is None and agent.planner.index == 1 and obs["ee_pos"][2] > 0.12:
            pb.resetBasePositionAndOrientation(
                world.registry[target],
                [spot[0], spot[1], W.CUBE_HALF_M + 0.001],
                [0, 0, 0, 1],
                physicsClientId=world.client,
            )
            dropped_at = t
        if dropped_at is not None and agent.planner.index == 0:
            break
    assert dropped_at is not None and agent.planner.index == 0, "the planner never went back to the pick"
    assert agent.planner.log[-1]["decision"] == "continue" and agent.planner.log[-2]["decision"] == "proceed"
    assert obs["gripper_closed"] and obs["finger_width_m"] < 0.01  # closed on nothing: no gripper change
    frame = agent.ground(agent.planner.current, obs)
    cube = prompts_lib.mask_centroid(obs["seg"] == world.registry[target])
    assert frame["phase"] == "pick" and np.allclose(frame["crosshair"], cube)


# --- --grounder color grounds from the camera image only -------------------------------------
def test_color_grounder_runs_the_loop_from_pixels_alone(world, monkeypatch):
    def no_oracle(name, seg, registry):
        raise AssertionError(f"the segmentation oracle was asked for {name!r}")

    system1 = ExpertSystem1(world)
    agent = rollout.VPVLAAgent(system1, grounder="color")
    scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, 1))
    obs = world.reset(scene, tasks_lib.load)
    agent.reset(world)
    agent.planner.step(obs["third"], obs["gripper_closed"], float(obs["ee_pos"][2]), obs["finger_width_m"])
    exact = prompts_lib.mask_centroid(obs["seg"] == world.registry[scene["target_object"]])
    monkeypatch.setattr(rollout.prompts_lib, "ground_sim", no_oracle)
    frame = agent.ground(agent.planner.current, obs)
    assert np.linalg.norm(np.subtract(frame["crosshair"], exact)) < 4.0  # 02's bench: ~1-2 px off
    result = rollout.run_episode(world, scene, agent, 120)
    assert result["success"], result["reason"]
    assert all(p is not None for p in system1.prompt_images)


def test_color_grounding_miss_is_grounding_failed_and_the_json_says_color(trained, world, monkeypatch):
    monkeypatch.setattr(rollout.prompts_lib, "ground_color", lambda name, rgb, colors: (None, 0.0))
    cfg = rollout.parse_config(["--policy", trained["ckpt"], "--episodes", "2", "--grounder", "color"])
    result = rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    assert result["failures"] == {"grounding_failed": 2} and result["grounder"] == "color"


# --- Planner fallbacks are counted ------------------------------------------------------------
def test_planner_fallbacks_are_counted_in_the_result(trained, world):
    def dead_server(prompt, images):
        raise urllib.error.URLError("connection refused")

    cfg = rollout.parse_config(["--policy", trained["ckpt"], "--episodes", "2", "--max-steps", "4"])
    agent = rollout.make_agent(cfg)
    agent.vlm = dead_server
    with pytest.warns(UserWarning, match="rule-based"):
        result = rollout.evaluate(cfg, agent, world)
    # every decomposition (one per episode) and every planner call fell back
    assert result["planner_fallbacks"] == 2 + agent.planner_calls >= 4


# --- Every flag is validated, whatever the policy --------------------------------------------
BAD_FLAGS = [
    ["--episodes", "0"],
    ["--max-steps", "-1"],
    ["--gif-episodes", "-1"],
    ["--seed", "1.5"],
    ["--vlm", "gpt"],
    ["--grounder", "sam"],
    ["--task", "fly"],
    ["--split", "mars"],
    ["--user-box", "10,10,20.5,30"],
    ["--user-box", "0,0,224,100"],
    ["--colors", "red,blue,pink,cyan"],
    ["--colors", "red,reed"],
    ["--shapes", "cone"],
    ["--bogus", "1"],
]


@pytest.mark.parametrize("policy", ["expert", "checkpoint"])
@pytest.mark.parametrize("bad", BAD_FLAGS, ids=lambda flags: " ".join(flags))
def test_bad_flags_exit_2_with_one_line(trained, policy, bad, capsys):
    args = ["--policy", trained["ckpt"] if policy == "checkpoint" else "expert", "--episodes", "1", *bad]
    assert exit_code(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err


@pytest.mark.parametrize(
    "flags", [["--user-box", "20,30,80,90"], ["--vlm", "openai"], ["--grounder", "color"]]
)
def test_flags_of_the_learned_agent_are_an_error_with_the_expert(flags, capsys):
    assert exit_code(["--policy", "expert", "--episodes", "1", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flags[0] in err[0] and "--policy expert" in err[0]


def test_server_flags_without_vlm_openai_are_an_error(trained, capsys):
    assert exit_code(["--policy", trained["ckpt"], "--base-url", "http://127.0.0.1:9/v1"]) == 2
    assert "--vlm openai" in capsys.readouterr().err


def test_gif_episodes_without_gif_is_said_to_be_ignored(capsys):
    cfg = rollout.parse_config(["--policy", "expert", "--gif-episodes", "3"])
    assert cfg.gif_episodes == 3 and "--gif-episodes is ignored" in capsys.readouterr().err


def test_two_colours_fill_up_to_three_and_no_body_is_left_behind(world):
    cfg = rollout.parse_config(
        ["--policy", "expert", "--colors", "purple,red", "--episodes", "3", "--max-steps", "1"]
    )
    rollout.evaluate(cfg, rollout.make_agent(cfg), world)
    for episode in range(3):  # the scenes evaluate built
        scene = tasks_lib.get("one_step").sample("id", W.episode_rng(0, episode), ["purple", "red"], None)
        objects = [o["color"] for o in scene["objects"]]
        trays = [c["color"] for c in scene["containers"]]
        assert len(set(objects)) == 3 and {"purple", "red"} <= set(objects), objects
        assert len(set(trays)) == 2 and not set(trays) & set(objects), (objects, trays)
        assert scene["target_object"] == "purple cube"
    n = pb.getNumBodies(physicsClientId=world.client)
    bodies = {pb.getBodyUniqueId(i, physicsClientId=world.client) for i in range(n)}
    assert bodies == {world.table, world.robot, *world.registry.values()}  # the last scene's bodies only
    assert len(bodies) == 2 + 3 + 2 and world.scene["instruction"] == scene["instruction"]


# --- Training scenes never leak into evaluation ----------------------------------------------
def test_a_checkpoint_refuses_to_score_its_own_demo_seeds(trained, tmp_path, capsys):
    policy, extra = policy_lib.load_checkpoint(trained["ckpt"])
    path = str(tmp_path / "listed.pt")
    policy_lib.save_checkpoint(path, policy, dict(extra, demo_seeds=[7, 8]))
    assert exit_code(["--policy", path, "--seed", "7", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seed 7" in err[0] and "trained on" in err[0]
    rollout.refuse_training_scenes(0, {"demo_seeds": [7, 8]})  # any other seed is fine


def test_a_checkpoint_without_demo_seeds_refuses_seeds_from_demo_seed_on(trained, tmp_path, capsys):
    policy, extra = policy_lib.load_checkpoint(trained["ckpt"])
    path = str(tmp_path / "old.pt")  # as written before 04_train.py stored its demo seeds
    policy_lib.save_checkpoint(path, policy, {k: v for k, v in extra.items() if k != "demo_seeds"})
    assert exit_code(["--policy", path, "--seed", str(W.DEMO_SEED + 5), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--seed {W.DEMO_SEED + 5}" in err[0] and "below" in err[0]
    rollout.refuse_training_scenes(W.DEMO_SEED - 1, {})


def test_the_tiny_checkpoint_is_never_scored_on_its_own_demo_seeds(trained):
    _, extra = policy_lib.load_checkpoint(trained["ckpt"])
    for seed in extra.get("demo_seeds", [W.DEMO_SEED]):  # 04_train.py lists them; older checkpoints do not
        with pytest.raises(W.UserError, match=f"--seed {seed}"):
            rollout.refuse_training_scenes(seed, extra)
