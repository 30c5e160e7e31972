"""Static instruction counts of the Pallas filter kernel, without a GPU (issue 6).

For each benchmark variant (the names of ``bench_inference.py``: ``pallas``,
``pallas_end_u2_rcp``, ...) this lowers :func:`hhmm_jax.fast.filter_fast`'s
kernel on the reference workload's shapes (T = 256, K = 16, M = 8) to Triton
IR for a stand-in H100 (compute capability 9.0, as the tests do), compiles
that IR with the ``triton`` package to PTX and a cubin for ``sm_90a``,
disassembles it (``cuobjdump -sass``) and counts the SASS instructions of
the time loop (the longest backward branch), divided by the lane steps one
thread does per iteration (``unroll`` x lanes a thread). Also reported:
registers a thread (``cuobjdump -res-usage``).

The count is a proxy for a variant's speed before a GPU call (benchmarks/LOG.md
compares it with the measured speeds), not a measurement: XLA compiles the kernel
with its own Triton, not this one.

Needs the ``triton`` wheel (about 1 GB installed; not a project dependency),
e.g. ``pip install --target /tmp/tsite triton==3.9.0``::

    PYTHONPATH=. .venv/bin/python benchmarks/kernel_sass.py --triton-site /tmp/tsite \\
        --variants pallas,pallas_end,pallas_end_u2,pallas_end_u2_rcp --out sass.json

An older tree's kernel is counted by putting that tree first on the path
(``PYTHONPATH=/tmp/old:.``, a copy with the old ``hhmm_jax/fast.py``).
"""

from __future__ import annotations

import argparse
import inspect
import os
import re
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

T, K, M = 256, 16, 8


def kernel_ttir(kw: dict) -> str:
    """The Triton IR text of ``filter_fast(**kw)``'s kernel for a stand-in H100."""
    from jax._src.gpu_info import GpuInfo
    from jax._src.pallas.triton import pallas_call_registration as reg

    from benchmarks.bench_inference import make_workload
    from hhmm_jax import fast
    from hhmm_jax.params import default_params
    from hhmm_jax.sampling import reference_spec

    texts = []
    lower, gpu_info = reg.lowering.lower_jaxpr_to_triton_module, reg.gpu_info_lib.get_gpu_info

    def capture(*a, **k):
        res = lower(*a, **k)
        texts.append(res.module.operation.get_asm(enable_debug_info=False))
        return res

    reg.lowering.lower_jaxpr_to_triton_module = capture
    reg.gpu_info_lib.get_gpu_info = lambda: GpuInfo(gpu_version=None, arch_name="9.0", compute_capability=90)
    try:
        params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), default_params(reference_spec()))
        batch = make_workload(64, T=T, K=K, M=M)[1]
        args = [params, batch, "pallas", tuple(kw.get("outputs", ("p_up",))),
                jnp.dtype(kw.get("out_dtype", jnp.float32)), kernel_unroll(kw), "derive",
                int(kw.get("block_plans", 16)), int(kw.get("num_warps", 4)), False, 0, bool(kw.get("prefetch", False))]
        core = getattr(fast, "filter_jitted", None) or getattr(fast, "_fast")     # older trees: _fast
        if "fast_reciprocal" in inspect.signature(core).parameters:   # absent from older trees (PYTHONPATH=old)
            args.append(bool(kw.get("fast_reciprocal", _filter_default("fast_reciprocal", False))))
        core.trace(*args).lower(lowering_platforms=("cuda",))
    finally:
        reg.lowering.lower_jaxpr_to_triton_module, reg.gpu_info_lib.get_gpu_info = lower, gpu_info
    if not texts:
        raise RuntimeError("no Pallas kernel was lowered")
    return texts[-1]


def _filter_default(arg: str, absent):
    """``filter_fast``'s default for ``arg`` in the tree on the path (``absent`` where it has no such
    argument, as older trees)."""
    from hhmm_jax.fast import filter_fast
    p = inspect.signature(filter_fast).parameters.get(arg)
    return absent if p is None else p.default


def kernel_unroll(kw: dict) -> int:
    """Steps a loop iteration of the kernel that ``filter_fast(**kw)`` runs (its default where not given)."""
    from hhmm_jax import fast
    u = kw.get("unroll", _filter_default("unroll", 1))
    return int(getattr(fast, "PALLAS_UNROLL", 1) if u is None else u)


