"""Runtime of every FinderNet stage (seed 7.4) for the cpu and paper configurations, batch 1 and batched.

    python benchmarks/model.py [--threads 2] [--repeat 5] [--batch 16] [--models cpu paper] [--reduced-precision]
                               [--out model.json]

Milliseconds per call and per item, median of --repeat runs after one warm-up, random latents/DEMs
(timing does not depend on the weights). Machine noise is large on shared cores, so every figure is
also given as a ratio to a baseline measured in the same run: one 512 x 512 fp32 matmul.
The seed's GPU figures for reference: encoder 1 ms, decoder 0.7 ms, complete LDC 223 ms.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path

import torch

from findernet.models import FinderNet, ModelConfig
from findernet.models.dyt import VARIANTS, YawTransformer


def timed(fn, repeat: int) -> float:
    """Median wall time of fn() in ms after one warm-up call."""
    with torch.no_grad():
        fn()
        runs = []
        for _ in range(repeat):
            start = time.perf_counter()
            fn()
            runs.append((time.perf_counter() - start) * 1000)
    return statistics.median(runs)


def baseline_ms(repeat: int) -> float:
    a, b = torch.rand(512, 512), torch.rand(512, 512)
    return timed(lambda: a @ b, max(repeat, 20))


def stage_functions(model: FinderNet, batch: int, reduced: bool = False) -> dict:
    """{stage: callable} on random inputs of one batch size; ``reduced`` adds the distance CNN in 16-bit floats
    (the literal graph, and the banded inference path in bfloat16)."""
    config = model.config
    size, latent = config.dem.size, config.latent_size
    dems = torch.rand(batch, 1, size, size) * 3
    la, lb = torch.rand(batch, 4, latent, latent), torch.rand(batch, 4, latent, latent)
    fa = model.features(la)
    fb = model.features(lb)
    volume = model.difference(fa, fb)
    stages = {"encoder": lambda: model.encode(dems), "decoder": lambda: model.decode(la)}
    for variant in VARIANTS:
        dyt = YawTransformer(latent, variant, config.yaw_bins, config.polar_radii, config.dyt_window)
        stages[f"dyt_{variant}"] = lambda dyt=dyt: dyt(la, lb)  # B pairs
        stages[f"dyt_{variant}_query"] = lambda dyt=dyt: dyt(la[:1], lb)  # one query against B: the detector's use
    stages |= {
        "features": lambda: model.features(la),
        "difference_volume": lambda: model.difference(fa, fb),
        "distance_cnn": lambda: model.distance_cnn(volume),
        "volume_and_cnn": lambda: model.distance_cnn(model.difference(fa, fb)),  # the literal Table 5 graph
        "banded_volume_cnn": lambda: model.distance_cnn.from_features(fa, fb),  # the same numbers, inference path
        "global_descriptor": lambda: model.global_descriptor(la),
        "full_pair": lambda: model.distance(la, lb),  # DYT + features of both + banded volume + CNN
    }
    if reduced:  # the literal graph in bfloat16 / float16: slower on CPUs without native 16-bit dot products
        for dtype in (torch.bfloat16, torch.float16):
            cnn, low = copy.deepcopy(model.distance_cnn).to(dtype), volume.to(dtype)
            stages[f"distance_cnn_{str(dtype).removeprefix('torch.')}"] = lambda cnn=cnn, low=low: cnn(low)
        # what FinderNet.set_precision("bfloat16") runs
        stages["banded_volume_cnn_bfloat16"] = lambda: model.distance_cnn.from_features(fa, fb, torch.bfloat16)
    return stages


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16, help="batched size for cpu (paper uses batch // 8)")
    parser.add_argument(
        "--reduced-precision",
        action="store_true",
        help="also time the distance CNN in bfloat16 and float16: without avx512_bf16 / "
        "avx512_fp16 (lscpu) 20-40x slower than float32, minutes for paper",
    )
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    results = {
        "threads": args.threads,
        "repeat": args.repeat,
        "baseline": "512x512 fp32 matmul",
        "baseline_ms": baseline_ms(args.repeat),
        "configs": {},
    }
    print(f"threads {args.threads}, baseline 512x512 matmul {results['baseline_ms']:.3f} ms")
    for name in args.models:
        model = FinderNet(ModelConfig.named(name)).eval()
        batched = args.batch if name == "cpu" else max(2, args.batch // 8)
        results["configs"][name] = {}
        for batch in (1, batched):
            stages = stage_functions(model, batch, args.reduced_precision)
            row = {}
            for stage, fn in stages.items():
                ms = timed(fn, args.repeat)
                row[stage] = {"ms_per_call": ms, "ms_per_item": ms / batch, "x_baseline": ms / results["baseline_ms"]}
            results["configs"][name][f"batch_{batch}"] = row
            print(f"\n{name} config, batch {batch}:  ms/call  ms/item  x baseline")
            for stage, r in row.items():
                print(f"  {stage:22s} {r['ms_per_call']:9.2f} {r['ms_per_item']:8.2f} {r['x_baseline']:9.1f}")
    if "cpu" in results["configs"] and "paper" in results["configs"]:
        cpu, paper = results["configs"]["cpu"]["batch_1"], results["configs"]["paper"]["batch_1"]
        print(
            "\npaper / cpu time at batch 1: "
            + ", ".join(f"{s} {paper[s]['ms_per_call'] / cpu[s]['ms_per_call']:.1f}x" for s in ("encoder", "full_pair"))
        )
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
