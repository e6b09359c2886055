"""A PyTorch twin of the IGANet decoder, layer for layer, for benchmarks only.

    .venv/bin/python benchmarks/torch_reference.py        # forward agreement with the JAX model

It is what a user would otherwise run (a CLIPort-style eager PyTorch decoder): the same stem,
blocks, nearest upsampling, fusion and loss, initialised from the JAX params, so that
benchmarks/train_throughput.py compares like with like. tests/test_torch_reference.py checks
that the two forward passes agree to 1e-4.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from iga_jax.config import ModelConfig


class TorchFusion(nn.Module):
    def __init__(self, text_dim: int, width: int, kind: str):
        super().__init__()
        self.kind = kind
        if kind == "mult":
            self.gate = nn.Linear(text_dim, width)
        elif kind == "film":
            self.gamma = nn.Linear(text_dim, width)
            self.beta = nn.Linear(text_dim, width)
        else:
            self.shift = nn.Linear(text_dim, width)

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:  # x: [B, C, H, W]
        if self.kind == "mult":
            return x * self.gate(g)[:, :, None, None]
        if self.kind == "film":
            return x * self.gamma(g)[:, :, None, None] + self.beta(g)[:, :, None, None]
        return x + self.shift(g)[:, :, None, None]


class TorchIGANet(nn.Module):
    """vision [B, h, w, Dv] (NHWC, as cached), text [B, Dt] -> logits [B, H, W]."""

    def __init__(self, cfg: ModelConfig, channels_last: bool = True):
        super().__init__()
        self.upsample = tuple(cfg.upsample)
        self.stem = nn.Conv2d(cfg.feat_dim, cfg.stem_width, 1)
        chans = (cfg.stem_width, *cfg.widths)
        self.blocks = nn.ModuleList([nn.Conv2d(chans[i], chans[i + 1], 3, padding=1) for i in range(len(cfg.widths))])
        self.fused = tuple(sorted(set(cfg.fuse_blocks))) if cfg.fusion != "none" else ()
        self.fusers = nn.ModuleList([TorchFusion(cfg.text_dim, cfg.widths[i], cfg.fusion) for i in self.fused])
        self.head = nn.Conv2d(cfg.widths[-1], 1, 1)
        self.channels_last = channels_last
        if channels_last:
            self.to(memory_format=torch.channels_last)

    def forward(self, vision: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        x = vision.permute(0, 3, 1, 2)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = F.relu(self.stem(x))
        for i, (conv, factor) in enumerate(zip(self.blocks, self.upsample, strict=True)):
            if factor > 1:
                x = F.interpolate(x, scale_factor=factor, mode="nearest")
            x = F.relu(conv(x))
            if i in self.fused:
                x = self.fusers[self.fused.index(i)](x, text)
        return self.head(x)[:, 0]


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The same loss as iga_jax.loss.cross_entropy, mean over the batch."""
    b = logits.shape[0]
    target = target.clamp_min(0).reshape(b, -1)
    pg = target / target.sum(-1, keepdim=True).clamp_min(1e-12)
    return -(pg * F.log_softmax(logits.reshape(b, -1), dim=-1)).sum(-1).mean()


def load_jax_params(net: TorchIGANet, params: dict) -> TorchIGANet:
    """Copy a JAX pure-dict param tree (nnx.to_pure_dict) into the torch twin."""

    def conv(m: nn.Conv2d, p: dict) -> None:  # flax [kh, kw, in, out] -> torch [out, in, kh, kw]
        m.weight.data = torch.from_numpy(np.asarray(p["kernel"]).transpose(3, 2, 0, 1).copy())
        m.bias.data = torch.from_numpy(np.asarray(p["bias"]).copy())

    def linear(m: nn.Linear, p: dict) -> None:  # flax [in, out] -> torch [out, in]
        m.weight.data = torch.from_numpy(np.asarray(p["kernel"]).T.copy())
        m.bias.data = torch.from_numpy(np.asarray(p["bias"]).copy())

    conv(net.stem, params["stem"])
    conv(net.head, params["head"])
    for i, block in enumerate(net.blocks):
        conv(block, params["blocks"][i])
    for i, fuser in enumerate(net.fusers):
        for name, sub in params["fusers"][i].items():
            linear(getattr(fuser, name), sub)
    if net.channels_last:
        net.to(memory_format=torch.channels_last)
    return net


def from_jax(cfg: ModelConfig, jax_model, channels_last: bool = True) -> TorchIGANet:
    from flax import nnx

    return load_jax_params(TorchIGANet(cfg, channels_last), nnx.to_pure_dict(nnx.state(jax_model, nnx.Param)))


def make_train_step(net: TorchIGANet, tc):
    """The twin's optimiser and training step, as the JAX run trains (train/trainer.py): AdamW with
    the same schedule (optax counts updates from 0, so step i uses schedule(i - 1)), weight decay
    and gradient clipping. step(vision, text, target, i) -> the loss, as a float."""
    from iga_jax.train.trainer import make_optimizer

    _, schedule = make_optimizer(tc)
    opt = torch.optim.AdamW(net.parameters(), lr=0.0, betas=(0.9, 0.999), eps=1e-8, weight_decay=tc.weight_decay)

    def step(vision: torch.Tensor, text: torch.Tensor, target: torch.Tensor, i: int) -> float:
        for g in opt.param_groups:
            g["lr"] = float(schedule(i - 1))
        opt.zero_grad(set_to_none=True)
        loss = cross_entropy(net(vision, text), target)
        loss.backward()
        if tc.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), tc.grad_clip)
        opt.step()
        return loss.item()

    return opt, step


if __name__ == "__main__":
    from iga_jax import config

    cfg = config.get_config("b32").model
    jm = cfg.create(0)
    x = cfg.fake_inputs(2)
    tm = from_jax(cfg, jm)
    with torch.no_grad():
        out = tm(torch.from_numpy(np.asarray(x["vision"])), torch.from_numpy(np.asarray(x["text"]))).numpy()
    ref = np.asarray(jm(x["vision"], x["text"]))
    print("max abs diff", float(np.abs(out - ref).max()), "max |ref|", float(np.abs(ref).max()))
