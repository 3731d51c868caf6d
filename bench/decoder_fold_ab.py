"""The decoder's zero-query fold against the full first self-attention, one process, alternating.

    taskset -c 0,1 python bench/decoder_fold_ab.py --compute-dtype bfloat16 \
        --xla-flags=--xla_cpu_experimental_onednn_fusion_type=dot

At inference `DecoderLayer` takes ACT's zero queries as one (1, 1, D) row and computes its first
self-attention as the values' projection (`MultiHeadAttention.of_uniform_values`). "old" patches
that shortcut out: the zero row is spelled out per query and attended as before. Both programs
are compiled in this process and timed in alternating rounds, so load and clock drift fall on
both; prints XLA's FLOP count of each, the largest chunk difference, and the medians.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import types
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="aloha_solo_act_o_tau")
    p.add_argument("--compute-dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--cameras", type=int, default=0, help="480x640 cameras (0: the state-only chunk)")
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument("--calls", type=int, default=40, help="timed calls per program and round")
    p.add_argument("--xla-flags", default="")
    args = p.parse_args()
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {args.xla_flags}".strip()

    import jax.numpy as jnp
    import numpy as np
    from latency import build_actjax_config

    from actjax.model import transformer
    from actjax.policy import Policy, select_obs

    case = types.SimpleNamespace(config=args.config, cameras=args.cameras, height=480, width=640,
                                 compute_dtype=args.compute_dtype)
    config = build_actjax_config(case)
    policy = Policy.random_init(config, warmup_batch=None)
    obs = select_obs(config.model, config.model.fake_obs(1, seed=1))

    def full_self_attention(self, x, query_pos, keys):  # before the fold: every query's row
        if x.shape[:2] == (1, 1):
            x = jnp.broadcast_to(x, (query_pos.shape[0], query_pos.shape[1], x.shape[-1]))
        qk = x + query_pos
        return self.self_attn(qk, qk, x, None, keys)

    import jax

    programs = {}
    for name, impl in (("fold", transformer.DecoderLayer._self_attention), ("old", full_self_attention)):
        with mock.patch.object(transformer.DecoderLayer, "_self_attention", impl):
            # a new function each time: jax.jit(policy.chunk_fn) would reuse the first trace
            compiled = jax.jit(lambda p, o: policy.chunk_fn(p, o)).lower(policy.params, obs).compile()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        programs[name] = compiled
        print(f"{name}: {cost.get('flops', 0.0) / 1e9:.3f} GFLOP (XLA's count)", flush=True)
    chunks = [np.asarray(f(policy.params, obs)) for f in programs.values()]
    print(f"max |fold - old| {np.abs(chunks[0] - chunks[1]).max():.2e} of {np.abs(chunks[1]).max():.2f}")
    times = {name: [] for name in programs}
    for r in range(args.rounds):
        order = list(programs.items()) if r % 2 == 0 else list(programs.items())[::-1]
        for name, f in order:
            for _ in range(3):
                np.asarray(f(policy.params, obs))
            for _ in range(args.calls):
                t0 = time.perf_counter()
                np.asarray(f(policy.params, obs))
                times[name].append(time.perf_counter() - t0)
    for name, t in times.items():
        ms = 1e3 * np.asarray(t)
        print(f"{name:5s} median {np.median(ms):.2f} ms  p10 {np.percentile(ms, 10):.2f}  min {ms.min():.2f}  "
              f"({len(ms)} calls)")
    print(f"fold / old (medians): {np.median(times['fold']) / np.median(times['old']):.2f}")


if __name__ == "__main__":
    main()
