"""Checkpoint files: weights_only loading, atomic writes, tamper detection, RNG round trip."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch

from flowdepth.train.checkpoint import (
    CheckpointError,
    capture_rng_state,
    content_digest,
    copy_checkpoint,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from flowdepth.train.distributed import ResumableSampler


def _payload() -> dict:
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    optimizer.step()
    return {
        "variant": "VI",
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "state": {"stage_index": 1, "global_step": 7},
        "rng": [capture_rng_state()],
        "config": {"stages": [{"name": "depth", "lr": 1e-4, "max_steps": None}]},
    }


def test_round_trip_with_weights_only(tmp_path):
    payload = _payload()
    path = save_checkpoint(tmp_path / "ck.pt", payload)
    # A plain weights_only load must work too: nothing in the file needs pickle code.
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "flowdepth-checkpoint" and "sha256" in raw
    loaded = load_checkpoint(path, expected_variant="VI")
    assert loaded["state"] == payload["state"]
    for name, tensor in payload["model"].items():
        assert torch.equal(loaded["model"][name], tensor)
    restored = torch.optim.Adam(torch.nn.Linear(3, 2).parameters())
    restored.load_state_dict(loaded["optimizer"])
    assert restored.state_dict()["state"][0]["step"] == payload["optimizer"]["state"][0]["step"]


def test_atomic_write_leaves_no_temp_files_and_replaces(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"variant": "VI", "x": torch.zeros(2)})
    save_checkpoint(path, {"variant": "VI", "x": torch.ones(2)})
    assert sorted(os.listdir(tmp_path)) == ["ck.pt"]
    assert torch.equal(load_checkpoint(path)["x"], torch.ones(2))


def test_failed_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"variant": "VI", "x": torch.zeros(2)})
    with pytest.raises(TypeError, match="checkpoint entries"):
        save_checkpoint(path, {"variant": "VI", "x": object()})
    assert sorted(os.listdir(tmp_path)) == ["ck.pt"]
    assert torch.equal(load_checkpoint(path)["x"], torch.zeros(2))


def test_other_variant_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "ck.pt", _payload())
    with pytest.raises(CheckpointError, match="belongs to variant VI.*uses variant III"):
        load_checkpoint(path, expected_variant="III")


def test_edited_and_resaved_file_fails_the_integrity_check(tmp_path):
    path = save_checkpoint(tmp_path / "ck.pt", _payload())
    body = torch.load(path, weights_only=True)
    body["model"]["weight"][0, 0] += 1.0
    torch.save(body, path)
    with pytest.raises(CheckpointError, match="integrity check"):
        load_checkpoint(path)


def test_flipped_bytes_are_refused(tmp_path):
    path = save_checkpoint(tmp_path / "ck.pt", _payload())
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 16] = bytes(16)
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_truncated_missing_and_foreign_files(tmp_path):
    path = save_checkpoint(tmp_path / "ck.pt", _payload())
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weight": torch.zeros(1)}, foreign)
    with pytest.raises(CheckpointError, match="not a flowdepth training checkpoint"):
        load_checkpoint(foreign)


class _Exploit:
    def __reduce__(self):
        return (print, ("code ran",))


def test_pickled_code_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pt"
    torch.save({"format": "flowdepth-checkpoint", "payload": _Exploit()}, path)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(path)
    assert "code ran" not in capsys.readouterr().out


def test_digest_sees_dtype_shape_and_values():
    base = content_digest({"a": torch.zeros(2, 2)})
    assert base == content_digest({"a": torch.zeros(2, 2)})
    assert base != content_digest({"a": torch.zeros(4)})
    assert base != content_digest({"a": torch.zeros(2, 2, dtype=torch.float64)})
    assert base != content_digest({"a": torch.tensor([[0.0, 0.0], [0.0, 1e-30]])})
    assert content_digest({"n": 1}) != content_digest({"n": 1.0})
    # bfloat16 has no numpy dtype: its bytes must still be hashed, with its own dtype
    bf16 = content_digest(torch.tensor(3.0, dtype=torch.bfloat16))
    assert len(bf16) == 64 and int(bf16, 16) >= 0  # a sha256 hex digest
    assert bf16 == content_digest(torch.tensor(3.0, dtype=torch.bfloat16))
    assert bf16 != content_digest(torch.tensor(3.0, dtype=torch.float16))
    zeros = torch.zeros(3, dtype=torch.bfloat16)  # the same bytes as float16 zeros
    assert content_digest(zeros) != content_digest(zeros.to(torch.float16))
    assert bf16 != content_digest(torch.tensor(3.0))
    assert bf16 != content_digest(torch.tensor(3.015625, dtype=torch.bfloat16))  # next value up


def test_rng_state_round_trip_through_a_checkpoint(tmp_path):
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.randn()  # leaves a cached gaussian in numpy's state
    path = save_checkpoint(tmp_path / "rng.pt", {"variant": "VI", "rng": capture_rng_state()})
    expected = (torch.rand(3), np.random.randn(3), [random.random() for _ in range(3)])
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    restore_rng_state(load_checkpoint(path)["rng"])
    assert torch.equal(torch.rand(3), expected[0])
    assert np.array_equal(np.random.randn(3), expected[1])
    assert [random.random() for _ in range(3)] == expected[2]


def test_resumable_sampler_skips_exactly_the_consumed_prefix():
    data = list(range(23))
    full = [list(ResumableSampler(data, num_replicas=2, rank=r, seed=5)) for r in range(2)]
    assert sorted(full[0] + full[1]) == sorted(set(full[0] + full[1]))  # disjoint shards
    assert len(full[0]) == len(full[1]) == 11
    sampler = ResumableSampler(data, num_replicas=2, rank=1, seed=5)
    sampler.set_position(0, 4)
    assert list(sampler) == full[1][4:] and len(sampler) == 7
    sampler.set_position(1)
    assert list(sampler) != full[1] and len(sampler) == 11  # another epoch, another order
    with pytest.raises(ValueError, match="start_index"):
        sampler.set_position(0, 12)


def test_copy_checkpoint_survives_later_saves_to_either_name(tmp_path):
    stage = save_checkpoint(tmp_path / "stage1.pt", {"variant": "VI", "x": torch.zeros(2)})
    last = copy_checkpoint(stage, tmp_path / "last.pt")
    assert torch.equal(load_checkpoint(last)["x"], torch.zeros(2))
    save_checkpoint(last, {"variant": "VI", "x": torch.ones(2)})
    assert torch.equal(load_checkpoint(stage)["x"], torch.zeros(2))
    assert torch.equal(load_checkpoint(last)["x"], torch.ones(2))
    assert sorted(os.listdir(tmp_path)) == ["last.pt", "stage1.pt"]
