"""One evaluation scene as `iga control` inputs: `python -m iga_jax.closedloop.frame SCENE_DIR OUT_DIR [TASK_ID]`.

Writes OUT_DIR/cam.json (the controller's camera file: intrinsics, depth_scale, T_base_camera)
and OUT_DIR/instruction.txt (the task's instruction; default the first grasp task), and prints
the paths of the scene's rgb.png and depth.png, so a demo can call the controller on a scene of
`iga data synth --eval-scenes`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from iga_jax import io
from iga_jax.errors import ConfigError, IgaError


def write_frame(scene_dir: str | Path, out: str | Path, task_id: str | None = None) -> dict:
    d, out = Path(scene_dir), Path(out)
    try:
        sc = json.loads((d / "scene.json").read_text())
    except FileNotFoundError:
        raise ConfigError(f"{d}: no scene.json (a scene folder of 'iga data synth --eval-scenes' is expected)") from None
    cam = sc["camera"]
    if "cam_to_base" not in cam:
        raise ConfigError(f"{d / 'scene.json'}: camera: no cam_to_base (a synthetic scene is expected)")
    tasks = sc["tasks"]
    task = next((t for t in tasks if t["id"] == task_id), None) if task_id else next((t for t in tasks if t["action"] == "grasp"), tasks[0])
    if task is None:
        raise ConfigError(f"{d / 'scene.json'}: no task {task_id!r}")
    io.atomic_write_json(out / "cam.json", {"width": cam["width"], "height": cam["height"], "fx": cam["fx"], "fy": cam["fy"], "cx": cam["cx"], "cy": cam["cy"],
                                            "depth_scale": 0.001, "T_base_camera": cam["cam_to_base"]})
    io.atomic_write_text(out / "instruction.txt", task["instruction"] + "\n")
    return {"rgb": str(d / sc["rgb"]), "depth": str(d / sc["depth"]), "camera": str(out / "cam.json"), "instruction": task["instruction"], "task": task["id"]}


def main(argv: list[str]) -> int:
    if len(argv) not in (2, 3):
        print(__doc__.splitlines()[0], file=sys.stderr)
        return 2
    try:
        info = write_frame(*argv)
    except IgaError as e:
        print(f"iga_jax.closedloop.frame: error: {e}", file=sys.stderr)
        return e.exit_code
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
