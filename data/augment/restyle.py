"""Inpainting backends: fill vacated pixels and restyle everything outside the labeled objects.

A backend takes batches of requests (image, mask of the pixels to regenerate, prompt, seed) and
returns images. Callers composite the labeled pixels back from the source exactly, so a backend
can never change a label, whatever it does.

- `opencv` (offline default): fills with cv2.inpaint (Telea); restyles with a procedural
  texture that follows the prompt's material words, laid on the table plane through the
  camera (perspective-correct when intrinsics and cam_to_base are known), modulated by the old
  background's low-frequency shading (shadows stay), plus a colour transfer toward the prompt's
  colour words and a light tint from its lighting words.
- `diffusers:<hub-id-or-local-dir>`: whichever diffusers inpainting pipeline the folder holds
  (AutoPipelineForInpainting: Stable Diffusion 1/2 inpainting, SDXL, Kandinsky ...). Loaded once
  per process, called with whole batches, on CUDA when present, else CPU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path

import cv2
import numpy as np

from iga_jax.camera import Intrinsics, deproject
from iga_jax.data.sim import textures
from iga_jax.errors import IgaError

OPENCV_VERSION = 1  # bump when the opencv restyle changes its output
FILL_PROMPT = "an empty table surface, nothing on it, same material and lighting"


@dataclasses.dataclass
class Request:
    rgb: np.ndarray  # [H, W, 3] uint8
    mask: np.ndarray  # [H, W] bool: pixels to regenerate
    prompt: str
    seed: int
    camera: dict | None = None  # scene.json camera (fx.., cam_to_base) for table-plane textures


# ---------------------------------------------------------------- prompt words -> style

MATERIALS = {
    "wood": ("wood", "wooden", "oak", "walnut", "pine", "bamboo", "timber", "plywood", "workbench"),
    "marble": ("marble", "granite", "stone", "quartz"),
    "checker": ("checker", "checkered", "chequered", "tiles", "tiled", "gingham", "plaid"),
    "linen": ("linen", "cloth", "fabric", "tablecloth", "cotton", "felt", "canvas"),
    "metal": ("metal", "steel", "stainless", "aluminium", "aluminum", "zinc", "iron"),
    "concrete": ("concrete", "cement", "terrazzo", "speckled", "asphalt"),
    "plain": ("plastic", "laminate", "formica", "painted", "paper", "cardboard", "rubber"),
}
COLOURS = {
    "red": (0.72, 0.18, 0.15), "green": (0.25, 0.55, 0.28), "blue": (0.2, 0.35, 0.7), "yellow": (0.9, 0.8, 0.3),
    "orange": (0.9, 0.5, 0.2), "purple": (0.5, 0.3, 0.6), "pink": (0.9, 0.6, 0.7), "brown": (0.5, 0.33, 0.2),
    "black": (0.12, 0.12, 0.12), "white": (0.92, 0.92, 0.9), "grey": (0.55, 0.55, 0.55), "gray": (0.55, 0.55, 0.55),
    "beige": (0.85, 0.78, 0.62), "cream": (0.93, 0.89, 0.78), "teal": (0.2, 0.55, 0.55), "navy": (0.12, 0.18, 0.4),
    "olive": (0.45, 0.45, 0.2), "mint": (0.6, 0.85, 0.7), "walnut": (0.35, 0.22, 0.13), "oak": (0.68, 0.5, 0.3),
    "pine": (0.8, 0.65, 0.42), "charcoal": (0.22, 0.22, 0.24), "turquoise": (0.25, 0.7, 0.7),
}
MATERIAL_COLOUR = {"wood": (0.55, 0.36, 0.2), "marble": (0.86, 0.86, 0.84), "linen": (0.86, 0.83, 0.76), "metal": (0.62, 0.64, 0.67), "concrete": (0.56, 0.56, 0.54)}
LIGHTS = {  # word -> (gain, rgb tint)
    "warm": (1.0, (1.08, 1.0, 0.84)), "golden": (1.05, (1.12, 0.98, 0.75)), "sunset": (1.0, (1.15, 0.92, 0.72)),
    "cool": (1.0, (0.9, 0.98, 1.12)), "cold": (1.0, (0.88, 0.97, 1.14)), "fluorescent": (1.05, (0.94, 1.04, 1.04)),
    "dim": (0.72, (1.0, 0.97, 0.92)), "evening": (0.78, (1.04, 0.96, 0.88)), "night": (0.6, (0.9, 0.92, 1.05)),
    "dark": (0.7, (1.0, 1.0, 1.0)), "bright": (1.15, (1.0, 1.0, 1.0)), "sunny": (1.15, (1.05, 1.02, 0.95)),
    "daylight": (1.1, (1.0, 1.0, 1.02)), "overcast": (0.9, (0.96, 0.99, 1.03)), "candlelight": (0.7, (1.18, 0.95, 0.7)),
}
WEAR = ("scratched", "worn", "old", "weathered", "rustic", "stained", "battered", "chipped", "scuffed", "distressed")


@dataclasses.dataclass(frozen=True)
class Style:
    material: str
    colour: tuple[float, float, float]
    gain: float
    tint: tuple[float, float, float]
    wear: bool
    words: tuple[str, ...]  # the prompt words that decided it (provenance)


def style_from_prompt(prompt: str, rng: np.random.Generator) -> Style:
    """Material, colour, light and wear from the prompt's words; what the prompt leaves open is drawn from rng."""
    words = re.findall(r"[a-z]+", prompt.lower())
    used = []
    material = next((m for w in words for m, ws in MATERIALS.items() if w in ws), None)
    if material:
        used.append(material)
    else:
        material = list(MATERIALS)[int(rng.integers(len(MATERIALS)))]
    colour_words = [w for w in words if w in COLOURS and not (w in ("oak", "walnut", "pine") and material != "wood")]
    if colour_words:
        colour = tuple(float(c) for c in np.mean([COLOURS[w] for w in colour_words], 0))
        used += colour_words
    elif material in MATERIAL_COLOUR:
        colour = MATERIAL_COLOUR[material]
    else:
        colour = tuple(float(c) for c in rng.uniform(0.25, 0.9, 3))
    if "pale" in words:
        colour = tuple(0.5 + 0.5 * c for c in colour)
    gain, tint = 1.0, (1.0, 1.0, 1.0)
    for w in words:
        if w in LIGHTS:
            g, t = LIGHTS[w]
            gain, tint = gain * g, tuple(a * b for a, b in zip(tint, t, strict=True))
            used.append(w)
    wear = any(w in WEAR for w in words)
    if wear:
        used.append("wear")
    return Style(material, colour, float(gain), tint, wear, tuple(used))


