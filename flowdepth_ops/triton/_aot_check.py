"""Compile every kernel variant for a CUDA target, on a machine without a GPU.

The interpreter (``TRITON_INTERPRET=1``) checks values but runs the kernels as numpy code, so
it cannot see what only the compiler sees: the types of loop-carried values, an int argument
equal to 1 arriving as a constexpr (triton specialises those), dtype casts, register use.
This runs triton's ahead-of-time path (Python AST -> TTIR -> TTGIR -> LLVM -> PTX -> cubin,
with the ptxas that ships in the triton wheel) for each kernel over dtypes, constexpr modes,
the GPU autotune configs, and sizes of 1, and reports registers and spill stores.

    python -m flowdepth_ops.triton._aot_check [--arch 90] [--quick]

Exit status 1 if any variant fails to compile. Needs triton, not a GPU, and must run without
``TRITON_INTERPRET`` (the kernels must be real ``JITFunction``s).
"""

from __future__ import annotations

import argparse
import itertools
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DTYPES = {"fp32": "fp32", "fp16": "fp16", "bf16": "bf16", "fp64": "fp64"}


def _variants(quick: bool):
    """(label, kernel, pointer dtypes by arg, scalar args, constexprs) of every check."""
    import triton.language as tl

    from . import _correlation_kernels as corr
    from . import _dual_head as dual
    from . import _warp_kernels as warp
    from ._correlation import displacement_block

    dtypes = ["fp32", "bf16"] if quick else list(DTYPES)
    ones = [False, True]  # sizes of 1 arrive as constexpr 1

    def acc(dtype):
        return tl.float64 if dtype == "fp64" else tl.float32

    def scalars(names, one):
        return {n: ("constexpr", 1) if one else ("i32", None) for n in names}

    for dtype, one in itertools.product(dtypes, ones):
        tag = f"{dtype}{' size-1' if one else ''}"
        ints = scalars(("C", "K", "H", "W", "W_CLASS"), one)
        for md, dil, dual_mode, store in [
            (4, 1, False, False),
            (0, 1, False, False),
            (2, 2, True, False),
            (4, 1, True, True),
        ]:
            yield (
                f"correlation_forward {tag} md={md} dil={dil} dual={dual_mode} store={store}",
                corr.correlation_forward_kernel,
                dict.fromkeys(("f1", "f2", "m1", "m2", "out", "factor_f", "factor_m"), dtype),
                ints,
                {
                    "MAX_DISP": md,
                    "DILATION": dil,
                    "DUAL": dual_mode,
                    "STORE_FACTORS": store,
                    "ACC": acc(dtype),
                    "BLOCK_J": displacement_block((2 * md + 1) ** 2),
                },
            )
        for second, scaled in itertools.product((False, True), (False, True)):
            yield (
                f"correlation_backward {tag} second={second} scaled={scaled}",
                corr.correlation_backward_kernel,
                dict.fromkeys(("grad_out", "scale", "other", "grad_in"), dtype),
                scalars(("C", "H", "W", "W_CLASS"), one),
                {
                    "MAX_DISP": 4,
                    "DILATION": 1,
                    "FOR_SECOND": second,
                    "HAS_SCALE": scaled,
                    "ACC": acc(dtype),
                },
            )
        weights = "fp64" if dtype == "fp64" else "fp32"
        for border in (False, True):
            pixel = {"BORDER": border, "ACC": acc(dtype)}
            yield (
                f"warp_forward {tag} border={border}",
                warp.warp_forward_kernel,
                dict.fromkeys(("x", "flow", "out"), dtype),
                scalars(("C", "H", "W", "HW_CLASS"), one),
                pixel,
            )
            yield (
                f"warp_grad_flow {tag} border={border}",
                warp.warp_grad_flow_kernel,
                dict.fromkeys(("grad_out", "x", "flow", "grad_flow"), dtype),
                scalars(("C", "H", "W", "HW_CLASS"), one),
                pixel,
            )
            yield (
                f"warp_corner {tag} border={border}",
                warp.warp_corner_kernel,
                {"flow": dtype, "keys": "i32", "weights": weights},
                {**scalars(("H", "W", "sentinel"), one)},
                {**pixel, "BLOCK_P": 256},
            )
        for gather, to_image, accumulate in [(True, True, False), (True, False, False)] + [
            (False, True, True),
            (False, False, False),
        ]:
            yield (
                f"range_sum {tag} gather={gather} image={to_image} accumulate={accumulate}",
                warp.range_sum_kernel,
                {
                    "values": dtype if gather else weights,
                    "order": "i64",
                    "weights": weights,
                    "range_start": "i64",
                    "range_end": "i64",
                    "dest": weights,
                },
                scalars(("R", "C", "hw"), one),
                {
                    "GATHER": gather,
                    "TO_IMAGE": to_image,
                    "ACCUMULATE": accumulate,
                    "ACC": acc(dtype),
                    "BLOCK_R": 64,
                    "BLOCK_C": 16,
                },
            )
        yield (
            f"warp_mask {tag}",
            warp.warp_mask_kernel,
            dict.fromkeys(("flow", "mask"), dtype),
            scalars(("H", "W"), one),
            {"ACC": acc(dtype), "BLOCK_P": 256},
        )
        yield (
            f"dual_head_product {tag}",
            dual.dual_head_product_kernel,
            dict.fromkeys(("features", "masks", "out"), dtype),
            scalars(("C", "K", "hw"), one),
            {"ACC": acc(dtype), "BLOCK_P": 256},
        )
        for for_masks in (False, True):
            yield (
                f"dual_head_product_backward {tag} masks={for_masks}",
                dual.dual_head_product_backward_kernel,
                dict.fromkeys(("grad_out", "other", "grad_in"), dtype),
                scalars(("C", "K", "hw"), one),
                {"FOR_MASKS": for_masks, "ACC": acc(dtype), "BLOCK_P": 256},
            )


