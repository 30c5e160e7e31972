"""Several processes (as several hosts would be): two JAX processes on this machine, joined by
``jax.distributed``, each passing only its own plans; their rows of the sharded results equal one
process's results on the whole batch."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hhmm_jax.batch import build_batch
from hhmm_jax.fast import filter_fast
from hhmm_jax.fast_viterbi import viterbi_fast
from hhmm_jax.spec import paper_spec
from tests.helpers import random_params, random_plan

ROOT = Path(__file__).resolve().parents[2]
N_PROCESSES = 2


def case(n=8):
    """The batch both processes slice (the same seed in every process)."""
    rng = np.random.default_rng(21)
    spec = paper_spec()
    params = random_params(rng, spec, concentration=0.7)
    plans = [random_plan(rng, spec, max_objects=3, max_actions=6, max_len=4) for _ in range(n)]
    return params, build_batch(plans, spec, shape=(n, 32, 8, 8))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(300)
def test_two_processes_each_with_its_own_plans(tmp_path):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    outs = [tmp_path / f"rows_{i}.npz" for i in range(N_PROCESSES)]
    procs = [subprocess.Popen([sys.executable, "-m", "tests.hhmm_jax.distributed_worker", str(i), str(N_PROCESSES), str(port),
                               str(outs[i])], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True) for i in range(N_PROCESSES)]
    try:
        logs = [p.communicate(timeout=240)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, p in enumerate(procs):
        assert p.returncode == 0, f"process {i} failed:\n{logs[i][-3000:]}"

    params, batch = case()
    ref_f = filter_fast(params, batch, engine="xla")
    ref_v = viterbi_fast(params, batch, engine="xla")
    got = [np.load(o) for o in outs]
    per = batch.symbols.shape[0] // N_PROCESSES
    devices = [set(g["devices"].tolist()) for g in got]      # each process ran on its own two devices
    assert all(len(d) == 2 for d in devices) and len(set.union(*devices)) == 2 * N_PROCESSES
    for i, g in enumerate(got):
        rows = slice(i * per, (i + 1) * per)
        for k, v in ref_f._asdict().items():
            if v is not None:
                np.testing.assert_array_equal(g[f"filter_{k}"], np.asarray(v)[rows], err_msg=k)
        for k, v in ref_v._asdict().items():
            np.testing.assert_array_equal(g[f"viterbi_{k}"], np.asarray(v)[rows], err_msg=k)
