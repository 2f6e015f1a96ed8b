"""Stage 1: the System 2 planner of VP-VLA (paper Sec. 3.2, Eq. 2-3,
appendix "System 2 Planner Prompt Details").

The planner turns one instruction into an ordered list of atomic subtasks and then, while the robot
runs, decides when the current subtask is finished and which object / location the next one is about.
It is *event driven* (Eq. 2): invoked at t = 0 and whenever the gripper state (with the finger opening:
closed on nothing is not holding) changes, so it costs almost nothing inside a 10 Hz loop.

    t:        0 . . m . . o . . . g . . . . . r . .   m = closes on air, o = reopens, g = closes on
    planner:  K     K     K       K           K       the cube, r = opens; K = planner invoked
    subtask:  0 pick (continue) - 1 place --- done    (a drop while carrying goes back to 0 pick)

Run:  python 01_planner.py "put the red cube in the blue tray, then put the yellow cube in the green tray"
      python 01_planner.py --vlm openai --base-url http://127.0.0.1:8000/v1 --model Qwen/Qwen3-VL-4B-Instruct
"""

import base64
import contextlib
import http.client
import json
import os
import re
import sys
import time
import urllib.error
import urllib.request
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from support import cli  # the command line every script shares (support/ is not part of the reading)

UserError = cli.UserError  # an instruction the planner cannot parse: one line, exit code 2
EVENTS = ("gripper", "z_rise")  # phi of Eq. 2, the event detector's modes (EventDetector below)
VLMS = ("stub", "openai")  # StubVLM (rules, offline) | OpenAIVLM (any /v1/chat/completions server), below


