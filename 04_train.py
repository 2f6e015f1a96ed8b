"""04_train.py: joint training of System 1, L = L1(actions) + lambda * 1_event * CE(grounding) (Eq. 6).

The paper (Sec. 3.3) trains the VLA on demonstrations whose frames carry visual prompts, and adds an
auxiliary grounding task on key frames only (the first frame and every frame where the event detector
fires): the VLM must write the binned JSON of the prompts it sees. That loss reaches only the VLM's
parameters omega; the action head psi learns from the L1 action loss alone.

    data/demos/*.npz --(02_prompts.annotate)--> per-frame crosshair / box / key flag / JSON
        --(02_prompts.prompt_image, drawn from stored geometry)--> the images of the variant
        --(03_policy.VPPolicy)--> K actions + grounding logits --> Eq. 6 --> AdamW (omega, psi)

    frame t:    o_t ...................  one sample: the chunk a_t .. a_{t+K-1} (K = 8)
    key frames: K . . . . . . K . . . .  (first frame, planner events): + lambda * CE(JSON)

Run:
    python 04_train.py --variant full --out runs/full       # records demos first if data/demos is short
    python 04_train.py --variant no_prompt --out runs/no_prompt
    python 04_train.py --demos one_step=4,pick=4 --steps 20 --out runs/tiny  # seconds: what the tests run
    python 04_train.py --demos sort=300 --out runs/sort     # any registered task's demos (tasks/__init__.py)
    torchrun --nproc_per_node=2 04_train.py --variant full --out runs/full_ddp
"""

import dataclasses
import glob
import importlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from support import (
    cli,  # the command line every script shares (support/ is not part of the reading)
    runs,  # torchrun's waiting, Ctrl-C after a step, the loss curve, peak memory
)
from support import files as files_lib  # folder locks and the annotation cache, shared by parallel trainings

prompts = importlib.import_module("02_prompts")
policy_lib = importlib.import_module("03_policy")
world_lib = importlib.import_module("00_world")  # demos are recorded in chapter zero's simulator
tasks = importlib.import_module("tasks")  # the registry: each family's demo seed (TASK.demo_seed)
common_lib = importlib.import_module("tasks.common")  # recording, the planner event each demo's task needs
HERE = os.path.dirname(os.path.abspath(__file__))


