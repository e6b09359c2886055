"""iga calibrate handeye --images DIR --poses POSES.json --camera CAM.json --out handeye.json

POSES.json: {"frames": [{"image": "000.png", "pose": [x, y, z, rx, ry, rz]}, ...]}, the robot's
TCP pose (base frame, metres, axis-angle) when each image was taken; "T_base_gripper" (4x4) may
replace "pose". The board is held by the gripper and the camera is fixed (eye-to-hand).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Eye-to-hand calibration with a ChArUco board (cv2.aruco) and cv2.calibrateHandEye on inverted "
        "robot poses. Writes T_base_camera (camera-to-base) and the residual to --out; reference it "
        "from CAM.json with \"extrinsics\": \"handeye.json\"."
    )
    p.add_argument("task", choices=["handeye"], help="what to calibrate (handeye: camera-to-base extrinsics)")
    p.add_argument("--images", required=True, help="directory of the board images named in --poses")
    p.add_argument("--poses", required=True, help="POSES.json: robot TCP pose for each image")
    p.add_argument("--camera", required=True, help="CAM.json with the camera's intrinsics (width, height, fx, fy, cx, cy)")
    p.add_argument("--board", default="7x5", help="ChArUco squares as XxY (default 7x5)")
    p.add_argument("--square", type=float, default=0.04, help="square side in metres (default 0.04)")
    p.add_argument("--marker", type=float, default=0.03, help="ArUco marker side in metres (default 0.03)")
    p.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary name (default DICT_5X5_100)")
    p.add_argument("--method", default="tsai", help="tsai | park | horaud | andreff | daniilidis")
    p.add_argument("--max-residual-mm", type=float, default=10.0, help="fail (exit 13) if the RMS translation residual is larger")
    p.add_argument("--out", required=True, help="handeye.json to write")


def _intrinsics(path: str):
    import numpy as np

    from iga_jax.camera import Intrinsics
    from iga_jax.errors import CameraError

    try:
        raw = json.loads(Path(path).read_text())
        K = Intrinsics(int(raw.get("width", 0)), int(raw.get("height", 0)), float(raw["fx"]), float(raw["fy"]), float(raw["cx"]), float(raw["cy"])).K
    except FileNotFoundError:
        raise CameraError(f"camera file {path}: no such file") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CameraError(f"camera file {path}: expected JSON with fx, fy, cx, cy ({e})") from None
    dist = np.asarray(raw.get("distortion", [0, 0, 0, 0, 0]), np.float64)
    return K, dist, (int(raw.get("width", 0)), int(raw.get("height", 0)))


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from iga_jax import io
    from iga_jax.deploy import calibrate
    from iga_jax.errors import CameraError

    try:
        sx, sy = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise CameraError(f"--board: expected XxY squares, e.g. 7x5, found {args.board!r}") from None
    board = calibrate.Board(sx, sy, args.square, args.marker, args.dict)
    K, dist, size = _intrinsics(args.camera)
    try:
        frames = json.loads(Path(args.poses).read_text())["frames"]
    except FileNotFoundError:
        raise CameraError(f"poses file {args.poses}: no such file") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CameraError(f"poses file {args.poses}: expected {{'frames': [{{'image': ..., 'pose': [...]}}]}} ({e})") from None
    grip, cam, used, skipped = [], [], [], []
    for i, f in enumerate(frames):
        img_path = Path(args.images) / str(f.get("image"))
        img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"poses file {args.poses}: frames[{i}]: image {img_path} cannot be read")
        if size[0] and (img.shape[1], img.shape[0]) != size:
            raise CameraError(f"{img_path}: image is {img.shape[1]}x{img.shape[0]}, the intrinsics are for {size[0]}x{size[1]}")
        T_cb = calibrate.board_pose(img, board, K, dist)
        if T_cb is None:
            skipped.append(f.get("image"))
            continue
        Tg = np.asarray(f["T_base_gripper"], np.float64) if "T_base_gripper" in f else calibrate.pose_to_matrix(f["pose"])
        grip.append(Tg)
        cam.append(T_cb)
        used.append(f.get("image"))
    T = calibrate.solve_eye_to_hand(grip, cam, args.method)
    res = calibrate.residual(T, grip, cam)
    out = {
        "T_base_camera": T.tolist(),
        "method": args.method,
        "residual": res,
        "frames_used": used,
        "frames_skipped": skipped,
        "board": {"squares": [sx, sy], "square_m": args.square, "marker_m": args.marker, "dictionary": args.dict},
        "camera": str(args.camera),
    }
    io.atomic_write_json(args.out, out)
    print(json.dumps({"out": args.out, "poses": len(used), "skipped": len(skipped), **{k: round(v, 4) for k, v in res.items() if k != "poses"}}))
    if res["translation_mm_rms"] > args.max_residual_mm:
        print(f"iga calibrate: warning: residual {res['translation_mm_rms']:.2f} mm > {args.max_residual_mm} mm", file=sys.stderr)
        raise CameraError(f"hand-eye residual {res['translation_mm_rms']:.2f} mm RMS exceeds --max-residual-mm {args.max_residual_mm} ({args.out} written for inspection)")
    return 0
