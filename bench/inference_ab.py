"""Batch-1 chunk programs side by side in one process, alternating: the inference shortcuts.

    taskset -c 0,1 python bench/inference_ab.py --compute-dtype bfloat16 \
        --xla-flags=--xla_cpu_experimental_onednn_fusion_type=dot

  old          the decoder's first self-attention spelled out per query (before the fold)
  fold         `DecoderLayer` takes ACT's zero queries as one (1, 1, D) row and computes that
               self-attention as the values' projection (`MultiHeadAttention.of_uniform_values`);
               weights passed as arguments; the span shortcut off
  span         the code as it is: with a short memory (a state-only chunk) the first layer's
               cross-attention and linear1 also run in the span of 1 + H·Lk rows
               (`DecoderLayer._cross_in_span`)
  frozen_fold  fold with the weights compiled in as constants (`Policy(freeze=True)`, hw.deploy's
               and actjax.serve's default): XLA evaluates what depends on the weights alone at
               compile time
  frozen       the code as it is, weights compiled in
The programs are compiled here and timed in alternating rounds, so load and clock drift fall on
all; prints XLA's FLOP count of each, the largest chunk difference from "old", and the medians.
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
    from train_variants import compiled_flops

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

    params = policy.params
    programs = {}
    layer = transformer.DecoderLayer
    no_span = lambda *a: False  # noqa: E731
    for name, impl, spans, frozen in (("old", full_self_attention, no_span, False),
                                      ("fold", layer._self_attention, no_span, False),
                                      ("span", layer._self_attention, layer._spans, False),
                                      ("frozen_fold", layer._self_attention, no_span, True),
                                      ("frozen", layer._self_attention, layer._spans, True)):
        with mock.patch.object(layer, "_self_attention", impl), mock.patch.object(layer, "_spans", spans):
            # a new function each time: jax.jit(policy.chunk_fn) would reuse the first trace
            if frozen:
                compiled = jax.jit(lambda o: policy.chunk_fn(params, o)).lower(obs).compile()
            else:
                compiled = jax.jit(lambda p, o: policy.chunk_fn(p, o)).lower(params, obs).compile()
        programs[name] = (lambda o, c=compiled: c(o)) if frozen else (lambda o, c=compiled: c(params, o))
        print(f"{name}: {(compiled_flops(compiled) or 0.0) / 1e9:.3f} GFLOP (XLA's count)", flush=True)
    chunks = {name: np.asarray(f(obs)) for name, f in programs.items()}
    for name in list(programs)[1:]:
        print(f"max |{name} - old| {np.abs(chunks[name] - chunks['old']).max():.2e} of {np.abs(chunks['old']).max():.2f}")
    times = {name: [] for name in programs}
    for r in range(args.rounds):
        order = list(programs.items()) if r % 2 == 0 else list(programs.items())[::-1]  # no fixed slot
        for name, f in order:
            for _ in range(3):
                np.asarray(f(obs))
            for _ in range(args.calls):
                t0 = time.perf_counter()
                np.asarray(f(obs))
                times[name].append(time.perf_counter() - t0)
    for name, t in times.items():
        ms = 1e3 * np.asarray(t)
        print(f"{name:11s} median {np.median(ms):.2f} ms  p10 {np.percentile(ms, 10):.2f}  min {ms.min():.2f}  "
              f"({len(ms)} calls)")
    for name in list(programs)[1:]:
        print(f"{name} / old (medians): {np.median(times[name]) / np.median(times['old']):.2f}")


if __name__ == "__main__":
    main()
