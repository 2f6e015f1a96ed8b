r"""03_policy.py - the System 1 controller of VP-VLA: a small VLM f_omega plus an action head h_psi.

Paper: Sec. 3.3 (System 1 Controller), Eq. (5) a_t = h_psi(f_omega(l, o_t, I_vp)) and Eq. (6)
L = L_action(theta) + lambda * 1_event * L_grounding(omega). The paper's f_omega is Qwen3-VL-4B in
starVLA's QwenOFT; ours is a few-hundred-thousand-parameter stand-in that trains on a 2-core CPU:

    instruction words -> word embeddings (unknown words -> <unk>) -------------------> text tokens
         v  2 attention queries (word + position), + proprio -> zero-init Linear -> FiLM (Perez et al. 2018)
    images (third, prompt, wrist) -> shared conv encoder, 4 x ReLU(gamma * GroupNorm(conv) + beta)
         -> 16 spatial-softmax keypoints (x, y, strength, the feature there) + 1 layout token
    ee_pos + gripper_closed -> one proprio token
    [ image tokens | text | proprio ] = prefix   [ K action queries ]   [ answer tokens ]
                         \______________ small transformer, prefix-LM mask ______________/
    action queries -> h_psi (residual MLP per query) -> K actions (dx, dy, dz, grip)
    answer tokens  -> LM head -> next JSON token (the grounding task, CE on answer tokens only)

The attention mask (row attends to column; P = prefix, Q = action queries, A = answer tokens):

            P   Q   A
        P [ x   .   . ]   the prefix is bidirectional and never sees queries or answers,
        Q [ x   .   . ]   so actions do not depend on whether an answer is being decoded,
        A [ x   .   \ ]   and answers are causal among themselves (greedy decoding works).

Because no answer token attends to a query and the action head never sees an answer token, the
grounding loss gives exactly zero gradient to psi (Eq. 6's "backpropagated only through omega").

Run: python 03_policy.py                 (architecture, parameter counts, chunk latency)
     python 03_policy.py --train-bench   (also: training samples/s, batch 32 + 8 key frames)
"""

import dataclasses
import importlib
import json
import os
import re
import sys
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from support import checkpoints as checkpoints_lib  # loading checkpoints an older 03_policy.py wrote
from support import cli  # the command line every script shares (support/ is not part of the reading)
from support import precision as precision_lib  # does this CPU train faster in bf16 ("auto")

prompts = importlib.import_module("02_prompts")  # GroundingTokenizer, grounding_json
PRECISIONS = ("auto", "fp32", "bf16")  # training arithmetic (Config.precision)


@dataclass
class Config:  # the model's shape: saved in every checkpoint, so the demo's switches live in DemoFlags
    variant: "cli.choices(VARIANTS)" = "full"  # a string: VARIANTS (below) is read when flags are parsed
    """which ablation of the paper (a key of VARIANTS); decides the images and the loss weights"""
    resolution: int = 64
    """R: images are resized to R x R inside the policy; 64 keeps a crosshair ~1 px wide at 1 cm/px"""
    conv_channels: int = 16
    """width of the shared conv encoder; 32 locates the crosshair only ~10% better (3.2 vs 3.5 px after 38k
    samples) but makes the encoder 3.5x slower (85 vs 24 ms per fwd+bwd of 120 images)"""
    n_keypoints: int = 16
    """spatial-softmax keypoints per image; each is one token carrying a precise (x, y)"""
    grid: int = 4
    """a grid x grid average-pooled map per image, flattened into one coarse colour-layout token"""
    d_model: int = 128
    """transformer width"""
    n_layers: int = 2
    """transformer depth; the transformer is half of a training step, a third layer costs +30%"""
    n_heads: int = 4
    """attention heads (32 dims each at d_model 128)"""
    chunk: int = 8
    """K actions per chunk: 0.8 s at 10 Hz, long enough to hide latency, short enough to react to a new prompt
    at the next event (the paper uses 16 on a real robot at a higher rate)"""
    max_text_len: int = 32
    """instruction words kept; the longest two-step template has 19"""
    film: bool = True
    """the words condition the conv encoder, so the no-prompt policy can bind "red cube" to a thing, and
    keypoints carry the feature they found; --no-film: the plain encoder (as in checkpoints without it)"""
    film_prompt: bool = True
    """FiLM the prompt view too; --no-film-prompt leaves it unconditioned, to measure whether the words matter
    there"""
    precision: cli.choices(PRECISIONS) = "auto"
    """training arithmetic: bf16 (convs, transformer matmuls), fp32, or auto = bf16 only with AMX tiles that
    ATen's and oneDNN's kernels may use (a step ~1.3x faster; AVX-512-BF16 alone: 0.8x, AVX2: 0.1x);
    rollouts: fp32"""

    def __post_init__(self):  # one-line errors naming the flag (cli.check), before any model is built
        at_least = cli.at_least
        cli.check(
            self,
            resolution=at_least(16),
            conv_channels=at_least(8),
            n_keypoints=at_least(1),
            grid=at_least(1),
            d_model=at_least(1),
            n_layers=at_least(1),
            n_heads=at_least(1),
            chunk=at_least(1),
            max_text_len=at_least(1),
        )
        if (
            self.conv_channels % 8 or self.d_model % self.n_heads
        ):  # GroupNorm(8, C); heads split d_model evenly
            raise cli.UserError(
                f"--conv-channels must be a multiple of 8 and --d-model of --n-heads; got "
                f"{self.conv_channels}, {self.d_model}, {self.n_heads}"
            )


