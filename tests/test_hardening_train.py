"""Interrupted training loses nothing: SIGKILL mid-save, resume after a kill, refused files.

Children are killed with SIGKILL (no cleanup handlers run), the way an OOM killer or a
cluster scheduler ends a job. No hook is added to the library: the child scripts below wrap
``torch.save`` themselves to die at a chosen point of a checkpoint write.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from flowdepth.data.synthetic import SyntheticConfig, generate_dataset
from flowdepth.train.checkpoint import (
    CheckpointError,
    content_digest,
    load_checkpoint,
    save_checkpoint,
)

REPO = Path(__file__).resolve().parent.parent
HEIGHT, WIDTH = 64, 128


def run_child(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# --- SIGKILL while a checkpoint is being written -------------------------------------------------

SAVE_LOOP = """
import sys, torch
from flowdepth.train.checkpoint import save_checkpoint
real_save = torch.save

def announced_save(*args, **kwargs):
    print("writing", flush=True)  # the parent kills us a few ms into this write
    return real_save(*args, **kwargs)

torch.save = announced_save
path = sys.argv[1]
big = torch.arange(6_000_000, dtype=torch.float32)  # 24 MB: a save takes a while
step = 0
while True:
    step += 1
    save_checkpoint(path, {"variant": "VI", "step": step, "weights": big + step})
    print("saved", step, flush=True)
"""


def test_sigkill_during_checkpoint_writes_never_leaves_a_half_file(tmp_path):
    path = tmp_path / "ckpt" / "last.pt"
    rng = random.Random(0)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    last_step = 0
    # From just inside a write (always mid-write: one takes >= 50 ms) to past its end.
    for delay in (0.002, 0.04, 0.1, 0.25):
        child = subprocess.Popen(
            [sys.executable, "-c", SAVE_LOOP, str(path)],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        saves_to_wait = rng.randint(1, 3)  # complete saves in this child before the kill
        while saves_to_wait:
            saves_to_wait -= child.stdout.readline().startswith("saved")
        assert child.stdout.readline().startswith("writing")
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        assert child.returncode == -signal.SIGKILL
        body = load_checkpoint(path, expected_variant="VI")  # the previous complete save
        assert torch.equal(body["weights"], torch.arange(6_000_000.0) + body["step"])
        assert body["step"] >= 1
        last_step = body["step"]
    assert last_step >= 1
    # The killed writes leave only hidden temp files beside it, never a second "last.pt";
    # at least one such leftover proves that a kill landed inside a write.
    names = [p.name for p in path.parent.iterdir()]
    assert [n for n in names if not n.startswith(".")] == ["last.pt"]
    assert any(n.startswith(".last.pt.") and n.endswith(".tmp") for n in names), names


def test_a_truncated_or_byte_flipped_checkpoint_is_refused_never_accepted(tmp_path):
    original = save_checkpoint(
        tmp_path / "good.pt",
        {"variant": "VI", "weights": torch.randn(64, 64), "nested": {"n": 3, "t": torch.ones(5)}},
    )
    data = original.read_bytes()
    reference = load_checkpoint(original)
    digest = content_digest(reference)
    rng = random.Random(1)
    # (an empty file, cut 0, is test_an_empty_checkpoint_file_is_refused below)
    cuts = sorted({1, 10, 100, len(data) // 2, len(data) - 22, len(data) - 1})
    cuts += [rng.randrange(1, len(data)) for _ in range(10)]
    for cut in cuts:
        damaged = tmp_path / f"cut{cut}.pt"
        damaged.write_bytes(data[:cut])
        with pytest.raises(CheckpointError):
            load_checkpoint(damaged)
    for position in [rng.randrange(len(data)) for _ in range(40)]:
        flipped = bytearray(data)
        flipped[position] ^= 0xFF
        damaged = tmp_path / f"flip{position}.pt"
        damaged.write_bytes(bytes(flipped))
        try:
            body = load_checkpoint(damaged)
        except CheckpointError:
            continue
        # A byte outside every record (zip padding, unchecked metadata) may change nothing;
        # what loads must then be exactly the original content.
        assert content_digest(body) == digest, f"flip at {position} accepted with other content"


def test_an_empty_checkpoint_file_is_refused(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty.pt"):
        load_checkpoint(tmp_path / "empty.pt")


# --- refused checkpoints --------------------------------------------------------------------------


def test_checkpoint_of_another_variant_is_refused_with_a_clear_message(tmp_path):
    path = save_checkpoint(tmp_path / "vi.pt", {"variant": "VI", "weights": torch.ones(3)})
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, expected_variant="III")
    message = str(info.value)
    assert str(path) in message and "variant VI" in message and "variant III" in message


def test_tampered_or_foreign_files_are_refused_with_a_clear_message(tmp_path):
    path = save_checkpoint(tmp_path / "good.pt", {"variant": "VI", "weights": torch.ones(3)})
    body = torch.load(path, weights_only=True)
    body["weights"][0] = 2.0  # edited and re-saved by hand: the digest no longer matches
    torch.save(body, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="integrity check"):
        load_checkpoint(tmp_path / "edited.pt")
    torch.save({"state_dict": {"w": torch.ones(2)}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a flowdepth training checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save({"format": "flowdepth-checkpoint", "payload": Path("x")}, tmp_path / "pickle.pt")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(tmp_path / "pickle.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="text.pt"):
        load_checkpoint(tmp_path / "text.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


# --- resume after SIGKILL -----------------------------------------------------------------------

TRAIN = """
import json, os, signal, sys, torch
from flowdepth.train import main
kill_at = int(sys.argv[1])  # die inside the kill_at-th checkpoint write (0: never)
real_save, calls = torch.save, [0]

