"""What a scene looks like, apart from its geometry: part colours, object and table textures, the
light, and `--appearance strong` (restyle_spec, from a generator of its own, and the table picture
render() paints, surface_picture). Nothing here moves a body or changes a label.
"""

from __future__ import annotations

import math
import re

import numpy as np

from iga_jax import camera
from iga_jax.data.sim import objects, textures

# ---------------------------------------------------------------- colours and the default draws (--appearance default)

def hsv(h: float, s: float, v: float) -> list[float]:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [round(c, 4) for c in [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]]


# Handles, heads and caps are often wood, black or metal; bodies can be any colour.
PLAIN = [[0.08, 0.08, 0.08], [0.45, 0.28, 0.14], [0.62, 0.62, 0.64], [0.85, 0.85, 0.82]]


def part_colour(rng: np.random.Generator, part_index: int) -> list[float]:
    if part_index > 0 and rng.random() < 0.5:
        base = PLAIN[int(rng.integers(len(PLAIN)))]
        return [round(float(np.clip(c + rng.normal(0, 0.04), 0, 1)), 4) for c in base]
    return hsv(float(rng.random()), float(rng.uniform(0.35, 0.9)), float(rng.uniform(0.45, 0.95)))


def light(rng: np.random.Generator) -> dict:
    az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(35, 80))
    warm = rng.uniform(-0.08, 0.08)
    return {
        "direction": [math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)],
        "color": [1.0 + warm, 1.0, 1.0 - warm], "distance": 2.0, "ambient": float(rng.uniform(0.45, 0.65)),
        "diffuse": float(rng.uniform(0.35, 0.55)), "specular": float(rng.uniform(0.0, 0.15)), "shadow": 1,
    }


def table_texture(rng: np.random.Generator) -> dict:
    """The default table's texture: one of textures.TABLE_KINDS in a hue that suits it."""
    kind = textures.TABLE_KINDS[int(rng.integers(len(textures.TABLE_KINDS)))]
    palette = {"wood": (0.07, 0.5, 0.65), "checker": (None, 0.25, 0.8), "marble": (None, 0.06, 0.85), "plain": (None, 0.2, 0.7), "linen": (0.1, 0.15, 0.82)}
    h, s, v = palette[kind]
    colour = hsv(float(rng.random()) if h is None else h + float(rng.uniform(-0.03, 0.03)), s * float(rng.uniform(0.6, 1.2)), v * float(rng.uniform(0.85, 1.1)))
    tex = {"kind": kind, "seed": int(rng.integers(2**31)), "colour": [min(1.0, c) for c in colour]}
    if kind == "checker":
        tex["cells"] = int(rng.integers(4, 12))
    return tex


# ---------------------------------------------------------------- appearance randomisation (--appearance strong)

APPEARANCES = ("default", "strong")
# Appended to the scene generator's seed-sequence key for the appearance generator: a stream of its
# own, so drawing appearance consumes nothing of the geometry's (poses, models, tasks stay the same).
APPEARANCE_KEY = 0xA77E
MATERIAL_KINDS = ("stripes", "speckle", "checker", "marble", "wood", "linen")


def appearance_rng(rng: np.random.Generator) -> np.random.Generator:
    """The appearance generator of a scene drawn from `rng`: a child of rng's seed sequence under
    APPEARANCE_KEY, read without advancing or spawning from `rng`."""
    ss = getattr(rng.bit_generator, "seed_seq", None)
    if not isinstance(ss, np.random.SeedSequence):
        raise ValueError("appearance 'strong' needs a generator made from a seed (np.random.default_rng(seed))")
    return np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, APPEARANCE_KEY)))


def material(arng: np.random.Generator) -> dict:
    kind = MATERIAL_KINDS[int(arng.integers(len(MATERIAL_KINDS)))]
    # White: pybullet multiplies a texture by the link colour, so the pattern takes the part's colour.
    desc = {"kind": kind, "seed": int(arng.integers(2**31)), "colour": [1.0, 1.0, 1.0]}
    if kind in ("stripes", "wood"):
        desc["freq"] = round(float(arng.uniform(3, 14)), 3)
    elif kind == "checker":
        desc["cells"] = int(arng.integers(3, 14))
    return desc


