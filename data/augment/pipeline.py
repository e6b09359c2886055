"""`iga data augment`: rotations, restyles and paraphrases of a dataset, written as format v1.

The output holds every source scene (val and test copied unchanged; train scenes with their
paraphrased tasks added) followed by each train scene's generated scenes:

    <id>            the source scene; tasks <task>-p<m> are paraphrases of <task> (same map file)
    <id>-r<k>       rotation k (the object, or the whole image: `--rotation-mode`)
    <id>-s<n>       restyle n (everything outside the labeled objects regenerated from a prompt)

Provenance: every generated scene's `source` names the scene it came from, the operation with
its parameters and seed, the backend and its fingerprint and the prompt; every paraphrased task's
`source` names its source task, the paraphraser (and LLM cache key) and its index.

Work runs in two phases. Texts first, in this process: restyle prompts and paraphrases for every
scene, so each LLM request is made once (a thread pool; every answer is cached on disk) whatever
the worker count. Then pixels, one job per source scene, in spawned worker processes. Every
random choice of a job is drawn from numpy generators seeded by (seed, scene index, operation,
k), so the bytes do not depend on the worker count or order. Each scene folder is written
atomically, then the job's record in .jobs/; a rerun skips recorded jobs and redoes a job cut
off midway completely (its scenes are rewritten to identical bytes), so a kill loses or
duplicates nothing. dataset.json is written last.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from iga_jax import io
from iga_jax.data.augment import paraphrase as para_lib
from iga_jax.data.augment import prompts as prompt_lib
from iga_jax.data.augment import restyle as restyle_lib
from iga_jax.data.augment import rotate as rot_lib
from iga_jax.data.augment.llm import ChatJSON, Stats, parse_source
from iga_jax.data.dataset import (
    Dataset,
    DatasetError,
    affordance_png,
    claim_output,
    encode_png,
    write_dataset_json,
    write_scene,
)
from iga_jax.data.records import SceneRecord, read_png

OP_ROTATE, OP_RESTYLE, OP_PROMPT, OP_PARAPHRASE = 1, 2, 3, 4


@dataclasses.dataclass(frozen=True)
class Options:
    rotations: int = 0  # K rotated copies of every train scene
    rotation_mode: str = "object"  # object: one labeled object turns about its centre; image: the whole image (2-D only)
    max_image_angle: float = 30.0  # |angle| bound of whole-image rotations, degrees
    restyle: int = 0  # N restyled copies of every train scene
    inpaint: str = "opencv"  # opencv | diffusers:<hub-id-or-local-dir>
    prompts: str = "templates"  # templates | llm:<model>
    paraphrases: int = 0  # M paraphrases of every train task
    llm: str = "templates"  # templates | openai:<model>
    seed: int = 0
    splits: tuple[str, ...] = ("train",)  # splits that are augmented; the others are copied
    steps: int = 25  # diffusers: num_inference_steps
    guidance: float = 7.5  # diffusers: guidance_scale
    batch: int = 4  # diffusers: images per pipeline call
    size: int | None = None  # diffusers: longer side the pipeline works at (default: the image's, to a multiple of 8)

    def check(self) -> None:
        for name in ("rotations", "restyle", "paraphrases"):
            if getattr(self, name) < 0:
                raise DatasetError(f"--{name}: expected 0 or more, found {getattr(self, name)}")
        if self.rotation_mode not in ("object", "image"):
            raise DatasetError(f"--rotation-mode: expected object or image, found {self.rotation_mode!r}")
        restyle_lib.parse_backend(self.inpaint)
        parse_source(self.prompts, flag="--prompts", allow=("templates", "llm"))
        parse_source(self.llm, flag="--llm", allow=("templates", "openai"))
        if self.rotations + self.restyle + self.paraphrases == 0:
            raise DatasetError("nothing to do: ask for --rotations K, --restyle N or --paraphrases M (at least one above 0)")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["splits"] = list(self.splits)
        return d


# ---------------------------------------------------------------- phase 1: texts


def _guard_counts() -> Counter:
    return Counter({"duplicate": 0, "lost_referent": 0, "unseen_split": 0})


def _chat(spec: str, flag: str, allow: tuple[str, ...], cache_dir: Path, timeout: float, max_retries: int) -> ChatJSON | None:
    kind, model = parse_source(spec, flag=flag, allow=allow)
    return None if kind == "templates" else ChatJSON(model, cache_dir, timeout=timeout, max_retries=max_retries)


def plan_texts(ds: Dataset, opts: Options, cache_dir: Path, *, timeout: float = 60.0, max_retries: int = 4, threads: int = 4,
               progress: bool = False) -> tuple[dict[str, dict], dict]:
    """scene id -> {"prompts": [(prompt, provenance)], "paraphrases": {task id: [(text, provenance)]}} for
    every scene to augment, and counts (drops by reason, LLM requests and cache hits)."""
    from iga_jax.progress import progress_bar

    guard = para_lib.UnseenGuard.for_dataset(ds)
    prompt_chat = _chat(opts.prompts, "--prompts", ("templates", "llm"), cache_dir, timeout, max_retries) if opts.restyle else None
    para_chat = _chat(opts.llm, "--llm", ("templates", "openai"), cache_dir, timeout, max_retries) if opts.paraphrases else None
    index = {sid: i for i, sid in enumerate(ds.scene_ids())}
    scenes = [sc for sc in ds.scenes() if sc.split in opts.splits]
    counts = _guard_counts()
    plan: dict[str, dict] = {sc.id: {"prompts": [], "paraphrases": {}} for sc in scenes}

    # LLM requests first, deduplicated and in parallel threads (the answers are cached per request).
    llm_para: dict[str, tuple[list[str], dict]] = {}
    llm_prompt: dict[str, tuple[list[str], dict]] = {}
    todo = []
    if para_chat is not None:
        todo += [("para", ins) for ins in dict.fromkeys(t.instruction for sc in scenes for t in sc.tasks)]
    if prompt_chat is not None:
        todo += [("prompt", sc.id) for sc in scenes]
    cats = {sc.id: [o.category for o in sc.objects if any(t.target == o.id for t in sc.tasks)] for sc in scenes}

    def ask(item):
        kind, key = item
        if kind == "para":
            return item, para_lib.llm_candidates(para_chat, key, opts.paraphrases, opts.seed)
        return item, prompt_lib.llm_prompts(prompt_chat, cats[key], opts.restyle, int(np.random.default_rng([opts.seed, index[key], OP_PROMPT]).integers(2**31)))

    if todo:
        with ThreadPoolExecutor(max_workers=threads) as ex:
            for (kind, key), res in progress_bar(len(todo), iterable=ex.map(ask, todo), desc="llm", unit="req", enabled=progress):
                (llm_para if kind == "para" else llm_prompt)[key] = res

    for sc in scenes:
        i = index[sc.id]
        p = plan[sc.id]
        if opts.restyle:
            if prompt_chat is None:
                rng = np.random.default_rng([opts.seed, i, OP_PROMPT])
                p["prompts"] = [(t, {"source": "templates"}) for t in prompt_lib.template_prompts(rng, opts.restyle)]
            else:
                texts, prov = llm_prompt[sc.id]
                p["prompts"] = [(t, prov) for t in texts]
                counts["prompts_dropped"] += opts.restyle - len(texts)
        if opts.paraphrases:
            cat_of = {o.id: o.category for o in sc.objects}
            for k, t in enumerate(sc.tasks):
                goal = t.goal or {}
                groups = para_lib.referents(t.instruction, cat_of.get(t.target), goal, cat_of.get(goal.get("object")))
                if para_chat is None:
                    rng = np.random.default_rng([opts.seed, i, OP_PARAPHRASE, k])
                    got = para_lib.select(para_lib.template_candidates(t.instruction), opts.paraphrases, t.instruction, groups, guard, rng, counts)
                    prov = {"source": "templates"}
                else:
                    cands, prov = llm_para[t.instruction]
                    got = para_lib.select(cands, opts.paraphrases, t.instruction, groups, guard, None, counts)
                counts["paraphrases_short"] += opts.paraphrases - len(got)
                p["paraphrases"][t.id] = [(g, prov) for g in got]
    stats = Stats()
    for c in (prompt_chat, para_chat):
        if c is not None:
            stats.add(c.stats)
    return plan, {"drops": dict(counts), "llm": dataclasses.asdict(stats)}


# ---------------------------------------------------------------- phase 2: pixels

_BACKEND = None
_DATASETS: dict[str, Dataset] = {}


def _backend(opts: Options):
    """One backend per process, loaded on first use (a diffusers pipeline is loaded once, never per image)."""
    global _BACKEND
    if _BACKEND is None:
        _BACKEND = restyle_lib.make_backend(opts.inpaint, steps=opts.steps, guidance=opts.guidance, batch=opts.batch, size=opts.size)
    return _BACKEND


def _dataset(root: str) -> Dataset:
    if root not in _DATASETS:
        _DATASETS[root] = Dataset(root)
    return _DATASETS[root]


def load_arrays(sc: SceneRecord) -> rot_lib.SceneArrays:
    depth = read_png(sc.depth_path, channels=1) if sc.depth_path is not None else None
    return rot_lib.SceneArrays(
        rgb=sc.load_rgb(), depth=depth,
        masks={o.id: sc.load_mask(o.id) for o in sc.objects},
        parts={o.id: {p: sc.load_mask(o.id, p) for p in o.part_paths} for o in sc.objects},
        maps={t.id: sc.load_affordance(t) for t in sc.tasks},
    )


def scene_files(sc: SceneRecord) -> dict[str, bytes]:
    """Every file a scene.json references, as bytes."""
    names = [sc.raw["rgb"]] + ([sc.raw["depth"]] if sc.raw.get("depth") else []) + ([sc.raw["sim"]] if sc.raw.get("sim") else [])
    for o in sc.raw["objects"]:
        names += [o["mask"], *o.get("parts", {}).values()]
    names += [t["affordance"] for t in sc.raw["tasks"]]
    return {n: (sc.dir / n).read_bytes() for n in dict.fromkeys(names)}


def _seed(*key: int) -> int:
    return int(np.random.default_rng(list(key)).integers(2**62))


def _paraphrase_tasks(sc: SceneRecord, paras: dict[str, list], seed: int, index: int) -> list[dict]:
    out = []
    for k, t in enumerate(sc.raw["tasks"]):
        for m, (text, prov) in enumerate(paras.get(t["id"], [])):
            nt = {key: v for key, v in copy.deepcopy(t).items() if key != "template"}
            nt["id"] = f"{t['id']}-p{m}"
            nt["instruction"] = text
            nt["source"] = {"generator": "iga data augment", "from": f"{sc.id}/{t['id']}", "original_instruction": t["instruction"],
                            "ops": [{"op": "paraphrase", "index": m, "seed": [seed, index, OP_PARAPHRASE, k]}], "backend": prov}
            out.append(nt)
    return out


def _provenance(sc: SceneRecord, op: dict, backend_fp: dict, prompt: str | None = None, prompt_prov: dict | None = None, two_d_only: bool = False) -> dict:
    return {"generator": "iga data augment", "from": sc.id, "ops": [op], "backend": backend_fp, "prompt": prompt,
            "prompt_source": prompt_prov, "two_d_only": two_d_only, "original_source": sc.raw.get("source")}


def _task_objects(sc: SceneRecord) -> set[int]:
    """Objects that carry labels a task needs: targets and push-goal objects."""
    objs = {t.target for t in sc.tasks}
    objs |= {int(t.goal["object"]) for t in sc.tasks if t.goal and t.goal.get("type") == "point" and "object" in t.goal}
    return objs


def _encode_labels(raw: dict, arr: rot_lib.SceneArrays, files: dict[str, bytes], changed_objects: set[int], changed_tasks: set[str], rgb: bool = True, depth: bool = True) -> dict[str, bytes]:
    """Files of a generated scene: source bytes where nothing changed, re-encoded labels where it did."""
    out = dict(files)
    out.pop(raw.get("sim") or "", None)
    if rgb:
        out[raw["rgb"]] = encode_png(arr.rgb, rgb=True)
    if depth and raw.get("depth") and arr.depth is not None:
        out[raw["depth"]] = encode_png(arr.depth, smooth=True)
    for o in raw["objects"]:
        if o["id"] in changed_objects:
            out[o["mask"]] = encode_png(arr.masks[o["id"]])
            for p, f in o["parts"].items():
                out[f] = encode_png(arr.parts[o["id"]][p])
    for t in raw["tasks"]:
        if t["id"] in changed_tasks:
            out[t["affordance"]] = encode_png(affordance_png(arr.maps[t["id"]]))
    keep = {raw["rgb"], raw.get("depth")} | {t["affordance"] for t in raw["tasks"]}
    for o in raw["objects"]:
        keep |= {o["mask"], *o["parts"].values()}
    return {k: v for k, v in out.items() if k in keep}


def _rotations(sc: SceneRecord, arr: rot_lib.SceneArrays, files: dict, opts: Options, index: int, backend) -> tuple[list[tuple[dict, dict]], Counter]:
    counts: Counter = Counter()
    K = opts.rotations
    task_parts = {t.id: (t.target, t.part) for t in sc.tasks}
    targets = sorted({t.target for t in sc.tasks})
    if not targets or K == 0:
        counts["rotations_skipped"] += K
        return [], counts
    plans = []
    for k in range(K):
        key = [opts.seed, index, OP_ROTATE, k]
        rng = np.random.default_rng(key)
        plan, why, attempts = None, None, 0
        for attempts in range(1, 13):
            if opts.rotation_mode == "image":
                angle = float(rng.uniform(5.0, opts.max_image_angle)) * (1 if rng.random() < 0.5 else -1)
                plan = rot_lib.plan_image_rotation(arr, angle, _task_objects(sc))
            else:
                # Angles spread over the circle, k-th around 360 (k+1)/(K+1); later attempts anywhere.
                spread = 180.0 / (K + 1)
                angle = 360.0 * (k + 1) / (K + 1) + float(rng.uniform(-spread, spread)) if attempts <= 6 else float(rng.uniform(0, 360))
                angle = (angle + 180.0) % 360.0 - 180.0
                obj = targets[int(rng.integers(len(targets)))]
                plan = rot_lib.plan_object_rotation(arr, obj, angle) if abs(angle) >= 10 else "angle too small"
            if isinstance(plan, str):
                why, plan = plan, None
                continue
            break
        if plan is None:
            counts[f"rotations_skipped ({why})"] += 1
            continue
        plans.append((k, key, plan, attempts))
    reqs = [restyle_lib.Request(arr.rgb, p.fill, restyle_lib.FILL_PROMPT, _seed(*key), sc.raw["camera"]) for _, key, p, _ in plans if opts.rotation_mode == "object"]
    fills = backend.fill(reqs) if reqs else []
    out = []
    fp = backend.fingerprint()
    for j, (k, key, plan, attempts) in enumerate(plans):
        raw = copy.deepcopy(sc.raw)
        raw["id"] = f"{sc.id}-r{k}"
        raw.pop("sim", None)
        if opts.rotation_mode == "object":
            new = rot_lib.apply_object_rotation(arr, plan, fills[j], task_parts)
            changed_o, changed_t = {plan.obj}, {t.id for t in sc.tasks if t.target == plan.obj}
            op = {"op": "rotate_object", "object": plan.obj, "angle_deg": round(plan.angle_deg, 4), "center": plan.center, "seed": key, "attempts": attempts, "fill": backend.name}
            two_d = False
        else:
            new = rot_lib.apply_image_rotation(arr, plan, lambda rgb, m, key=key: backend.fill([restyle_lib.Request(rgb, m, restyle_lib.FILL_PROMPT, _seed(*key), None)])[0])
            for tid, (target, part) in task_parts.items():
                has_part = part in new.parts.get(target, {})
                src_region = arr.parts[target][part] if has_part else arr.masks[target]
                region = new.parts[target][part] if has_part else new.masks[target]
                new.maps[tid] = rot_lib.restrict_map(rot_lib.warp_map(arr.maps[tid], plan.A, src_region), region)
            changed_o, changed_t = set(new.masks), {t.id for t in sc.tasks}
            op = {"op": "rotate_image", "angle_deg": round(plan.angle_deg, 4), "center": plan.center, "seed": key, "attempts": attempts, "fill": backend.name}
            two_d = True
            raw["camera"] = {"width": raw["camera"]["width"], "height": raw["camera"]["height"]}
        if any(new.maps[t] is None or not np.isfinite(new.maps[t]).all() or new.maps[t].sum() <= 0 for t in changed_t):
            counts["rotations_skipped (a part vanished)"] += 1
            continue
        # Objects whose mask left the image entirely (whole-image turns) are dropped.
        gone = {o for o in changed_o if not new.masks[o].any()}
        raw["objects"] = [o for o in raw["objects"] if o["id"] not in gone]
        for o in raw["objects"]:
            if o["id"] in changed_o:
                o.update(rot_lib.update_object_json(o, new.masks[o["id"]]))
                o.pop("aabb_base", None)
                o["parts"] = {p: f for p, f in o["parts"].items() if new.parts[o["id"]][p].any() or any(t.target == o["id"] and t.part == p for t in sc.tasks)}
        for t in raw["tasks"]:
            t["source"] = {"from": f"{sc.id}/{t['id']}"}
            if t["target"] in changed_o:
                part = t.get("part")
                pm = new.parts[t["target"]].get(part) if part else None
                if t.get("axis") is not None:
                    t["axis"] = rot_lib.update_axis_json(t["axis"], pm if pm is not None else new.masks[t["target"]], keep_3d=False)
            if two_d and t.get("goal", {}).get("pixel") is not None:
                t["goal"]["pixel"] = rot_lib.transform_point(plan.A, t["goal"]["pixel"])
        raw["source"] = _provenance(sc, op, fp, two_d_only=two_d)
        out.append((raw, _encode_labels(raw, new, files, changed_o, changed_t)))
        counts["rotations"] += 1
    return out, counts


def _restyles(sc: SceneRecord, arr: rot_lib.SceneArrays, files: dict, opts: Options, index: int, prompts: list, backend) -> tuple[list[tuple[dict, dict]], Counter]:
    counts: Counter = Counter()
    keep = _task_objects(sc)
    labeled = np.zeros(arr.shape, bool)
    for o in keep:
        labeled |= arr.masks[o]
    removed = sorted(set(arr.masks) - keep)
    remove = np.zeros(arr.shape, bool)
    for o in removed:
        remove |= arr.masks[o]
    remove = (cv2.dilate(remove.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~labeled
    depth = arr.depth
    if depth is not None and remove.any():  # removed objects leave the table's depth behind
        depth = cv2.inpaint(depth, remove.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        depth[labeled] = arr.depth[labeled]
    keys = [[opts.seed, index, OP_RESTYLE, n] for n in range(len(prompts))]
    reqs = [restyle_lib.Request(arr.rgb, ~labeled, p, _seed(*key), sc.raw["camera"]) for (p, _), key in zip(prompts, keys, strict=True)]
    results = backend.restyle(reqs, [remove] * len(reqs)) if reqs else []
    fp = backend.fingerprint()
    out = []
    for n, ((img, style), (prompt, pprov), key) in enumerate(zip(results, prompts, keys, strict=True)):
        img = img.copy()
        img[labeled] = arr.rgb[labeled]  # the labeled objects composited back pixel-exactly
        raw = copy.deepcopy(sc.raw)
        raw["id"] = f"{sc.id}-s{n}"
        raw.pop("sim", None)
        raw["objects"] = [o for o in raw["objects"] if o["id"] in keep]
        for t in raw["tasks"]:
            t["source"] = {"from": f"{sc.id}/{t['id']}"}
        op = {"op": "restyle", "seed": key, "prompt": prompt, "style": style, "kept_objects": sorted(keep), "removed_objects": removed}
        raw["source"] = _provenance(sc, op, fp, prompt=prompt, prompt_prov=pprov)
        new = dataclasses.replace(arr, rgb=img, depth=depth)
        out.append((raw, _encode_labels(raw, new, files, set(), set(), depth=bool(removed))))
        counts["restyles"] += 1
    counts["restyles_skipped"] += opts.restyle - len(prompts)
    return out, counts


def _job_record(out: Path, sid: str) -> Path:
    return out / ".jobs" / f"{sid}.json"


def _job(args: tuple) -> dict:
    src, out, index, sid, texts, opts_d = args
    out = Path(out)
    rec = _job_record(out, sid)
    if rec.is_file():
        return json.loads(rec.read_text())
    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would oversubscribe
    opts = Options(**{**opts_d, "splits": tuple(opts_d["splits"])})
    sc = _dataset(src).scene(sid)
    files = scene_files(sc)
    scenes_dir = out / "scenes"
    counts: Counter = Counter()
    written = []
    if texts is None:  # a split that is not augmented: copied unchanged
        write_scene(scenes_dir, copy.deepcopy(sc.raw), files)
        written.append(sc.id)
    else:
        raw = copy.deepcopy(sc.raw)
        extra = _paraphrase_tasks(sc, texts["paraphrases"], opts.seed, index)
        raw["tasks"] = raw["tasks"] + extra
        counts["paraphrases"] += len(extra)
        write_scene(scenes_dir, raw, files)
        written.append(sc.id)
        if opts.rotations or opts.restyle:
            arr = load_arrays(sc)
            backend = _backend(opts)
            generated = []
            if opts.rotations:
                g, c = _rotations(sc, arr, files, opts, index, backend)
                generated += g
                counts.update(c)
            if opts.restyle:
                g, c = _restyles(sc, arr, files, opts, index, texts["prompts"], backend)
                generated += g
                counts.update(c)
            for raw_g, images in generated:
                write_scene(scenes_dir, raw_g, images)
                written.append(raw_g["id"])
    res = {"source": sid, "split": sc.split, "ids": written, "counts": dict(counts)}
    io.atomic_write_json(rec, res)
    return res


# ---------------------------------------------------------------- driver


def augment(src: str | os.PathLike, out: str | os.PathLike, opts: Options, *, workers: int = 1, llm_cache: str | os.PathLike | None = None,
            llm_timeout: float = 60.0, llm_retries: int = 4, overwrite: bool = False, progress: bool = False) -> dict:
    """Write the augmented dataset of `src` to `out` (resumable). Returns a summary with counts."""
    from iga_jax.progress import run_jobs

    opts.check()
    ds = Dataset(src)
    out = Path(out).resolve()
    if out == ds.root or ds.root in out.parents:
        raise DatasetError(f"--out {out}: must not be inside the source dataset {ds.root}")
    claim_output(out, {"source": str(ds.root), **opts.to_json()}, overwrite, "iga data augment", "augment.json")
    for d in (out / "scenes", out / ".jobs"):  # half-written scenes and job records of a killed run
        io.sweep_stale(d)
    cache_dir = Path(llm_cache) if llm_cache else out / "llm_cache"
    texts, text_stats = plan_texts(ds, opts, cache_dir, timeout=llm_timeout, max_retries=llm_retries, progress=progress)
    opts_d = opts.to_json()
    jobs = [(str(ds.root), i, sid) for i, sid in enumerate(ds.scene_ids())]
    jobs = [(src_root, str(out), i, sid, texts.get(sid), opts_d) for src_root, i, sid in jobs]
    results = run_jobs(_job, jobs, workers=workers, desc="augment", unit="scene", progress=progress)
    splits: dict[str, list[str]] = {}
    counts: Counter = Counter()
    for r in results:
        splits.setdefault(r["split"], []).extend(r["ids"])
        counts.update(r["counts"])
    counts.update({k: v for k, v in text_stats["drops"].items() if v})
    src_meta = {k: ds.meta.get(k) for k in ("name", "generator", "created_by") if ds.meta.get(k) is not None}
    meta = {k: ds.meta[k] for k in ("depth_unit_m", "missing") if k in ds.meta}
    write_dataset_json(out, splits, name=f"{ds.meta.get('name', ds.root.name)}-augmented", created_by="iga data augment",
                       generator={"name": "iga data augment", "source": str(ds.root), "source_dataset": src_meta, "options": opts_d, "counts": dict(sorted(counts.items()))}, **meta)
    return {"path": str(out), "scenes": sum(len(v) for v in splits.values()), "splits": {k: len(v) for k, v in splits.items()},
            "counts": dict(sorted(counts.items())), "llm": text_stats["llm"]}
