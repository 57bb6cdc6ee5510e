"""KITTI readers: raw monocular snippets (monodepth2-style) and KITTI 2015 flow pairs.

Both serve a real KITTI download and the synthetic data of :mod:`flowdepth.data.synthetic`
(which writes the same layouts).

Intrinsics: monodepth2 uses one normalised ``K = [[0.58, 0, 0.5], [0, 1.92, 0.5]]`` for
all of KITTI (``intrinsics="kitti"``). With ``intrinsics="auto"`` (default) the reader
uses ``DATE/calib_cam_to_cam.txt`` (``P_rect_0X`` normalised by ``S_rect_0X``) when it
exists, else that K: the synthetic data needs its own calib; for real KITTI the file
gives almost the same K (fx/W 0.581, fy/H 1.924, cx/W 0.491, cy/H 0.461).
Horizontal flips mirror the principal point exactly (``cx -> W - 1 - cx``, pixel centres at
integer coordinates); monodepth2 keeps K, which differs by one pixel for cx = W/2.
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from .augment import ColorJitter
from .calib import read_rectified_intrinsics
from .errors import DataFormatError, require_file
from .flow_io import read_kitti_depth, read_kitti_flow
from .images import FRAME_EXTENSIONS, find_frame, read_image
from .png import read_png
from .splits import SIDES, read_split
from .velodyne import generate_depth_map

KITTI_NORMALISED_K = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]], np.float64)


def scale_intrinsics(K: torch.Tensor, scale: int) -> torch.Tensor:
    """K (..., 4, 4) (or (..., 3, 3)) in pixels of the full-size input -> K of pyramid
    level ``scale`` (monodepth2: the first two rows divided by 2**scale)."""
    scaled = K.clone()
    scaled[..., :2, :] = scaled[..., :2, :] / (2**scale)
    return scaled


def _to_4x4(K3: np.ndarray) -> np.ndarray:
    K = np.eye(4, dtype=np.float64)
    K[:3, :3] = K3
    return K


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


def load_gt_depths(npz_path: str | Path) -> list[np.ndarray]:
    """The ``data`` object array of a monodepth2 ``gt_depths.npz``: (H, W) float32 per test line."""
    path = require_file(npz_path)
    with open(path, "rb") as handle:
        if handle.read(4) != b"PK\x03\x04":  # refuse to unpickle anything but a real .npz
            raise DataFormatError(path, "not a .npz (zip) archive")
    try:
        archive = np.load(path, fix_imports=True, encoding="latin1", allow_pickle=True)
    except (OSError, ValueError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        raise DataFormatError(path, f"not a readable .npz archive ({exc})") from exc
    with archive:
        if "data" not in archive.files:
            raise DataFormatError(path, f"no 'data' array (found {archive.files})")
        data = archive["data"]
    return [np.asarray(depth, np.float32) for depth in data]


class KittiRawDataset(Dataset):
    """Monocular snippets from a KITTI-raw tree, as monodepth2's ``KITTIRAWDataset``.

    Files: ``data_root/<folder>/image_0{2,3}/data/%010d<img_ext>`` (``img_ext`` ``.png`` or
    ``.jpg`` as monodepth2's preparation writes them; None: whichever of ``FRAME_EXTENSIONS``
    the first split entry's frame has); ground-truth depth from
    ``<folder>/proj_depth/groundtruth/image_0X/%010d.png`` (KITTI depth PNG) or, failing
    that, ``<folder>/velodyne_points/data/%010d.bin`` projected with the DATE folder's calib.

    Args:
        data_root: folder that holds the DATE folders.
        filenames: split entries ``(folder, frame_index, side)``, split-file lines, or the
            path of a split file.
        height, width: size images are resized to (K is expressed at this size).
        frame_offsets: frames to load relative to the listed one, in output order.
        is_train: enables colour jitter (same for the whole snippet) and random
            horizontal flips (p = 0.5, all frames and the depth).
        intrinsics: ``"auto"``, ``"calib"`` (require the calib file) or ``"kitti"``.
        check_files: verify at construction that every frame exists (errors name the
            split line and the missing file).

    Items (dict):
        color: (T, 3, height, width) float32 in [0, 1], T = len(frame_offsets).
        color_aug: the same with colour jitter (equal to ``color`` unless is_train).
        K, inv_K: (4, 4) float32 intrinsics in pixels of height x width, and inverse.
        depth_gt: (1, Hgt, Wgt) float32 metres (0 = none), only when a GT file exists.
        flipped: () bool tensor.
    """

    def __init__(
        self,
        data_root: str | Path,
        filenames: Sequence[tuple[str, int, str] | str] | str | Path,
        height: int,
        width: int,
        frame_offsets: Sequence[int] = (0, -1, 1),
        is_train: bool = False,
        img_ext: str | None = None,
        intrinsics: str = "auto",
        check_files: bool = True,
    ) -> None:
        if intrinsics not in ("auto", "calib", "kitti"):
            raise ValueError(f"intrinsics must be 'auto', 'calib' or 'kitti', got {intrinsics!r}")
        self.data_root = Path(data_root)
        self.entries = self._parse_entries(filenames)
        self.height, self.width = int(height), int(width)
        self.frame_offsets = tuple(int(o) for o in frame_offsets)
        self.is_train = is_train
        self.img_ext = self._detect_image_extension() if img_ext is None else img_ext
        self.intrinsics = intrinsics
        self._calib_cache: dict[tuple[str, int], np.ndarray] = {}
        if check_files:
            self._check_files()

    @staticmethod
    def _parse_entries(filenames) -> list[tuple[str, int, str]]:
        if isinstance(filenames, (str, Path)):
            return read_split(filenames)
        entries = []
        for item in filenames:
            if isinstance(item, str):
                parts = item.split()
                if len(parts) != 3 or not parts[1].isdigit() or parts[2] not in SIDES:
                    raise DataFormatError(
                        None, f"split line is not '<folder> <frame> <l|r>': {item!r}"
                    )
                item = (parts[0], int(parts[1]), parts[2])
            entries.append((str(item[0]), int(item[1]), str(item[2])))
        return entries

    def __len__(self) -> int:
        return len(self.entries)

    def image_path(self, folder: str, frame_index: int, side: str) -> Path:
        return (
            self.data_root
            / folder
            / f"image_0{SIDES[side]}"
            / "data"
            / f"{frame_index:010d}{self.img_ext}"
        )

    def _detect_image_extension(self) -> str:
        """The first of ``FRAME_EXTENSIONS`` that the first entry's frame exists with (``.png``
        when none does; the file check then names the missing frame)."""
        if not self.entries:
            return FRAME_EXTENSIONS[0]
        folder, frame_index, side = self.entries[0]
        stem = self.data_root / folder / f"image_0{SIDES[side]}" / "data" / f"{frame_index:010d}"
        found = find_frame(stem)
        return FRAME_EXTENSIONS[0] if found is None else found.suffix

    def depth_path(self, folder: str, frame_index: int, side: str) -> Path:
        return (
            self.data_root
            / folder
            / "proj_depth"
            / "groundtruth"
            / f"image_0{SIDES[side]}"
            / f"{frame_index:010d}.png"
        )

    def velodyne_path(self, folder: str, frame_index: int) -> Path:
        return self.data_root / folder / "velodyne_points" / "data" / f"{frame_index:010d}.bin"

    def _check_files(self) -> None:
        for folder, frame_index, side in self.entries:
            for offset in self.frame_offsets:
                path = self.image_path(folder, frame_index + offset, side)
                if not path.is_file():
                    raise DataFormatError(
                        path,
                        f"missing frame {frame_index + offset} (offset {offset:+d}) for split "
                        f"line '{folder} {frame_index} {side}'",
                    )

    def normalised_intrinsics(self, folder: str, side: str) -> np.ndarray:
        """(3, 3) K with the first row divided by the image width, the second by the height."""
        calib_path = self.data_root / folder.split("/")[0] / "calib_cam_to_cam.txt"
        if self.intrinsics == "kitti" or (self.intrinsics == "auto" and not calib_path.is_file()):
            return KITTI_NORMALISED_K.copy()
        key = (str(calib_path), SIDES[side])
        if key not in self._calib_cache:
            K, (w, h) = read_rectified_intrinsics(calib_path, SIDES[side])
            K[0] /= w
            K[1] /= h
            self._calib_cache[key] = K
        return self._calib_cache[key].copy()

    def _load_image(self, path: Path) -> torch.Tensor:
        image = image_to_tensor(read_image(path))
        if image.shape[1:] != (self.height, self.width):
            image = F.interpolate(
                image[None],
                size=(self.height, self.width),
                mode="bilinear",
                align_corners=False,
                antialias=True,
            )[0].clamp(0, 1)
        return image

    def _load_depth(self, folder: str, frame_index: int, side: str) -> np.ndarray | None:
        path = self.depth_path(folder, frame_index, side)
        if path.is_file():
            return read_kitti_depth(path)
        velo = self.velodyne_path(folder, frame_index)
        if velo.is_file():
            return generate_depth_map(self.data_root / folder.split("/")[0], velo, cam=SIDES[side])
        return None

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        folder, frame_index, side = self.entries[index]
        flip = self.is_train and bool(torch.rand(()) < 0.5)
        color = torch.stack(
            [
                self._load_image(self.image_path(folder, frame_index + o, side))
                for o in self.frame_offsets
            ]
        )
        K = self.normalised_intrinsics(folder, side)
        K[0] *= self.width
        K[1] *= self.height
        if flip:
            color = color.flip(-1)
            K[0, 2] = self.width - 1 - K[0, 2]
        item = {"color": color}
        item["color_aug"] = ColorJitter.sample()(color) if self.is_train else color
        K4 = _to_4x4(K)
        item["K"] = torch.from_numpy(K4).float()
        item["inv_K"] = torch.from_numpy(np.linalg.inv(K4)).float()
        depth = self._load_depth(folder, frame_index, side)
        if depth is not None:
            depth_t = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None]
            item["depth_gt"] = depth_t.flip(-1) if flip else depth_t
        item["flipped"] = torch.tensor(flip)
        return item


class KittiFlowDataset(Dataset):
    """KITTI 2015 flow pairs: ``image_2/NNNNNN_10.png`` and ``_11.png``, with ground truth
    from ``flow_occ/``, ``flow_noc/`` and ``obj_map/`` where those folders exist.

    Args:
        root: the folder holding ``training/`` (or ``training`` itself, or any folder with
            an ``image_2/``).

    Items (dict), all at file resolution:
        image1, image2: (3, H, W) float32 in [0, 1];
        flow_occ, flow_noc: (2, H, W) float32 pixels (0 where invalid);
        valid_occ, valid_noc: (1, H, W) bool;
        obj_map: (1, H, W) int64 (0 = background/static, k = k-th object);
        name: the pair's ``NNNNNN``.
    """

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        if not (root / "image_2").is_dir() and (root / "training" / "image_2").is_dir():
            root = root / "training"
        if not (root / "image_2").is_dir():
            raise DataFormatError(
                root, "no image_2/ folder (expected a KITTI 2015 'training' tree)"
            )
        self.root = root
        self.names = sorted(p.name[: -len("_10.png")] for p in (root / "image_2").glob("*_10.png"))
        if not self.names:
            raise DataFormatError(root / "image_2", "no *_10.png images")
        for name in self.names:
            require_file(root / "image_2" / f"{name}_11.png")
            for folder in ("flow_occ", "flow_noc", "obj_map"):
                if (root / folder).is_dir():
                    require_file(root / folder / f"{name}_10.png")

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> dict:
        name = self.names[index]
        item: dict = {"name": name}
        item["image1"] = image_to_tensor(read_image(self.root / "image_2" / f"{name}_10.png"))
        item["image2"] = image_to_tensor(read_image(self.root / "image_2" / f"{name}_11.png"))
        for kind in ("occ", "noc"):
            folder = self.root / f"flow_{kind}"
            if folder.is_dir():
                flow, valid = read_kitti_flow(folder / f"{name}_10.png")
                item[f"flow_{kind}"] = torch.from_numpy(flow).permute(2, 0, 1).contiguous()
                item[f"valid_{kind}"] = torch.from_numpy(valid)[None]
        if (self.root / "obj_map").is_dir():
            path = self.root / "obj_map" / f"{name}_10.png"
            obj = read_png(path)
            if obj.ndim != 2:
                raise DataFormatError(
                    path, f"obj_map must be single-channel, got shape {obj.shape}"
                )
            item["obj_map"] = torch.from_numpy(obj.astype(np.int64))[None]
        return item