# --- The variants of the ablation study (Sec. 4.5 and its table) ----------------------------------
# images: which views enter the policy, in this order; "prompt" is 02_prompts.prompt_image, i.e. the
# third-person view with the crosshair and box drawn on it. overlay "separate" keeps the raw view
# beside it (the method), "direct" replaces the raw view by it (50.8 vs 53.8 in the paper).
_FULL = dict(
    images=("third", "prompt", "wrist"),
    style="crosshair",
    overlay="separate",
    lambda_ground=0.1,
    key_frames_only=True,
    decomposition=True,
)
VARIANTS = {
    "full": _FULL,
    "no_prompt": dict(_FULL, images=("third", "wrist"), style=None, overlay=None, lambda_ground=0.0),
    "no_grounding": dict(_FULL, lambda_ground=0.0),
    "all_frame_grounding": dict(_FULL, key_frames_only=False),
    "point": dict(_FULL, style="point"),
    "direct_overlay": dict(_FULL, images=("prompt", "wrist"), overlay="direct"),
    "no_decomposition": dict(_FULL, decomposition=False),
}


# --- Inputs: the same preprocessing for training and rollout, so the two cannot drift -------------
class Vocab:
    """Word-level vocabulary built from the training instructions. A colour never seen in training
    becomes <unk>, as it would for any tokenizer that never saw the word: that is the point of the
    visual prompt, which still shows the policy where the object is."""

    def __init__(self, words):
        self.words = list(words)  # index -> word; 0 = <pad>, 1 = <unk>
        self.index = {w: i for i, w in enumerate(self.words)}
        self.pad_id, self.unk_id = 0, 1

    @staticmethod
    def split(text):
        return re.findall(r"[a-z0-9]+|,", text.lower())  # the comma marks "..., then ..."

    @classmethod
    def build(cls, instructions):
        seen = sorted({w for text in instructions for w in cls.split(text)})
        return cls(["<pad>", "<unk>"] + seen)

    def encode(self, text, length):
        ids = [self.index.get(w, self.unk_id) for w in self.split(text)][:length]
        return ids + [self.pad_id] * (length - len(ids))

    def __len__(self):
        return len(self.words)

    def ids_of(self, words):  # the ids of the words it knows, e.g. of 00_world.COLORS
        return sorted({self.index[w] for w in words if w in self.index})

    def drop_words(self, text_ids, word_ids, p, generator=None):
        """Word dropout: in a random share p of the samples all words in `word_ids` become <unk>. A policy
        that saw "the <unk> cube" in training still follows the prompt past a colour it never heard."""
        hit = torch.isin(text_ids, torch.tensor(list(word_ids), dtype=text_ids.dtype))  # (B, L)
        chosen = torch.rand(len(text_ids), 1, generator=generator) < p  # (B, 1): whole samples
        return text_ids.masked_fill(hit & chosen, self.unk_id)  # a copy; text_ids is unchanged


