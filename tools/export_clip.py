#!/usr/bin/env python3
"""Export a Hugging Face CLIP checkpoint into the reward server's model directory.

The layout written here is what the server's `--model DIR` accepts (see the design notes, "Model directory"):

    OUT/onnx/vision_model.onnx     pixel_values f32 [N,3,S,S]                        -> image_embeds f32 [N,D]
    OUT/onnx/text_model.onnx       input_ids i64 [N,L], attention_mask i64 [N,L]     -> text_embeds f32 [N,D]
    OUT/onnx/*_quantized.onnx      (with --quantize) the same graphs, int8 dynamic quantisation of the weights
    OUT/onnx/*_fp16.onnx           (with --fp16) the same graphs in float16, inputs and outputs still f32/i64
    OUT/tokenizer.json             Hugging Face `tokenizers` serialisation of the CLIP BPE tokenizer
    OUT/preprocessor_config.json   CLIPImageProcessor settings (size, crop, mean, std, resample)
    OUT/config.json                the CLIPConfig (projection_dim, text max_position_embeddings, ...)

Both embeddings are the projected ones (CLIPModel.get_image_features / get_text_features, i.e. the
`image_embeds` / `text_embeds` of CLIP{Vision,Text}ModelWithProjection), NOT L2-normalised: the server
normalises. N is dynamic in both graphs and L is dynamic in the text graph (2..max_position_embeddings), so the
server can pad a batch to its longest row instead of always to 77. The text graph pools at the first
end-of-text token exactly as Hugging Face does (argmax(input_ids) for legacy configs with eos_token_id == 2,
the first `eos_token_id` otherwise); every row must therefore contain 49407, and anything after it (49407 or 0
padding, attention_mask 0) does not change the row's embedding. The export check below proves that.

Every export is checked before this script reports success: onnxruntime against torch on a batch of 3 images
and 3 token rows of different lengths (max abs diff < 1e-4), batch-vs-single consistency, and padding
invariance (< 1e-5). The int8 twins must keep a cosine of 0.5 to the float graphs, the fp16 twins 0.999 on every
row (`check_fp16`). A failed check raises, and the CLI exits non-zero.

Usage:
    python tools/export_clip.py SRC OUT [--quantize] [--fp16] [--exporter dynamo|legacy] [--opset 18]
    python tools/export_clip.py --fp16-only MODEL_DIR    # add the fp16 twins to an existing model directory

`--fp16-only` needs no torch and no transformers (only onnx, onnxconverter-common, onnxruntime and numpy): it
converts MODEL_DIR's fp32 graphs and checks the twins against them. torch and transformers are imported only
by the functions that need them.

SRC is a local directory written by `save_pretrained` or a hub id (only useful where the hub is reachable).
Importable: `load(src)` returns (model, tokenizer, image_processor) and `export(...)` writes the directory.
"""

from __future__ import annotations

import argparse
import json
import os
import logging
import sys
import warnings
from pathlib import Path

import numpy as np

# The ids the server relies on. They are CLIP's (OpenAI's vocabulary has 49408 entries, the last two special).
START_OF_TEXT = 49406
END_OF_TEXT = 49407

VISION_FILE = "vision_model.onnx"
TEXT_FILE = "text_model.onnx"
VISION_QUANTIZED_FILE = "vision_model_quantized.onnx"
TEXT_QUANTIZED_FILE = "text_model_quantized.onnx"
VISION_FP16_FILE = "vision_model_fp16.onnx"
TEXT_FP16_FILE = "text_model_fp16.onnx"

# Tolerances of the export check.
TORCH_ATOL = 1e-4  # onnxruntime vs torch, and a row of a batch vs the same input alone
PADDING_ATOL = 1e-5  # a text row padded after its end token vs the same row unpadded
FP16_MIN_COSINE = 0.999  # every fp16 row against the fp32 graph's row (image and text)

# Operators left in float32 by the fp16 conversion, on top of onnxconverter-common's own block list (which
# covers operators without float16 kernels). None needed so far: CLIP's LayerNorm, Softmax and the attention mask
# (-3.4e38, which becomes -1e4) convert with a cosine above 0.99999 on tiny-clip and snake-clip; the pooling is an
# ArgMax over int64 ids and is untouched.
FP16_KEEP_FLOAT32_OPS: list[str] = []