@dataclass
class Config:
    variant: cli.choices(policy_lib.VARIANTS) = "full"
    """a key of 03_policy.VARIANTS: which images, prompt style, grounding weight"""
    out: str = "runs/full"
    """run folder: policy.pt, loss.csv, loss.png, log.txt"""
    demos_dir: str = "data/demos"
    """recorded expert episodes (python -m tasks record); shared by all variants"""
    demos: str = "one_step=200,pick=200"
    """TASK=COUNT,...: demos per family, recorded first where a folder holds fewer; any task of
    tasks/__init__.py (make sort: sort=300; make scoop: hook=120); the scene seeds are each task's
    TASK.demo_seed"""
    miss_fraction: float = 0.1
    """share of demos whose first grasp misses on purpose and is retried (recoveries)"""
    word_dropout: float = 0.0
    """share of samples whose colour and cell words become <unk> (0: both arms' headline)"""
    shift_px: int = 0
    """random-shift augmentation of the action batch: each sample's views move by up to this many px"""
    lambda_ground: float | None = None
    """grounding weight of Eq. 6; unset: the variant's (0.1 for full, 0 without prompts)"""
    film_skip_prompt: bool = False
    """the instruction conditions the raw views only, not the prompt view"""
    precision: cli.choices(policy_lib.PRECISIONS) = "auto"
    """03_policy.Config.precision: bf16 where the CPU has AMX, else fp32"""
    steps: int = 4000
    """optimiser steps (~7 min on 2 CPU cores for the full variant)"""
    batch: int = 32
    """action samples per step (the released code: 32)"""
    key_batch: int = 8
    """key-frame samples per step for the grounding loss (the released code: 8)"""
    lr_omega: float = 5e-4
    """learning rate of the VLM (omega); the paper: 1e-5 for a pretrained one, ours is new"""
    lr_psi: float = 1e-3
    """learning rate of the action head (psi); the paper: 1e-4, ten times omega's; ours is larger"""
    warmup: int = 200
    """linear warm-up steps, then cosine decay to 10%"""
    weight_decay: float = 0.01
    """AdamW's, on both parameter groups"""
    grad_clip: float = 1.0
    """gradient-norm clip, as in the paper's recipe"""
    resolution: int = 64
    """R: the policy's image size (cameras stay 224)"""
    chunk: int = 8
    """K: actions per chunk"""
    seed: int = 0
    """where this run's random draws start: model initialisation and batch sampling (the demos' scenes are
    each task's TASK.demo_seed)"""
    log_every: int = 100
    """one log line every N steps"""
    save_every_s: float = 120.0
    """checkpoint at least this often, so an interruption loses little"""
    resume: bool = False
    """continue from out/policy.pt (weights, optimiser, step)"""

    def __post_init__(self):  # each value against what it means (cli.check: a UserError naming the flag)
        at_least, between = cli.at_least, cli.between
        cli.check(
            self,
            miss_fraction=between(0, 1),
            word_dropout=between(0, 1),
            shift_px=between(0, self.resolution // 2 - 1),
            lambda_ground=at_least(0),
            steps=at_least(1),
            batch=at_least(1),
            key_batch=at_least(1),
            lr_omega=at_least(0),
            lr_psi=at_least(0),
            warmup=at_least(0),
            weight_decay=at_least(0),
            grad_clip=at_least(0),
            resolution=at_least(16),
            chunk=at_least(1),
            seed=at_least(0),
            log_every=at_least(1),
            save_every_s=at_least(0),
        )
        if not demo_families(self):
            raise cli.UserError(f"--demos must name at least one family with demos, got {self.demos!r}")


# --- Data: demos -> annotated, drawn, tensorised samples ------------------------------------------
def demo_counts(text):
    """--demos "one_step=200,pick=200" -> {"one_step": 200, "pick": 200}; a UserError names what is wrong."""
    counts = {}
    for item in cli.split_list(text):  # the list convention of every flag (support/cli.py)
        name, _, count = item.strip().partition("=")
        if not count.strip().isdigit():
            raise world_lib.UserError(
                f"--demos must be TASK=COUNT,... (e.g. one_step=200,pick=200), got {text!r}"
            )
        if name.strip() not in tasks.TASKS:
            raise world_lib.UserError(
                f"--demos: unknown task {name.strip()!r}; one of {', '.join(tasks.TASKS)}"
            )
        counts[name.strip()] = int(count)
    return counts


def demo_families(cfg):
    """(task, count, folder, scene seed) of every family of demos this run trains on, in the registry's order
    (however --demos lists them: the same demos give the same samples). Each family has its own folder and
    seed (its TASK.demo_seed), so adding one never changes another. The registry's first family (one_step)
    lives in demos_dir itself, where `python -m tasks record` puts demos by default; the others beside it."""
    counts, first = demo_counts(cfg.demos), next(iter(tasks.TASKS))
    return [
        (
            task,
            counts[task],
            cfg.demos_dir if task == first else f"{cfg.demos_dir}_{task}",
            tasks.get(task).TASK.demo_seed,
        )
        for task in tasks.TASKS
        if counts.get(task, 0) > 0
    ]


def ensure_demos(cfg):
    """The demo files of every family, recorded (tasks/common.record) where a folder holds too few. The first
    `count` files by name: a smaller run's demos are always among a larger run's (nested subsets)."""

    def top_up(family):
        task, count, folder, seed = family
        have = len(glob.glob(os.path.join(folder, "episode_*.npz")))
        if have < count:
            print(f"recording {count - have} expert demos ({task}) into {folder}", flush=True)
            common_lib.record(
                folder, count, seed=seed, split="id", task=task, miss_fraction=cfg.miss_fraction
            )

    # Two trainings started side by side (make demo --workers 2) record two families at once: each family's
    # folder is locked while it is topped up, and one another process holds is done last.
    files_lib.each_under_its_lock(demo_families(cfg), lambda family: family[2], top_up)
    files = []
    for _, count, folder, _ in demo_families(cfg):
        files += sorted(glob.glob(os.path.join(folder, "episode_*.npz")))[:count]
    return files


def chunk_targets(actions, K):
    """(T, 4) actions -> (T, K, 4): the K actions from each frame on. Past the end the arm holds
    still with the last gripper command, which is what the episode's end looks like."""
    hold = np.concatenate([np.zeros(3, np.float32), actions[-1, 3:]])
    padded = np.concatenate([actions, np.tile(hold, (K - 1, 1))])  # (T + K - 1, 4)
    return np.stack([padded[t : t + K] for t in range(len(actions))])  # (T, K, 4)


def annotations(path):
    """02_prompts.annotate of one demo, cached beside it: every variant of a run (and every run on the
    same demos) reads the same annotation, so it is computed once. The cache is keyed by the source of
    the planner and the prompt chapters and by the event the demo's task needs (tool use: z_rise), so
    editing either chapter, or a task's EVENT, re-annotates."""
    episode = world_lib.load_episode(path)
    event = common_lib.planner_event(episode["scene"]["task"])  # what 05_rollout's planner runs with
    sources = [os.path.join(HERE, f"{name}.py") for name in ("01_planner", "02_prompts")]
    key = files_lib.sources_key(sources, salt=event)
    cache = os.path.join(os.path.dirname(path), ".annotations", key, os.path.basename(path) + ".json")
    return episode, files_lib.json_cache(cache, lambda: prompts.annotate(episode, event=event))


def build_dataset(cfg, files, variant, vocab=None):
    """All frames of all episodes as tensors, with the variant's images drawn from stored geometry."""
    tokenizer = prompts.GroundingTokenizer()
    episodes, columns = [], {k: [] for k in ("images", "proprio", "chunks", "answers", "key", "episode")}
    for index, path in enumerate(tqdm(files, desc="annotating demos", file=sys.stderr, disable=None)):
        episode, frames = annotations(path)
        episodes.append(episode["instruction"])
        for t, frame in enumerate(frames):
            views = {"third": episode["third"][t], "wrist": episode["wrist"][t]}
            if variant["style"] is not None:
                views["prompt"] = prompts.prompt_image(
                    episode["third"][t],
                    frame,
                    variant["style"],
                    variant["decomposition"],
                    size=cfg.resolution,
                )
            images = policy_lib.images_to_tensor([views[n] for n in variant["images"]], cfg.resolution)
            columns["images"].append(images)  # (n_img, 3, R, R) uint8
            columns["proprio"].append([*episode["ee_pos"][t], episode["gripper_closed"][t]])
            json_target = prompts.frame_json(frame, decomposition=variant["decomposition"])
            columns["answers"].append(tokenizer.encode(json_target))
            columns["key"].append(frame["key_frame"])
            columns["episode"].append(index)
        columns["chunks"].append(chunk_targets(episode["actions"], cfg.chunk))
    vocab = vocab or policy_lib.Vocab.build(episodes)
    longest = max(len(a) for a in columns["answers"])
    answers = torch.full((len(columns["answers"]), longest), tokenizer.pad_id, dtype=torch.long)
    for i, ids in enumerate(columns["answers"]):
        answers[i, : len(ids)] = torch.tensor(ids)
    max_len = policy_lib.Config.max_text_len
    text = torch.tensor([vocab.encode(instruction, max_len) for instruction in episodes])  # (E, L)
    episode_of = torch.tensor(columns["episode"])
    return dict(
        images=torch.stack(columns["images"]),
        text=text[episode_of],
        proprio=torch.tensor(np.asarray(columns["proprio"], np.float32)),
        chunks=torch.from_numpy(np.concatenate(columns["chunks"])),
        answers=answers,
        key=torch.tensor(columns["key"]),
        vocab=vocab,
    )


# --- The training recipe: what every arm of a comparison shares, and what it may choose ---------------
# Word dropout replaces the colour words and the cell numbers of an instruction by <unk> in a share of
# the training samples; then the prompt image (where there is one) is the channel that always says
# where. `make fair` runs every recipe for both arms; each arm's headline recipe is its best on `id`
# only, and for both full and no_prompt that is plain (no dropout, the variant's lambda): results/fair/
# RESULTS.md. So the defaults below are the headline, and the other recipes are flags.
DROPPED_WORDS = (*world_lib.COLORS, "1", "2", "3", "4")  # object and place words (colours, rows, columns)


def shift_images(images, max_px, generator=None):
    """Random shifts (DrQ, Kostrikov et al. 2020; Diffusion Policy's random crop): each sample's views move
    together by up to max_px pixels in x and y, edges repeated. The target and the gripper move together
    in the third-person and prompt views, so what stays true is where they are relative to each other.
    images (B, n_img, 3, R, R) uint8 -> the same shape, a new tensor."""
    B, n_img, C, R, _ = images.shape
    padded = torch.nn.functional.pad(
        images.flatten(1, 2).float(), (max_px,) * 4, mode="replicate"
    )  # (B, n*3, R+2s, R+2s)
    offset = torch.randint(
        0, 2 * max_px + 1, (B, 2), generator=generator
    )  # (B, 2): top-left corner of the crop
    rows = (offset[:, 0, None] + torch.arange(R))[:, None, :, None]  # (B, 1, R, 1)
    cols = (offset[:, 1, None] + torch.arange(R))[:, None, None, :]  # (B, 1, 1, R)
    crop = padded[
        torch.arange(B)[:, None, None, None], torch.arange(n_img * C)[None, :, None, None], rows, cols
    ]
    return crop.to(torch.uint8).view(B, n_img, C, R, R)


def recipe(cfg):
    """(lambda_ground, word_dropout) of this run: lambda from the flag, or the variant's (0.1 for full)."""
    variant = policy_lib.VARIANTS[cfg.variant]
    return (variant["lambda_ground"] if cfg.lambda_ground is None else cfg.lambda_ground), cfg.word_dropout


def augmentations(cfg, vocab, word_dropout, generator):
    """(words, pixels): what a batch's text ids and action images go through (word dropout, random shifts;
    each the identity when it is off), drawing from the run's generator."""
    dropped_ids = vocab.ids_of(DROPPED_WORDS)
    words = (
        (lambda ids: vocab.drop_words(ids, dropped_ids, word_dropout, generator)) if word_dropout else None
    )
    pixels = (lambda images: shift_images(images, cfg.shift_px, generator)) if cfg.shift_px else None
    return words or (lambda ids: ids), pixels or (lambda images: images)


# --- Eq. (6): one optimisation step ----------------------------------------------------------------
def training_step(
    ddp_policy,
    policy,
    data,
    action_idx,
    key_idx,
    lambda_ground,
    words=lambda ids: ids,
    pixels=lambda images: images,
):
    """The two terms of L = L1(action chunk) + lambda * CE(grounding JSON on key frames), on one batch.

    One network, two handles on it:
        action batch    -> ddp_policy -> K actions      -> L1
        key-frame batch -> policy     -> answer logits  -> CE   (only when lambda > 0)
    `policy` is the bare VPPolicy. `ddp_policy` is, under torchrun, its DistributedDataParallel wrapper,
    whose backward averages the gradients across processes (both terms': they land in the same parameters),
    and in one process `policy` itself. The answer tokens never reach the action queries, so the CE term has
    no path to psi: Eq. 6's "only through omega" (tested).

    `words` maps a batch's text ids to what the model reads (word dropout, or unchanged); `pixels` does the
    same for the action batch's images (random shifts). The key frames are never shifted: their JSON
    answers are pixel coordinates of the unshifted image."""
    actions, _ = ddp_policy(
        pixels(data["images"][action_idx]), words(data["text"][action_idx]), data["proprio"][action_idx]
    )
    target = policy.normalize_actions(data["chunks"][action_idx])  # (B, K, 4)
    action_loss = policy_lib.action_l1(actions, target)
    ground_loss = torch.zeros(())
    if lambda_ground > 0:
        answers = data["answers"][key_idx]  # (B_key, A)
        _, logits = policy(
            data["images"][key_idx], words(data["text"][key_idx]), data["proprio"][key_idx], answers
        )
        ground_loss = policy_lib.grounding_ce(logits, answers, policy.tokenizer.pad_id)
    return action_loss, ground_loss


def learning_rate_factor(step, cfg):
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def set_learning_rates(optimizer, step, cfg):
    for group, base in zip(optimizer.param_groups, (cfg.lr_omega, cfg.lr_psi)):  # (omega, psi)
        group["lr"] = base * learning_rate_factor(step, cfg)


# --- Setting a run up: processes, demos, the policy, a resumed checkpoint, Ctrl-C -------------------
def setup_distributed():
    """torchrun --nproc_per_node=2: one process per core, gradients averaged by DDP. -> (rank, world size)"""
    if int(os.environ.get("WORLD_SIZE", 1)) <= 1:
        return 0, 1
    dist.init_process_group("gloo")
    torch.set_num_threads(1)
    return dist.get_rank(), dist.get_world_size()


def record_demos(cfg, rank, world_size):
    """The demo files: rank 0 records what is missing, the other ranks wait, then list the same files."""
    return runs.rank_zero_first(lambda: ensure_demos(cfg), rank, world_size)


def make_policy(cfg, data):
    policy_cfg = policy_lib.Config(
        variant=cfg.variant,
        resolution=cfg.resolution,
        chunk=cfg.chunk,
        film_prompt=not cfg.film_skip_prompt,
        precision=cfg.precision,
    )
    policy = policy_lib.VPPolicy(policy_cfg, data["vocab"])
    flat = data["chunks"].reshape(-1, 4)
    policy.set_normalization(flat.mean(0), flat.std(0), data["proprio"].mean(0), data["proprio"].std(0))
    optimizer = policy_lib.make_optimizer(policy, cfg.lr_omega, cfg.lr_psi, cfg.weight_decay)
    return policy, optimizer


def resume(cfg, policy, optimizer):
    """-> (start step, loss history, stats of the earlier segments); a run of another variant or
    vocabulary in the same folder is a CheckpointError (a UserError: one line, exit code 2)."""
    path = os.path.join(cfg.out, "policy.pt")
    if not (cfg.resume and os.path.exists(path)):
        return 0, [], {}
    loaded, extra = policy_lib.load_checkpoint(path)
    if loaded.cfg.variant != cfg.variant or loaded.vocab.words != policy.vocab.words:
        raise policy_lib.CheckpointError(
            f"--resume: {path} is a {loaded.cfg.variant!r} run on other demos or words than this "
            f"{cfg.variant!r} run; pick another --out or drop --resume"
        )
    policy.load_state_dict(loaded.state_dict())
    optimizer.load_state_dict(extra["optimizer"])
    print(f"resumed from step {extra['step']}", flush=True)
    return extra["step"], extra["history"], extra.get("segments", {})


def ddp_wrapper(policy, lambda_ground, world_size):
    """What the action batch runs through: `policy` itself, or under torchrun its DistributedDataParallel
    wrapper. lambda = 0 never uses the LM head: DDP must be told, or step 2 waits for its gradients."""
    if world_size == 1:
        return policy
    return torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=lambda_ground == 0)