def images_to_tensor(images, size):
    """list of uint8 (H, W, 3) RGB -> uint8 tensor (n_img, 3, size, size). INTER_AREA averages the
    224 px camera down without aliasing thin prompt lines away; uint8 keeps a training set small."""
    resized = [
        img if img.shape[:2] == (size, size) else cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        for img in images
    ]
    return torch.from_numpy(np.stack(resized)).permute(0, 3, 1, 2).contiguous()  # (n_img, 3, R, R)


def prepare_inputs(obs, instruction, prompt_image, image_names, vocab, size, max_text_len):
    """One sample as the policy sees it: (images uint8 (n_img,3,R,R), text_ids (L,), proprio (4,)).
    04_train.py calls this per recorded frame, predict_chunk per control step."""
    views = {"third": obs["third"], "wrist": obs["wrist"], "prompt": prompt_image}
    images = images_to_tensor([views[name] for name in image_names], size)
    text_ids = torch.tensor(vocab.encode(instruction, max_text_len), dtype=torch.long)  # (L,)
    proprio = torch.tensor(
        [*np.asarray(obs["ee_pos"], np.float32), float(obs["gripper_closed"])], dtype=torch.float32
    )  # (4,)
    return images, text_ids, proprio


# --- f_omega, part 1: the image encoder, conditioned on the instruction (FiLM) -------------------
def film_group_norm(h, norm, film=None):
    """FiLM (Perez et al. 2018) after a GroupNorm: (1 + dg) * GroupNorm(h) + db, per sample and channel.
    h (N, C, h, w); norm: the nn.GroupNorm, with its affine w, b; film (N, 2, C) = (dg, db), or None.

    GroupNorm(h) = w * n + b (n: h normalised in its group), so FiLM folds into one affine per sample:
        (1 + dg) (w n + b) + db  =  [w (1 + dg)] n + [b (1 + dg) + db]  =  gain * n + shift
    F.group_norm takes one affine for all samples; seen as one sample of N*C channels in N*groups groups,
    the N samples get one each, in one fused kernel (1.6x faster than normalising, then scaling)."""
    N, C, hh, ww = h.shape
    gain, shift = norm.weight.expand(N, C), norm.bias.expand(N, C)  # (N, C): GroupNorm's own affine
    if film is not None:
        gain, shift = gain * (1 + film[:, 0]), shift * (1 + film[:, 0]) + film[:, 1]  # (N, C)
    one_sample = h.reshape(1, N * C, hh, ww)  # (1, N*C, h, w): a group never spans two samples
    out = F.group_norm(one_sample, N * norm.num_groups, gain.flatten(), shift.flatten(), norm.eps)
    return out.view(N, C, hh, ww)


