#!/usr/bin/env bash
# Build flowdepth_ops._C with AddressSanitizer + UndefinedBehaviorSanitizer into a temp dir
# and run the op tests (tests/test_ops_*.py, or the files given as arguments) against it.
#
#   scripts/asan_test.sh                      # all op tests
#   scripts/asan_test.sh tests/test_ops_warp.py -k grad
#
# Nothing in the repository is modified: the package is copied to a temp dir, the
# instrumented extension is built there with torch.utils.cpp_extension.load, and pytest runs
# from that dir so `import flowdepth_ops` resolves to the copy. Python itself is not
# instrumented, so libasan/libubsan are LD_PRELOADed. Leak detection is off (CPython and
# torch keep allocations alive until exit). Any ASan report or UB aborts the test process.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PYTHON="${PYTHON:-$REPO/../venv/bin/python}"
[ -x "$PYTHON" ] || PYTHON="$(command -v python3)"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/flowdepth-asan.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT

cp -r "$REPO/flowdepth_ops" "$WORK/flowdepth_ops"
find "$WORK/flowdepth_ops" -name '_C*.so' -delete
find "$WORK/flowdepth_ops" -name '__pycache__' -prune -exec rm -rf {} +

echo "asan_test: building the instrumented extension in $WORK/build"
# A setup script of our own (the repository's setup.py is untouched) so that nothing imports
# the instrumented library before libasan is preloaded.
cat > "$WORK/setup_asan.py" <<'PY'
import os
from pathlib import Path

from setuptools import setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

repo = Path(os.environ["FLOWDEPTH_REPO"])
sanitize = [
    "-fsanitize=address,undefined",
    "-fno-omit-frame-pointer",
    "-fno-sanitize-recover=undefined",
]
setup(
    name="flowdepth_ops_asan",
    ext_modules=[
        CppExtension(
            name="flowdepth_ops._C",
            sources=sorted(str(p) for p in (repo / "csrc").rglob("*.cpp")),
            include_dirs=[str(repo / "csrc")],
            extra_compile_args={"cxx": ["-O1", "-g", "-fopenmp", *sanitize]},
            extra_link_args=["-fopenmp", *sanitize],
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
)
PY
(cd "$WORK" && FLOWDEPTH_REPO="$REPO" MAX_JOBS="${MAX_JOBS:-2}" "$PYTHON" setup_asan.py -q \
    build_ext --build-lib "$WORK" --build-temp "$WORK/build" >"$WORK/build.log" 2>&1) ||
    { cat "$WORK/build.log"; exit 1; }
ls "$WORK"/flowdepth_ops/_C*.so >/dev/null

LIBASAN="$(gcc -print-file-name=libasan.so)"
LIBUBSAN="$(gcc -print-file-name=libubsan.so)"
export LD_PRELOAD="$(readlink -f "$LIBASAN"):$(readlink -f "$LIBUBSAN")"
export ASAN_OPTIONS="detect_leaks=0:abort_on_error=1:halt_on_error=1:print_stacktrace=1"
export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1"

if [ "$#" -eq 0 ]; then
    set -- "$REPO"/tests/test_ops_*.py
else
    args=()
    for a in "$@"; do
        case "$a" in tests/*) args+=("$REPO/$a") ;; *) args+=("$a") ;; esac
    done
    set -- "${args[@]}"
fi

cd "$WORK"
"$PYTHON" -c "
import flowdepth_ops, flowdepth_ops._extension as e
assert flowdepth_ops.__file__.startswith('$WORK'), flowdepth_ops.__file__
assert e.LOADED, e.STATUS
print('asan_test: using', flowdepth_ops.__file__, '+ instrumented _C')"
echo "asan_test: LD_PRELOAD=$LD_PRELOAD"
"$PYTHON" -m pytest -q -p no:cacheprovider -m "not slow and not gpu and not triton" "$@"
echo "asan_test: OK, no sanitizer report"