class ExportCheckError(RuntimeError):
    """The exported graphs do not reproduce the torch model."""


# --------------------------------------------------------------------------------------------------------------
# Loading


def image_processor_class():
    """CLIPImageProcessor, preferring the PIL implementation where transformers has one (no torchvision needed).

    Both write the same preprocessor_config.json ("image_processor_type": "CLIPImageProcessor").
    """
    import transformers

    cls = getattr(transformers, "CLIPImageProcessorPil", None)
    return cls if cls is not None else transformers.CLIPImageProcessor


def openai_image_processor(image_size: int = 224):
    """A CLIPImageProcessor with OpenAI's preprocessing: bicubic shortest edge, centre crop, OpenAI mean/std."""
    return image_processor_class()(
        do_resize=True,
        size={"shortest_edge": image_size},
        resample=3,  # PIL.Image.BICUBIC
        do_center_crop=True,
        crop_size={"height": image_size, "width": image_size},
        do_rescale=True,
        rescale_factor=1 / 255,
        do_normalize=True,
        image_mean=[0.48145466, 0.4578275, 0.40821073],
        image_std=[0.26862954, 0.26130258, 0.27577711],
        do_convert_rgb=True,
    )


def load(src: str):
    """Load (model, tokenizer, image_processor) from a save_pretrained directory or a hub id.

    The model is loaded in float32 with eager attention (plain MatMul/Softmax in the graph). A missing
    preprocessor_config.json falls back to OpenAI's preprocessing at the model's image size; a missing tokenizer
    is an error (there is no way to make one up).
    """
    from transformers import CLIPModel, CLIPTokenizerFast

    import torch

    model = CLIPModel.from_pretrained(src, dtype=torch.float32, attn_implementation="eager")
    try:
        tokenizer = CLIPTokenizerFast.from_pretrained(src)
    except Exception as err:  # noqa: BLE001 - re-raised with the reason
        raise SystemExit(f"export_clip: cannot load a CLIP tokenizer from {src!r}: {err}") from err
    try:
        image_processor = image_processor_class().from_pretrained(src)
    except (OSError, ValueError):
        size = model.config.vision_config.image_size
        print(f"export_clip: no preprocessor_config.json in {src!r}; using OpenAI's preprocessing at {size}px")
        image_processor = openai_image_processor(size)
    return model, tokenizer, image_processor


# --------------------------------------------------------------------------------------------------------------
# The two towers as plain modules: one tensor in (two for text), one tensor out.


def _pooled(output):
    # transformers >= 5 returns a BaseModelOutputWithPooling whose pooler_output is projected; 4.x a tensor.
    import torch

    return output if torch.is_tensor(output) else output.pooler_output


def _towers(model):
    import torch

    class VisionTower(torch.nn.Module):
        def __init__(self, clip):
            super().__init__()
            self.clip = clip

        def forward(self, pixel_values):
            return _pooled(self.clip.get_image_features(pixel_values=pixel_values))

    class TextTower(torch.nn.Module):
        def __init__(self, clip):
            super().__init__()
            self.clip = clip

        def forward(self, input_ids, attention_mask):
            return _pooled(self.clip.get_text_features(input_ids=input_ids, attention_mask=attention_mask))

    return VisionTower(model).eval(), TextTower(model).eval()


# --------------------------------------------------------------------------------------------------------------
# Export