class ImageEncoder(nn.Module):
    """Shared across views. GroupNorm, not BatchNorm: batch statistics of 32 nearly identical frames
    are noisy and differ between training and rollout (Diffusion Policy warns about the same)."""

    def __init__(self, cfg):
        super().__init__()
        c, self.film = cfg.conv_channels, cfg.film
        layers, c_in = [], 3
        for stride in (2, 2, 1, 1):  # R -> R/4: 16 x 16 maps at R = 64, cheap yet sub-pixel via softmax
            layers += [nn.Conv2d(c_in, c, 3, stride, 1), nn.GroupNorm(8, c), nn.ReLU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.keypoint_maps = nn.Conv2d(c, cfg.n_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(cfg.n_keypoints))  # learned softmax sharpness
        # a keypoint token says where (x, y), how strongly (max logit) and, with FiLM, what (its feature)
        self.keypoint_proj = nn.Sequential(
            nn.Linear(3 + c * cfg.film, cfg.d_model), nn.GELU(), nn.Linear(cfg.d_model, cfg.d_model)
        )
        # The whole grid x grid pooled map becomes ONE layout token: which colour is roughly where,
        # for the instruction words to match against, without paying attention cost for g*g tokens.
        self.grid, self.layout_proj = cfg.grid, nn.Linear(c * cfg.grid**2, cfg.d_model)

    def forward(self, x, film=None, dtype=torch.float32):  # x (N, 3, R, R) normalised; film (N, 4, 2, C)
        N, h = len(x), x.to(dtype)  # bf16 while training on AMX: these 16-channel convs run ~1.9x faster
        for i, (conv, norm) in enumerate(zip(self.convs[0::3], self.convs[1::3])):  # (conv, norm, ReLU) x 4
            h = F.conv2d(h, conv.weight.to(dtype), conv.bias.to(dtype), conv.stride, conv.padding)
            h = F.relu(film_group_norm(h, norm, None if film is None else film[:, i]))  # (N, C, h, w)
        feat = h.float()  # (N, C, h, w): keypoints in fp32, where sub-pixel positions are decided
        # Spatial softmax (Levine et al. 2016): each map -> the expected (x, y) of its activation,
        # a differentiable argmax that locates a crosshair to a fraction of a pixel.
        maps = self.keypoint_maps(feat).flatten(2)  # (N, n_kp, h*w)
        attn = torch.softmax(maps * self.log_temperature.exp()[:, None], dim=-1)  # (N, n_kp, h*w)
        ys, xs = torch.meshgrid(*(torch.linspace(-1, 1, n) for n in feat.shape[2:]), indexing="ij")
        values = [torch.stack([xs.flatten(), ys.flatten()], -1).expand(N, -1, -1)]  # (N, h*w, 2): cell x, y
        if self.film:
            values.append(feat.flatten(2).transpose(1, 2))  # (N, h*w, C): what each cell holds
        mean = attn @ torch.cat(values, -1)  # (N, n_kp, 2 [+ C]): expected position [and feature]
        strength = maps.amax(-1, keepdim=True)  # (N, n_kp, 1): is the thing there at all (a box?)
        keypoints = self.keypoint_proj(
            torch.cat([mean[..., :2], strength, mean[..., 2:]], -1)
        )  # (N, n_kp, d)
        layout = self.layout_proj(F.adaptive_avg_pool2d(feat, self.grid).flatten(1))  # (N, d)
        return torch.cat([keypoints, layout[:, None]], 1)  # (N, n_kp + 1, d)


# --- f_omega, part 2: a pre-norm transformer block with an explicit mask -------------------------
class Block(nn.Module):
    def __init__(self, d, n_heads):
        super().__init__()
        self.n_heads, self.ln1, self.ln2 = n_heads, nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv, self.out = nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x, allowed):  # x: (B, T, d); allowed: (B, 1, T, T) bool, True = may attend
        B, T, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, T, 3, self.n_heads, d // self.n_heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, heads, T, d_head)
        with torch.autocast("cpu", enabled=False):  # fp32 even in bf16 training: 8x faster backward on CPU
            y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=allowed)  # like q
        x = x + self.out(y.transpose(1, 2).reshape(B, T, d))  # (B, T, d)
        return x + self.mlp(self.ln2(x))  # (B, T, d)


