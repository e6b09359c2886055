"""One evaluation scene as `iga control` inputs: `python -m iga_jax.closedloop.frame SCENE_DIR OUT_DIR [TASK_ID | --instruction TEXT]`.

Writes OUT_DIR/cam.json (the controller's camera file: intrinsics, depth_scale, T_base_camera)
and OUT_DIR/instruction.txt (the task's instruction; default the first grasp task), and prints
the paths of the scene's rgb.png and depth.png, so a demo can call the controller on a scene of
`iga data synth --eval-scenes`. --instruction TEXT writes TEXT, after checking that it is one of
the grammar's phrasings of an intent for an object of the scene (`showcase_task`): the demo's
showcase (SHOWCASE, the Makefile's DEMO_INSTRUCTION) asks for something the scene has.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from iga_jax import io
from iga_jax.errors import ConfigError, IgaError

# The demo's one `iga control` call (Makefile DEMO_INSTRUCTION; tests/test_showcase.py checks that
# the two agree and that the ground-truth map succeeds on it in the smoke scene): a part task in
# the spirit of the paper's "pick up the cup with hot coffee", on scene 1's frying pan: a hot pan
# is held by its handle. (Scene 1's kettle handle is mostly hidden behind its body from the camera,
# so its map and jaws would be a few pixels; the pan's handle is long and in plain view.)
SHOWCASE = "lift the pan, it is hot"


def showcase_task(scene_json: dict, instruction: str) -> dict:
    """The scene's task that `instruction` asks for, with `instruction` as its text: the grammar's
    phrasing it matches names the intent and the category, the scene's object of that category
    the target, and a task of the scene with that target and intent the part and the action."""
    import re

    from iga_jax.data.sim import grammar

    text = " ".join(instruction.lower().split())
    cats = {o["category"]: o["id"] for o in scene_json["objects"]}
    for intent in grammar.INTENTS.values():
        for tpl in (*intent.seen, *intent.unseen):
            if "{dir}" in tpl or "{goal}" in tpl:
                continue  # pushes carry a goal the judge reads from the scene's own task
            m = re.fullmatch(re.escape(tpl).replace(re.escape("{obj}"), "(?P<obj>[a-z ]+)"), text)
            if not m or m["obj"] not in cats:
                continue
            task = next((t for t in scene_json["tasks"] if t["target"] == cats[m["obj"]] and t["intent"] == intent.name), None)
            if task is None:
                raise ConfigError(f"--instruction {instruction!r}: the scene's {m['obj']} has no {intent.name} task "
                                  f"(its tasks: {', '.join(sorted({t['intent'] for t in scene_json['tasks'] if t['target'] == cats[m['obj']]}))})")
            return {**task, "instruction": instruction, "template": tpl}
    raise ConfigError(f"--instruction {instruction!r}: not a grasp phrasing of the grammar for an object of this scene "
                      f"(objects: {', '.join(sorted(c for c in cats if c not in ('cube', 'random_urdf')))})")


def write_frame(scene_dir: str | Path, out: str | Path, task_id: str | None = None, instruction: str | None = None) -> dict:
    d, out = Path(scene_dir), Path(out)
    try:
        sc = json.loads((d / "scene.json").read_text())
    except FileNotFoundError:
        raise ConfigError(f"{d}: no scene.json (a scene folder of 'iga data synth --eval-scenes' is expected)") from None
    cam = sc["camera"]
    if "cam_to_base" not in cam:
        raise ConfigError(f"{d / 'scene.json'}: camera: no cam_to_base (a synthetic scene is expected)")
    tasks = sc["tasks"]
    if instruction is not None:
        task = showcase_task(sc, instruction)
    elif task_id:
        task = next((t for t in tasks if t["id"] == task_id), None)
    else:
        task = next((t for t in tasks if t["action"] == "grasp"), tasks[0])
    if task is None:
        raise ConfigError(f"{d / 'scene.json'}: no task {task_id!r}")
    io.atomic_write_json(out / "cam.json", {"width": cam["width"], "height": cam["height"], "fx": cam["fx"], "fy": cam["fy"], "cx": cam["cx"], "cy": cam["cy"],
                                            "depth_scale": 0.001, "T_base_camera": cam["cam_to_base"]})
    io.atomic_write_text(out / "instruction.txt", task["instruction"] + "\n")
    return {"rgb": str(d / sc["rgb"]), "depth": str(d / sc["depth"]), "camera": str(out / "cam.json"), "instruction": task["instruction"], "task": task["id"]}


def main(argv: list[str]) -> int:
    instruction = None
    if "--instruction" in argv:
        i = argv.index("--instruction")
        if i + 1 >= len(argv):
            print(__doc__.splitlines()[0], file=sys.stderr)
            return 2
        instruction, argv = argv[i + 1], argv[:i] + argv[i + 2 :]
    if len(argv) not in (2, 3) or (instruction is not None and len(argv) != 2):
        print(__doc__.splitlines()[0], file=sys.stderr)
        return 2
    try:
        info = write_frame(*argv, instruction=instruction)
    except IgaError as e:
        print(f"iga_jax.closedloop.frame: error: {e}", file=sys.stderr)
        return e.exit_code
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