def _export_graph(module, args, path: Path, input_names, output_name, dynamic, exporter: str, opset: int):
    """torch.onnx.export with named dynamic axes; `dynamic` maps input name -> {axis: (name, max or None)}."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" notes
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # exporter chatter (deprecations, tracer notes); the check is the judge
        if exporter == "dynamo":
            from torch.export import Dim

            dims = {}
            shapes = {}
            for name in input_names:
                axes = {}
                for axis, (dim_name, dim_max) in dynamic[name].items():
                    if dim_name not in dims:
                        dims[dim_name] = Dim(dim_name, max=dim_max) if dim_max else Dim(dim_name)
                    axes[axis] = dims[dim_name]
                shapes[name] = axes
            program = torch.onnx.export(
                module,
                args,
                input_names=list(input_names),
                output_names=[output_name],
                dynamic_shapes=shapes,
                opset_version=opset,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
            program.save(str(path), external_data=False)
        elif exporter == "legacy":
            axes = {name: {axis: dim_name for axis, (dim_name, _) in dynamic[name].items()} for name in input_names}
            axes[output_name] = {0: "batch"}
            torch.onnx.export(
                module,
                args,
                str(path),
                input_names=list(input_names),
                output_names=[output_name],
                dynamic_axes=axes,
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
        else:
            raise ValueError(f"unknown exporter {exporter!r} (dynamo or legacy)")
    _strip_metadata(path)
    _require_self_contained(path)


def _strip_metadata(path: Path):
    """Drop the exporter's debugging metadata: stack traces with this machine's absolute paths, FX node dumps,
    module hierarchies. The graph, its names and its shapes are untouched; the file gets smaller and no longer
    depends on where it was made."""
    import onnx

    model = onnx.load(str(path))

    def strip_graph(graph):
        del graph.metadata_props[:]
        graph.doc_string = ""
        for values in (graph.input, graph.output, graph.value_info, graph.initializer):
            for value in values:
                del value.metadata_props[:]
                value.doc_string = ""
        for node in graph.node:
            del node.metadata_props[:]
            node.doc_string = ""
            for attribute in node.attribute:
                if attribute.HasField("g"):
                    strip_graph(attribute.g)
                for sub in attribute.graphs:
                    strip_graph(sub)

    strip_graph(model.graph)
    del model.metadata_props[:]
    model.doc_string = ""
    onnx.save(model, str(path))


def _require_no_local_paths(path: Path):
    """No file in the model directory may name a path on the machine that made it."""
    data = path.read_bytes()
    for marker in {str(Path(__file__).resolve().parent), sys.prefix, str(Path.home())} - {"", "/"}:
        if marker.encode() in data:
            raise ExportCheckError(f"{path.name} contains the local path {marker!r}")


def _require_self_contained(path: Path):
    """The server loads one file per graph: no external-data side files."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False)
    external = [t.name for t in graph.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL]
    if external:
        raise ExportCheckError(f"{path.name} stores {len(external)} tensors outside the file, e.g. {external[0]}")
    onnx.checker.check_model(graph)