# --- Eq. (5): a_t = h_psi(f_omega(l, o_t, I_vp)) -------------------------------------------------
class VPPolicy(nn.Module):
    def __init__(self, cfg, vocab):
        super().__init__()
        self.cfg, self.vocab, self.variant = cfg, vocab, VARIANTS[cfg.variant]  # Config checked both
        self.bf16 = precision_lib.train_in_bf16(cfg.precision)  # chosen on the machine that builds the model
        self.image_names, self.tokenizer = self.variant["images"], prompts.GroundingTokenizer()
        d, n_img = cfg.d_model, len(self.image_names)
        # omega: everything a pretrained VLM would bring (vision, text, transformer, LM head)
        self.encoder = ImageEncoder(cfg)
        self.image_embed = nn.Parameter(0.02 * torch.randn(n_img, 1, d))  # which view a token is from
        self.slot_embed = nn.Parameter(0.02 * torch.randn(1, cfg.n_keypoints + 1, d))  # which keypoint/cell
        self.word_embed = nn.Embedding(len(vocab), d)
        self.text_pos = nn.Parameter(0.02 * torch.randn(1, cfg.max_text_len, d))
        self.proprio_proj = nn.Linear(4, d)
        if cfg.film:  # two queries, so "which object" and "which place" can be read separately
            self.film_queries = nn.Parameter(0.02 * torch.randn(2, d))
            self.film_out = nn.Linear(2 * d + 4, 4 * 2 * cfg.conv_channels)  # -> (dg, db) x 4 layers
            nn.init.zeros_(self.film_out.weight)  # identity FiLM at init: training starts from the
            nn.init.zeros_(self.film_out.bias)  # unconditioned encoder and learns what words change
            self.film_on = [float(cfg.film_prompt or name != "prompt") for name in self.image_names]
        self.answer_embed = nn.Embedding(self.tokenizer.vocab_size, d)
        self.answer_pos = nn.Parameter(0.02 * torch.randn(1, self.tokenizer.max_len, d))  # 19 ids at most
        self.blocks = nn.ModuleList([Block(d, cfg.n_heads) for _ in range(cfg.n_layers)])
        self.ln_final, self.lm_head = nn.LayerNorm(d), nn.Linear(d, self.tokenizer.vocab_size)
        # psi: what the paper's action decoder adds on top of the VLM. The K query tokens count as
        # psi too: a pretrained VLM does not have them, they exist only to carry actions, and they
        # get the action head's larger learning rate. Eq. (6) holds because no answer attends to them.
        self.action_queries = nn.Parameter(0.02 * torch.randn(1, cfg.chunk, d))
        self.action_head = nn.ModuleDict(
            dict(
                ln=nn.LayerNorm(d),
                mlp=nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d)),
                out=nn.Linear(d, 4),
            )
        )
        # Normalisation statistics travel with the weights (set by 04_train.py, saved in checkpoints).
        for name, value in (("action_mean", 0), ("action_std", 1), ("proprio_mean", 0), ("proprio_std", 1)):
            self.register_buffer(name, torch.full((4,), float(value)))

    @property
    def resolution(self):
        return self.cfg.resolution  # draw prompt images at this size (02_prompts.prompt_image size=)

    def psi_parameters(self):
        return [self.action_queries, *self.action_head.parameters()]

    def omega_parameters(self):
        psi = {id(p) for p in self.psi_parameters()}
        return [p for p in self.parameters() if id(p) not in psi]

    def set_normalization(self, action_mean, action_std, proprio_mean, proprio_std):
        for name, value in zip(
            ("action_mean", "action_std", "proprio_mean", "proprio_std"),
            (action_mean, action_std, proprio_mean, proprio_std),
        ):
            # a floor on std: the gripper or z can be constant in a tiny data set
            value = torch.as_tensor(np.asarray(value, np.float32))
            getattr(self, name).copy_(value.clamp_min(1e-3) if name.endswith("std") else value)

    def normalize_actions(self, actions):  # (..., 4) metres/step -> the scale the head predicts
        return (actions - self.action_mean) / self.action_std

    def forward(self, images, text_ids, proprio, answer_ids=None):
        """images (B, n_img, 3, R, R) float in [0, 1] (uint8 accepted), text_ids (B, L), proprio (B, 4),
        answer_ids (B, A) or None -> (normalised actions (B, K, 4), answer_logits (B, A, V) or None).
        answer_logits[:, i] predicts answer_ids[:, i + 1] (see grounding_ce)."""
        B, n_img = images.shape[:2]
        x = images.flatten(0, 1).float()  # (B*n_img, 3, R, R), then mean 0.5 and std 0.25 for [0, 1] pixels
        x = x.mul_(4 / 255).sub_(2) if images.dtype == torch.uint8 else (x - 0.5) / 0.25  # in place on a copy
        # Training stores text at max_text_len; attention need not pay for columns that are all <pad>.
        length = max(int((text_ids != self.vocab.pad_id).sum(1).max()), 1)
        text_ids = text_ids[:, :length]  # (B, L)
        text_valid = text_ids != self.vocab.pad_id  # (B, L)
        text = self.word_embed(text_ids) + self.text_pos[:, :length]  # (B, L, d)
        prop_in = (proprio - self.proprio_mean) / self.proprio_std  # (B, 4)
        film = None
        if self.cfg.film:  # FiLM (Perez et al. 2018): the words set each conv channel's gain and bias
            scores = (text @ self.film_queries.T).masked_fill(~text_valid[..., None], -1e9)  # (B, L, 2)
            pooled = torch.softmax(scores / self.cfg.d_model**0.5, 1).transpose(1, 2) @ text  # (B, 2, d)
            film = self.film_out(torch.cat([pooled.flatten(1), prop_in], -1)).view(B, 1, 4, 2, -1)  # per view
            film = (film * torch.tensor(self.film_on)[:, None, None, None]).flatten(
                0, 1
            )  # (B*n_img, 4, 2, C)
        low = self.bf16 and torch.is_grad_enabled()  # bf16 in training only (Config.precision)
        img = self.encoder(x, film, torch.bfloat16 if low else torch.float32)  # (B*n_img, n_tok, d)
        img = img.view(B, n_img, -1, self.cfg.d_model) + self.image_embed + self.slot_embed
        img, prop = img.flatten(1, 2), self.proprio_proj(prop_in)[:, None]  # (B, n_img*n_tok, d), (B, 1, d)
        parts = [img, text, prop, self.action_queries.expand(B, -1, -1)]
        A = 0 if answer_ids is None else answer_ids.shape[1]
        if A:
            parts.append(self.answer_embed(answer_ids) + self.answer_pos[:, :A])  # (B, A, d)
        x = torch.cat(parts, 1)  # (B, T, d), T = P + K + A
        P, K = img.shape[1] + length + 1, self.cfg.chunk
        allowed = self.attention_mask(P, K, A, text_valid, img.shape[1])
        with torch.autocast("cpu", torch.bfloat16, enabled=low):  # residual stream: fp32 + bf16 = fp32
            for block in self.blocks:
                x = block(x, allowed)  # (B, T, d)
        x = self.ln_final(x.float())
        h = self.action_head.ln(x[:, P : P + K])  # (B, K, d): only the query outputs reach psi
        actions = self.action_head.out(h + self.action_head.mlp(h))  # (B, K, 4)
        logits = self.lm_head(x[:, P + K :]) if A else None  # (B, A, V)
        return actions, logits

    @staticmethod
    def attention_mask(P, K, A, text_valid, n_img_tokens):
        """(B, 1, T, T) bool, the prefix-LM mask drawn in the module docstring; <pad> words are hidden."""
        T = P + K + A
        idx = torch.arange(T)
        is_prefix, is_answer = idx < P, idx >= P + K
        causal_answers = is_answer[:, None] & is_answer[None, :] & (idx[None, :] <= idx[:, None])
        allowed = is_prefix[None, :] | causal_answers  # (T, T)
        key_valid = torch.ones(text_valid.shape[0], T, dtype=torch.bool)  # (B, T)
        key_valid[:, n_img_tokens : n_img_tokens + text_valid.shape[1]] = text_valid
        return (allowed[None] & key_valid[:, None, :])[:, None]  # (B, 1, T, T)

    # --- the interface rollout uses (LeRobot-style: reset, predict) -----------------------------
    def reset(self):
        pass  # nothing to clear: the policy is stateless, 05_rollout.py executes and re-plans chunks

    def _batch(self, obs, instruction, prompt_image):
        if "prompt" in self.image_names and prompt_image is None:
            raise ValueError(f"variant {self.cfg.variant!r} needs a prompt image (02_prompts.prompt_image)")
        images, text_ids, proprio = prepare_inputs(
            obs,
            instruction,
            prompt_image,
            self.image_names,
            self.vocab,
            self.resolution,
            self.cfg.max_text_len,
        )
        return images[None], text_ids[None], proprio[None]  # batch of one

    @torch.inference_mode()
    def predict_chunk(self, obs, instruction, prompt_image=None):
        """-> float32 (K, 4): K actions in metres/step and grip, clipped to the action contract.
        No train()/eval() switch is needed: the model has no dropout and no BatchNorm."""
        actions, _ = self(*self._batch(obs, instruction, prompt_image))
        actions = actions[0] * self.action_std + self.action_mean  # (K, 4) de-normalised
        actions[:, :3].clamp_(-0.03, 0.03)
        actions[:, 3].clamp_(0.0, 1.0)
        return actions.numpy().astype(np.float32)

    @torch.inference_mode()
    def ground(self, obs, instruction, prompt_image=None):
        """Greedy decoding of the grounding answer -> the parsed JSON list, or None if it is not one."""
        batch, ids = self._batch(obs, instruction, prompt_image), [self.tokenizer.bos_id]
        while len(ids) < self.tokenizer.max_len and ids[-1] != self.tokenizer.eos_id:
            _, logits = self(*batch, answer_ids=torch.tensor([ids]))  # (1, len(ids), V)
            ids.append(int(logits[0, -1].argmax()))
        text = self.tokenizer.decode(ids)  # None unless the ids spell the grounding grammar
        return None if text is None else json.loads(text)  # the grammar only spells lists


