"""Small dataset folders written by the tests: Replica (NICE-SLAM and PNeRFLoc export),
7-Scenes and Cambridge layouts with constant-colour images, constant depth and distinct poses."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

def pose(i: int) -> np.ndarray:
    """A distinct, exactly rigid camera-to-world pose per index."""
    a = 0.1 * i
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [0.5 * i, -0.25 * i, 1.0 + i]
    return T



def colour(i: int) -> tuple[int, int, int]:
    i = i % 10
    return (10 * i + 20, 200 - 10 * i, 128)  # RGB



def write_rgb(path: Path, w: int, h: int, rgb) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = rgb[::-1]  # OpenCV writes BGR
    assert cv2.imwrite(str(path), img)



def write_depth(path: Path, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), values.astype(np.uint16))



def write_nice_slam(folder: Path, n: int, w: int = 120, h: int = 68, offset: int = 0,
                     depth_raw: int = 13107) -> None:
    """results/frame%06d.jpg + depth%06d.png (depth_raw / 6553.5 m) + traj.txt."""
    for i in range(n):
        write_rgb(folder / "results" / f"frame{i:06d}.jpg", w, h, colour(i + offset))
        write_depth(folder / "results" / f"depth{i:06d}.png",
                     np.full((h, w), depth_raw + i, np.uint16))
    (folder / "traj.txt").write_text(
        "".join(" ".join(f"{v:.17g}" for v in pose(i + offset).ravel()) + "\n"
                for i in range(n)))



def write_export(exp: Path, ref_ids, query_ids, w=60, h=34):
    K = np.eye(4)
    K[:3, :3] = [[30.0, 0, 29.5], [0, 31.0, 16.5], [0, 0, 1]]
    (exp / "intrinsic").mkdir(parents=True)
    np.savetxt(exp / "intrinsic" / "intrinsic_color.txt", K)
    np.savetxt(exp / "intrinsic" / "intrinsic_depth.txt", K)
    (exp / "pose").mkdir()
    for i in list(ref_ids) + list(query_ids):
        write_rgb(exp / "color" / f"{i}.jpg", w, h, colour(i % 7))
        write_depth(exp / "depth" / f"{i}.png", np.full((h, w), 6553 + (i % 3)))
        np.savetxt(exp / "pose" / f"{i}.txt", pose(i % 50))



def write_7scenes(root: Path, train=(1, 2), test=(3,), n=4, ext="png"):
    root.mkdir(parents=True)
    (root / "TrainSplit.txt").write_text("".join(f"sequence{s}\r\n" for s in train))
    (root / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in test))
    for s in (*train, *test):
        seq = root / f"seq-{s:02d}"
        for i in range(n):
            stem = seq / f"frame-{i:06d}"
            write_rgb(Path(f"{stem}.color.{ext}"), 640, 480, colour(i))
            d = np.full((480, 640), 1500, np.uint16)
            d[:, 320:] = 65535   # invalid half
            d[0:240, 0:320] = 0  # invalid quarter
            write_depth(Path(f"{stem}.depth.png"), d)
            np.savetxt(f"{stem}.pose.txt", pose(10 * s + i))


CAMB_HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"



def camb_pose_line(rel: str, i: int) -> tuple[str, np.ndarray]:
    T_world_cam = pose(i)
    R_cam_world = T_world_cam[:3, :3].T
    from jaxloc.geometry import rotation_to_quaternion
    q = np.asarray(rotation_to_quaternion(R_cam_world), np.float64)
    c = T_world_cam[:3, 3]
    return f"{rel} {' '.join(f'{v:.12f}' for v in (*c, *q))}\n", T_world_cam



def write_cambridge(root: Path, n_train=3, n_test=2, w=96, h=54, nvm=True):
    expected = {}
    for split, ids in (("train", range(n_train)), ("test", range(10, 10 + n_test))):
        lines = CAMB_HEADER
        for i in ids:
            rel = f"seq{1 + i // 10}/frame{i:05d}.png"
            write_rgb(root / rel, w, h, colour(i % 7))
            line, T = camb_pose_line(rel, i)
            lines += line
            expected[rel] = T
        (root / f"dataset_{split}.txt").write_text(lines)
    if nvm:
        cams = [f"seq1/frame{i:05d}.jpg {1600.0 + 10 * i} 1 0 0 0 0 0 0 0 0\n"
                for i in range(n_train)]
        (root / "reconstruction.nvm").write_text(f"NVM_V3\n\n{len(cams)}\n" + "".join(cams)
                                                 + "0\n\n0\n")
    return expected