def dying_save(obj, stream, *args, **kwargs):
    calls[0] += 1
    if calls[0] == kill_at:
        stream.write(b"PK\\x03\\x04 half of a checkpoint")
        stream.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    return real_save(obj, stream, *args, **kwargs)

torch.save = dying_save
result = main(sys.argv[2:])
print("LOSSES " + json.dumps(result.losses))
"""


@pytest.fixture(scope="module")
def synthetic_raw(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic")
    config = SyntheticConfig(
        height=HEIGHT, width=WIDTH, num_sequences=2, frames_per_sequence=6, num_test_sequences=1
    )
    generate_dataset(out, config)
    return out / "raw"


def train_args(raw: Path, run_dir: Path, *extra: str) -> list[str]:
    return [
        "--output-dir",
        str(run_dir),
        f"data.root={json.dumps(str(raw))}",
        f"data.height={HEIGHT}",
        f"data.width={WIDTH}",
        "batch_size=1",
        "threads=1",
        "progress=false",
        "log_every=1",
        "checkpoint_every=1",
        "device=cpu",
        "stages.0.max_steps=1",
        "stages.1.max_steps=2",
        "stages.2.max_steps=1",
        *extra,
    ]


def losses_of(child: subprocess.CompletedProcess) -> list[float]:
    assert child.returncode == 0, child.stderr[-4000:]
    line = next(x for x in child.stdout.splitlines() if x.startswith("LOSSES "))
    return json.loads(line[len("LOSSES ") :])


@pytest.mark.slow
def test_resume_after_sigkill_mid_save_reproduces_the_uninterrupted_losses(synthetic_raw, tmp_path):
    """Saves: 1 = stage1_depth.pt (step 1), 2 = last.pt (step 2, mid stage 2, Adam state),
    3 = stage2_flow.pt (step 3). SIGKILL inside write 3 leaves last.pt at step 2."""
    expected = losses_of(run_child(TRAIN, "0", *train_args(synthetic_raw, tmp_path / "full")))
    assert len(expected) == 4

    run_dir = tmp_path / "killed"
    killed = run_child(TRAIN, "3", *train_args(synthetic_raw, run_dir))
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-4000:]
    last = load_checkpoint(run_dir / "checkpoints" / "last.pt", expected_variant="VI")
    assert last["state"]["global_step"] == 2
    assert not (run_dir / "checkpoints" / "stage2_flow.pt").exists()

    resumed = losses_of(
        run_child(TRAIN, "0", *train_args(synthetic_raw, run_dir, "--resume", str(run_dir)))
    )
    assert resumed == expected[2:]  # bitwise: the very next loss and the one after
    steps = [json.loads(r)["step"] for r in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]


# --- torch.load is only ever called with weights_only=True --------------------------------------


def test_every_torch_load_passes_weights_only_true():
    calls = []
    for package in ("flowdepth", "flowdepth_ops"):
        for path in sorted((REPO / package).rglob("*.py")):
            text = path.read_text()
            for match in re.finditer(r"\btorch\.load\s*\(", text):
                depth, end = 1, match.end()
                while depth and end < len(text):
                    depth += {"(": 1, ")": -1}.get(text[end], 0)
                    end += 1
                call = text[match.start() : end]
                line = text.count("\n", 0, match.start()) + 1
                calls.append((f"{path.relative_to(REPO)}:{line}", call))
    assert calls, "no torch.load call found: the scan is broken"
    unsafe = [where for where, call in calls if not re.search(r"weights_only\s*=\s*True", call)]
    assert not unsafe, f"torch.load without weights_only=True at {unsafe}"
    aliased = []
    for package in ("flowdepth", "flowdepth_ops"):
        for path in sorted((REPO / package).rglob("*.py")):
            if re.search(
                r"from\s+torch\s+import\s+[^\n]*\bload\b|=\s*torch\.load\b(?!\s*\()",
                path.read_text(),
            ):
                aliased.append(str(path.relative_to(REPO)))
    assert not aliased, f"torch.load imported or aliased (bypasses the scan) in {aliased}"