# --- Eq. (6): the two loss terms (04_train.py weights them with lambda on key frames), the optimiser ---
def action_l1(actions, target_actions):
    """L1 between predicted and target chunks, both normalised (B, K, 4)."""
    return (actions - target_actions).abs().mean()


def grounding_ce(answer_logits, answer_ids, pad_id):
    """CE on the answer tokens only (the released code puts CE on every token; we do not): logit i
    predicts token i + 1, padding after <eos> is ignored."""
    return F.cross_entropy(
        answer_logits[:, :-1].flatten(0, 1), answer_ids[:, 1:].flatten(), ignore_index=pad_id
    )


def make_optimizer(policy, lr_omega, lr_psi, weight_decay=0.01):
    """AdamW at omega's and psi's rates, fused: one kernel for all 73 tensors (1.3 ms per step, not 4.2)."""
    groups = [
        dict(params=policy.omega_parameters(), lr=lr_omega),
        dict(params=policy.psi_parameters(), lr=lr_psi),
    ]
    return torch.optim.AdamW(groups, weight_decay=weight_decay, fused=True)  # any CPU: no special unit needed


# --- Checkpoints: weights + config + vocabulary + normalisation + variant -------------------------
class CheckpointError(cli.UserError):
    """A checkpoint that is missing, unreadable or of another 03_policy.py: one line, exit code 2."""