def quantize(src: Path, dst: Path):
    """Dynamic int8 quantisation of the weights (QInt8), onnxruntime's recipe for CPU transformers."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8, use_external_data_format=False)
    _require_self_contained(dst)


def to_fp16(src: Path, dst: Path) -> int:
    """Write the float16 twin of the fp32 graph `src` to `dst`; returns how many constants were clamped.

    onnxconverter-common's `convert_float_to_float16` with `keep_io_types=True`: weights and arithmetic become
    float16 and Cast nodes at the edges keep the inputs and outputs float32 (int64 stays int64), so the server
    feeds and reads the twin exactly as it does the fp32 graph. Constants beyond float16's range are clamped
    (the attention mask's -3.4e38 becomes -1e4, magnitudes below 1e-7 become 1e-7); the count is returned.
    """
    import onnx
    from onnxconverter_common import float16

    model = onnx.load(str(src))
    block = list(float16.DEFAULT_OP_BLOCK_LIST) + FP16_KEEP_FLOAT32_OPS
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        converted = float16.convert_float_to_float16(model, keep_io_types=True, op_block_list=block)
    clamped = sum(1 for w in caught if "will be truncated" in str(w.message))
    onnx.save(converted, str(dst))
    _require_self_contained(dst)
    return clamped


def add_fp16(out_dir, seed: int = 0) -> dict:
    """Write `onnx/*_fp16.onnx` next to the fp32 graphs of the model directory `out_dir` and check them.

    Needs only onnx, onnxconverter-common, onnxruntime and numpy (no torch): this is `--fp16-only`, and what
    `export(..., fp16=True)` runs after its own checks. Raises ExportCheckError when a twin is off.
    """
    out_dir = Path(out_dir)
    onnx_dir = out_dir / "onnx"
    for float_file, fp16_file in ((VISION_FILE, VISION_FP16_FILE), (TEXT_FILE, TEXT_FP16_FILE)):
        if not (onnx_dir / float_file).is_file():
            raise ExportCheckError(f"{out_dir}: onnx/{float_file} is missing (not a model directory?)")
        print(f"export_clip: converting onnx/{float_file} to float16")
        clamped = to_fp16(onnx_dir / float_file, onnx_dir / fp16_file)
        size = (onnx_dir / fp16_file).stat().st_size / (onnx_dir / float_file).stat().st_size
        print(f"export_clip: wrote onnx/{fp16_file} ({size:.0%} of the fp32 size; {clamped} constants clamped "
              "to float16's range)")
        _require_no_local_paths(onnx_dir / fp16_file)
    try:
        return check_fp16(out_dir, seed=seed)
    except ExportCheckError:
        for fp16_file in (VISION_FP16_FILE, TEXT_FP16_FILE):  # a twin that fails its check is not left behind
            (onnx_dir / fp16_file).unlink(missing_ok=True)
        raise


def export(model, tokenizer, image_processor, out_dir, quantize_weights: bool = False, exporter: str = "dynamo",
           opset: int = 18, seed: int = 0, fp16: bool = False) -> dict:
    """Write the model directory `out_dir` (see the module docs) and check it. Returns the check's figures.

    `model` is a CLIPModel, `tokenizer` a CLIPTokenizerFast (its tokenizer.json is written), `image_processor` a
    CLIPImageProcessor. `quantize_weights` adds the int8 twins, `fp16` the float16 ones (`add_fp16`). Raises
    ExportCheckError when the graphs do not reproduce torch.
    """
    import torch

    if opset < 17:
        raise ValueError("opset must be >= 17 (LayerNormalization)")
    out_dir = Path(out_dir)
    onnx_dir = out_dir / "onnx"
    onnx_dir.mkdir(parents=True, exist_ok=True)
    model = model.float().eval()
    vision, text = _towers(model)

    size = model.config.vision_config.image_size
    max_len = model.config.text_config.max_position_embeddings
    example_images = torch.zeros(2, 3, size, size)
    example_ids = torch.full((2, 7), 1, dtype=torch.long)
    example_ids[:, 0], example_ids[:, -1] = START_OF_TEXT, END_OF_TEXT
    example_mask = torch.ones_like(example_ids)

    print(f"export_clip: exporting the vision tower ({exporter}, opset {opset})")
    _export_graph(vision, (example_images,), onnx_dir / VISION_FILE, ["pixel_values"], "image_embeds",
                  {"pixel_values": {0: ("batch", None)}}, exporter, opset)
    print(f"export_clip: exporting the text tower ({exporter}, opset {opset})")
    _export_graph(text, (example_ids, example_mask), onnx_dir / TEXT_FILE, ["input_ids", "attention_mask"],
                  "text_embeds",
                  {"input_ids": {0: ("batch", None), 1: ("sequence", max_len)},
                   "attention_mask": {0: ("batch", None), 1: ("sequence", max_len)}},
                  exporter, opset)

    _write_tokenizer(tokenizer, out_dir / "tokenizer.json")
    image_processor.save_pretrained(str(out_dir))
    model.config.save_pretrained(str(out_dir))

    report = check(model, out_dir, seed=seed)
    if quantize_weights:
        print("export_clip: quantising (dynamic, QInt8 weights)")
        quantize(onnx_dir / VISION_FILE, onnx_dir / VISION_QUANTIZED_FILE)
        quantize(onnx_dir / TEXT_FILE, onnx_dir / TEXT_QUANTIZED_FILE)
        report.update(check_quantized(out_dir, seed=seed))
    if fp16:
        report.update(add_fp16(out_dir, seed=seed))
    for name in sorted(os.listdir(onnx_dir)):
        if not name.endswith(".onnx"):
            raise ExportCheckError(f"unexpected side file onnx/{name}: graphs must be self-contained")
    for path in out_dir.rglob("*"):
        if path.is_file():
            _require_no_local_paths(path)
    print("export_clip: wrote " + ", ".join(sorted(str(p.relative_to(out_dir)) for p in out_dir.rglob("*")
                                                    if p.is_file())))
    return report


def _write_tokenizer(tokenizer, path: Path):
    backend = getattr(tokenizer, "backend_tokenizer", None)
    if backend is None:
        raise ValueError("need a fast (tokenizers-backed) CLIP tokenizer to write tokenizer.json")
    # Compact JSON: half the size of the pretty form (1.7 MB instead of 3.6 MB for CLIP's 49408-entry vocabulary).
    backend.save(str(path), pretty=False)


# --------------------------------------------------------------------------------------------------------------
# Check


def _session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _random_rows(rng: np.random.Generator, lengths, vocab_size: int):
    """Token rows [start, random words..., end] of the given total lengths (ids of words < START_OF_TEXT)."""
    high = min(vocab_size, START_OF_TEXT)
    rows = []
    for length in lengths:
        row = rng.integers(0, high, size=length).astype(np.int64)
        row[0], row[-1] = START_OF_TEXT, END_OF_TEXT
        rows.append(row)
    return rows


def _pad(rows, length: int, pad_id: int):
    ids = np.full((len(rows), length), pad_id, dtype=np.int64)
    mask = np.zeros((len(rows), length), dtype=np.int64)
    for i, row in enumerate(rows):
        ids[i, : len(row)] = row
        mask[i, : len(row)] = 1
    return ids, mask


def _max_diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


def _require(name: str, diff: float, tol: float, report: dict):
    report[name] = diff
    status = "ok" if diff < tol else "FAIL"
    print(f"export_clip: check {name:<34} max abs diff {diff:.3e} (< {tol:.0e}) {status}")
    if not diff < tol:
        raise ExportCheckError(f"{name}: max abs diff {diff:.3e} is not below {tol:.0e}")


def _check_io(session, inputs, output, dims_expected, file_name):
    got_in = [(i.name, i.type, i.shape) for i in session.get_inputs()]
    got_out = [(o.name, o.type, o.shape) for o in session.get_outputs()]
    names = [name for name, _, _ in got_in]
    if names != inputs or [name for name, _, _ in got_out] != [output]:
        raise ExportCheckError(f"{file_name}: inputs {got_in} outputs {got_out}, expected {inputs} -> {output}")
    for (name, _, shape), expected in zip(got_in, dims_expected):
        for axis, want in enumerate(expected):
            if want is None and isinstance(shape[axis], int):
                raise ExportCheckError(f"{file_name}: axis {axis} of {name} is fixed at {shape[axis]}, want dynamic")
            if want is not None and shape[axis] != want:
                raise ExportCheckError(f"{file_name}: axis {axis} of {name} is {shape[axis]}, want {want}")


def check(model, out_dir, seed: int = 0) -> dict:
    """onnxruntime vs torch, batch vs single, padding invariance. Raises ExportCheckError on a mismatch."""
    import torch

    out_dir = Path(out_dir)
    vision, text = _towers(model.float().eval())
    rng = np.random.default_rng(seed)
    size = model.config.vision_config.image_size
    dim = model.config.projection_dim
    max_len = model.config.text_config.max_position_embeddings
    report = {}

    vision_session = _session(out_dir / "onnx" / VISION_FILE)
    _check_io(vision_session, ["pixel_values"], "image_embeds", [[None, 3, size, size]], VISION_FILE)
    images = rng.standard_normal((3, 3, size, size)).astype(np.float32)
    with torch.no_grad():
        want = vision(torch.from_numpy(images)).numpy()
    got = vision_session.run(["image_embeds"], {"pixel_values": images})[0]
    if got.shape != (3, dim) or got.dtype != np.float32:
        raise ExportCheckError(f"image_embeds is {got.dtype}{list(got.shape)}, want float32[3, {dim}]")
    _require("vision onnx vs torch", _max_diff(got, want), TORCH_ATOL, report)
    single = np.concatenate([vision_session.run(None, {"pixel_values": images[i : i + 1]})[0] for i in range(3)])
    _require("vision batch vs single", _max_diff(got, single), TORCH_ATOL, report)

    text_session = _session(out_dir / "onnx" / TEXT_FILE)
    _check_io(text_session, ["input_ids", "attention_mask"], "text_embeds", [[None, None], [None, None]], TEXT_FILE)
    rows = _random_rows(rng, [5, 11, 17], model.config.text_config.vocab_size)
    longest = max(len(r) for r in rows)
    ids, mask = _pad(rows, longest, END_OF_TEXT)
    with torch.no_grad():
        want = text(torch.from_numpy(ids), torch.from_numpy(mask)).numpy()
    got = text_session.run(["text_embeds"], {"input_ids": ids, "attention_mask": mask})[0]
    if got.shape != (3, dim) or got.dtype != np.float32:
        raise ExportCheckError(f"text_embeds is {got.dtype}{list(got.shape)}, want float32[3, {dim}]")
    _require("text onnx vs torch", _max_diff(got, want), TORCH_ATOL, report)
    single = np.concatenate(
        [text_session.run(None, {"input_ids": r[None, :], "attention_mask": np.ones((1, len(r)), np.int64)})[0]
         for r in rows])
    _require("text batch vs single", _max_diff(got, single), TORCH_ATOL, report)
    for pad_id in (END_OF_TEXT, 0):
        ids77, mask77 = _pad(rows, max_len, pad_id)
        padded = text_session.run(None, {"input_ids": ids77, "attention_mask": mask77})[0]
        _require(f"text padded to {max_len} with {pad_id}", _max_diff(padded, single), PADDING_ATOL, report)
    with torch.no_grad():
        want77 = text(torch.from_numpy(ids77), torch.from_numpy(mask77)).numpy()
    _require("text torch padded vs unpadded", _max_diff(want77, single), PADDING_ATOL, report)
    return report


def _cosine_rows(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.sum(a * b, axis=1)


def check_quantized(out_dir, seed: int = 0) -> dict:
    """The int8 graphs load, keep the float graphs' inputs/outputs and roughly agree with them (cosine)."""
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed + 1)
    report = {}
    pairs = [(VISION_FILE, VISION_QUANTIZED_FILE), (TEXT_FILE, TEXT_QUANTIZED_FILE)]
    for float_file, int8_file in pairs:
        full = _session(out_dir / "onnx" / float_file)
        int8 = _session(out_dir / "onnx" / int8_file)
        if [(i.name, i.shape) for i in full.get_inputs()] != [(i.name, i.shape) for i in int8.get_inputs()] or \
                [o.name for o in full.get_outputs()] != [o.name for o in int8.get_outputs()]:
            raise ExportCheckError(f"{int8_file} does not have the inputs and outputs of {float_file}")
        if float_file == VISION_FILE:
            size = full.get_inputs()[0].shape[2]
            feeds = {"pixel_values": rng.standard_normal((3, 3, size, size)).astype(np.float32)}
        else:
            ids, mask = _pad(_random_rows(rng, [5, 11, 17], START_OF_TEXT), 17, END_OF_TEXT)
            feeds = {"input_ids": ids, "attention_mask": mask}
        a = full.run(None, feeds)[0]
        b = int8.run(None, feeds)[0]
        if b.shape != a.shape or not np.all(np.isfinite(b)):
            raise ExportCheckError(f"{int8_file} gives {b.shape}, want {a.shape} (finite)")
        cosine = float(np.min(_cosine_rows(a, b)))
        name = f"{int8_file.removesuffix('.onnx')} cosine to float"
        report[name] = cosine
        print(f"export_clip: check {name:<34} min {cosine:.4f}")
        if cosine < 0.5:
            raise ExportCheckError(f"{int8_file}: cosine to the float graph is only {cosine:.3f}")
    return report


