"""The training set named by :class:`DataConfig`, rendering the synthetic default if asked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from .config import ConfigError, DataConfig
from .distributed import DistributedContext, barrier


def split_file(data: DataConfig) -> Path:
    """``<root>/splits/<split>/<train_file>``."""
    return Path(data.root) / "splits" / data.split / data.train_file


def ensure_synthetic_data(data: DataConfig, context: DistributedContext) -> None:
    """Render the default synthetic dataset when the split file is missing (rank 0 only).

    The generator writes ``<out>/raw`` (KITTI raw) and ``<out>/flow`` (KITTI 2015), so the
    dataset goes to ``root``'s parent and ``root`` must be named ``raw``.
    """
    if split_file(data).is_file():
        return
    root = Path(data.root)
    if not data.generate_if_missing:
        raise ConfigError(
            f"data.root: no split file {split_file(data)}; point data.root at a KITTI-raw tree "
            "or set data.generate_if_missing=true to render the synthetic dataset"
        )
    if root.name != "raw":
        raise ConfigError(
            f"data.root={root} has no split file {split_file(data)}; to render the synthetic "
            "dataset there, data.root must end in '/raw' (the generator writes <out>/raw)"
        )
    if context.is_main:
        from flowdepth.data.synthetic import SyntheticConfig, generate_dataset

        print(f"flowdepth train: rendering the synthetic dataset into {root.parent}", flush=True)
        generate_dataset(root.parent, SyntheticConfig())
    barrier(context)


def build_train_dataset(data: DataConfig, context: DistributedContext) -> Dataset:
    """``KittiRawDataset`` over the split's training files at ``data.height x data.width``."""
    from flowdepth.data.kitti import KittiRawDataset
    from flowdepth.data.splits import read_split

    ensure_synthetic_data(data, context)
    filenames = read_split(split_file(data))
    return KittiRawDataset(
        data.root,
        filenames,
        data.height,
        data.width,
        frame_offsets=tuple(data.frame_offsets),
        is_train=data.augment,
        img_ext=data.img_ext,
    )


# What a training step reads; anything else (e.g. per-drive-sized ``depth_gt``) is dropped so
# batches always collate.
TRAINING_KEYS = ("color", "color_aug", "K", "inv_K", "flow_gt", "flow_valid")


class SeededSamples(Dataset):
    """Makes each sample's random augmentation a function of ``(seed, epoch_key, index)``.

    The wrapped dataset may draw its augmentation (flips, colour jitter) from the global
    torch RNG; here every ``__getitem__`` runs under a forked RNG seeded from the sample's
    identity. So a sample is augmented the same way whichever DataLoader worker loads it and
    however far into the epoch a resumed run starts, and loading leaves the caller's RNG
    untouched. Set :attr:`epoch_key` before building each epoch's loader.
    """

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed
        self.epoch_key = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(hash((self.seed, self.epoch_key, index)) % 2**63)
            item = self.dataset[index]
        return {key: value for key, value in item.items() if key in TRAINING_KEYS}
