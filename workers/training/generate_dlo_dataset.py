"""CLI: simulate a DLO motion dataset into .npz shards + manifest.json.

python -m workers.training.generate_dlo_dataset --out DIR --n 200000 --seed 0
"""

from __future__ import annotations

import argparse
import time

import torch

from workers.synth.dlo_data import write_shards


def main(argv: list[str] | None = None) -> None:
    """Parse arguments and write the shards."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard-size", type=int, default=10_000)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument(
        "--shards",
        type=int,
        nargs="*",
        default=None,
        help="only these shard indices (for splitting over workers)",
    )
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    t0 = time.time()
    last = [0.0]

    def progress(f: float) -> None:
        if f - last[0] >= 0.02 or f >= 1.0:
            last[0] = f
            print(f"dataset.progress fraction={f:.3f} seconds={time.time() - t0:.0f}", flush=True)

    m = write_shards(
        a.out,
        a.n,
        seed=a.seed,
        shard_size=a.shard_size,
        batch=a.batch,
        shard_indices=a.shards,
        progress=progress,
    )
    print(
        f"dataset.finished n={m['n']} shards={len(m['shards'])} seconds={time.time() - t0:.0f}",
        flush=True,
    )


if __name__ == "__main__":
    main()
