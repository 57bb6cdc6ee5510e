#!/usr/bin/env bash
# Build the sdist, a wheel from that sdist, install the wheel into a fresh venv beside the torch
# it was built against (--no-deps: the user's torch stays), and run the ops from there on the
# C++ backend: a correlation, a warp and the spatial-correlation-sampler shim against the
# reference, plus `flowdepth --version`. Run by CI after the tests (`make package-check`).
#
#   PYTHON=.venv/bin/python scripts/check_wheel.sh
#
# PYTHON must have torch, setuptools, ninja and `build`. Nothing in the repository changes; the
# sdist, wheel and venv live in a temp dir.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-$REPO/.venv/bin/python}"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/flowdepth-wheel.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
TORCH_VERSION="$("$PYTHON" -c 'import torch; print(torch.__version__.split("+")[0])')"

echo "check_wheel: sdist, then a wheel built from it (against torch $TORCH_VERSION)"
# --no-isolation: the wheel compiles against the torch already installed, not a downloaded one.
"$PYTHON" -m build --no-isolation --outdir "$WORK/dist" "$REPO" > "$WORK/build.log" 2>&1 \
    || { tail -40 "$WORK/build.log"; exit 1; }
ls -l "$WORK/dist"

echo "check_wheel: a fresh venv with torch==$TORCH_VERSION, then the wheel with --no-deps"
"$PYTHON" -m venv "$WORK/venv"
VENV_PY="$WORK/venv/bin/python"
"$VENV_PY" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION" numpy tqdm pillow safetensors
"$VENV_PY" -m pip install --quiet --disable-pip-version-check --no-deps "$WORK"/dist/flowdepth-*.whl

echo "check_wheel: the installed ops"
cd "$WORK"  # not the repository: the imports must resolve to the installed wheel
FLOWDEPTH_REQUIRE_CPP=1 "$VENV_PY" - "$WORK/venv" <<'PY'
import sys
from importlib.metadata import files
from pathlib import Path

import torch

import flowdepth_ops
from flowdepth_ops import _dispatch, _extension, reference
from flowdepth_ops.compat import SpatialCorrelationSampler

venv = Path(sys.argv[1]).resolve()
assert venv in Path(flowdepth_ops.__file__).resolve().parents, flowdepth_ops.__file__
installed = {str(f) for f in files("flowdepth")}
for name in ("flowdepth_ops/_build_info.json", "flowdepth/py.typed", "flowdepth_ops/py.typed"):
    assert name in installed, f"{name} is not in the wheel"
assert any(n.startswith("flowdepth_ops/_C") and n.endswith(".so") for n in installed)
assert any(n.endswith("licenses/LICENSE") for n in installed), "LICENSE is not in the wheel"
ok, why = flowdepth_ops.available_backends()["cpp"]
assert ok and _extension.built_for_torch() == torch.__version__, (why, _extension.built_for_torch())

g = torch.Generator().manual_seed(0)
f1, f2 = torch.randn(2, 5, 7, 9, generator=g), torch.randn(2, 5, 7, 9, generator=g)
flow = 3 * torch.randn(2, 2, 7, 9, generator=g)
assert _dispatch.select("correlation", f1, f2) is _dispatch.CPP.implementation("correlation")
torch.testing.assert_close(flowdepth_ops.correlation(f1, f2, 3), reference.correlation(f1, f2, 3))
torch.testing.assert_close(flowdepth_ops.backward_warp(f1, flow), reference.backward_warp(f1, flow))
sampler = SpatialCorrelationSampler(kernel_size=1, patch_size=7)
shim = sampler(f1, f2).reshape(2, 49, 7, 9) / f1.shape[1]
torch.testing.assert_close(shim, reference.correlation(f1, f2, 3))
print(f"check_wheel: flowdepth_ops {flowdepth_ops.__version__} from {Path(flowdepth_ops.__file__).parent}: {why}")
PY
"$WORK/venv/bin/flowdepth" --version
"$VENV_PY" -m flowdepth --version
echo "check_wheel: ok"