def recolour_urdf(urdf: str, old: dict[str, list[float]], new: dict[str, list[float]]) -> str:
    """The URDF with part p's visuals recoloured from old[p] to new[p], each primitive keeping its
    shade (its colour / the part colour) and the dark interiors unchanged. Visual materials only:
    the collision shapes, masses and inertias, so the physics, are the same text."""

    def sub(m: re.Match) -> str:
        part, j, rgba = m.group(1), m.group(2), [float(x) for x in m.group(3).split()]
        if part not in new or tuple(rgba) == tuple(objects.INTERIOR_RGBA):
            return m.group(0)
        o = old[part]
        k = int(np.argmax(o))
        shade = rgba[k] / o[k] if o[k] > 0 else 1.0
        r, g, b = (min(1.0, c * shade) for c in new[part][:3])
        return f'<material name="{part}_{j}"><color rgba="{r:.4f} {g:.4f} {b:.4f} {rgba[3]:.4f}"/>'

    return re.sub(r'<material name="([^"]+?)_(\d+)"><color rgba="([^"]+)"/>', sub, urdf)


def restyle_spec(spec: dict, arng: np.random.Generator) -> None:
    """Strong appearance randomisation of a sampled spec, in place, from `arng` alone.

    A held-out model must not be recognisable by colour: every part of every labelled object gets
    a colour of any hue and often a material of its own (so a handle may differ from its body);
    some parts take another object's colour; every distractor takes the colour (and material) of
    a target's part; the table any texture and hue; the background (what the camera sees past the
    table) a texture; the light a wider range. Only what is drawn changes, never a shape or pose.
    """
    labelled = [b for b in spec["bodies"] if b["kind"] == "parts" and not b.get("distractor") and b.get("colours")]
    looks: list[tuple[list[float], dict | None]] = []  # (colour, material) of every labelled part, as worn
    for b in labelled:
        colours: dict[str, list[float]] = {}
        tex: dict[str, dict] = {}
        specular: dict[str, list[float]] = {}
        for link, part in sorted(b["links"].items(), key=lambda kv: int(kv[0])):
            if arng.random() < 0.8:
                colours[part] = hsv(float(arng.random()), float(arng.uniform(0.1, 0.95)), float(arng.uniform(0.2, 0.97)))
            else:  # metal, wood, black, white: what handles and bodies are often made of, on any part
                base = PLAIN[int(arng.integers(len(PLAIN)))]
                colours[part] = [round(float(np.clip(c + arng.normal(0, 0.05), 0, 1)), 4) for c in base]
            if arng.random() < 0.45:
                tex[link] = material(arng)
            specular[link] = [round(float(arng.uniform(0.0, 0.9)), 3)] * 3
        b["restyle"] = {"colours": colours}
        b["textures"], b["specular"] = tex, specular
    # Borrowed colours: a part wears another object's part colour, so no colour names an object.
    for b in labelled:
        others = [lk for ob in labelled if ob is not b for lk in [(ob["restyle"]["colours"][p], ob["textures"].get(li)) for li, p in ob["links"].items()]]
        for link, part in b["links"].items():
            if others and arng.random() < 0.25:
                c, t = others[int(arng.integers(len(others)))]
                b["restyle"]["colours"][part] = list(c)
                if t is not None:
                    b["textures"][link] = dict(t)
                else:
                    b["textures"].pop(link, None)
    for b in labelled:
        b["urdf"] = recolour_urdf(b["urdf"], b["colours"], b["restyle"]["colours"])
        b["colours"] = b["restyle"].pop("colours")
        del b["restyle"]
        looks += [(b["colours"][part], b["textures"].get(link)) for link, part in sorted(b["links"].items(), key=lambda kv: int(kv[0]))]
    # Distractors in the targets' colours and materials.
    for b in spec["bodies"]:
        if not b.get("distractor") or not looks:
            continue
        c, t = looks[int(arng.integers(len(looks)))]
        b["rgba"] = {"-1": [*c[:3], 1.0]}
        b["textures"] = {"-1": dict(t)} if t is not None else {}
    table = spec["table"]
    kind = textures.TABLE_KINDS[int(arng.integers(len(textures.TABLE_KINDS)))]
    tdesc = {"kind": kind, "seed": int(arng.integers(2**31)),
             "colour": [min(1.0, c) for c in hsv(float(arng.random()), float(arng.uniform(0.05, 0.7)), float(arng.uniform(0.35, 0.95)))]}
    if kind == "checker":
        tdesc["cells"] = int(arng.integers(3, 14))
    # The background the objects stand on: mats, sheets and cloths around the workspace, some in
    # the targets' colours (the camera sees the table, rarely anything past it).
    patches = []
    for _ in range(int(arng.integers(1, 6))):
        pk = MATERIAL_KINDS[int(arng.integers(len(MATERIAL_KINDS)))]
        colour = looks[int(arng.integers(len(looks)))][0] if looks and arng.random() < 0.4 else hsv(
            float(arng.random()), float(arng.uniform(0.05, 0.9)), float(arng.uniform(0.3, 0.95)))
        patches.append({"kind": pk, "seed": int(arng.integers(2**31)), "colour": [min(1.0, float(c)) for c in colour[:3]],
                        "shape": "ellipse" if arng.random() < 0.3 else "rect",
                        # Texture (u, v) in [0, 1] over the 1.6 x 1.4 m top; the workspace is its middle third.
                        "center": [round(float(arng.uniform(0.25, 0.75)), 4), round(float(arng.uniform(0.25, 0.75)), 4)],
                        "size": [round(float(arng.uniform(0.06, 0.3)), 4), round(float(arng.uniform(0.06, 0.3)), 4)],
                        "angle": round(float(arng.uniform(0, 180)), 2)})
    tdesc["patches"] = patches
    # pybullet's box does not map its top face onto a texture as a picture (a four-colour test
    # texture rendered as one colour over the whole view), so the table is drawn white and lit, and
    # render() paints this picture on it in table coordinates (surface_picture), light and shadows kept.
    table["textures"] = {}
    spec["table_surface"] = tdesc
    bkind = textures.BACKGROUND_KINDS[int(arng.integers(len(textures.BACKGROUND_KINDS)))]
    spec["background"] = {"kind": bkind, "seed": int(arng.integers(2**31)),
                          "colour": hsv(float(arng.random()), float(arng.uniform(0.0, 0.6)), float(arng.uniform(0.25, 0.95))),
                          "colour2": hsv(float(arng.random()), float(arng.uniform(0.0, 0.6)), float(arng.uniform(0.2, 0.9)))}
    az, el = arng.uniform(0, 2 * math.pi), math.radians(arng.uniform(25, 85))
    warm = arng.uniform(-0.18, 0.18)
    spec["light"] = {
        "direction": [math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)],
        "color": [1.0 + warm, 1.0, 1.0 - warm], "distance": 2.0, "ambient": float(arng.uniform(0.3, 0.75)),
        "diffuse": float(arng.uniform(0.25, 0.65)), "specular": float(arng.uniform(0.0, 0.4)), "shadow": 1,
    }


