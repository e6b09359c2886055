"""Restyle prompts: imagined scenes ("a scratched wooden workbench under warm light").

`templates`: an offline grammar whose words are the ones the opencv backend understands
(materials, colours, lighting, wear), so every template prompt visibly drives the restyle.
`llm:<model>`: an OpenAI-compatible chat model writes them, one cached request per scene.
"""

from __future__ import annotations

import numpy as np

WEAR = ["scratched", "worn", "polished", "clean", "rustic", "glossy", "matte", "weathered", "stained", "brand-new"]
COLOUR = ["", "", "red", "green", "blue", "grey", "white", "black", "beige", "teal", "cream", "navy", "olive", "charcoal"]
MATERIAL = ["wooden", "oak", "walnut", "pine", "marble", "granite", "checkered", "linen", "steel", "concrete", "laminate", "bamboo", "tiled"]
SURFACE = ["workbench", "kitchen table", "desk", "countertop", "dining table", "lab bench", "coffee table", "picnic table"]
LIGHT = ["under warm light", "in bright daylight", "under cool fluorescent light", "in dim evening light", "at sunset",
         "under a soft lamp", "on an overcast day", "by candlelight", "in golden afternoon light", "under cold light"]

PROMPT_SCHEMA = {
    "type": "object", "additionalProperties": False, "required": ["prompts"],
    "properties": {"prompts": {"type": "array", "items": {"type": "string", "minLength": 8, "maxLength": 200}}},
}


def template_prompt(rng: np.random.Generator) -> str:
    pick = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    words = [pick(WEAR), pick(COLOUR), pick(MATERIAL), pick(SURFACE)]
    body = " ".join(w for w in words if w)
    art = "an" if body[0] in "aeiou" else "a"
    return f"{art} {body} {pick(LIGHT)}"


def template_prompts(rng: np.random.Generator, n: int) -> list[str]:
    """n prompts, distinct when the grammar allows (it has over a million)."""
    out: list[str] = []
    for _ in range(50 * n):
        if len(out) == n:
            break
        p = template_prompt(rng)
        if p not in out:
            out.append(p)
    return out


def llm_messages(categories: list[str], n: int) -> list[dict]:
    objs = ", ".join(sorted(set(categories))) or "a few household objects"
    return [
        {"role": "system", "content": "You write short descriptions of imagined scenes for restyling the background of tabletop robot photos. "
                                      "Describe only the table surface, the background and the lighting (materials, colours, light), never the objects."},
        {"role": "user", "content": f"The table holds: {objs}. Write {n} different descriptions, each under 20 words, for example "
                                    f"\"a scratched wooden workbench under warm light\". Answer with only a JSON object "
                                    f"{{\"prompts\": [{n} strings]}}."},
    ]


def llm_prompts(chat, categories: list[str], n: int, seed: int) -> tuple[list[str], dict]:
    """Up to n prompts from a ChatJSON client (cached; fewer when the reply was dropped or short),
    and their provenance."""
    reply = chat.ask(llm_messages(categories, n), PROMPT_SCHEMA, seed=seed, schema_name="restyle_prompts")
    prov = {"llm": chat.model, "cache_key": reply.key, "model_returned": reply.model, "system_fingerprint": reply.system_fingerprint}
    if reply.value is None:
        return [], {**prov, "error": reply.error}
    prompts = list(dict.fromkeys(p.strip() for p in reply.value["prompts"] if p.strip()))[:n]
    return prompts, prov