# --- The training loop of Eq. 6 ------------------------------------------------------------------
def train_loop(cfg, ddp_policy, policy, optimizer, data, run, interrupted):
    """Steps run["start_step"] .. cfg.steps - 1 (or until Ctrl-C); rank 0 logs every cfg.log_every steps into
    run["history"] and saves at least every cfg.save_every_s. -> the number of steps done."""
    variant, lambda_ground, is_main = policy_lib.VARIANTS[cfg.variant], run["lambda_ground"], run["rank"] == 0
    n_frames = len(data["key"])
    key_pool = torch.arange(n_frames) if not variant["key_frames_only"] else torch.nonzero(data["key"])[:, 0]
    last_save, window_start, window, steps_done = time.time(), time.time(), [], 0
    bar = tqdm(
        range(run["start_step"], cfg.steps),
        desc=f"training {cfg.variant}",
        file=sys.stderr,
        disable=None if is_main else True,
    )  # None: off when stderr is not a terminal
    policy.train()
    for step in bar:
        set_learning_rates(optimizer, step, cfg)
        action_idx = torch.randint(n_frames, (cfg.batch,), generator=run["generator"])
        key_idx = key_pool[torch.randint(len(key_pool), (cfg.key_batch,), generator=run["generator"])]
        action_loss, ground_loss = training_step(
            ddp_policy, policy, data, action_idx, key_idx, lambda_ground, run["words"], run["pixels"]
        )
        loss = action_loss + lambda_ground * ground_loss  # Eq. 6
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        optimizer.step()
        window.append((action_loss.item(), ground_loss.item()))
        steps_done += 1
        if is_main and ((step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps):
            rate = len(window) * cfg.batch * run["world_size"] / (time.time() - window_start)
            run["history"].append(log_line(step, window, rate))
            window, window_start = [], time.time()
        if is_main and (time.time() - last_save > cfg.save_every_s or interrupted):
            save(
                cfg,
                policy,
                optimizer,
                step + 1,
                run["history"],
                dict(run["data_stats"], segments=run["segments"]),
            )
            last_save = time.time()
        if interrupted:
            break
    bar.close()
    return steps_done


def log_line(step, window, rate):
    a, g = np.mean(window, axis=0)
    tqdm.write(f"step {step + 1} | action_l1 {a:.4f} | ground_ce {g:.3f} | {rate:.0f} samples/s")
    sys.stdout.flush()  # shows up in a log file too, not only on a terminal
    return [step + 1, round(float(a), 5), round(float(g), 5), round(rate, 1)]


# --- The run folder: checkpoint, loss curve, stats ---------------------------------------------
def save(cfg, policy, optimizer, step, history, data_stats):
    extra = dict(
        step=step,
        optimizer=optimizer.state_dict(),
        history=history,
        train_config=dataclasses.asdict(cfg),
        **data_stats,
    )
    policy_lib.save_checkpoint(os.path.join(cfg.out, "policy.pt"), policy, extra)


def write_stats(cfg, data_stats, segments):
    # read by the studies' cost tables (tools/runner.py)
    with open(os.path.join(cfg.out, "train_stats.json"), "w") as f:
        json.dump(dict(data_stats, **segments, variant=cfg.variant), f)


def finish(cfg, policy, optimizer, run, steps_done, minutes, interrupted):
    """Rank 0: the final checkpoint, loss.csv / loss.png and train_stats.json, whose totals sum every
    segment of a resumed run."""
    segments, world_size = run["segments"], run["world_size"]
    segments = dict(
        train_minutes=round(segments.get("train_minutes", 0) + minutes, 2),
        samples=segments.get("samples", 0) + steps_done * cfg.batch * world_size,
        steps=run["start_step"] + steps_done,
    )
    segments["samples_per_s"] = round(segments["samples"] / max(1e-9, segments["train_minutes"] * 60), 1)
    data_stats = dict(run["data_stats"], peak_memory_mb=runs.peak_memory_mb())
    save(
        cfg,
        policy,
        optimizer,
        run["start_step"] + steps_done,
        run["history"],
        dict(data_stats, segments=segments),
    )
    runs.write_loss_curve(cfg.out, run["history"], title=f"04_train.py --variant {cfg.variant}")
    write_stats(cfg, data_stats, segments)
    print(
        f"saved {os.path.join(cfg.out, 'policy.pt')} after {run['start_step'] + steps_done} steps "
        f"({minutes:.1f} min "
        f"training, {segments['samples_per_s']} samples/s, peak memory {data_stats['peak_memory_mb']} MB"
        f"{', interrupted' if interrupted else ''})",
        flush=True,
    )


def main(cfg):
    rank, world_size = setup_distributed()
    torch.manual_seed(cfg.seed)
    variant = policy_lib.VARIANTS[cfg.variant]
    lambda_ground, word_dropout = recipe(cfg)
    os.makedirs(cfg.out, exist_ok=True)
    try:
        files = record_demos(cfg, rank, world_size)
    except KeyboardInterrupt:  # record() keeps every finished episode: the next run records the rest
        print("interrupted while recording demos; the episodes recorded so far are kept", file=sys.stderr)
        return 130
    data = build_dataset(cfg, files, variant)
    policy, optimizer = make_policy(cfg, data)
    start_step, history, segments = resume(cfg, policy, optimizer)
    ddp_policy = ddp_wrapper(policy, lambda_ground, world_size)
    generator = torch.Generator().manual_seed(cfg.seed * 1000 + rank + start_step)  # batches and augmentation
    words, pixels = augmentations(cfg, data["vocab"], word_dropout, generator)
    n_frames, n_key = len(data["key"]), int(data["key"].sum())
    data_stats = dict(
        demos=len(files),
        frames=n_frames,
        key_frames=n_key,
        lambda_ground=lambda_ground,
        word_dropout=word_dropout,
        shift_px=cfg.shift_px,
        demo_seeds=sorted({s for *_, s in demo_families(cfg)}),
        demo_families=[dict(task=t, count=n, seed=s) for t, n, _, s in demo_families(cfg)],
    )
    if rank == 0:
        print(
            f"variant {cfg.variant}: {len(files)} demos, {n_frames} frames ({n_key} key frames), images "
            f"{list(variant['images'])} at {cfg.resolution} px, lambda {lambda_ground}, "
            f"word dropout {word_dropout}",
            flush=True,
        )
    run = dict(
        rank=rank,
        world_size=world_size,
        start_step=start_step,
        history=history,
        segments=segments,
        lambda_ground=lambda_ground,
        generator=generator,
        words=words,
        pixels=pixels,
        data_stats=data_stats,
    )
    train_start = time.time()
    with runs.ctrl_c_stops_after_the_step() as interrupted:
        steps_done = train_loop(cfg, ddp_policy, policy, optimizer, data, run, interrupted)
        if rank == 0:
            finish(cfg, policy, optimizer, run, steps_done, (time.time() - train_start) / 60, interrupted)
    if world_size > 1:
        dist.destroy_process_group()
    return 130 if interrupted else 0  # tools/experiments.py must not count an interrupted run as finished


def parse_config(argv):
    return cli.parse(argv, Config)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