def surface_picture(rgb: np.ndarray, depth: np.ndarray, seg: np.ndarray, cam: dict, desc: dict,
                    table_center: tuple[float, float], table_size: tuple[float, float, float]) -> None:
    """Paint the table's picture (textures.surface) on its pixels, in place: each pixel's base-frame
    (x, y) from its depth picks the texel, and the white table's rendered colour (the light, its
    colour and the shadows) multiplies it. The table is the first body built (unique id 0).
    cam: the scene.json camera (scene.intrinsics); the table top is `table_size` (x, y) around
    `table_center` in the base frame."""
    import cv2

    table = (seg >= 0) & ((seg & ((1 << 24) - 1)) == 0)
    if not table.any():
        return
    xy = camera.image_to_base(depth, camera.Intrinsics.from_json(cam), np.asarray(cam["cam_to_base"]))[:2]
    tex = textures.surface(desc)
    n = tex.shape[0]
    x0, y0 = table_center[0] - table_size[0] / 2, table_center[1] - table_size[1] / 2
    col = ((xy[0] - x0) / table_size[0] * n - 0.5).astype(np.float32)
    row = ((xy[1] - y0) / table_size[1] * n - 0.5).astype(np.float32)
    texel = cv2.remap(tex, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lit = rgb.astype(np.float32) * texel
    rgb[table] = np.clip(lit[table] + 0.5, 0, 255).astype(np.uint8)