@dataclass
class Config:
    instruction: cli.Positional[str] = "pick up the red cube and place it in the blue tray"
    """the task to plan and trace"""
    vlm: cli.choices(VLMS) = "stub"
    """stub: offline | openai: any /v1/chat/completions server"""
    base_url: str = "http://127.0.0.1:8000/v1"
    """--vlm openai: e.g. vLLM or Ollama serving Qwen3-VL"""
    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """--vlm openai: the paper's System 2 VLM (Sec. 4.1)"""
    event: cli.choices(EVENTS) = "gripper"
    """phi of Eq. 2: gripper (open / closed / empty) | z_rise (the tool-use rise)"""
    debounce: int = 2
    """steps a new state must hold: 2 = 0.1 s late at 10 Hz, and one-step flicker is ignored"""
    retries: int = 2
    """extra attempts after an invalid answer / failed request, then the rule-based answer"""
    timeout_s: float = 30.0
    """--vlm openai: seconds per HTTP request; the paper measured 0.78 s per VLM call"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        cli.check(self, debounce=cli.at_least(1), retries=cli.at_least(0), timeout_s=cli.at_least(0.1))


# --- Data preparation: rule-based decomposition ----------------------------------------------
# The released code splits on ", and", "," and " and "; so do we, but only before a verb
# ("salt and pepper" stays).
PICK_VERBS = r"pick up|pick|grab|grasp|lift up|lift|take|get"
PLACE_VERBS = r"put|place|set|drop|move|bring|transfer|carry|stack|take"
OTHER_VERBS = r"open|close|shut|push|pull|turn on|turn off|turn|press|slide|rotate|flip|wipe|pour|scoop|stir"
ALL_VERBS = "|".join(sorted({*PICK_VERBS.split("|"), *PLACE_VERBS.split("|"), *OTHER_VERBS.split("|")}))
SPLIT_RE = re.compile(
    rf"(?:\s*[,;]\s*(?:and\s+)?|\.\s+|\s+and\s+)(?:then\s+)?(?=(?:{ALL_VERBS})\b)"
    r"|\s*[,;]?\s+(?:and\s+)?then\s+"
)  # "..., then ..." splits whatever follows
PREPS = r"into|in to|inside|in|onto|on top of|on|to|next to|near|at"
PLACE_RE = re.compile(rf"^(?:{PLACE_VERBS})\s+(?:(?P<obj>.+?)\s+)?(?P<prep>{PREPS})\s+(?P<loc>.+)$")
PICK_RE = re.compile(rf"^(?:{PICK_VERBS})\s+(?P<obj>.+?)(?:\s+up)?$")
OTHER_RE = re.compile(rf"^(?P<verb>{OTHER_VERBS})\s+(?P<rest>.+)$")
PRONOUNS = {"it", "them", "that", "this", "this one", "that one"}
CONTAINERS = {
    "tray",
    "bowl",
    "basket",
    "box",
    "bin",
    "drawer",
    "pot",
    "pan",
    "sink",
    "jar",
    "cup",
    "mug",
    "bag",
    "cabinet",
    "container",
    "microwave",
    "oven",
    "bucket",
}
FORMS = (
    '"pick up the X and place it in the Y", "put the X in the Y", "move the X to the Y", "sort the X", '
    '"open/close the X", chained with ", then" or " and "'
)
SORT_RE = re.compile(r"^(?:sort (?P<obj>.+)|(?:throw|put) (?P<held>.+?) in its bin)$")  # knowledge


def _clean(text):
    """Lower case, single spaces, no trailing full stop, no leading "please"/"first"."""
    text = " ".join(text.lower().replace("\u2019", "'").split()).rstrip(".!")
    return re.sub(r"^(?:please|first|now)\s+", "", text)


def _noun(phrase):
    """'the red cube' -> 'red cube': the grounder looks names up without articles. A source after "from"
    ('the red mug from the plate') says where the object stands, not what it is: the name is 'red mug'."""
    if not phrase:
        return None
    return re.sub(r"^(?:the|a|an)\s+", "", re.sub(r"\s+from\s+.*$", "", phrase.strip())).strip()


def _preposition(prep, location):
    """'into'/'to' become 'in' for containers, 'onto'/'to' become 'on' for surfaces: subtasks read alike."""
    if prep == "to":
        return "in" if location.split()[-1] in CONTAINERS else "on"
    return {"into": "in", "in to": "in", "inside": "in", "onto": "on", "on top of": "on"}.get(prep, prep)


def decompose(instruction: str, knowledge=None) -> list[str]:
    """Split an instruction into atomic subtasks; a place subtask names its object, never "it"."""
    subtasks, held, last_object = [], None, None
    table = (knowledge or {}).get("category_of", {})  # the task's {object: category}; "bins": {category: bin}
    for clause in [c for c in SPLIT_RE.split(_clean(instruction)) if c]:
        if (m := SORT_RE.match(clause)) and (obj := _noun(m["obj"] or m["held"])) not in table:
            known = ", ".join(table) or "no object (the task being planned gives no categories)"
            raise UserError(f"cannot sort '{obj}': the stub VLM's category table has {known}")
        if m:  # "sort the X" is "put the X in the bin of its category"
            clause = f"put the {obj} in the {knowledge['bins'][table[obj]]}"
        if m := PLACE_RE.match(clause):
            obj = _noun(re.sub(r"\s+(?:down|up|back)$", "", m["obj"] or "it"))
            if obj in PRONOUNS:
                obj = held or last_object
            if obj is None:
                raise UserError(f"'{clause}' says 'it' before naming an object; understood forms: {FORMS}")
            loc = _noun(m["loc"])
            if held != obj:  # "put the X in the Y" implies picking X up first
                subtasks.append(f"pick up the {obj}")
            subtasks.append(f"place the {obj} {_preposition(m['prep'], loc)} the {loc}")
            held, last_object = None, obj
        elif m := PICK_RE.match(clause):
            held = last_object = _noun(re.sub(r"^up\s+", "", m["obj"]))
            subtasks.append(f"pick up the {held}")
        elif OTHER_RE.match(clause):
            subtasks.append(clause)  # manipulation verbs stay as written ("close the drawer")
        else:
            raise UserError(f"cannot parse '{clause}' in {instruction!r}; understood forms: {FORMS}")
    if not subtasks:
        raise UserError(f"empty instruction; understood forms: {FORMS}")
    return subtasks


def subtask_targets(subtask: str) -> tuple[str, str | None, str | None]:
    """(kind, target_object, target_location) by the paper's rules: PICK and OTHER name the object only."""
    s = _clean(subtask)
    if m := PLACE_RE.match(s):
        return "place", _noun(m["obj"]) or _noun(m["loc"]), _noun(m["loc"])
    if m := PICK_RE.match(s):
        return "pick", _noun(re.sub(r"^up\s+", "", m["obj"])), None
    rest = OTHER_RE.match(s)["rest"] if OTHER_RE.match(s) else s
    parts = re.split(rf"\s+(?:{PREPS}|from|with)\s+", rest)
    obj = _noun(parts[0]) if parts[0] not in PRONOUNS or len(parts) == 1 else _noun(parts[-1])
    return "other", obj, None


