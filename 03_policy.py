r"""03_policy.py - the System 1 controller of VP-VLA: a small VLM f_omega plus an action head h_psi.

Paper: Sec. 3.3 (System 1 Controller), Eq. (5) a_t = h_psi(f_omega(l, o_t, I_vp)) and Eq. (6)
L = L_action(theta) + lambda * 1_event * L_grounding(omega). The paper's f_omega is Qwen3-VL-4B in
starVLA's QwenOFT; ours is a few-hundred-thousand-parameter stand-in that trains on a 2-core CPU:

    instruction words -> word embeddings (unknown words -> <unk>) -------------------> text tokens
         |  2 attention queries over (word + position), + proprio -> zero-init Linear
         v  FiLM: a (gamma, beta) per channel for each of the 4 conv layers, (1, 0) at init
    images (third, prompt, wrist) -> shared conv encoder, ReLU(gamma * GroupNorm(conv) + beta)
         -> 16 spatial-softmax keypoints (x, y, strength, the feature there) + 1 layout token
    ee_pos + gripper_closed -> one proprio token
    [ image tokens | text | proprio ] = prefix   [ K action queries ]   [ answer tokens ]
                         \______________ small transformer, prefix-LM mask ______________/
    action queries -> h_psi (residual MLP per query) -> K actions (dx, dy, dz, grip)
    answer tokens  -> LM head -> next JSON token (the grounding task, CE on answer tokens only)

FiLM (Perez et al. 2018; as in BC-Z and RT-1): without it the encoder never sees the words, so the
no-prompt baseline cannot bind "red cube" to a thing; with it the words choose what the keypoints look
for. The queries see word positions, so "red cube ... blue tray" is not "blue cube ... red tray".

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
import argparse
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

prompts = importlib.import_module("02_prompts")  # GroundingTokenizer, grounding_json


@dataclass
class Config:
    variant: str = "full"
    """which ablation of the paper (a key of VARIANTS); decides the images and the loss weights"""
    resolution: int = 64
    """R: images are resized to R x R inside the policy; 64 keeps a crosshair ~1 px wide at 1 cm/px"""
    conv_channels: int = 16
    """width of the shared conv encoder; 32 locates the crosshair only ~10% better (3.2 vs 3.5 px
    after 38k samples) but makes the encoder 3.5x slower (85 vs 24 ms per fwd+bwd of 120 images)"""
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
    """K actions per chunk: 0.8 s at 10 Hz, long enough to hide latency, short enough to react
    to a new prompt at the next event (the paper uses 16 on a real robot at a higher rate)"""
    max_text_len: int = 32
    """instruction words kept; the longest two-step template has 19"""
    film: bool = True
    """FiLM-condition the conv encoder on the instruction and let each keypoint carry the feature it
    found; False is the encoder before that change (what a checkpoint without this field holds)"""
    film_prompt: bool = True
    """FiLM the prompt view too; False leaves it unconditioned (identity FiLM), to measure whether the
    words matter on the view that already marks the target"""
    precision: str = "auto"
    """transformer matmuls in training: "bf16" (autocast), "fp32", or "auto" = bf16 when the CPU has AMX
    tiles (torch.cpu._is_amx_tile_supported()), else fp32; AVX-512 alone makes bf16 slower here"""
    train_bench: bool = False
    """also time a training step (forward + backward, batch 32 + 8 key frames)"""
    latency_calls: int = 200
    """repeated predict_chunk calls for the median latency"""


# --- The variants of the ablation study (Sec. 4.5 and its table) ----------------------------------
# images: which views enter the policy, in this order; "prompt" is 02_prompts.prompt_image, i.e. the
# third-person view with the crosshair and box drawn on it. overlay "separate" keeps the raw view
# beside it (the method), "direct" replaces the raw view by it (50.8 vs 53.8 in the paper).
_FULL = dict(images=("third", "prompt", "wrist"), style="crosshair", overlay="separate",
             lambda_ground=0.1, key_frames_only=True, decomposition=True)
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

    def ids_of(self, words):
        """The ids of those `words` this vocabulary knows, e.g. the colour words of 00_world.COLORS."""
        return sorted({self.index[w] for w in words if w in self.index})

    def drop_words(self, text_ids, word_ids, p, generator=None):
        """Word dropout for training: in a random fraction p of the samples every word of `word_ids`
        becomes <unk>, all of a sample's at once. A policy that has seen "the <unk> cube" in training
        still follows the prompt when a test instruction names a colour it never heard."""
        hit = torch.isin(text_ids, torch.tensor(list(word_ids), dtype=text_ids.dtype))  # (B, L)
        chosen = torch.rand(len(text_ids), 1, generator=generator) < p  # (B, 1): whole samples
        return text_ids.masked_fill(hit & chosen, self.unk_id)  # a copy; text_ids is unchanged


def images_to_tensor(images, size):
    """list of uint8 (H, W, 3) RGB -> uint8 tensor (n_img, 3, size, size). INTER_AREA averages the
    224 px camera down without aliasing thin prompt lines away; uint8 keeps a training set small."""
    resized = [img if img.shape[:2] == (size, size)
               else cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) for img in images]
    return torch.from_numpy(np.stack(resized)).permute(0, 3, 1, 2).contiguous()  # (n_img, 3, R, R)


def prepare_inputs(obs, instruction, prompt_image, image_names, vocab, size, max_text_len):
    """One sample as the policy sees it: (images uint8 (n_img,3,R,R), text_ids (L,), proprio (4,)).
    04_train.py calls this per recorded frame, predict_chunk per control step."""
    views = {"third": obs["third"], "wrist": obs["wrist"], "prompt": prompt_image}
    images = images_to_tensor([views[name] for name in image_names], size)
    text_ids = torch.tensor(vocab.encode(instruction, max_text_len), dtype=torch.long)  # (L,)
    proprio = torch.tensor([*np.asarray(obs["ee_pos"], np.float32), float(obs["gripper_closed"])],
                           dtype=torch.float32)  # (4,)
    return images, text_ids, proprio


# --- f_omega, part 1: the image encoder, conditioned on the instruction (FiLM) -------------------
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
        # a keypoint token says where (x, y), how strongly (max logit) and, with FiLM, what: the conv
        # feature averaged under its softmax, so "the red thing" and "the crosshair" differ in content
        self.keypoint_proj = nn.Sequential(nn.Linear(3 + c * cfg.film, cfg.d_model), nn.GELU(),
                                           nn.Linear(cfg.d_model, cfg.d_model))
        # The whole grid x grid pooled map becomes ONE layout token: which colour is roughly where,
        # for the instruction words to match against, without paying attention cost for g*g tokens.
        self.grid, self.layout_proj = cfg.grid, nn.Linear(c * cfg.grid ** 2, cfg.d_model)

    def forward(self, x, film=None):  # x: (N, 3, R, R) normalised; film: (N, 4, 2, C) or None (= identity)
        h = x
        for i in range(4):
            conv, norm = self.convs[3 * i], self.convs[3 * i + 1]
            h = conv(h)  # (N, C, h, w)
            if film is None:
                h = norm(h)
            else:  # FiLM after the norm, folded into its affine: (1 + dg) * (w * n + b) + db
                N, C, hh, ww = h.shape
                scale = norm.weight * (1 + film[:, i, 0])  # (N, C)
                shift = norm.bias * (1 + film[:, i, 0]) + film[:, i, 1]  # (N, C)
                # the N samples as one sample of N*C channels: GroupNorm's fused kernel then applies a
                # per-sample affine; a broadcast multiply-add after it made the encoder 1.6x slower
                h = F.group_norm(h.reshape(1, N * C, hh, ww), N * norm.num_groups, scale.flatten(),
                                 shift.flatten(), norm.eps).view(N, C, hh, ww)  # (N, C, h, w)
            h = F.relu(h)
        feat = h  # (N, C, h, w)
        N, C, h, w = feat.shape
        # Spatial softmax (Levine et al. 2016): each map -> the expected (x, y) of its activation,
        # a differentiable argmax that locates a crosshair to a fraction of a pixel.
        maps = self.keypoint_maps(feat).flatten(2)  # (N, n_kp, h*w)
        attn = torch.softmax(maps * self.log_temperature.exp()[:, None], dim=-1)  # (N, n_kp, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        values = torch.stack([xs.flatten(), ys.flatten()], -1).expand(N, -1, -1)  # (N, h*w, 2): cell (x, y)
        if self.film:
            values = torch.cat([values, feat.flatten(2).transpose(1, 2)], -1)  # (N, h*w, 2 + C)
        pooled = attn @ values  # (N, n_kp, 2 [+ C]): expected position [and feature] under each softmax
        strength = maps.amax(-1, keepdim=True)  # (N, n_kp, 1): is the thing there at all (a box?)
        keypoints = self.keypoint_proj(torch.cat([pooled[..., :2], strength, pooled[..., 2:]], -1))  # (N, n_kp, d)
        layout = self.layout_proj(F.adaptive_avg_pool2d(feat, self.grid).flatten(1))  # (N, d)
        return torch.cat([keypoints, layout[:, None]], 1)  # (N, n_kp + 1, d)


# --- f_omega, part 2: a pre-norm transformer block with an explicit mask -------------------------
class Block(nn.Module):
    def __init__(self, d, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.ln1, self.qkv, self.out = nn.LayerNorm(d), nn.Linear(d, 3 * d), nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, x, allowed):  # x: (B, T, d); allowed: (B, 1, T, T) bool, True = may attend
        B, T, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, T, 3, self.n_heads, d // self.n_heads).unbind(2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, heads, T, d_head)
        with torch.autocast("cpu", enabled=False):  # fp32 even under bf16: its CPU backward is ~8x slower in bf16
            y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=allowed)  # (B, heads, T, d_head)
        x = x + self.out(y.transpose(1, 2).reshape(B, T, d))  # (B, T, d)
        return x + self.mlp(self.ln2(x))  # (B, T, d)


# --- Eq. (5): a_t = h_psi(f_omega(l, o_t, I_vp)) -------------------------------------------------
class VPPolicy(nn.Module):
    def __init__(self, cfg, vocab):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"unknown variant {cfg.variant!r}; expected one of {sorted(VARIANTS)}")
        if cfg.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"unknown precision {cfg.precision!r}; expected auto, fp32 or bf16")
        self.cfg, self.vocab, self.variant = cfg, vocab, VARIANTS[cfg.variant]
        amx = getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()  # private: may vanish
        self.bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and amx)  # see Config.precision
        self.image_names = self.variant["images"]
        self.tokenizer = prompts.GroundingTokenizer()
        d, n_img = cfg.d_model, len(self.image_names)
        # omega: everything a pretrained VLM would bring (vision, text, transformer, LM head)
        self.encoder = ImageEncoder(cfg)
        tokens_per_image = cfg.n_keypoints + 1
        self.image_embed = nn.Parameter(0.02 * torch.randn(n_img, 1, d))  # which view a token is from
        self.slot_embed = nn.Parameter(0.02 * torch.randn(1, tokens_per_image, d))  # which keypoint/cell
        self.word_embed = nn.Embedding(len(vocab), d)
        self.text_pos = nn.Parameter(0.02 * torch.randn(1, cfg.max_text_len, d))
        self.proprio_proj = nn.Linear(4, d)
        if cfg.film:  # two queries, so "which object" and "which place" can be read separately
            self.film_queries = nn.Parameter(0.02 * torch.randn(2, d))
            self.film_out = nn.Linear(2 * d + 4, 4 * 2 * cfg.conv_channels)  # -> (dg, db) x 4 layers
            nn.init.zeros_(self.film_out.weight)  # identity FiLM at init: training starts from the
            nn.init.zeros_(self.film_out.bias)    # unconditioned encoder and learns what words change
            film_on = [cfg.film_prompt or name != "prompt" for name in self.image_names]
            self.register_buffer("film_on", torch.tensor(film_on, dtype=torch.float32), persistent=False)
        self.answer_embed = nn.Embedding(self.tokenizer.vocab_size, d)
        self.answer_pos = nn.Parameter(0.02 * torch.randn(1, self.tokenizer.max_len, d))  # 19 ids at most
        self.blocks = nn.ModuleList([Block(d, cfg.n_heads) for _ in range(cfg.n_layers)])
        self.ln_final = nn.LayerNorm(d)
        self.lm_head = nn.Linear(d, self.tokenizer.vocab_size)
        # psi: what the paper's action decoder adds on top of the VLM. The K query tokens count as
        # psi too: a pretrained VLM does not have them, they exist only to carry actions, and they
        # get the action head's larger learning rate. Eq. (6) holds because no answer attends to them.
        self.action_queries = nn.Parameter(0.02 * torch.randn(1, cfg.chunk, d))
        self.action_head = nn.ModuleDict(dict(
            ln=nn.LayerNorm(d), mlp=nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d)),
            out=nn.Linear(d, 4)))
        # Normalisation statistics travel with the weights (set by 04_train.py, saved in checkpoints).
        for name, value in [("action_mean", 0.0), ("action_std", 1.0),
                            ("proprio_mean", 0.0), ("proprio_std", 1.0)]:
            self.register_buffer(name, torch.full((4,), value))

    @property
    def resolution(self):
        return self.cfg.resolution  # draw prompt images at this size (02_prompts.prompt_image size=)

    def psi_parameters(self):
        return [self.action_queries, *self.action_head.parameters()]

    def omega_parameters(self):
        psi = {id(p) for p in self.psi_parameters()}
        return [p for p in self.parameters() if id(p) not in psi]

    def set_normalization(self, action_mean, action_std, proprio_mean, proprio_std):
        for name, value in zip(("action_mean", "action_std", "proprio_mean", "proprio_std"),
                               (action_mean, action_std, proprio_mean, proprio_std)):
            # a floor on std: the gripper or z can be constant in a tiny data set
            value = torch.as_tensor(np.asarray(value, np.float32))
            getattr(self, name).copy_(value.clamp_min(1e-3) if name.endswith("std") else value)

    def normalize_actions(self, actions):  # (..., 4) metres/step -> the scale the head predicts
        return (actions - self.action_mean) / self.action_std

    def forward(self, images, text_ids, proprio, answer_ids=None):
        """images (B, n_img, 3, R, R) float in [0, 1] (uint8 accepted), text_ids (B, L), proprio (B, 4),
        answer_ids (B_a, A) or None -> (normalised actions (B, K, 4), answer_logits (B_a, A, V) or None).
        answer_logits[:, i] predicts answer_ids[:, i + 1] (see grounding_ce). The answers belong to the
        LAST B_a <= B samples: a training step sends its action samples and its key frames through one
        call (training_losses), so the encoder runs once, and only the key frames pay for answer tokens."""
        prefix, text_valid = self.prefix(images, text_ids, proprio)  # (B, P, d), (B, L)
        n_key = 0 if answer_ids is None else len(answer_ids)
        if n_key in (0, len(prefix)):
            return self.decode(prefix, text_valid, answer_ids)
        split = len(prefix) - n_key
        actions, _ = self.decode(prefix[:split], text_valid[:split])  # (B - B_a, K, 4)
        key_actions, logits = self.decode(prefix[split:], text_valid[split:], answer_ids)  # (B_a, K, 4), (B_a, A, V)
        return torch.cat([actions, key_actions]), logits

    def prefix(self, images, text_ids, proprio):
        """The prefix tokens (B, P, d) and which text columns are words (B, L'): f_omega's inputs."""
        if images.dtype == torch.uint8:
            images = images.float() / 255
        B, n_img = images.shape[:2]
        # Training stores text at max_text_len; attention need not pay for columns that are all <pad>.
        length = max(int((text_ids != self.vocab.pad_id).sum(1).max()), 1)
        text_ids = text_ids[:, :length]  # (B, L)
        text_valid = text_ids != self.vocab.pad_id  # (B, L)
        text = self.word_embed(text_ids) + self.text_pos[:, :length]  # (B, L, d)
        prop_in = (proprio - self.proprio_mean) / self.proprio_std  # (B, 4)
        film = None
        if self.cfg.film:  # FiLM (Perez et al. 2018): the instruction sets each conv channel's gain and bias
            scores = (text @ self.film_queries.T).masked_fill(~text_valid[..., None], -1e9)  # (B, L, 2)
            pooled = torch.softmax(scores / self.cfg.d_model ** 0.5, 1).transpose(1, 2) @ text  # (B, 2, d)
            film = self.film_out(torch.cat([pooled.flatten(1), prop_in], -1))  # (B, 8C)
            film = film.view(B, 1, 4, 2, -1) * self.film_on.view(1, n_img, 1, 1, 1)  # (B, n_img, 4, 2, C)
            film = film.flatten(0, 1)  # (B*n_img, 4, 2, C)
        x = (images.flatten(0, 1) - 0.5) / 0.25  # (B*n_img, 3, R, R)
        img = self.encoder(x, film).view(B, n_img, -1, self.cfg.d_model)  # (B, n_img, n_tok, d)
        img = (img + self.image_embed + self.slot_embed).flatten(1, 2)  # (B, n_img*n_tok, d)
        prop = self.proprio_proj(prop_in)[:, None]  # (B, 1, d)
        return torch.cat([img, text, prop], 1), text_valid  # (B, P, d), (B, L)

    def decode(self, prefix, text_valid, answer_ids=None):
        """The transformer over [prefix | K queries | answers] and the two heads (see forward)."""
        B, P, K = prefix.shape[0], prefix.shape[1], self.cfg.chunk
        parts = [prefix, self.action_queries.expand(B, -1, -1)]
        A = 0 if answer_ids is None else answer_ids.shape[1]
        if A:
            parts.append(self.answer_embed(answer_ids) + self.answer_pos[:, :A])  # (B, A, d)
        x = torch.cat(parts, 1)  # (B, T, d), T = P + K + A
        allowed = self.attention_mask(P, K, A, text_valid, P - text_valid.shape[1] - 1)
        # bf16 only for the transformer's matmuls: there AMX pays (~2.7x per MLP); convs with 16 channels
        # run slower in bf16, and the residual stream stays fp32 (fp32 + bf16 promotes to fp32).
        with torch.autocast("cpu", torch.bfloat16, enabled=self.bf16 and torch.is_grad_enabled()):
            for block in self.blocks:
                x = block(x, allowed)  # (B, T, d)
        x = self.ln_final(x.float())
        h = self.action_head.ln(x[:, P:P + K])  # (B, K, d): only the query outputs reach psi
        actions = self.action_head.out(h + self.action_head.mlp(h))  # (B, K, 4)
        logits = self.lm_head(x[:, P + K:]) if A else None  # (B, A, V)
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
        key_valid[:, n_img_tokens:n_img_tokens + text_valid.shape[1]] = text_valid
        return (allowed[None] & key_valid[:, None, :])[:, None]  # (B, 1, T, T)

    # --- the interface rollout uses (LeRobot-style: reset, predict) -----------------------------
    def reset(self):
        pass  # nothing to clear: the policy is stateless, 05_rollout.py executes and re-plans chunks

    def _batch(self, obs, instruction, prompt_image):
        if "prompt" in self.image_names and prompt_image is None:
            raise ValueError(f"variant {self.cfg.variant!r} needs a prompt image (02_prompts.prompt_image)")
        images, text_ids, proprio = prepare_inputs(obs, instruction, prompt_image, self.image_names,
                                                   self.vocab, self.resolution, self.cfg.max_text_len)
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


# --- Eq. (6): the two loss terms (04_train.py weights them with lambda on key frames) -------------
def action_l1(actions, target_actions):
    """L1 between predicted and target chunks, both normalised (B, K, 4)."""
    return (actions - target_actions).abs().mean()


def grounding_ce(answer_logits, answer_ids, pad_id):
    """CE on the answer tokens only (the released code puts CE on every token; we do not): logit i
    predicts token i + 1, padding after <eos> is ignored."""
    V = answer_logits.shape[-1]
    return F.cross_entropy(answer_logits[:, :-1].reshape(-1, V), answer_ids[:, 1:].reshape(-1),
                           ignore_index=pad_id)


def training_losses(model, policy, action_batch, key_batch=None):
    """Eq. (6)'s two terms for one step, from ONE forward pass (1.?x faster than one per batch).
    action_batch = (images, text_ids, proprio, chunks in metres/step); key_batch = (images, text_ids,
    proprio, answer_ids) or None when lambda = 0. `model` is `policy` or its DDP wrapper. The key frames
    only add rows: their answers see no action query, so the CE term still never reaches psi (tested)."""
    images, text_ids, proprio, chunks = action_batch
    if key_batch is not None:
        images, text_ids, proprio = (torch.cat([a, k]) for a, k in zip((images, text_ids, proprio), key_batch))
    actions, logits = model(images, text_ids, proprio, None if key_batch is None else key_batch[3])
    action_loss = action_l1(actions[:len(chunks)], policy.normalize_actions(chunks))  # key rows: no L1
    if key_batch is None:
        return action_loss, torch.zeros(())
    return action_loss, grounding_ce(logits, key_batch[3], policy.tokenizer.pad_id)


# --- Checkpoints: weights + config + vocabulary + normalisation + variant -------------------------
class CheckpointError(RuntimeError):
    pass


CHECKPOINT_FORMAT = "vp-vla-mini policy v1"
HOW_TO_TRAIN = "train one with `python 04_train.py --variant full --out runs/full`"


def save_checkpoint(path, policy, extra=None):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"  # write, then rename: an interrupted save never leaves a truncated checkpoint
    torch.save(dict(format=CHECKPOINT_FORMAT, config=dataclasses.asdict(policy.cfg),
                    variant=policy.cfg.variant, vocab=policy.vocab.words,
                    state_dict=policy.state_dict(), extra=extra or {}), tmp)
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
        config = {"film": False, **ckpt["config"]}  # written before FiLM existed: the encoder it had
        policy = VPPolicy(Config(**config), Vocab(ckpt["vocab"]))
        policy.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, RuntimeError) as err:  # an old config, another tokenizer, ...
        raise CheckpointError(f"{path} does not match this 03_policy.py ({' '.join(str(err).split())[:200]}); "
                              f"{HOW_TO_TRAIN}") from None
    return policy.eval(), ckpt["extra"]


# --- Demo: architecture, sizes, latency, training throughput -------------------------------------
def demo_vocab():
    colours = ["red", "green", "blue", "yellow", "orange", "purple"]
    return Vocab.build([f"pick up the {a} cube and place it in the {b} tray, then put the {a} "
                        f"cylinder in the {b} tray" for a in colours for b in colours])


def train_step_time(policy, steps=10, batch=32, key_batch=8, fused_adamw=True):
    """Seconds per optimiser step: L1 on `batch` action samples + lambda * CE on `key_batch` key frames,
    both in one forward (training_losses). fused_adamw: one kernel for all parameters instead of a loop."""
    R, n_img, tok = policy.resolution, len(policy.image_names), policy.tokenizer
    answer = tok.encode(prompts.grounding_json((100.0, 120.0), (30, 40, 90, 100)))

    def fake(n):
        return (torch.randint(0, 256, (n, n_img, 3, R, R), dtype=torch.uint8),
                torch.randint(2, len(policy.vocab), (n, 16)), torch.rand(n, 4))
    action_batch = (*fake(batch), 0.01 * torch.randn(batch, policy.cfg.chunk, 4))
    key_in = (*fake(key_batch), torch.tensor([answer] * key_batch))  # answers (8, A)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=fused_adamw)
    policy.train()
    times = []
    for _ in range(steps + 2):  # two warm-up steps
        start = time.perf_counter()
        action_loss, ground_loss = training_losses(policy, policy, action_batch, key_in)
        loss = action_loss + 0.1 * ground_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - start)
    return float(np.median(times[2:])), len(answer)  # median: this machine's load is noisy


def main(cfg):
    torch.manual_seed(0)
    policy = VPPolicy(cfg, demo_vocab()).eval()
    print(policy)
    n_omega = sum(p.numel() for p in policy.omega_parameters())
    n_psi = sum(p.numel() for p in policy.psi_parameters())
    n_tokens = len(policy.image_names) * (cfg.n_keypoints + 1)
    print(f"variant {cfg.variant}: images {list(policy.image_names)} at {cfg.resolution} px, "
          f"{n_tokens} image tokens, chunk K={cfg.chunk}")
    print(f"parameters: omega (VLM) {n_omega:,} | psi (action head) {n_psi:,}")
    rng = np.random.default_rng(0)
    obs = {"third": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
           "ee_pos": np.array([0.5, 0.0, 0.2], np.float32), "gripper_closed": 0.0}
    prompt = rng.integers(0, 256, (cfg.resolution, cfg.resolution, 3), dtype=np.uint8)
    instruction = "pick up the red cube and place it in the blue tray"
    times = []
    for _ in range(cfg.latency_calls + 10):
        start = time.perf_counter()
        chunk = policy.predict_chunk(obs, instruction, prompt)
        times.append(time.perf_counter() - start)
    print(f"predict_chunk -> {chunk.shape} {chunk.dtype}: median {1e3 * np.median(times[10:]):.2f} ms "
          f"per chunk on CPU ({torch.get_num_threads()} threads; the paper's 4B model: 108 ms on a 4090)")
    if cfg.train_bench:
        step_s, A = train_step_time(policy)
        print(f"training: {step_s * 1e3:.0f} ms per step of 32 action samples + 8 key frames "
              f"({A} answer tokens) -> {32 / step_s:.0f} action samples/s")


def parse_config(cls, argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(cls):
        if f.type in (bool, "bool"):  # --film / --no-film: a flag must be able to switch a True default off
            parser.add_argument(f"--{f.name.replace('_', '-')}", action=argparse.BooleanOptionalAction,
                                default=f.default)
        else:
            parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    cfg = cls(**vars(parser.parse_args(argv)))
    if cfg.variant not in VARIANTS:
        print(f"error: --variant must be one of {', '.join(VARIANTS)}, got {cfg.variant!r}", file=sys.stderr)
        sys.exit(2)
    if cfg.precision not in ("auto", "fp32", "bf16"):
        print(f"error: --precision must be auto, fp32 or bf16, got {cfg.precision!r}", file=sys.stderr)
        sys.exit(2)
    return cfg


if __name__ == "__main__":
    main(parse_config(Config, sys.argv[1:]))