def check_fp16(out_dir, seed: int = 0) -> dict:
    """The fp16 twins keep the fp32 graphs' inputs, outputs and element types, and every row's embedding has a
    cosine of at least FP16_MIN_COSINE to the fp32 one: 4 random images, and 4 token rows of different lengths
    padded to the longest and to the full context (49407- and 0-padding). Raises ExportCheckError otherwise."""
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed + 2)
    report = {}
    pairs = [(VISION_FILE, VISION_FP16_FILE), (TEXT_FILE, TEXT_FP16_FILE)]
    for float_file, fp16_file in pairs:
        full = _session(out_dir / "onnx" / float_file)
        half = _session(out_dir / "onnx" / fp16_file)
        signature = lambda values: [(v.name, v.type, v.shape) for v in values]  # noqa: E731
        if signature(full.get_inputs()) != signature(half.get_inputs()) or \
                signature(full.get_outputs()) != signature(half.get_outputs()):
            raise ExportCheckError(f"{fp16_file} has inputs {signature(half.get_inputs())} and outputs "
                                   f"{signature(half.get_outputs())}, {float_file} {signature(full.get_inputs())} "
                                   f"and {signature(full.get_outputs())}")
        if float_file == VISION_FILE:
            size = full.get_inputs()[0].shape[2]
            feeds = [{"pixel_values": rng.standard_normal((4, 3, size, size)).astype(np.float32)}]
        else:
            rows = _random_rows(rng, [2, 7, 16, 40], START_OF_TEXT)
            longest = max(len(r) for r in rows)
            context = _context_length(out_dir, full)
            feeds = []
            for length, pad_id in ((longest, END_OF_TEXT), (context, END_OF_TEXT), (context, 0)):
                ids, mask = _pad(rows, length, pad_id)
                feeds.append({"input_ids": ids, "attention_mask": mask})
        cosines = []
        for feed in feeds:
            a = full.run(None, feed)[0]
            b = half.run(None, feed)[0]
            if b.shape != a.shape or b.dtype != np.float32 or not np.all(np.isfinite(b)):
                raise ExportCheckError(f"{fp16_file} gives {b.dtype}{list(b.shape)}, want float32{list(a.shape)} "
                                       "(finite)")
            cosines.extend(_cosine_rows(a.astype(np.float64), b.astype(np.float64)))
        cosine = float(np.min(cosines))
        name = f"{fp16_file.removesuffix('.onnx')} cosine to float"
        report[name] = cosine
        status = "ok" if cosine >= FP16_MIN_COSINE else "FAIL"
        print(f"export_clip: check {name:<34} min {cosine:.7f} (>= {FP16_MIN_COSINE}) {status}")
        if not cosine >= FP16_MIN_COSINE:
            raise ExportCheckError(f"{fp16_file}: a row's cosine to the float graph is only {cosine:.6f} "
                                   f"(< {FP16_MIN_COSINE}); keep more operators in float32 (FP16_KEEP_FLOAT32_OPS)")
    return report