# --- Eq. 2: the event detector --------------------------------------------------------------
class EventDetector:
    """E_t = 1(|phi(S_t) - phi(S_{t-1})| > eps), debounced; each mode keeps its own state.
    gripper: phi = gripper_phi(). A value more than eps from the accepted state for `debounce` steps in
             a row becomes the accepted state, and E_t = 1 once: a shorter flicker never fires.
    z_rise:  phi = end-effector height. Fires once z has stayed eps (metres) above its lowest point
             for `debounce` steps; then follows the peak, re-arming when z falls eps below it."""

    def __init__(self, mode="gripper", eps=None, debounce=2):
        if mode not in EVENTS:
            raise ValueError(f"event mode must be 'gripper' or 'z_rise', got {mode!r}")
        self.mode, self.debounce = mode, max(1, int(debounce))
        self.eps = eps if eps is not None else (0.5 if mode == "gripper" else 0.04)  # 4 cm: a lift, not noise
        self.reset()

    def reset(self):
        self.accepted_state, self.pending_steps = None, 0  # gripper: the state E_t last fired for
        self.lowest_z, self.peak_z, self.rising_steps = None, None, 0  # z_rise: peak_z is None while armed

    def update(self, gripper_state: float, ee_z: float) -> bool:
        return self._gripper(float(gripper_state)) if self.mode == "gripper" else self._z_rise(float(ee_z))

    def _gripper(self, phi):
        if self.accepted_state is None:  # t = 0: nothing to compare with
            self.accepted_state = phi
        self.pending_steps = self.pending_steps + 1 if abs(phi - self.accepted_state) > self.eps else 0
        if fired := self.pending_steps >= self.debounce:
            self.accepted_state, self.pending_steps = phi, 0
        return fired

    def _z_rise(self, z):
        if self.peak_z is not None:  # after a fire: follow the peak until the arm comes down again
            self.peak_z = max(self.peak_z, z)
            if self.peak_z - z > self.eps:
                self.lowest_z, self.peak_z = z, None  # re-armed from here
            return False
        self.lowest_z = z if self.lowest_z is None else min(self.lowest_z, z)  # t = 0 starts the low
        self.rising_steps = self.rising_steps + 1 if z - self.lowest_z > self.eps else 0
        if fired := self.rising_steps >= self.debounce:
            self.peak_z, self.rising_steps = z, 0
        return fired


EMPTY_BELOW_M = 0.01  # closed fingers nearer than 1 cm hold nothing (a 4.5 cm cube: ~0.045 m, air: ~0.000 m)
OPEN, HOLDING, EMPTY = 0.0, 1.0, 2.0  # the values of phi: any two differ by more than eps = 0.5


def gripper_phi(gripper_closed, finger_width_m=None) -> float:
    """phi of Eq. 2 in gripper mode. Without a finger width, the paper's open / closed; with one, an object
    slipping out of the closed hand changes phi too (a VLM sees it as an empty closed gripper)."""
    if float(gripper_closed) <= 0.5:
        return OPEN
    return EMPTY if finger_width_m is not None and finger_width_m < EMPTY_BELOW_M else HOLDING


