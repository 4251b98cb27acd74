#!/usr/bin/env python3
"""The CPU paths of one model, side by side: speed and what each does to the model's answers.

Issue 15 asks which of this CPU's faster paths (int8, fp16, OpenVINO, whose CPU plugin runs bf16
on AMX) are worth serving, and at what cost in accuracy. Each path is a plain onnxruntime session
in its own process (the OpenVINO wheel cannot share a virtualenv with the CPU one), run in
interleaved rounds (A B C A B C ...) so that the noise of a shared machine falls on all of them;
a path's speed is reported as its median over rounds of its ratio to the fp32 CPU session of the
same round. Accuracy is measured on the shipped reference pictures (`assets/prompt_references`,
K = 10 pictures for each of the 5 Table 1 goals): each path's image and text embeddings, their
cosine to the fp32 CPU path's, and the zero-shot accuracy of picking each picture's goal among
the five.

    tools/.venv/bin/python tools/bench_cpu_paths.py models/snake-clip \\
        --openvino-python OV_VENV/bin/python --rounds 3 --seconds 4

Needs onnxruntime, numpy, tokenizers and pillow in both interpreters; the OpenVINO one needs the
`onnxruntime-openvino` wheel. Prints a markdown table and writes JSON with --json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

GOALS = ["a vertical line", "a green L", "a red W", "a blue circle", "a rainbow"]
REPO = Path(__file__).resolve().parent.parent
REFERENCES = REPO / "assets" / "prompt_references"

# The worker: one session per tower of one path, timed at one batch size, plus the embeddings.
WORKER = r'''
import json, sys, time
from pathlib import Path
import numpy as np
import onnxruntime as ort
from PIL import Image
from tokenizers import Tokenizer

spec = json.loads(sys.argv[1])
model = Path(spec["model"])
options = ort.SessionOptions()
options.intra_op_num_threads = spec["threads"]
options.inter_op_num_threads = 1
options.add_session_config_entry("session.intra_op.allow_spinning", "0")
providers = [(spec["provider"], spec["provider_options"])] if spec["provider_options"] else [spec["provider"]]
vision = ort.InferenceSession(str(model / "onnx" / spec["vision"]), options, providers=providers)
text = ort.InferenceSession(str(model / "onnx" / spec["text"]), options, providers=providers)
config = json.loads((model / "preprocessor_config.json").read_text())
size = config["crop_size"]["height"]
mean = np.array(config["image_mean"], np.float32)[:, None, None]
std = np.array(config["image_std"], np.float32)[:, None, None]

def pixels(path):
    img = Image.open(path).convert("RGB")
    if img.size != (size, size):
        raise SystemExit(f"{path}: {img.size}, expected {size}x{size} (this bench does no resizing)")
    x = np.asarray(img, np.float32).transpose(2, 0, 1) * config["rescale_factor"]
    return (x - mean) / std

refs = spec["references"]
images = np.stack([pixels(p) for p in refs]).astype(np.float32)
tokenizer = Tokenizer.from_file(str(model / "tokenizer.json"))
rows = [tokenizer.encode(g).ids for g in spec["goals"]]
rows = [r if r and r[0] == 49406 else [49406] + r for r in rows]
rows = [r if r[-1] == 49407 else r + [49407] for r in rows]
width = max(len(r) for r in rows)
ids = np.array([r + [0] * (width - len(r)) for r in rows], np.int64)
mask = np.array([[1] * len(r) + [0] * (width - len(r)) for r in rows], np.int64)
vin = vision.get_inputs()[0].name
tin = {i.name for i in text.get_inputs()}
feed = {"input_ids": ids, "attention_mask": mask}
image_embeddings = vision.run(None, {vin: images})[0]
text_embeddings = text.run(None, {k: v for k, v in feed.items() if k in tin})[0]

batch = np.resize(images, (spec["batch"],) + images.shape[1:]).astype(np.float32)
vision.run(None, {vin: batch})
times, started = [], time.perf_counter()
while time.perf_counter() - started < spec["seconds"] or len(times) < 3:
    t = time.perf_counter()
    vision.run(None, {vin: batch})
    times.append(time.perf_counter() - t)
elapsed = time.perf_counter() - started
times.sort()
print(json.dumps({
    "images_per_second": len(times) * spec["batch"] / elapsed,
    "p50_ms": times[len(times) // 2] * 1e3,
    "providers": vision.get_providers(),
    "image_embeddings": image_embeddings.tolist(),
    "text_embeddings": text_embeddings.tolist(),
}))
'''


def unit(rows):
    """Rows scaled to unit length."""
    import numpy as np

    a = np.asarray(rows, dtype=np.float64)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def paths(model: Path, openvino_python: str | None, threads: int):
    """The paths to compare: (name, interpreter, provider, options, vision file, text file)."""
    onnx = model / "onnx"
    out = [("CPU fp32", sys.executable, "CPUExecutionProvider", {}, "vision_model.onnx", "text_model.onnx")]
    if (onnx / "vision_model_quantized.onnx").exists():
        out.append(("CPU int8 (dynamic quantisation)", sys.executable, "CPUExecutionProvider", {},
                    "vision_model_quantized.onnx", "text_model_quantized.onnx"))
    if (onnx / "vision_model_fp16.onnx").exists():
        out.append(("CPU fp16 graphs", sys.executable, "CPUExecutionProvider", {},
                    "vision_model_fp16.onnx", "text_model_fp16.onnx"))
    if openvino_python:
        for hint in ["f32", "bf16"]:
            out.append((f"OpenVINO CPU, {hint} inference", openvino_python, "OpenVINOExecutionProvider",
                        {"device_type": "CPU", "num_of_threads": str(threads), "load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": hint}})},
                        "vision_model.onnx", "text_model.onnx"))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path, help="model directory (e.g. models/snake-clip)")
    parser.add_argument("--openvino-python", help="a Python whose onnxruntime is the onnxruntime-openvino wheel")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=4.0, help="timed seconds per path per round")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write every figure here")
    args = parser.parse_args(argv)

    import numpy as np

    references = sorted(str(p) for g in GOALS for p in (REFERENCES / g.replace(" ", "_")).glob("*.png"))
    labels = np.array([GOALS.index(Path(p).parent.name.replace("_", " ")) for p in references])
    todo = paths(args.model, args.openvino_python, args.threads)
    runs: dict[str, list[dict]] = {name: [] for name, *_ in todo}
    for r in range(args.rounds):
        for name, python, provider, options, vision, text in todo:
            spec = {"model": str(args.model), "provider": provider, "provider_options": options,
                    "vision": vision, "text": text, "threads": args.threads, "batch": args.batch,
                    "seconds": args.seconds, "references": references, "goals": GOALS}
            done = subprocess.run([python, "-c", WORKER, json.dumps(spec)], capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"{name}: the worker failed:\n{done.stderr.strip()}")
            runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(f"round {r + 1}/{args.rounds}: {name}: {runs[name][-1]['images_per_second']:.1f} images/s",
                  file=sys.stderr)

    base = todo[0][0]
    base_images = unit(runs[base][0]["image_embeddings"])
    base_texts = unit(runs[base][0]["text_embeddings"])
    report = []
    for name, *_ in todo:
        first = runs[name][0]
        images, texts = unit(first["image_embeddings"]), unit(first["text_embeddings"])
        ratios = [run["images_per_second"] / runs[base][k]["images_per_second"] for k, run in enumerate(runs[name])]
        accuracy = float(np.mean(np.argmax(images @ texts.T, axis=1) == labels))
        report.append({
            "path": name,
            "providers": first["providers"],
            "images_per_second_median": statistics.median(r["images_per_second"] for r in runs[name]),
            "p50_ms_median": statistics.median(r["p50_ms"] for r in runs[name]),
            "ratio_to_fp32_median": statistics.median(ratios),
            "ratios": ratios,
            "image_cosine_to_fp32_min": float(np.min(np.sum(images * base_images, axis=1))),
            "text_cosine_to_fp32_min": float(np.min(np.sum(texts * base_texts, axis=1))),
            "zero_shot_accuracy": accuracy,
        })
    print(f"| path ({args.model.name}, batch {args.batch}, {args.threads} threads, {args.rounds} interleaved rounds) "
          "| images/s (median) | vs fp32, same round (median) | min cosine to fp32, images / texts "
          f"| zero-shot accuracy ({len(references)} references, 5 goals) |")
    print("|---|---:|---:|---:|---:|")
    for row in report:
        print(f"| {row['path']} | {row['images_per_second_median']:.0f} | {row['ratio_to_fp32_median']:.2f}x "
              f"| {row['image_cosine_to_fp32_min']:.4f} / {row['text_cosine_to_fp32_min']:.4f} "
              f"| {100 * row['zero_shot_accuracy']:.0f}% |")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