def loop_instructions(sass: str) -> int:
    """SASS instructions inside the longest backward branch (the kernel's time loop)."""
    rows = [(int(m.group(1), 16), line) for line in sass.splitlines()
            if (m := re.match(r"\s+/\*([0-9a-f]{4,})\*/\s", line))]
    best = 0
    for addr, line in rows:
        b = re.search(r"BRA (0x[0-9a-f]+)", line)
        if b and int(b.group(1), 16) < addr:
            lo = int(b.group(1), 16)
            best = max(best, sum(1 for a, _ in rows if lo <= a <= addr))
    if not best:
        raise RuntimeError("no loop found in the SASS")
    return best


def count(name: str, triton_site: str, workdir: str) -> dict:
    """Compile variant ``name`` and count its loop (a row of the report)."""
    from benchmarks.bench_inference import pallas_variant
    kind_kw = pallas_variant(name)
    if kind_kw is None:
        raise SystemExit(f"--variants: {name!r} is not a Pallas filter variant (pallas[_end][_bbN][_wN][_pf][_uN][_rcp|_div])")
    kw = kind_kw[1]
    ttir = os.path.join(workdir, f"{name}.ttir")
    with open(ttir, "w") as f:
        f.write(kernel_ttir(kw))
    warps = int(kw.get("num_warps", 4))
    script = ("import sys, triton\nfrom triton.backends.compiler import GPUTarget\n"
              "k = triton.compile(sys.argv[1], target=GPUTarget('cuda', 90, 32), "
              "options={'num_warps': int(sys.argv[2]), 'num_stages': 1})\n"
              "open(sys.argv[1][:-5] + '.cubin', 'wb').write(k.asm['cubin'])\n")
    env = dict(os.environ, PYTHONPATH=triton_site, TRITON_DEFAULT_FP_FUSION="1")
    subprocess.run([sys.executable, "-c", script, ttir, str(warps)], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    bin_dir = os.path.join(triton_site, "triton", "backends", "nvidia", "bin")
    cubin = ttir[:-5] + ".cubin"
    dump = lambda flag: subprocess.run([os.path.join(bin_dir, "cuobjdump"), flag, cubin], check=True,
                                       capture_output=True, text=True).stdout
    sass = dump("-sass")
    regs = re.search(r"REG:(\d+)", dump("-res-usage"))
    n = loop_instructions(sass)
    lanes_per_thread = int(kw.get("block_plans", 16)) * M / (32 * warps)
    per_step = n / kernel_unroll(kw) / lanes_per_thread
    return dict(variant=name, loop_instructions=n, lanes_per_thread=lanes_per_thread,
                steps_per_iteration=kernel_unroll(kw), instructions_per_lane_step=per_step,
                registers=int(regs.group(1)) if regs else None,
                mufu=sorted(set(re.findall(r"MUFU\.[A-Z0-9]+", sass))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="pallas,pallas_end,pallas_end_u2,pallas_end_rcp,pallas_end_u2_rcp")
    ap.add_argument("--triton-site", required=True, help="folder with the triton package (pip install --target)")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    if not os.path.isdir(os.path.join(args.triton_site, "triton")):
        ap.error(f"--triton-site: no triton package in {args.triton_site}; "
                 "pip install --target DIR triton==3.9.0")
    rows = []
    with tempfile.TemporaryDirectory() as work:
        print(f"{'variant':>24} {'loop':>5} {'lanes/thread':>12} {'steps/iter':>10} {'instr/lane step':>15} "
              f"{'regs':>5}  MUFU")
        for name in [v for v in args.variants.split(",") if v]:
            r = count(name, args.triton_site, work)
            rows.append(r)
            print(f"{r['variant']:>24} {r['loop_instructions']:>5} {r['lanes_per_thread']:>12g} "
                  f"{r['steps_per_iteration']:>10} {r['instructions_per_lane_step']:>15.1f} {r['registers']!s:>5}  "
                  f"{' '.join(r['mufu'])}", flush=True)
    if args.out:
        from hhmm_jax.fileio import atomic_write_json
        atomic_write_json(args.out, dict(schema=1, workload=dict(T=T, K=K, M=M), rows=rows))
    return rows


if __name__ == "__main__":
    main()