# --- Appendix, Table "task decomposition": the first prompt -----------------------------------
def decomposition_prompt(instruction: str, knowledge=None) -> str:
    rules = "".join(f"\n- {rule}" for rule in (knowledge or {}).get("prompt_rules", ()))  # sort: bins
    return f"""Task description: {" ".join(instruction.split())}

Instruction: break this robot manipulation task into an ordered list of atomic subtasks.

Subtask types:
- pick: grasp and lift one object (e.g. "pick up the cup")
- place: put the held object somewhere (e.g. "place the cup on the table")
- manipulation: act on an object in place (e.g. "close the drawer", "open the microwave")

Rules:
- Keep each subtask short and plain.
- Use the object and location names exactly as the task description spells them.{rules}

Output format (one JSON object, nothing else):
{{"subtasks": ["subtask 1", "subtask 2", ...]}}"""


# --- Appendix, Table "subtask completion detection": the prompt at every event -----------------
# One gripper: LEFT; RIGHT is marked absent (the paper's template also serves two arms).
# We add the finger opening.
COMPLETION_PROMPT = (
    """Task: {task}
Current subtask: {current}
Next subtask: {next_subtask}

Images:
- Image A: the scene when the current subtask began.
- Image B: the scene now.
Compare Image A with Image B to judge whether the current subtask is finished.

Gripper state:
LEFT_GRIPPER = {state}{opening}
RIGHT_GRIPPER = absent (single-arm robot)
{notices}
Decision:
- "continue" if "{current}" is still under way;
- "proceed" if it is finished and the robot should move on to the next subtask.
Proceed only when the images and the gripper state both say the subtask is finished. A closed gripper
that is empty in the images (LEFT_FINGER_OPENING under {empty_m:.3f} m, if given) has picked up nothing.

Answer rules:
- target_object: the noun phrase of the object, with its colour (e.g. "red cube", "drawer").
- target_location: a noun phrase for where it goes (e.g. "blue tray"), else null.
- The targets describe the subtask worked on after your decision: the next one if you proceed
  (the current one if it was the last), the current one if you continue.
- pick: target_object only. place: target_object and target_location.
- other actions (open, close, push, ...): target_object only.

Output format (one JSON object, nothing else):
{{"reasoning": "...", "decision": "continue" or "proceed", "target_object": "...", """
    '"target_location": "..." or null}}'
)


def completion_prompt(
    task, current, next_subtask, gripper_closed, change=None, rise_m=None, finger_width_m=None
) -> str:
    """change = (previous, current) gripper words if the state changed since the last call
    ("closed -> closed": the closed hand lost what it held, or gained it);
    rise_m = the end effector's rise (the tool-use appendix's z_rise)."""
    notices = ""
    if change is not None:
        notices += (
            f"\nGRIPPER STATE CHANGE DETECTED:\nLEFT_GRIPPER: {change[0]} -> {change[1]}\n"
            "A change like this often means the current subtask has just been finished;\n"
            "weigh it together with the images before you decide.\n"
        )
    if rise_m is not None:  # tool use: a gripper closed on a tool cannot show a stage ending, a rise can
        notices += (
            f"\nEND EFFECTOR RISE DETECTED: the gripper rose {rise_m:.3f} m since the last check.\n"
            "The gripper stays closed on a held tool from its grasp on, so once the tool is held,\n"
            "judge progress from the images and this rise, not from the gripper state.\n"
        )
    opening = "" if finger_width_m is None else f"\nLEFT_FINGER_OPENING = {finger_width_m:.3f} m"
    return COMPLETION_PROMPT.format(
        task=" ".join(task.split()),
        current=current,
        notices=notices,
        opening=opening,
        next_subtask=next_subtask or "None (this is the last subtask)",
        state="closed" if gripper_closed else "open",
        empty_m=EMPTY_BELOW_M,
    )


