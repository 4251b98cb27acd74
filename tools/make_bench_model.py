#!/usr/bin/env python3
"""Make a random-weight CLIP with the ViT-B/32 architecture, for benchmarks (never committed, ~600 MB).

`CLIPConfig()`'s defaults are openai/clip-vit-base-patch32's architecture: vision ViT-B/32 (224 px, patch 32,
width 768, 12 layers, 12 heads), text transformer (width 512, 12 layers, 8 heads, context 77, vocabulary
49408), projection 512. The weights are random (seeded), so throughput and latency are those of the real
model while the embeddings mean nothing. The tokenizer and image processor are the real ones (see
make_tiny_clip.py), and the export goes through export_clip.export like any checkpoint, check included.

    python tools/make_bench_model.py [--out bench-models/vit-b32] [--quantize]

The default output directory is git-ignored. About a minute on two cores, --quantize included.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
sys.path.insert(0, str(TOOLS))

import export_clip  # noqa: E402
import make_tiny_clip  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(REPO / "bench-models" / "vit-b32"), help="output directory")
    parser.add_argument("--quantize", action="store_true", help="also write the int8 *_quantized.onnx variants")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--exporter", choices=["dynamo", "legacy"], default="dynamo")
    args = parser.parse_args(argv)

    from transformers import CLIPConfig

    start = time.time()
    config = CLIPConfig()  # ViT-B/32
    with tempfile.TemporaryDirectory() as tmp:
        print(f"make_bench_model: random ViT-B/32 (seed {args.seed}) -> {tmp}")
        make_tiny_clip.make_checkpoint(config, Path(tmp), seed=args.seed)
        model, tokenizer, image_processor = export_clip.load(tmp)
        export_clip.export(model, tokenizer, image_processor, args.out, quantize_weights=args.quantize,
                           exporter=args.exporter)
    for path in sorted(Path(args.out).rglob("*")):
        if path.is_file():
            print(f"make_bench_model: {path.relative_to(args.out)} {path.stat().st_size / 1e6:.1f} MB")
    print(f"make_bench_model: done in {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
