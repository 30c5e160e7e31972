"""One process of tests/hhmm_jax/test_distributed.py: ``python -m tests.hhmm_jax.distributed_worker ID N PORT OUT``.

Joins an ``N``-process JAX cluster on the CPU (2 devices a process, gloo collectives), passes its own
slice of the shared test batch to :func:`hhmm_jax.sharding.shard_batch` ``(..., local=True)``, runs the
sharded filter and Viterbi over all ``2 N`` devices and saves its rows of the results to ``OUT``.
"""

import os
import sys


def main(pid: int, n: int, port: int, out: str) -> None:
    os.environ["JAX_PLATFORMS"] = "cpu"
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n, process_id=pid,
                               initialization_timeout=60)
    import numpy as np

    from hhmm_jax.batch import take_plans
    from hhmm_jax.sharding import batch_mesh, filter_sharded, process_rows, shard_batch, viterbi_sharded
    from tests.hhmm_jax.test_distributed import case

    assert jax.process_count() == n and jax.device_count() == 2 * n, (jax.process_count(), jax.device_count())
    params, batch = case()
    per = batch.symbols.shape[0] // n
    mesh = batch_mesh()
    local = shard_batch(take_plans(batch, np.arange(pid * per, (pid + 1) * per)), mesh, local=True)
    filt = filter_sharded(params, local, mesh, engine="xla")
    vit = viterbi_sharded(params, local, mesh, engine="xla")
    rows = {f"filter_{k}": process_rows(v) for k, v in filt._asdict().items() if v is not None}
    rows.update({f"viterbi_{k}": process_rows(v) for k, v in vit._asdict().items()})
    rows["devices"] = np.array(sorted({s.device.id for s in filt.p_up.addressable_shards}))
    np.savez(out, **rows)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