def rule_based_answer(current, next_subtask, change=None, rose=False, finger_width_m=None) -> dict:
    """What a good VLM concludes from the gripper alone: a pick ends when the gripper comes to hold something
    (under z_rise also "closed -> closed": air at the last rise), a place or other action when it opens; else
    a rise does."""
    kind = subtask_targets(current)[0]
    if change is not None:
        empty = change[1] == "closed" and gripper_phi(1, finger_width_m) == EMPTY
        finished = (change[1] == "closed" if kind == "pick" else change == ("closed", "open")) and not empty
        why = f"gripper {change[0]} -> {change[1]}" + (
            f" on nothing ({finger_width_m:.3f} m)" if empty else ""
        )
        why += f" {'ends' if finished else 'does not end'} '{current}'"
    else:
        finished, why = rose, ("the arm rose after" if rose else "no state change yet in") + f" '{current}'"
    _, obj, loc = subtask_targets(next_subtask if finished and next_subtask else current)
    return {
        "reasoning": why,
        "decision": "proceed" if finished else "continue",
        "target_object": obj,
        "target_location": loc,
    }


# --- Eq. 3: the VLM, as vlm(prompt, images) -> str ------------------------------------------
class StubVLM:
    """Offline VLM: reads the prompt text (nothing else) and answers in the paper's JSON formats. It
    judges a grasp by LEFT_FINGER_OPENING, what a real VLM sees as a full or empty closed gripper."""

    def __init__(self, knowledge=None):  # the task's world knowledge (sort: categories); a VLM has its own
        self.knowledge = knowledge or {}

    def __call__(self, prompt: str, images: list) -> str:
        if m := re.search(r"^Task description: (.*)$", prompt, re.M):  # decomposition prompt
            try:
                return json.dumps({"subtasks": decompose(m[1], self.knowledge)})
            except ValueError:
                return json.dumps({"subtasks": []})
        field_of = lambda label: re.search(rf"^{label}: (.*)$", prompt, re.M)[1]
        nxt = field_of("Next subtask")
        change = re.search(r"^LEFT_GRIPPER: (\w+) -> (\w+)$", prompt, re.M)
        # fingers shut on nothing can measure a hair under zero (-2e-8 m), which the prompt writes -0.000
        opening = re.search(r"^LEFT_FINGER_OPENING = (-?[0-9.]+) m$", prompt, re.M)
        return json.dumps(
            rule_based_answer(
                field_of("Current subtask"),
                None if nxt.startswith("None (") else nxt,
                change.groups() if change else None,
                "END EFFECTOR RISE DETECTED" in prompt,
                float(opening[1]) if opening else None,
            )
        )


class VLMError(RuntimeError):
    """A VLM call that failed: the server is down, timed out, or answered something unusable."""


# What a VLM call can really raise: the planner falls back on these, a bug of ours (TypeError...) surfaces.
VLM_CALL_ERRORS = (
    VLMError,
    urllib.error.URLError,
    TimeoutError,
    ConnectionError,
    http.client.HTTPException,
    ValueError,
)