# ---------------------------------------------------------------- opencv backend


def _texture_tile(style: Style, seed: int) -> np.ndarray:
    """[128, 128, 3] float32 in [0, 1]."""
    kind = {"metal": "plain", "concrete": "speckle"}.get(style.material, style.material)
    desc = {"kind": kind, "seed": int(seed), "colour": list(style.colour)}
    tile = textures.render(desc).astype(np.float32) / 255.0
    if style.material == "metal":  # brushed: fine streaks along one direction
        rng = np.random.default_rng(seed)
        streak = cv2.GaussianBlur(rng.normal(0, 1, (textures.SIZE, textures.SIZE)).astype(np.float32), (0, 0), sigmaX=20, sigmaY=0.6)
        tile = tile * (1 + 0.25 * streak / max(1e-6, float(np.abs(streak).max())))[..., None]
    if style.wear:
        rng = np.random.default_rng(seed + 1)
        scratches = np.zeros((textures.SIZE, textures.SIZE), np.uint8)
        for _ in range(int(rng.integers(8, 16))):
            p = rng.integers(0, textures.SIZE, 2)
            d = rng.normal(0, 1, 2)
            q = p + (d / np.linalg.norm(d) * rng.uniform(10, 50)).astype(int)
            cv2.line(scratches, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), 255, 1, cv2.LINE_AA)
        tile = tile * (1 - 0.35 * scratches[..., None].astype(np.float32) / 255)
    return np.clip(tile, 0, 1)