CHECKPOINT_FORMAT = "vp-vla-mini policy v1"
HOW_TO_TRAIN = "train one with `python 04_train.py --variant full --out runs/full`"


def save_checkpoint(path, policy, extra=None):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"  # write, then rename: an interrupted save never leaves a truncated checkpoint
    torch.save(
        dict(
            format=CHECKPOINT_FORMAT,
            config=dataclasses.asdict(policy.cfg),
            variant=policy.cfg.variant,
            vocab=policy.vocab.words,
            state_dict=policy.state_dict(),
            extra=extra or {},
        ),
        tmp,
    )
    os.replace(tmp, path)


def load_checkpoint(path):
    """-> (policy in eval mode, extra dict). Any problem -> CheckpointError saying what to do."""
    if not os.path.isfile(path):
        raise CheckpointError(f"no checkpoint at {path}: {HOW_TO_TRAIN}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # no pickled code is run
    except Exception as err:
        reason = " ".join(str(err).split())[:200]  # torch's messages span lines; an error is one line
        raise CheckpointError(f"{path} is not a readable checkpoint ({reason}); {HOW_TO_TRAIN}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a {CHECKPOINT_FORMAT} checkpoint; {HOW_TO_TRAIN}")
    try:
        config = checkpoints_lib.upgrade_config(ckpt["config"])  # an older checkpoint's config, as today's
        policy = VPPolicy(Config(**config), Vocab(ckpt["vocab"]))
        policy.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, RuntimeError) as err:  # an old config, another tokenizer, ...
        raise CheckpointError(
            f"{path} does not match this 03_policy.py ({' '.join(str(err).split())[:200]}); {HOW_TO_TRAIN}"
        ) from None
    return policy.eval(), ckpt["extra"]