class OpenAIVLM:
    """Any OpenAI-compatible /v1/chat/completions server, standard library only; images go as base64 PNG
    image_url parts; 5xx, 429 and network errors are retried."""

    def __init__(
        self,
        base_url="http://127.0.0.1:8000/v1",
        model="Qwen/Qwen3-VL-4B-Instruct",
        timeout_s=30.0,
        retries=2,
        backoff_s=0.5,
        api_key_env=("VP_VLA_API_KEY", "OPENAI_API_KEY"),
    ):
        base = base_url.rstrip("/")
        self.url = (base if base.endswith("/v1") else base + "/v1") + "/chat/completions"
        self.model, self.timeout_s, self.retries, self.backoff_s = model, timeout_s, retries, backoff_s
        self.api_key = next((os.environ[k] for k in api_key_env if os.environ.get(k)), None)

    @staticmethod
    def png_data_url(rgb: np.ndarray) -> str:
        ok, png = cv2.imencode(
            ".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
        )  # cv2 wants BGR
        if not ok:  # our image, not the server: a bug to see, never an empty picture sent to the VLM
            raise RuntimeError(
                f"cv2.imencode could not encode a {np.shape(rgb)} {np.asarray(rgb).dtype} image as PNG"
            )
        return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode("ascii")

    def __call__(self, prompt: str, images: list) -> str:
        content = [{"type": "text", "text": prompt}] + [
            {"type": "image_url", "image_url": {"url": self.png_data_url(im)}} for im in images
        ]
        body = json.dumps(
            {
                "model": self.model,
                "messages": [{"role": "user", "content": content}],
                "temperature": 0.0,
                "max_tokens": 512,
            }
        ).encode()
        headers = {"Content-Type": "application/json"} | (
            {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}
        )  # local servers need no key
        error = None
        for attempt in range(self.retries + 1):
            time.sleep(self.backoff_s * attempt)  # 0 s before the first attempt
            try:
                request = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
                with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                    message = json.loads(response.read())["choices"][0]["message"]["content"]
                if isinstance(message, list):  # some servers return content parts
                    message = "".join(part.get("text", "") for part in message)
                return message or ""
            except urllib.error.HTTPError as e:
                error = f"HTTP {e.code} from {self.url}"
                if e.code < 500 and e.code != 429:
                    break  # a wrong model name or key will not fix itself
            except (*VLM_CALL_ERRORS, KeyError, IndexError) as e:  # KeyError, IndexError: the reply's shape
                error = f"{type(e).__name__}: {e} ({self.url})"
        raise VLMError(f"VLM request failed after {attempt + 1} attempt(s): {error}")


# --- Parsing what a VLM writes back ---------------------------------------------------------
def first_json_object(text: str) -> dict | None:
    """The first JSON object in text that may carry prose, code fences or a <think> block."""
    text = re.sub(r"<think>.*?</think>", "", text or "", flags=re.S)
    decoder = json.JSONDecoder()
    for start in (i for i, ch in enumerate(text) if ch == "{"):
        with contextlib.suppress(ValueError):  # not JSON from this brace on: try the next one
            if isinstance(value := decoder.raw_decode(text, start)[0], dict):
                return value
    return None


def parse_subtasks(text):
    subtasks = (first_json_object(text) or {}).get("subtasks")
    ok = isinstance(subtasks, list) and subtasks and all(isinstance(s, str) and s.strip() for s in subtasks)
    return [" ".join(s.split()) for s in subtasks] if ok else None


def parse_completion(text, kinds):
    """Validated completion answer, or None. kinds maps each decision to the kind ("pick", "place",
    "other") of the subtask its targets describe: a place needs a location, the others drop it.
    "reasoning" may be missing (it is never used); the other three keys must be there."""
    answer = first_json_object(text) or {}
    decision = str(answer.get("decision", "")).strip().lower()
    obj, loc = answer.get("target_object"), answer.get("target_location")
    if decision not in kinds or "target_location" not in answer or not isinstance(obj, str) or not _noun(obj):
        return None
    loc = None if loc is None or str(loc).strip().lower() in ("", "null", "none", "n/a") else loc
    if not (loc is None or isinstance(loc, str)) or (kinds[decision] == "place" and loc is None):
        return None
    name = lambda phrase: _noun(" ".join(phrase.lower().split()))  # registry names are lower case
    return {
        "reasoning": str(answer.get("reasoning", "")),
        "decision": decision,
        "target_object": name(obj),
        "target_location": name(loc) if kinds[decision] == "place" else None,
    }


# --- The planner: Eq. 2 decides when, Eq. 3 decides what ---------------------------------------
@dataclass
class PlannerOutput:
    subtask_index: int
    subtask: str
    target_object: str | None
    target_location: str | None  # None while picking (the paper's PICK rule)
    advanced: bool  # this invocation moved on to the next subtask (or finished the task)
    done: bool  # the last subtask is complete


