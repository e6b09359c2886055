"""A tiny Stable Diffusion inpainting pipeline with random weights, built from configs the way
diffusers' own tests build theirs, saved with save_pretrained so it loads through the real
`from_pretrained` path (`--inpaint diffusers:<dir>`). Used by tests and benchmarks/augment_throughput.py."""

from __future__ import annotations

import json
from pathlib import Path

from iga_jax.encoders.owlvit import bytes_to_unicode  # GPT-2/CLIP's byte-level alphabet


def write_tiny_clip_tokenizer(d: Path) -> None:
    """vocab.json + merges.txt: every byte alone and word-final, no merges (CLIPTokenizer.from_pretrained reads them)."""
    d.mkdir(parents=True, exist_ok=True)
    chars = bytes_to_unicode()
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in chars:
        vocab.setdefault(c, len(vocab))
        vocab.setdefault(c + "</w>", len(vocab))
    (d / "vocab.json").write_text(json.dumps(vocab))
    (d / "merges.txt").write_text("#version: 0.2\n")


def build_tiny_inpaint_pipeline(out: str | Path, seed: int = 0) -> Path:
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionInpaintPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    out = Path(out)
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        block_out_channels=(16, 32), layers_per_block=1, sample_size=8, in_channels=9, out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"), up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=32, attention_head_dim=4, norm_num_groups=8,
    )
    # Four blocks: latents 1/8 of the image, as in Stable Diffusion (the UNet's cost, attention
    # included, then scales as a real pipeline's does).
    vae = AutoencoderKL(block_out_channels=[8, 16, 16, 16], in_channels=3, out_channels=3, down_block_types=["DownEncoderBlock2D"] * 4,
                        up_block_types=["UpDecoderBlock2D"] * 4, latent_channels=4, norm_num_groups=8, sample_size=64)
    text = CLIPTextModel(CLIPTextConfig(bos_token_id=0, eos_token_id=1, pad_token_id=1, hidden_size=32, intermediate_size=37,
                                        layer_norm_eps=1e-5, num_attention_heads=4, num_hidden_layers=2, vocab_size=600, max_position_embeddings=77))
    tok_dir = out.parent / f".{out.name}-tokenizer"
    write_tiny_clip_tokenizer(tok_dir)
    tokenizer = CLIPTokenizer.from_pretrained(str(tok_dir), model_max_length=77)
    sched = DDIMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False, set_alpha_to_one=False, steps_offset=1)
    pipe = StableDiffusionInpaintPipeline(vae=vae, text_encoder=text, tokenizer=tokenizer, unet=unet, scheduler=sched,
                                          safety_checker=None, feature_extractor=None, requires_safety_checker=False)
    pipe.save_pretrained(str(out))
    return out