# --- Demo: architecture, sizes, latency, training throughput -------------------------------------
def demo_vocab():
    colours = ["red", "green", "blue", "yellow", "orange", "purple"]
    return Vocab.build(
        [
            f"pick up the {a} cube and place it in the {b} tray, then put the {a} cylinder in the {b} tray"
            for a in colours
            for b in colours
        ]
    )


def train_step_time(policy, steps=10, batch=32, key_batch=8):
    """Seconds per optimiser step as 04_train.py takes one: L1 on `batch` action samples + 0.1 * CE on
    `key_batch` key frames, one forward each (one shared forward was no faster), clipping, AdamW."""
    R, n_img, tok = policy.resolution, len(policy.image_names), policy.tokenizer
    answer = tok.encode(prompts.grounding_json((100.0, 120.0), (30, 40, 90, 100)))
    act_in, key_in = (
        (
            torch.randint(0, 256, (n, n_img, 3, R, R), dtype=torch.uint8),  # random pixels and words
            torch.randint(2, len(policy.vocab), (n, 16)),
            torch.rand(n, 4),
        )
        for n in (batch, key_batch)
    )
    target, answer_ids = torch.randn(batch, policy.cfg.chunk, 4), torch.tensor([answer] * key_batch)
    opt, times = make_optimizer(policy, 5e-4, 1e-3), []
    policy.train()
    for _ in range(steps + 2):  # two warm-up steps
        start = time.perf_counter()
        actions, _ = policy(*act_in)
        _, logits = policy(*key_in, answer_ids=answer_ids)
        loss = action_l1(actions, target) + 0.1 * grounding_ce(logits, answer_ids, tok.pad_id)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        times.append(time.perf_counter() - start)
    return float(np.median(times[2:])), answer_ids.shape[1]  # median: this machine's load is noisy


@dataclass
class DemoFlags:  # switches of this demo only, kept out of the Config that every checkpoint saves
    train_bench: bool = False
    """also time a training step (forward + backward + AdamW, batch 32 + 8 key frames)"""
    latency_calls: int = 200
    """repeated predict_chunk calls for the median latency"""

    def __post_init__(self):
        cli.check(self, latency_calls=cli.at_least(1))


def main(cfg, demo=None):
    demo = DemoFlags() if demo is None else demo  # built per call: a default argument is one shared object
    torch.manual_seed(0)
    policy = VPPolicy(cfg, demo_vocab()).eval()
    print(policy)
    n_omega, n_psi = (
        sum(map(torch.numel, ps)) for ps in (policy.omega_parameters(), policy.psi_parameters())
    )
    print(
        f"variant {cfg.variant}: images {list(policy.image_names)} at {cfg.resolution} px, "
        f"{len(policy.image_names) * (cfg.n_keypoints + 1)} image tokens, chunk K={cfg.chunk}"
    )
    print(f"parameters: {n_omega + n_psi:,} = omega (VLM) {n_omega:,} + psi (action head) {n_psi:,}")
    rng = np.random.default_rng(0)
    obs = {
        "third": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "ee_pos": np.array([0.5, 0.0, 0.2], np.float32),
        "gripper_closed": 0.0,
    }
    prompt = rng.integers(0, 256, (cfg.resolution, cfg.resolution, 3), dtype=np.uint8)
    times = []
    for _ in range(demo.latency_calls + 10):
        start = time.perf_counter()
        chunk = policy.predict_chunk(obs, "pick up the red cube and place it in the blue tray", prompt)
        times.append(time.perf_counter() - start)
    print(
        f"predict_chunk -> {chunk.shape} {chunk.dtype}: median {1e3 * np.median(times[10:]):.2f} ms "
        f"per chunk on CPU ({torch.get_num_threads()} threads; the paper's 4B model: 108 ms on a 4090)"
    )
    if demo.train_bench:
        step_s, A = train_step_time(policy)
        print(
            f"training ({'bf16' if policy.bf16 else 'fp32'}): {step_s * 1e3:.0f} ms per step of 32 action "
            f"samples + 8 key frames ({A} answer tokens) -> {32 / step_s:.0f} action samples/s"
        )


def parse_config(argv):
    return cli.parse(argv, Config, DemoFlags)


if __name__ == "__main__":
    sys.exit(cli.run(main, parse_config))