def pick_to_redo(subtasks, index, phi) -> int:
    """The subtask to go back to when the closed hand lost its hold during subtasks[index] (phi: now OPEN or
    EMPTY). A tool is the object of a pick followed by another pick, made with it (tool use: "pick up the
    hook", then "pick up the basket"), and the hand holds it from then on: losing it, open or empty, goes back
    to its pick. Else an object that left the closed hand while placing goes back to its pick, right before;
    an opening hand finishes a place, and the index stays."""
    kinds = [subtask_targets(s)[0] for s in subtasks]
    tool = next((i for i in range(index) if kinds[i] == kinds[i + 1] == "pick"), None)
    if tool is not None:
        return tool
    return index - 1 if phi == EMPTY and kinds[max(index - 1, 0) : index + 1] == ["pick", "place"] else index


class Planner:
    """Call .step() once per control step; the VLM runs only at t = 0 and on events (after the last subtask
    only when the hand loses what it held: a finished pick may be undone). .calls counts invocations, .log
    keeps one dict per call, .fallbacks the answers (the decomposition's too) the VLM failed to give: an
    invalid answer is retried `retries` times, a failed call (VLM_CALL_ERRORS) falls back at once."""

    def __init__(self, instruction, vlm=None, event="gripper", debounce=2, retries=2, knowledge=None):
        self.instruction, self.vlm, self.retries = instruction, vlm or StubVLM(knowledge), retries
        self.detector = EventDetector(event, debounce=debounce)
        self.subtasks, problem = self._ask(decomposition_prompt(instruction, knowledge), [], parse_subtasks)
        self.decomposition_source = "vlm" if self.subtasks else "rule"
        if not self.subtasks:
            self.subtasks = decompose(instruction, knowledge)  # UserError: bad input, before any rollout
            warnings.warn(
                f"planner: {problem} for the decomposition; using the rule-based split", stacklevel=2
            )
        self.reset()

    def reset(self):
        self.detector.reset()
        self.index, self.t, self.calls, self.log = 0, 0, 0, []
        self.current, self.image_a, self.last_phi, self.z_low = None, None, None, np.inf
        self.last_event = False  # E_t of the latest step (shown by the demo trace)

    @property
    def fallbacks(self) -> int:
        return (self.decomposition_source == "rule") + sum(entry["source"] == "rule" for entry in self.log)

    def _ask(self, prompt, images, parse):
        """(parsed answer, None) or (None, what went wrong) after at most 1 + retries attempts."""
        problem = None
        for _ in range(self.retries + 1):
            try:
                text = self.vlm(prompt, images)
            except VLM_CALL_ERRORS as e:  # a rollout must survive a dead server (not a bug of ours)
                return None, f"VLM error: {e}"
            if (parsed := parse(text)) is not None:
                return parsed, None
            problem = f"{self.retries + 1} invalid answers, the last {str(text)[:60]!r}"
        return None, problem

    def step(
        self,
        frame: "np.ndarray | Callable[[], np.ndarray]",
        gripper_closed: float,
        ee_z: float,
        finger_width_m: float | None = None,
    ) -> PlannerOutput | None:
        """frame: the overhead image, or a function that renders it (System 2 looks only on a call);
        finger_width_m: the measured finger opening (None: unknown, a closed gripper holds)."""
        phi = gripper_phi(gripper_closed, finger_width_m)
        event = self.last_event = self.detector.update(phi, ee_z)
        self.t, self.z_low = self.t + 1, min(self.z_low, float(ee_z))
        lost_hold = event and self.last_phi == HOLDING and phi != HOLDING  # dropped, or let go
        if (self.t > 1 and not event) or (self.current is not None and self.current.done and not lost_hold):
            return None  # the cheap path: no event, keep the previous output
        frame = frame() if callable(frame) else frame
        if lost_hold:
            self.index = pick_to_redo(self.subtasks, self.index, phi)  # ask again if that pick is done
        self.image_a = np.array(frame, copy=True) if self.image_a is None else self.image_a  # t = 0: Image A
        word = lambda value: "open" if value == OPEN else "closed"
        change = None if self.last_phi in (None, phi) else (word(self.last_phi), word(phi))
        rise_m = float(ee_z) - self.z_low if event and self.detector.mode == "z_rise" else None
        current = self.subtasks[self.index]
        nxt = self.subtasks[self.index + 1] if self.index + 1 < len(self.subtasks) else None
        prompt = completion_prompt(
            self.instruction, current, nxt, phi != OPEN, change, rise_m, finger_width_m
        )
        kinds = {"continue": subtask_targets(current)[0], "proceed": subtask_targets(nxt or current)[0]}
        answer, problem = self._ask(prompt, [self.image_a, frame], lambda text: parse_completion(text, kinds))
        source = "vlm" if answer else "rule"
        if source == "rule":
            warnings.warn(
                f"planner: {problem} at step {self.t - 1}; using the rule-based answer", stacklevel=2
            )
            answer = rule_based_answer(current, nxt, change, rise_m is not None, finger_width_m)
        advanced = answer["decision"] == "proceed"
        done = advanced and nxt is None
        if advanced and not done:
            self.index, self.image_a = self.index + 1, np.array(frame, copy=True)  # new Image A
        self.calls, self.last_phi, self.z_low = self.calls + 1, phi, float(ee_z)
        self.log.append({"t": self.t - 1, "source": source, **answer})
        self.current = PlannerOutput(
            self.index,
            self.subtasks[self.index],
            answer["target_object"],
            answer["target_location"],
            advanced,
            done,
        )
        return self.current


