"""Q-networks shared by all four drones (paper §3.1.2) and the two ablations.

- ``attention`` (ours): a 256-wide feature extractor (Linear, LayerNorm, ReLU) embeds the
  drone's own observation into the query; each other drone inside its 5 x 5 neighbourhood
  becomes a key/value token (plus a learned "nobody" token, so a lone drone attends to
  something); 4-head attention (embed_dim 256, kdim = vdim = 64 to keep a batch-512 update
  cheap on 2 CPU cores) mixes them, absent neighbours masked out; an MLP decoder maps
  [own features, attended features] to 5 Q-values.
- ``degenerate``: the public code's form: the whole observation is one token, so attention
  over a sequence of length one is an identity over its value/output projections.
- ``mlp``: feature extractor straight into the decoder.
"""

from __future__ import annotations

import torch
from torch import nn

from services.grid import env as E

ARCHS = ("attention", "degenerate", "mlp")
HIDDEN = 256
HEADS = 4
TOKEN_DIM = 64  # key/value width of the neighbour tokens (kdim = vdim)
OWN_DIM = E.SLICE_OTHERS.start  # own scalars + the three 5 x 5 channels


def _extractor(d_in: int, width: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, width), nn.LayerNorm(width), nn.ReLU(),
        nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(),
    )


def _decoder(d_in: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, width), nn.ReLU(), nn.Linear(width, E.N_ACTIONS))


class AttentionQNet(nn.Module):
    def __init__(self, width: int = HIDDEN, heads: int = HEADS, token_dim: int = TOKEN_DIM):
        super().__init__()
        self.own = _extractor(OWN_DIM, width)
        self.other = nn.Sequential(nn.Linear(E.OTHER_DIM, token_dim), nn.LayerNorm(token_dim), nn.ReLU())
        self.null = nn.Parameter(torch.zeros(1, 1, token_dim))  # "nobody near": keeps a key unmasked
        self.attn = nn.MultiheadAttention(width, heads, kdim=token_dim, vdim=token_dim, batch_first=True)
        self.decoder = _decoder(2 * width, width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        own = self.own(obs[:, :OWN_DIM])  # (B, W): the query token
        others = obs[:, E.SLICE_OTHERS].reshape(-1, E.N_DRONES - 1, E.OTHER_DIM)
        tokens = torch.cat([self.null.expand(obs.shape[0], 1, -1), self.other(others)], dim=1)
        mask = torch.cat([torch.zeros_like(others[:, :1, 0]), others[:, :, 0]], 1) < 0.5
        mask[:, 0] = False  # the null token is always visible
        attended, _ = self.attn(own[:, None], tokens, tokens, key_padding_mask=mask, need_weights=False)
        return self.decoder(torch.cat([own, attended[:, 0]], dim=1))


class DegenerateAttentionQNet(nn.Module):
    def __init__(self, width: int = HIDDEN, heads: int = HEADS):
        super().__init__()
        self.features = _extractor(E.OBS_DIM, width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.decoder = _decoder(width, width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.features(obs)[:, None]  # a sequence of length one
        attended, _ = self.attn(x, x, x, need_weights=False)
        return self.decoder(attended[:, 0])


class MLPQNet(nn.Module):
    def __init__(self, width: int = HIDDEN):
        super().__init__()
        self.features = _extractor(E.OBS_DIM, width)
        self.decoder = _decoder(width, width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.features(obs))


def make_qnet(arch: str) -> nn.Module:
    if arch == "attention":
        return AttentionQNet()
    if arch == "degenerate":
        return DegenerateAttentionQNet()
    if arch == "mlp":
        return MLPQNet()
    raise ValueError(f"unknown arch {arch!r}; choose from {ARCHS}")