def _resource_usage(cubin: bytes) -> str:
    """``REG:n STACK:n ...`` of the kernel, from the cuobjdump bundled with triton."""
    import triton

    tool = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
    if not tool.exists():
        return "?"
    with tempfile.NamedTemporaryFile(suffix=".cubin") as handle:
        handle.write(cubin)
        handle.flush()
        text = subprocess.run(
            [str(tool), "-res-usage", handle.name], capture_output=True, text=True
        ).stdout
    match = re.search(r"REG:(\d+) STACK:(\d+) SHARED:(\d+) LOCAL:(\d+)", text)
    if match is None:
        return "?"
    reg, stack, _, local = match.groups()
    return f"regs {reg} stack {stack} local {local}"


def compile_all(arch: int, quick: bool) -> int:
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource
    from triton.runtime.autotuner import Autotuner

    target = GPUTarget("cuda", arch, 32)
    failures = 0
    count = 0
    started = time.perf_counter()
    for label, kernel, pointers, scalar_args, constexprs in _variants(quick):
        configs = [None]
        if isinstance(kernel, Autotuner):
            configs = kernel.configs[:1] if quick else kernel.configs
            kernel = kernel.fn
        names = kernel.arg_names
        for config in configs:
            meta = dict(constexprs)
            num_warps = 4
            if config is not None:
                meta.update(config.kwargs)
                num_warps = config.num_warps
            signature, constants = {}, {}
            for name in names:
                if name in pointers:
                    signature[name] = f"*{pointers[name]}"
                elif name in scalar_args:
                    kind, value = scalar_args[name]
                    signature[name] = kind
                    if kind == "constexpr":
                        constants[(names.index(name),)] = value
                elif name in meta:
                    signature[name] = "constexpr"
                    constants[(names.index(name),)] = meta[name]
                else:
                    raise KeyError(f"{label}: no value for argument {name!r}")
            blocks = {k: v for k, v in meta.items() if k.startswith("BLOCK_")}
            try:
                source = ASTSource(fn=kernel, signature=signature, constexprs=constants)
                compiled = triton.compile(source, target=target, options={"num_warps": num_warps})
                usage = _resource_usage(compiled.asm["cubin"])
                print(f"ok    {label} {blocks} warps={num_warps}: {usage}")
            except Exception as error:  # report every failing variant, then fail
                failures += 1
                first_line = str(error).strip().splitlines()[:3]
                print(f"FAIL  {label} {blocks} warps={num_warps}: {' | '.join(first_line)}")
            count += 1
    elapsed = time.perf_counter() - started
    print(f"{count - failures}/{count} variants compiled for sm_{arch} in {elapsed:.0f} s")
    return failures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="AOT-compile the Triton kernels (no GPU needed)")
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability, e.g. 80")
    parser.add_argument("--quick", action="store_true", help="fp32/bf16, first config only")
    args = parser.parse_args(argv)
    from ._runtime import interpreting

    if interpreting():
        print("unset TRITON_INTERPRET: the AOT check needs compiled (not interpreted) kernels")
        return 2
    return 1 if compile_all(args.arch, args.quick) else 0


if __name__ == "__main__":
    sys.exit(main())