def _context_length(out_dir: Path, session) -> int:
    """The text graph's longest row: config.json's text max_position_embeddings, else a fixed axis, else 77."""
    config = out_dir / "config.json"
    if config.is_file():
        value = json.loads(config.read_text()).get("text_config", {}).get("max_position_embeddings")
        if isinstance(value, int) and value >= 2:
            return value
    axis = session.get_inputs()[0].shape[1]
    return axis if isinstance(axis, int) else 77


# --------------------------------------------------------------------------------------------------------------
# CLI


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", nargs="?", help="Hugging Face CLIP checkpoint: a save_pretrained directory or a hub id")
    parser.add_argument("out", nargs="?", help="output model directory (created; existing files are overwritten)")
    parser.add_argument("--quantize", action="store_true", help="also write int8 *_quantized.onnx variants")
    parser.add_argument("--fp16", action="store_true",
                        help="also write float16 *_fp16.onnx variants (f32 inputs and outputs), checked against fp32")
    parser.add_argument("--fp16-only", metavar="MODEL_DIR",
                        help="only add the *_fp16.onnx twins to the existing model directory MODEL_DIR (no torch "
                             "needed); takes no SRC or OUT")
    parser.add_argument("--exporter", choices=["dynamo", "legacy"], default="dynamo",
                        help="torch.onnx exporter: torch.export-based (default) or the TorchScript one")
    parser.add_argument("--opset", type=int, default=18, help="ONNX opset (>= 17; default 18)")
    parser.add_argument("--report", help="also write the check's figures as JSON to this file")
    args = parser.parse_args(argv)
    if args.fp16_only is not None:
        if args.src is not None or args.out is not None or args.quantize or args.fp16:
            parser.error("--fp16-only MODEL_DIR takes no SRC, OUT, --quantize or --fp16")
    elif args.src is None or args.out is None:
        parser.error("SRC and OUT are required (or --fp16-only MODEL_DIR)")

    try:
        if args.fp16_only is not None:
            if not Path(args.fp16_only).is_dir():
                parser.error(f"--fp16-only: {args.fp16_only} is not a directory")
            report = add_fp16(args.fp16_only)
        else:
            model, tokenizer, image_processor = load(args.src)
            report = export(model, tokenizer, image_processor, args.out, quantize_weights=args.quantize,
                            exporter=args.exporter, opset=args.opset, fp16=args.fp16)
    except ExportCheckError as err:
        print(f"export_clip: EXPORT CHECK FAILED: {err}", file=sys.stderr)
        return 1
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
    print("export_clip: all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