# --- Demo: a simulated gripper trace (no simulator needed) ------------------------------------
def simulated_trace(subtasks):
    """(gripper_closed, ee_z, note) per step: descend, toggle the gripper at the bottom, lift; the first
    place phase starts with a one-step gripper flicker to show the debounce."""
    rows, grip, flickered = [(0.0, 0.20, "")], 0.0, False
    for s in subtasks:
        kind = subtask_targets(s)[0]
        if kind == "place" and not flickered:
            rows += [(0.0, 0.20, "one-step flicker"), (1.0, 0.20, "")]
            flickered = True
        toggles = [1.0] if kind == "pick" else [0.0] if kind == "place" else [1.0, 0.0]
        rows += [(grip, 0.12, ""), (grip, 0.05, "")]
        for grip in toggles:
            rows += [(grip, 0.05, ""), (grip, 0.05, "")]
        rows += [(grip, 0.12, ""), (grip, 0.20, "")]
    return rows


def main(cfg: Config) -> int:
    vlm = OpenAIVLM(cfg.base_url, cfg.model, cfg.timeout_s, cfg.retries) if cfg.vlm == "openai" else StubVLM()
    planner = Planner(
        cfg.instruction, vlm, cfg.event, cfg.debounce, cfg.retries
    )  # UserError: an unparsable instruction
    print(json.dumps({"subtasks": planner.subtasks}, indent=2))
    frame = np.full((224, 224, 3), 128, np.uint8)  # no simulator here: a grey stand-in frame
    print(f"trace (event={cfg.event}, debounce={cfg.debounce} steps at 10 Hz, vlm={cfg.vlm}):")
    print("   t  gripper  z_m   E  planner")
    for t, (grip, z, note) in enumerate(simulated_trace(planner.subtasks)):
        out = planner.step(frame, grip, z)
        what = (
            "-"
            if out is None
            else (
                f"{planner.log[-1]['decision']:8s} -> "
                + ("DONE" if out.done else f"[{out.subtask_index}] {out.subtask}")
                + f"  (object={out.target_object}, "
                f"location={out.target_location})"
            )
        )
        event, note = "-" if t == 0 else "1" if planner.last_event else ".", f"  <- {note}" if note else ""
        print(f"  {t:2d}  {'closed' if grip else 'open':7s}  {z:.2f}  {event}  {what}{note}")
    print(f"planner invoked {planner.calls} times in {t + 1} steps; done={planner.current.done}")
    return 0


def parse_config(argv):
    return cli.parse(argv, Config)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