def table_coords(shape: tuple[int, int], camera: dict | None, tile_m: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates (pixels of a 128-px tile) of every image pixel: the table plane z = 0
    of the base frame seen through the camera when it is known, else the image plane."""
    h, w = shape
    n = float(textures.SIZE)
    if camera and camera.get("fx") and camera.get("cam_to_base"):
        K = Intrinsics(w, h, float(camera["fx"]), float(camera["fy"]), float(camera["cx"]), float(camera["cy"]))
        T = np.asarray(camera["cam_to_base"], np.float64)
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = deproject(K, uu.ravel(), vv.ravel(), 1.0)  # camera frame, at unit depth
        d = T[:3, :3] @ rays
        o = T[:3, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -o[2] / d[2]
        s = np.where(s > 0, s, np.nan)  # rays above the horizon never reach the table
        p = o + s * d
        u = (p[0] / tile_m * n).reshape(h, w)
        v = (p[1] / tile_m * n).reshape(h, w)
        bad = ~np.isfinite(u)
        if bad.any():
            u[bad], v[bad] = (uu[bad] * 4 * n / w), (vv[bad] * 4 * n / w)
        return u.astype(np.float32), v.astype(np.float32)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    return uu * (4 * n / w), vv * (4 * n / w)


def _lab_stats(img: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lab = cv2.cvtColor(img, cv2.COLOR_RGB2LAB).astype(np.float32)[mask]
    return lab.mean(0), lab.std(0) + 1e-3


def colour_transfer(rgb: np.ndarray, mask: np.ndarray, target_rgb: tuple[float, float, float], strength: float = 0.8) -> np.ndarray:
    """Reinhard transfer in Lab of the masked pixels toward a target colour (mean), keeping their contrast."""
    mean, std = _lab_stats(rgb, mask)
    tgt = cv2.cvtColor(np.uint8([[np.asarray(target_rgb) * 255]]), cv2.COLOR_RGB2LAB).astype(np.float32)[0, 0]
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2LAB).astype(np.float32)
    new_mean = (1 - strength) * mean + strength * tgt
    new_std = std * np.array([0.8, 0.6, 0.6], np.float32)
    lab = (lab - mean) / std * new_std + new_mean
    return cv2.cvtColor(np.clip(lab, 0, 255).astype(np.uint8), cv2.COLOR_LAB2RGB)


def opencv_fill(rgb: np.ndarray, mask: np.ndarray, radius: int = 5) -> np.ndarray:
    if not mask.any():
        return rgb.copy()
    out = cv2.inpaint(rgb, mask.astype(np.uint8), radius, cv2.INPAINT_TELEA)
    res = rgb.copy()
    res[mask] = out[mask]
    return res


def opencv_restyle(req: Request, remove: np.ndarray | None = None) -> tuple[np.ndarray, Style]:
    """The request's masked pixels regenerated in the prompt's style (others untouched).
    remove: pixels (unlabeled objects) inpainted away first, so they leave no ghost in the shading."""
    rng = np.random.default_rng(req.seed)
    style = style_from_prompt(req.prompt, rng)
    base = opencv_fill(req.rgb, remove) if remove is not None and remove.any() else req.rgb
    h, w = base.shape[:2]
    # Shading of the old background: its luminance at a scale above the old texture's, relative
    # to the large-scale mean, so shadows and light falloff survive but patterns mostly do not.
    lum = cv2.cvtColor(base, cv2.COLOR_RGB2GRAY).astype(np.float32) + 8.0
    fine = cv2.GaussianBlur(lum, (0, 0), max(2.0, w / 160))
    coarse = cv2.GaussianBlur(lum, (0, 0), w / 8)
    shade = np.clip(fine / coarse, 0.45, 1.4)
    falloff = np.clip(coarse / float(np.median(coarse)), 0.6, 1.3)
    u, v = table_coords((h, w), req.camera, tile_m=float(rng.uniform(0.2, 0.45)))
    tile = _texture_tile(style, int(rng.integers(2**31)))
    tex = cv2.remap(tile, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    ct = colour_transfer(base, req.mask if req.mask.any() else np.ones((h, w), bool), style.colour).astype(np.float32) / 255.0
    new = 0.8 * tex * (shade * falloff)[..., None] + 0.2 * ct
    new = new * style.gain * np.asarray(style.tint, np.float32)
    new = np.clip(new * 255 + 0.5, 0, 255).astype(np.uint8)
    out = req.rgb.copy()
    out[req.mask] = new[req.mask]
    return out, style


class OpenCVBackend:
    name = "opencv"

    def fingerprint(self) -> dict:
        return {"backend": "opencv", "opencv": cv2.__version__, "algorithm": f"iga-restyle-v{OPENCV_VERSION}"}

    def fill(self, reqs: list[Request]) -> list[np.ndarray]:
        return [opencv_fill(r.rgb, r.mask) for r in reqs]

    def restyle(self, reqs: list[Request], removes: list[np.ndarray | None]) -> list[tuple[np.ndarray, dict]]:
        out = []
        for r, rm in zip(reqs, removes, strict=True):
            img, style = opencv_restyle(r, rm)
            out.append((img, {"material": style.material, "colour": [round(c, 3) for c in style.colour], "gain": round(style.gain, 3),
                              "tint": [round(c, 3) for c in style.tint], "wear": style.wear, "prompt_words": list(style.words)}))
        return out


# ---------------------------------------------------------------- diffusers backend


def _dir_fingerprint(path: Path) -> str:
    """sha256 over the folder's JSON/TXT files and, for weights, name, size and their first MiB
    (hashing multi-GB weights in full on every start would cost minutes)."""
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file() and ".cache" not in p.parts):
        rel = f.relative_to(path).as_posix()
        h.update(rel.encode())
        if f.suffix in (".json", ".txt"):
            h.update(f.read_bytes())
        else:
            h.update(str(f.stat().st_size).encode())
            with f.open("rb") as fh:
                h.update(fh.read(1 << 20))
    return h.hexdigest()


class DiffusersBackend:
    """A diffusers inpainting pipeline, loaded once; batches of up to `batch` images per call.

    steps/guidance: num_inference_steps / guidance_scale. size: the side the pipeline works at
    (images are resized to it, to a multiple of 8, and back)."""

    name = "diffusers"

    def __init__(self, source: str, *, steps: int = 25, guidance: float = 7.5, batch: int = 4, size: int | None = None, device: str | None = None):
        try:
            import torch
            import transformers

            transformers.utils.logging.set_verbosity_error()  # import-time notices (torchvision, processors) are not the user's business
            import diffusers
        except ImportError:
            raise IgaError("--inpaint diffusers:... needs diffusers and torch: pip install 'iga-jax[augment]'") from None
        self.source, self.steps, self.guidance, self.batch, self.size = source, int(steps), float(guidance), int(batch), size
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.dtype = torch.float16 if self.device == "cuda" else torch.float32
        diffusers.utils.logging.set_verbosity_error()
        diffusers.utils.logging.disable_progress_bar()
        local = Path(source).expanduser()
        try:
            self.pipe = diffusers.AutoPipelineForInpainting.from_pretrained(str(local) if local.is_dir() else source, dtype=self.dtype)
        except (OSError, ValueError, EnvironmentError) as e:
            raise IgaError(f"--inpaint diffusers:{source}: cannot load an inpainting pipeline ({str(e).splitlines()[0]})") from None
        self.pipe = self.pipe.to(self.device)
        self.pipe.set_progress_bar_config(disable=True)
        self._fp = {
            "backend": "diffusers", "source": source, "pipeline": type(self.pipe).__name__, "diffusers": diffusers.__version__,
            "torch": torch.__version__, "device": self.device, "dtype": str(self.dtype).replace("torch.", ""),
            "steps": self.steps, "guidance": self.guidance,
            # A local folder is hashed; a hub id is recorded as given (pin a revision by passing its snapshot folder).
            "weights": _dir_fingerprint(local) if local.is_dir() else source,
        }

    def fingerprint(self) -> dict:
        return dict(self._fp)

    def _work_size(self, h: int, w: int) -> tuple[int, int]:
        if self.size:
            s = self.size / max(h, w)
            h, w = h * s, w * s
        return max(8, int(round(h / 8)) * 8), max(8, int(round(w / 8)) * 8)

    def _run(self, reqs: list[Request]) -> list[np.ndarray]:
        import torch
        from PIL import Image

        out = []
        for i in range(0, len(reqs), self.batch):
            chunk = reqs[i : i + self.batch]
            h, w = chunk[0].rgb.shape[:2]
            hh, ww = self._work_size(h, w)
            images = [Image.fromarray(r.rgb).resize((ww, hh), Image.BICUBIC) for r in chunk]
            masks = [Image.fromarray(r.mask.astype(np.uint8) * 255).resize((ww, hh), Image.NEAREST) for r in chunk]
            # One generator per image: an image's noise depends on its own seed, not on its batch.
            gens = [torch.Generator(device="cpu").manual_seed(int(r.seed) % (2**63)) for r in chunk]
            with torch.inference_mode():
                res = self.pipe(prompt=[r.prompt for r in chunk], image=images, mask_image=masks, height=hh, width=ww,
                                num_inference_steps=self.steps, guidance_scale=self.guidance, generator=gens, output_type="np")
            for r, img in zip(chunk, res.images, strict=True):
                img = np.clip(np.asarray(img) * 255 + 0.5, 0, 255).astype(np.uint8)
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
                o = r.rgb.copy()
                o[r.mask] = img[r.mask]
                out.append(o)
        return out

    def fill(self, reqs: list[Request]) -> list[np.ndarray]:
        return self._run([dataclasses.replace(r, prompt=FILL_PROMPT) for r in reqs])

    def restyle(self, reqs: list[Request], removes: list[np.ndarray | None]) -> list[tuple[np.ndarray, dict]]:
        # Unlabeled objects lie inside the regenerated region already: the pipeline repaints them.
        return [(img, {}) for img in self._run(reqs)]


def parse_backend(spec: str) -> tuple[str, str | None]:
    if spec == "opencv":
        return "opencv", None
    if spec.startswith("diffusers:") and len(spec) > len("diffusers:"):
        return "diffusers", spec[len("diffusers:") :]
    raise IgaError(f"--inpaint: expected opencv or diffusers:<hub-id-or-local-dir>, found {spec!r}")


def make_backend(spec: str, **diffusers_kw):
    kind, src = parse_backend(spec)
    return OpenCVBackend() if kind == "opencv" else DiffusersBackend(src, **diffusers_kw)
