#!/usr/bin/env python3
"""Prompt tuning (CoOp) for a CLIP model directory: learn context vectors so that a goal's text embedding matches
reference pictures of the goal, every CLIP weight frozen. CLIP Snake's third way to turn a goal into a reward.

    python tools/tune_prompt.py --model models/snake-clip --goal "a green L" \\
        --references assets/prompt_references/a_green_L --out models/snake-clip/prompts/a_green_L.safetensors \\
        [--m 16] [--steps 300] [--lr 0.01] [--seed 0] [--holdout assets/table1_references/a_green_L] \\
        [--contrast runs/contrast-31337]     # a `snake-ppo dataset --count 1000 --seed 31337` folder
    python tools/tune_prompt.py --table models/snake-clip/prompts     # markdown table of the written reports

The prompt is `[SOT] [V]_1 ... [V]_M [GOAL tokens] [EOT]`: M learnable vectors of the token-embedding width right
after the start token, then the goal's own tokens and the end token (the goal is truncated so that the whole
prompt fits the context length). Loss: 1 - the mean cosine similarity between the prompt's text embedding and the
L2-normalised image embeddings of the K references. Adam, seeded; the context starts at N(0, 0.02^2) (CoOp's
generic random init).

No Hugging Face checkpoint is needed: only the ONNX graphs of the model directory are used.
- Image embeddings come from onnxruntime on `onnx/vision_model.onnx`, with the server's preprocessing read from
  `preprocessor_config.json` (shortest edge to `size`, bicubic; centre crop; /255; mean/std). No gradient flows
  there.
- The text tower is the shipped `onnx/text_model.onnx` itself, cut open so that the token-embedding lookup's
  output becomes a graph input `inputs_embeds` (`with_inputs_embeds`); `input_ids` stays an input, for the
  end-of-text pooling and the shapes. That graph runs through `OnnxGraph`, a small interpreter of the ONNX
  operators a CLIP text export uses, each a line or two of `autograd.numpy` (HIPS autograd: reverse-mode
  gradients of numpy code, pure Python), so gradients reach `inputs_embeds` and the tuned embedding comes from
  exactly the computation the server runs. No torch is needed. (onnx2torch was tried first: it has no converter
  for LessOrEqual, And or GatherND, nor for Reshape with allowzero=1, all of which the dynamo export uses.)
- Before tuning, the interpreted text tower is checked against onnxruntime on the original graph (the plain goal
  and its 80 template prompts, max abs diff < 1e-4), the cut graph under onnxruntime against the interpreter on
  a random context and against the original graph when fed the token table's rows.

It checks its own work and exits 1 when a check fails (after writing its files): the tuned prompt's mean
similarity to the references must beat the plain goal text's and the 80-template ImageNet ensemble's; in
leave-one-out (tune on K-1, score the held-out one; K more runs with the same settings) the held-out references
must score higher with the tuned prompt than with the plain text on average; the written file must reload with
the exact format, a unit-norm embedding equal (1e-5) to onnxruntime's embedding of the stored context through the
cut graph.

Writes OUT (safetensors: `embedding` f32 [D], L2-normalised; `context` f32 [M, W]; string metadata `format`,
`goal`, `m`, `k`, `steps`, `seed`, `lr`, `clip_fingerprint`, `similarity_tuned`, `similarity_plain`,
`similarity_ensemble`), OUT's stem + `_loss.png` (loss curves) and OUT's stem + `.json` (all figures).
`clip_fingerprint` is the server's model fingerprint: SHA-256 of onnx/vision_model.onnx, onnx/text_model.onnx and
tokenizer.json, concatenated in that order (the fp32 graphs; a server started with --quantized has another).
"""

from __future__ import annotations

import argparse
import hashlib
import html
import json
import os
import re
import struct
import sys
import time
from pathlib import Path

# numpy's BLAS on one thread: the matrices are small, and one thread makes runs bit-reproducible.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FORMAT = "reward-server learned prompt v1"
TEMPLATES_FILE = ROOT / "data" / "imagenet80_templates.txt"
METADATA_KEYS = ["format", "goal", "m", "k", "steps", "seed", "lr", "clip_fingerprint", "similarity_tuned",
                 "similarity_plain", "similarity_ensemble"]
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".webp", ".bmp"}
# The id of "x" in CLIP's vocabulary: stands in `input_ids` at the context positions (CoOp's "X X X ... goal").
# Only the pooling looks at those ids (first end-of-text token, or argmax for old configs); any ordinary token does.
PLACEHOLDER_TEXT = "x"


def log(msg: str):
    print(msg, flush=True)


# --------------------------------------------------------------------------------------------------------------
# Model directory: files, fingerprint, tokenizer, preprocessing


class ModelDir:
    def __init__(self, root: Path):
        self.root = Path(root)
        self.vision_onnx = self.root / "onnx" / "vision_model.onnx"
        self.text_onnx = self.root / "onnx" / "text_model.onnx"
        self.tokenizer_json = self.root / "tokenizer.json"
        for p in (self.vision_onnx, self.text_onnx, self.tokenizer_json, self.root / "config.json",
                  self.root / "preprocessor_config.json"):
            if not p.is_file():
                raise SystemExit(f"{p}: missing (a model directory in the Hugging Face ONNX layout is expected)")
        self.config = json.loads((self.root / "config.json").read_text())
        self.preprocessor = json.loads((self.root / "preprocessor_config.json").read_text())
        text = self.config.get("text_config", {})
        self.context_length = int(text.get("max_position_embeddings", 77))

    def fingerprint(self) -> str:
        """The server's `model_fingerprint`: SHA-256 over the vision graph, the text graph and the tokenizer."""
        h = hashlib.sha256()
        for p in (self.vision_onnx, self.text_onnx, self.tokenizer_json):
            h.update(p.read_bytes())
        return h.hexdigest()


def clean(text: str) -> str:
    """OpenAI's CLIP text cleaning: ftfy, HTML unescaped twice, whitespace collapsed, lower case."""
    import ftfy

    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return re.sub(r"\s+", " ", text).strip().lower()


class ClipTokenizer:
    """tokenizer.json's BPE on cleaned text, wrapped in start/end tokens, truncated keeping the end token."""

    def __init__(self, path: Path, context_length: int):
        from tokenizers import Tokenizer

        self.tok = Tokenizer.from_file(str(path))
        self.tok.no_padding()
        self.tok.no_truncation()
        self.start = self.tok.token_to_id("<|startoftext|>")
        self.end = self.tok.token_to_id("<|endoftext|>")
        if self.start is None or self.end is None:
            raise SystemExit(f"{path}: vocabulary has no <|startoftext|> / <|endoftext|>")
        self.context_length = context_length
        (self.placeholder,) = self.body(PLACEHOLDER_TEXT)

    def body(self, text: str) -> list[int]:
        return self.tok.encode(clean(text), add_special_tokens=False).ids

    def encode(self, text: str) -> list[int]:
        return [self.start] + self.body(text)[: self.context_length - 2] + [self.end]

    def batch(self, texts):
        """int64 input_ids and attention_mask, zero-padded to the longest row (as the server pads)."""
        rows = [self.encode(t) for t in texts]
        n = max(len(r) for r in rows)
        ids = np.zeros((len(rows), n), np.int64)
        mask = np.zeros((len(rows), n), np.int64)
        for i, r in enumerate(rows):
            ids[i, : len(r)], mask[i, : len(r)] = r, 1
        return ids, mask


def _size(value, key):
    return value if isinstance(value, int) else value[key]


def preprocess(path: Path, pre: dict) -> np.ndarray:
    """The server's (OpenAI's) transform: EXIF orientation, RGB, bicubic shortest edge to `size` (long edge
    truncated), centre crop with offsets round((H - S) / 2), /255, (x - mean) / std. float32 [3, S, S]."""
    from PIL import Image, ImageOps

    image = ImageOps.exif_transpose(Image.open(path)).convert("RGB")
    if pre.get("do_resize", True):
        size = pre["size"]
        short_target = size if isinstance(size, int) else size.get("shortest_edge")
        w, h = image.size
        short, long = (w, h) if w <= h else (h, w)
        if short != short_target:
            new_long = int(short_target * long / short)
            new_w, new_h = (short_target, new_long) if w <= h else (new_long, short_target)
            resample = {0: Image.NEAREST, 2: Image.BILINEAR, 3: Image.BICUBIC}.get(pre.get("resample", 3),
                                                                                 Image.BICUBIC)
            image = image.resize((new_w, new_h), resample)
    if pre.get("do_center_crop", True):
        crop = pre.get("crop_size", pre.get("size"))
        ch = _size(crop, "height")
        cw = _size(crop, "width")
        w, h = image.size
        top, left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))
        image = image.crop((left, top, left + cw, top + ch))
    x = np.asarray(image, dtype=np.uint8).astype(np.float32) * np.float32(pre.get("rescale_factor", 1 / 255))
    mean = np.asarray(pre["image_mean"], np.float32)
    std = np.asarray(pre["image_std"], np.float32)
    return np.ascontiguousarray(((x - mean) / std).transpose(2, 0, 1), dtype=np.float32)


def image_files(folder: Path) -> list[Path]:
    folder = Path(folder)
    if folder.is_file():
        return [folder]
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise SystemExit(f"{folder}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    return files


def session(path_or_bytes, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    src = path_or_bytes if isinstance(path_or_bytes, bytes) else str(path_or_bytes)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


def image_embeddings(model: ModelDir, files, threads: int = 1) -> np.ndarray:
    """L2-normalised image embeddings [K, D] through onnxruntime on the vision graph."""
    vision = session(model.vision_onnx, threads)
    pixels = np.stack([preprocess(p, model.preprocessor) for p in files])
    name = vision.get_inputs()[0].name
    out = vision.run(None, {name: pixels})[0].astype(np.float32)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def read_templates(path: Path = TEMPLATES_FILE) -> list[str]:
    """The 80 ImageNet templates, from the repository's data file (the server embeds the same file)."""
    templates = [t.strip() for t in path.read_text().splitlines() if t.strip()]
    assert len(templates) == 80 and all("{}" in t for t in templates), (path, len(templates))
    return templates


def fill(template: str, text: str) -> str:
    return template.replace("{}", text, 1)


# --------------------------------------------------------------------------------------------------------------
# The text graph under autograd


def with_inputs_embeds(model):
    """Graph surgery on a CLIP text export: remove the token-embedding Gather, feed its output as a new graph input
    `inputs_embeds` float [batch, sequence, W]. Returns (new model, token table as float32 [V, W]).

    The token table is the Gather's rank-2 initializer with the most rows (the vocabulary; the position table is
    the other Gather's). Position embeddings are still added inside the graph, so `inputs_embeds` is exactly
    Hugging Face's `inputs_embeds` (the token embeddings alone)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.ModelProto.FromString(model.SerializeToString())  # a copy
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    gathers = [n for n in g.node if n.op_type == "Gather" and n.input[0] in inits
               and len(inits[n.input[0]].dims) == 2]
    if not gathers:
        raise SystemExit("text graph: no embedding Gather on an initializer")
    gather = max(gathers, key=lambda n: inits[n.input[0]].dims[0])
    table_name, out = gather.input[0], gather.output[0]
    table = numpy_helper.to_array(inits[table_name]).astype(np.float32)
    g.node.remove(gather)
    for n in g.node:
        for i, x in enumerate(n.input):
            if x == out:
                n.input[i] = "inputs_embeds"
    for o in g.output:
        if o.name == out:
            raise SystemExit("text graph: the token embeddings are a graph output")
    if not any(table_name in n.input for n in g.node):
        g.initializer.remove(inits[table_name])
    g.input.append(helper.make_tensor_value_info("inputs_embeds", TensorProto.FLOAT,
                                                 ["batch", "sequence", int(table.shape[1])]))
    onnx.checker.check_model(model)
    return model, table


# The operators, on numpy arrays and on autograd's boxes of them. Shape and index computations (int and bool
# tensors) never carry a gradient and run on plain values (`_val`).


def _val(x):
    from autograd.tracer import getval

    return getval(x)


def _ints(t) -> list[int]:
    return [int(v) for v in np.asarray(_val(t)).reshape(-1).tolist()]


def _axis(axis: int, rank: int) -> int:
    return axis + rank if axis < 0 else axis


def _gather(x, a):
    data, idx = x
    idx = np.asarray(_val(idx))
    axis = _axis(a.get("axis", 0), np.ndim(data))
    idx = np.where(idx < 0, idx + np.shape(data)[axis], idx)
    return data[(slice(None),) * axis + (idx,)]


def _gather_nd(x, a):
    data, idx = x
    idx = np.asarray(_val(idx))
    if a.get("batch_dims", 0) != 0:
        raise NotImplementedError("GatherND with batch_dims != 0")
    return data[tuple(idx[..., i] for i in range(idx.shape[-1]))]


def _reshape(x, a):
    import autograd.numpy as anp

    data, shape = x[0], _ints(x[1])
    if not a.get("allowzero", 0):
        shape = [np.shape(data)[i] if s == 0 else s for i, s in enumerate(shape)]
    return anp.reshape(data, shape)


def _unsqueeze(x, a):
    import autograd.numpy as anp

    data = x[0]
    axes = _ints(x[1]) if len(x) > 1 and x[1] is not None else list(a["axes"])
    shape = list(np.shape(data))
    for ax in sorted(_axis(v, len(shape) + len(axes)) for v in axes):
        shape.insert(ax, 1)
    return anp.reshape(data, shape)


def _squeeze(x, a):
    import autograd.numpy as anp

    data = x[0]
    shape = list(np.shape(data))
    axes = _ints(x[1]) if len(x) > 1 and x[1] is not None else a.get("axes")
    drop = {_axis(v, len(shape)) for v in axes} if axes is not None else {i for i, s in enumerate(shape) if s == 1}
    return anp.reshape(data, [s for i, s in enumerate(shape) if i not in drop])


def _slice(x, a):
    data, starts, ends = x[0], _ints(x[1]), _ints(x[2])
    axes = _ints(x[3]) if len(x) > 3 and x[3] is not None else list(range(len(starts)))
    steps = _ints(x[4]) if len(x) > 4 and x[4] is not None else [1] * len(starts)
    index = [slice(None)] * np.ndim(data)
    for s, e, ax, st in zip(starts, ends, axes, steps):
        if st <= 0:
            raise NotImplementedError("Slice with a step <= 0")
        index[_axis(ax, np.ndim(data))] = slice(s, e, st)
    return data[tuple(index)]


def _shape(x, a):
    dims = list(np.shape(x[0]))
    start, end = a.get("start", 0), a.get("end", len(dims))
    return np.array(dims[start:end], dtype=np.int64)


def _expand(x, a):
    import autograd.numpy as anp

    shape = np.broadcast_shapes(np.shape(x[0]), tuple(_ints(x[1])))
    if np.asarray(_val(x[0])).dtype.kind == "f":
        return x[0] + anp.zeros(shape, dtype=np.asarray(_val(x[0])).dtype)
    return np.broadcast_to(_val(x[0]), shape).copy()


def _gemm(x, a):
    import autograd.numpy as anp

    A, B = x[0], x[1]
    if a.get("transA", 0):
        A = anp.swapaxes(A, -1, -2)
    if a.get("transB", 0):
        B = anp.swapaxes(B, -1, -2)
    y = np.float32(a.get("alpha", 1.0)) * anp.matmul(A, B)
    if len(x) > 2 and x[2] is not None:
        y = y + np.float32(a.get("beta", 1.0)) * x[2]
    return y


def _softmax(x, a):
    import autograd.numpy as anp

    axis = a.get("axis", -1)
    z = x[0] - np.max(_val(x[0]), axis=axis, keepdims=True)  # a constant shift: the softmax is unchanged
    e = anp.exp(z)
    return e / anp.sum(e, axis=axis, keepdims=True)


def _layer_norm(x, a):
    import autograd.numpy as anp

    data = x[0]
    axes = tuple(range(_axis(a.get("axis", -1), np.ndim(data)), np.ndim(data)))
    mean = anp.mean(data, axis=axes, keepdims=True)
    centred = data - mean
    var = anp.mean(centred * centred, axis=axes, keepdims=True)
    y = centred / anp.sqrt(var + np.float32(a.get("epsilon", 1e-5))) * x[1]
    return y + x[2] if len(x) > 2 and x[2] is not None else y


def _argmax(x, a):
    data = np.asarray(_val(x[0]))
    axis, keep = a.get("axis", 0), bool(a.get("keepdims", 1))
    if a.get("select_last_index", 0):
        out = data.shape[axis] - 1 - np.argmax(np.flip(data, axis), axis=axis)
    else:
        out = np.argmax(data, axis=axis)  # the first maximum, as ONNX
    return np.expand_dims(out, axis).astype(np.int64) if keep else out.astype(np.int64)


def _div(x, a):
    if np.asarray(_val(x[0])).dtype.kind == "f":
        return x[0] / x[1]
    return np.trunc(np.true_divide(_val(x[0]), _val(x[1]))).astype(np.asarray(_val(x[0])).dtype)


_DTYPES = {1: np.float32, 2: np.uint8, 3: np.int8, 5: np.int16, 6: np.int32, 7: np.int64, 9: np.bool_,
           10: np.float16, 11: np.float64}


def _cast(x, a):
    if a["to"] not in _DTYPES:
        raise NotImplementedError(f"Cast to ONNX element type {a['to']}")
    to = np.dtype(_DTYPES[a["to"]])
    if to.kind == "f" and np.asarray(_val(x[0])).dtype.kind == "f":
        return x[0].astype(to)  # keeps the gradient
    return np.asarray(_val(x[0])).astype(to)


def _constant(x, a):
    from onnx import numpy_helper

    if "value" in a:
        return np.array(numpy_helper.to_array(a["value"]))
    for key, dtype in (("value_float", np.float32), ("value_int", np.int64), ("value_floats", np.float32),
                       ("value_ints", np.int64)):
        if key in a:
            return np.array(a[key], dtype=dtype)
    raise NotImplementedError(f"Constant with {sorted(a)}")


def _constant_of_shape(x, a):
    from onnx import numpy_helper

    value = np.array(numpy_helper.to_array(a["value"])) if "value" in a else np.zeros(1, np.float32)
    return np.full(_ints(x[0]), value.reshape(-1)[0], dtype=value.dtype)


def _fold(fn):
    def op(x, a):
        out = x[0]
        for y in x[1:]:
            out = fn(out, y)
        return out

    return op


def _logic(fn):
    return lambda x, a: fn(*[_val(t) for t in x])


def _erf(x, a):
    try:
        from autograd.scipy.special import erf
    except ImportError as err:  # scipy is not a requirement; CLIP's quick_gelu needs no Erf
        raise NotImplementedError(f"Erf needs scipy ({err})") from err
    return erf(x[0])


def _ops():
    import autograd.numpy as anp

    return {
        "Add": lambda x, a: x[0] + x[1],
        "Sub": lambda x, a: x[0] - x[1],
        "Mul": lambda x, a: x[0] * x[1],
        "Div": _div,
        "Pow": lambda x, a: anp.power(x[0], x[1]),
        "Neg": lambda x, a: -x[0],
        "Sqrt": lambda x, a: anp.sqrt(x[0]),
        "Erf": _erf,
        "Tanh": lambda x, a: anp.tanh(x[0]),
        "Sigmoid": lambda x, a: np.float32(0.5) * (anp.tanh(np.float32(0.5) * x[0]) + np.float32(1.0)),
        "Relu": lambda x, a: anp.maximum(x[0], np.float32(0.0)),
        "MatMul": lambda x, a: anp.matmul(x[0], x[1]),
        "Gemm": _gemm,
        "Softmax": _softmax,
        "LayerNormalization": _layer_norm,
        "Cast": _cast,
        "Shape": _shape,
        "Gather": _gather,
        "GatherND": _gather_nd,
        "Reshape": _reshape,
        "Transpose": lambda x, a: anp.transpose(x[0], a.get("perm")),
        "Unsqueeze": _unsqueeze,
        "Squeeze": _squeeze,
        "Concat": lambda x, a: anp.concatenate([t for t in x if t is not None], axis=a["axis"]),
        "Slice": _slice,
        "Range": lambda x, a: np.arange(_val(x[0]), _val(x[1]), _val(x[2]), dtype=np.asarray(_val(x[0])).dtype),
        "Expand": _expand,
        "Equal": _logic(np.equal),
        "Less": _logic(np.less),
        "LessOrEqual": _logic(np.less_equal),
        "Greater": _logic(np.greater),
        "GreaterOrEqual": _logic(np.greater_equal),
        "And": _logic(np.logical_and),
        "Or": _logic(np.logical_or),
        "Not": _logic(np.logical_not),
        "Where": lambda x, a: anp.where(_val(x[0]), x[1], x[2]),
        "Max": _fold(anp.maximum),
        "Min": _fold(anp.minimum),
        "ArgMax": _argmax,
        "Identity": lambda x, a: x[0],
        "Constant": _constant,
        "ConstantOfShape": _constant_of_shape,
    }


class OnnxGraph:
    """Runs an ONNX graph (default domain) on numpy arrays through `autograd.numpy`, so gradients flow from its
    outputs to its float inputs.

    Initializers are plain (frozen) arrays; nodes run in the graph's order (ONNX requires a topological one). Only
    the operators of `_ops()` are supported, and an unsupported one is refused when the graph is loaded."""

    def __init__(self, model):
        from onnx import helper, numpy_helper

        g = model.graph
        self.consts = {i.name: np.array(numpy_helper.to_array(i)) for i in g.initializer}
        self.ops = _ops()
        self.nodes = []
        for n in g.node:
            if n.domain not in ("", "ai.onnx"):
                raise NotImplementedError(f"operator domain {n.domain!r} ({n.op_type})")
            if n.op_type not in self.ops:
                raise NotImplementedError(f"ONNX operator {n.op_type} (node {n.name})")
            attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
            self.nodes.append((self.ops[n.op_type], list(n.input), list(n.output), attrs))
        self.inputs = [i.name for i in g.input if i.name not in self.consts]
        self.outputs = [o.name for o in g.output]

    def __call__(self, **feeds):
        missing = set(self.inputs) - set(feeds)
        if missing:
            raise ValueError(f"missing graph inputs {sorted(missing)}")
        env = dict(self.consts)
        env.update(feeds)
        for op, ins, outs, attrs in self.nodes:
            result = op([env[x] if x else None for x in ins], attrs)
            if not isinstance(result, tuple):
                result = (result,)
            for name, value in zip(outs, result):
                if name:
                    env[name] = value
        return [env[o] for o in self.outputs]


class TextTower:
    """The model's text graph, cut at the token embeddings, under autograd (frozen weights)."""

    def __init__(self, model: ModelDir):
        import onnx

        self.original = onnx.load(str(model.text_onnx))
        self.cut, self.table = with_inputs_embeds(self.original)
        self.graph = OnnxGraph(self.cut)
        self.width = int(self.table.shape[1])
        self.has_mask = "attention_mask" in self.graph.inputs

    def __call__(self, ids, embeds, mask=None):
        """Raw (unnormalised) text embeddings [N, D] of int64 ids [N, L] and token embeddings [N, L, W]."""
        ids = np.asarray(ids, dtype=np.int64)
        feeds = {"input_ids": ids, "inputs_embeds": embeds}
        if self.has_mask:
            feeds["attention_mask"] = np.ones_like(ids) if mask is None else np.asarray(mask, dtype=np.int64)
        return self.graph(**feeds)[0]

    def encode_ids(self, ids, mask=None):
        ids = np.asarray(ids, dtype=np.int64)
        return self(ids, self.table[ids], mask)


class Prompt:
    """`[SOT] [V]_1..[V]_M goal [EOT]` for one goal: ids, and token embeddings with the context spliced in."""

    def __init__(self, tokenizer: ClipTokenizer, tower: TextTower, goal: str, m: int):
        room = tokenizer.context_length - 2 - m
        if room < 1:
            raise SystemExit(f"M = {m} leaves no room for the goal in a context of {tokenizer.context_length}")
        self.body = tokenizer.body(goal)[:room]
        self.m = m
        self.ids = np.array([[tokenizer.start] + [tokenizer.placeholder] * m + self.body + [tokenizer.end]],
                            dtype=np.int64)
        fixed = tower.table[self.ids[0]]
        self.head, self.tail = fixed[:1], fixed[1 + m:]
        self.tower = tower

    def embeds(self, context):
        """Token embeddings [1, L, W]: the start token's, the context [M, W], the goal's and the end token's."""
        import autograd.numpy as anp

        return anp.concatenate([self.head, context, self.tail])[None]

    def embedding(self, context):
        """L2-normalised text embedding [D] of the prompt with this context [M, W]."""
        import autograd.numpy as anp

        e = self.tower(self.ids, self.embeds(context))[0]
        return e / anp.sqrt(anp.sum(e * e))


def graph_vs_onnx(tower: TextTower, tokenizer: ClipTokenizer, texts, threads: int = 1) -> float:
    """Max abs diff of raw text embeddings, the interpreter (cut graph, table lookup) vs onnxruntime (original)."""
    ids, mask = tokenizer.batch(texts)
    ort_text = session(tower.original.SerializeToString(), threads)
    feeds = {"input_ids": ids}
    if "attention_mask" in [i.name for i in ort_text.get_inputs()]:
        feeds["attention_mask"] = mask
    want = ort_text.run(None, feeds)[0]
    return float(np.abs(tower.encode_ids(ids, mask) - want).max())


def onnx_cut(tower: TextTower, ids: np.ndarray, embeds: np.ndarray, threads: int = 1, sess=None) -> np.ndarray:
    """Raw text embeddings from onnxruntime on the cut graph (ids, inputs_embeds, all-ones mask)."""
    sess = sess or session(tower.cut.SerializeToString(), threads)
    feeds = {"input_ids": ids.astype(np.int64), "inputs_embeds": np.asarray(embeds, np.float32)}
    if tower.has_mask:
        feeds["attention_mask"] = np.ones_like(ids, dtype=np.int64)
    return sess.run(None, feeds)[0]


def text_embeddings(tower: TextTower, tokenizer: ClipTokenizer, texts, threads: int = 1) -> np.ndarray:
    """L2-normalised embeddings of plain texts through onnxruntime on the original graph (what the server runs)."""
    ids, mask = tokenizer.batch(texts)
    ort_text = session(tower.original.SerializeToString(), threads)
    feeds = {"input_ids": ids}
    if "attention_mask" in [i.name for i in ort_text.get_inputs()]:
        feeds["attention_mask"] = mask
    out = ort_text.run(None, feeds)[0]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def ensemble_embedding(tower, tokenizer, goal: str, templates, threads: int = 1) -> np.ndarray:
    """Prompt ensembling: embed each filled template, normalise each, average, normalise the average."""
    e = text_embeddings(tower, tokenizer, [fill(t, goal) for t in templates], threads).mean(axis=0)
    return e / np.linalg.norm(e)


# --------------------------------------------------------------------------------------------------------------
# Tuning


class Adam:
    """Adam (Kingma & Ba), as torch.optim.Adam with its defaults: betas (0.9, 0.999), eps 1e-8, no weight decay."""

    def __init__(self, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.lr, (self.b1, self.b2), self.eps = lr, betas, eps
        self.m = self.v = None
        self.t = 0

    def step(self, param: np.ndarray, grad: np.ndarray) -> np.ndarray:
        if self.m is None:
            self.m, self.v = np.zeros_like(param), np.zeros_like(param)
        self.t += 1
        self.m = self.b1 * self.m + (1 - self.b1) * grad
        self.v = self.b2 * self.v + (1 - self.b2) * grad * grad
        m_hat = self.m / (1 - self.b1 ** self.t)
        v_hat = self.v / (1 - self.b2 ** self.t)
        return (param - self.lr * m_hat / (np.sqrt(v_hat) + self.eps)).astype(param.dtype)


def initial_context(m: int, width: int, seed: int) -> np.ndarray:
    """CoOp's generic random init: N(0, 0.02^2), from a seeded generator."""
    return (np.random.default_rng(seed).standard_normal((m, width)) * 0.02).astype(np.float32)


def tune(prompt: Prompt, image_embeds: np.ndarray, steps: int, lr: float, seed: int, desc: str = "tuning",
         progress: bool = True):
    """CoOp: Adam on the context vectors to maximise the mean cosine to the references. Returns (context, losses);
    losses[i] is the loss before step i, and losses[steps] that of the returned context."""
    import autograd.numpy as anp
    from autograd import value_and_grad
    from tqdm import tqdm

    images = np.asarray(image_embeds, np.float32)

    def loss_fn(context):
        return 1.0 - anp.mean(anp.dot(images, prompt.embedding(context)))

    loss_and_grad = value_and_grad(loss_fn)
    context = initial_context(prompt.m, prompt.tower.width, seed)
    opt = Adam(lr)
    losses = []
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False, dynamic_ncols=True)
    for _ in bar:
        loss, grad = loss_and_grad(context)
        context = opt.step(context, np.asarray(grad, np.float32))
        losses.append(float(loss))
        bar.set_postfix(sim=f"{1.0 - losses[-1]:.4f}", refresh=False)
    bar.close()
    losses.append(float(loss_fn(context)))
    return context, losses


def similarities(image_embeds: np.ndarray, text_embed: np.ndarray) -> list[float]:
    return [float(v) for v in image_embeds @ text_embed]


def mean_direction(image_embeds: np.ndarray) -> np.ndarray:
    """The image goal: the normalised mean of the references, the unit vector of highest mean cosine to them."""
    e = image_embeds.mean(axis=0)
    return e / np.linalg.norm(e)


def contrast(model: ModelDir, dataset: Path, goal: str, embeddings: dict, threads: int = 1) -> dict:
    """Beyond the references: on a `snake-ppo dataset` folder (images + captions.jsonl), the pictures whose captions
    include the goal text verbatim against all the others. Per embedding: mean similarity of each group, their
    gap, and AUROC (the chance that a goal picture outscores a non-goal one)."""
    rows = [json.loads(line) for line in (Path(dataset) / "captions.jsonl").read_text().splitlines() if line.strip()]
    pos = np.array([goal in r["captions"] for r in rows])
    if pos.all() or not pos.any():
        raise SystemExit(f"{dataset}: {int(pos.sum())} of {len(rows)} pictures show {goal!r}; need some of each")
    images = image_embeddings(model, [Path(dataset) / r["image"] for r in rows], threads)
    out = {"pictures": len(rows), "showing_goal": int(pos.sum())}
    for name, e in embeddings.items():
        s = images @ e
        p, n = s[pos], s[~pos]
        auroc = float(np.mean([(v > n).mean() + 0.5 * (v == n).mean() for v in p]))
        out[name] = {"goal_mean": float(p.mean()), "other_mean": float(n.mean()),
                     "gap": float(p.mean() - n.mean()), "auroc": auroc}
    return out


# --------------------------------------------------------------------------------------------------------------
# Output


def safetensors_bytes(tensors: dict, metadata: dict) -> bytes:
    """A safetensors file, byte for byte the same for the same inputs: f32 tensors in name order, metadata in the
    given order. (The safetensors library writes metadata in hash-map order, which changes from run to run.)"""
    header = {"__metadata__": {str(k): str(v) for k, v in metadata.items()}}
    blobs, offset = [], 0
    for name in sorted(tensors):
        data = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(np.shape(tensors[name])),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the tensor data starts 8-byte aligned, as the library writes it
    return struct.pack("<Q", len(text)) + text + b"".join(blobs)


def write_prompt_file(path: Path, embedding: np.ndarray, context: np.ndarray, metadata: dict):
    assert list(metadata) == METADATA_KEYS, list(metadata)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(safetensors_bytes({"embedding": embedding, "context": context}, metadata))


def read_prompt_file(path: Path):
    """(tensors, metadata) of a learned-prompt file."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})


def plot(path: Path, goal: str, losses, loo_losses, plain: float, ensemble: float, bound: float, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=100)
    for i, curve in enumerate(loo_losses):
        ax.plot(curve, color="tab:blue", alpha=0.18, lw=0.8, label="leave-one-out runs (K-1 references)"
                if i == 0 else None)
    ax.plot(losses, color="tab:blue", lw=1.8, label="tuned on all K references")
    ax.axhline(1 - plain, color="tab:red", ls="--", lw=1, label=f"plain text ({plain:.3f})")
    ax.axhline(1 - ensemble, color="tab:orange", ls="--", lw=1, label=f"80-template ensemble ({ensemble:.3f})")
    ax.axhline(1 - bound, color="tab:green", ls=":", lw=1, label=f"image goal, the best any vector can ({bound:.3f})")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("1 - mean cosine to the references")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def shown(path: Path) -> str:
    """A path for reports: relative to the working directory when inside it, else the last three parts."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(Path(*path.parts[-3:]))


def table(folder: Path) -> str:
    """Markdown table of the JSON reports in a folder (for the prompts' README)."""
    rows = ["| goal | plain | ensemble | tuned | image goal (bound) | leave-one-out: held-out tuned > plain | "
            "held-out mean plain / ensemble / tuned | Table 1 picture plain / ensemble / tuned | time |",
            "|---|---:|---:|---:|---:|---:|---|---|---:|"]
    for p in sorted(folder.glob("*.json")):
        r = json.loads(p.read_text())
        if r.get("format") != FORMAT:
            continue
        t, loo = r["train"], r["leave_one_out"]
        hold = r.get("holdout") or {}
        pic = (f"{np.mean(hold['plain']):.3f} / {np.mean(hold['ensemble']):.3f} / {np.mean(hold['tuned']):.3f}"
               if hold else "-")
        rows.append(f"| {r['goal']} | {t['plain']:.3f} | {t['ensemble']:.3f} | **{t['tuned']:.3f}** | "
                    f"{t['image_goal']:.3f} | {loo['wins']} of {loo['k']} | {loo['plain_mean']:.3f} / "
                    f"{loo['ensemble_mean']:.3f} / **{loo['tuned_mean']:.3f}** | {pic} | "
                    f"{r['seconds']['total']:.0f} s |")
    reports = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    reports = [r for r in reports if r.get("format") == FORMAT and r.get("contrast")]
    if reports:
        rows += ["", "| goal | pictures showing it | plain: goal / other / AUROC | ensemble: goal / other / AUROC | "
                 "tuned: goal / other / AUROC |", "|---|---:|---|---|---|"]
        for r in reports:
            c = r["contrast"]
            cells = [f"{c[k]['goal_mean']:.3f} / {c[k]['other_mean']:.3f} / {c[k]['auroc']:.3f}"
                     for k in ("plain", "ensemble", "tuned")]
            rows.append(f"| {r['goal']} | {c['showing_goal']} of {c['pictures']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# --------------------------------------------------------------------------------------------------------------


def run(args) -> int:
    t_start = time.perf_counter()
    model = ModelDir(args.model)
    tokenizer = ClipTokenizer(model.tokenizer_json, model.context_length)
    tower = TextTower(model)
    templates = read_templates(args.templates)
    refs = image_files(args.references)
    k = len(refs)
    if k < 2:
        raise SystemExit(f"{args.references}: {k} reference(s); leave-one-out needs at least 2")
    failures = []

    def check(ok: bool, what: str):
        log(f"  [{'ok' if ok else 'FAILED'}] {what}")
        if not ok:
            failures.append(what)

    log(f"model {shown(model.root)}: text width {tower.width}, context {model.context_length}; goal {args.goal!r}, "
        f"K = {k}, M = {args.m}, {args.steps} steps, lr {args.lr}, seed {args.seed}")
    # 1. The interpreted text tower is the shipped graph.
    prompt = Prompt(tokenizer, tower, args.goal, args.m)
    log("checks of the text tower under autograd:")
    diff = graph_vs_onnx(tower, tokenizer, [args.goal] + [fill(t, args.goal) for t in templates], args.threads)
    check(diff < 1e-4, f"interpreter vs onnxruntime, the goal and its 80 template prompts: max abs diff {diff:.2e} "
          f"< 1e-4")
    ctx = (np.random.default_rng(args.seed + 1).standard_normal((args.m, tower.width)) * 0.3).astype(np.float32)
    emb = prompt.embeds(ctx)
    got = tower(prompt.ids, emb)
    ids_np = prompt.ids
    table_rows = tower.table[prompt.ids]
    cut = session(tower.cut.SerializeToString(), args.threads)
    diff_cut = float(np.abs(onnx_cut(tower, ids_np, emb, sess=cut) - got).max())
    check(diff_cut < 1e-4, f"interpreter vs onnxruntime on the cut graph, a random context: max abs diff "
          f"{diff_cut:.2e} < 1e-4")
    orig = session(tower.original.SerializeToString(), args.threads)
    feeds = {"input_ids": ids_np}
    if "attention_mask" in [i.name for i in orig.get_inputs()]:
        feeds["attention_mask"] = np.ones_like(ids_np)
    diff_orig = float(np.abs(onnx_cut(tower, ids_np, table_rows, sess=cut) - orig.run(None, feeds)[0]).max())
    check(diff_orig < 1e-5, f"cut graph fed the token table's rows vs the original graph: max abs diff "
          f"{diff_orig:.2e} < 1e-5")

    # 2. Figures before tuning.
    images = image_embeddings(model, refs, args.threads)
    plain_e = text_embeddings(tower, tokenizer, [args.goal], args.threads)[0]
    ens_e = ensemble_embedding(tower, tokenizer, args.goal, templates, args.threads)
    plain, ens = similarities(images, plain_e), similarities(images, ens_e)
    bound = similarities(images, mean_direction(images))
    log(f"references: plain {np.mean(plain):.4f}, ensemble {np.mean(ens):.4f}, image goal {np.mean(bound):.4f} "
        f"(mean cosine over {k})")

    # 3. Tune on all K.
    t0 = time.perf_counter()
    context, losses = tune(prompt, images, args.steps, args.lr, args.seed, desc=f"tuning {args.goal!r}",
                           progress=not args.quiet)
    t_tune = time.perf_counter() - t0
    tuned_e = np.asarray(prompt.embedding(context), np.float32)
    tuned = similarities(images, tuned_e)
    log(f"tuned in {t_tune:.1f} s: mean similarity {np.mean(tuned):.4f} (plain {np.mean(plain):.4f}, "
        f"ensemble {np.mean(ens):.4f})")

    # 4. Leave-one-out.
    t0 = time.perf_counter()
    loo, loo_losses = [], []
    for i in range(k):
        keep = [j for j in range(k) if j != i]
        c_i, l_i = tune(prompt, images[keep], args.steps, args.lr, args.seed,
                        desc=f"leave-one-out {i + 1}/{k}", progress=not args.quiet)
        e_i = np.asarray(prompt.embedding(c_i), np.float32)
        loo_losses.append(l_i)
        loo.append({"reference": refs[i].name, "plain": plain[i], "ensemble": ens[i],
                    "tuned": float(images[i] @ e_i), "image_goal": float(images[i] @ mean_direction(images[keep]))})
        log(f"  held out {refs[i].name}: tuned {loo[-1]['tuned']:.4f}, plain {plain[i]:.4f}, "
            f"ensemble {ens[i]:.4f}, image goal of the other {k - 1} {loo[-1]['image_goal']:.4f}")
    t_loo = time.perf_counter() - t0
    wins = sum(r["tuned"] > r["plain"] for r in loo)

    # 5. Optional pictures never tuned on (e.g. the Table 1 reference).
    holdout = None
    if args.holdout:
        files = image_files(args.holdout)
        h = image_embeddings(model, files, args.threads)
        holdout = {"files": [f.name for f in files], "plain": similarities(h, plain_e),
                   "ensemble": similarities(h, ens_e), "tuned": similarities(h, tuned_e)}
        log(f"hold-out pictures ({shown(args.holdout)}): plain {np.mean(holdout['plain']):.4f}, ensemble "
            f"{np.mean(holdout['ensemble']):.4f}, tuned {np.mean(holdout['tuned']):.4f}")

    contrast_figures = None
    if args.contrast:
        contrast_figures = contrast(model, args.contrast, args.goal,
                                    {"plain": plain_e, "ensemble": ens_e, "tuned": tuned_e}, args.threads)
        c = contrast_figures
        log(f"contrast on {c['pictures']} dataset pictures ({c['showing_goal']} show the goal): " + "; ".join(
            f"{k} {c[k]['goal_mean']:.3f} vs {c[k]['other_mean']:.3f} (gap {c[k]['gap']:.3f}, AUROC "
            f"{c[k]['auroc']:.3f})" for k in ("plain", "ensemble", "tuned")))

    # 6. Write.
    out = Path(args.out)
    plot_path = out.with_name(out.stem + "_loss.png")
    report_path = out.with_name(out.stem + ".json")
    fingerprint = model.fingerprint()
    metadata = {"format": FORMAT, "goal": args.goal, "m": args.m, "k": k, "steps": args.steps, "seed": args.seed,
                "lr": repr(args.lr), "clip_fingerprint": fingerprint,
                "similarity_tuned": f"{np.mean(tuned):.6f}", "similarity_plain": f"{np.mean(plain):.6f}",
                "similarity_ensemble": f"{np.mean(ens):.6f}"}
    write_prompt_file(out, tuned_e, context, metadata)
    plot(plot_path, args.goal, losses, loo_losses, float(np.mean(plain)), float(np.mean(ens)),
         float(np.mean(bound)), f"prompt tuning: {args.goal!r} on {model.root.name} (M={args.m}, K={k}, "
         f"lr {args.lr}, seed {args.seed})")

    # 7. Check the file and the verdicts.
    log("checks of the result:")
    tensors, meta = read_prompt_file(out)
    check(sorted(tensors) == ["context", "embedding"] and sorted(meta) == sorted(METADATA_KEYS)
          and meta["format"] == FORMAT and tensors["embedding"].dtype == np.float32
          and tensors["embedding"].shape == (images.shape[1],) and tensors["context"].shape == (args.m, tower.width),
          f"{out.name}: tensors embedding [{images.shape[1]}] and context [{args.m}, {tower.width}] f32, "
          f"metadata {', '.join(METADATA_KEYS)}")
    norm = float(np.linalg.norm(tensors["embedding"]))
    check(abs(norm - 1.0) < 1e-5, f"stored embedding is unit-norm ({norm:.7f})")
    stored_embeds = prompt.embeds(tensors["context"])
    again = onnx_cut(tower, ids_np, stored_embeds, sess=cut)[0]
    again /= np.linalg.norm(again)
    d_file = float(np.abs(again - tensors["embedding"]).max())
    check(d_file < 1e-5, f"stored embedding = onnxruntime's embedding of the stored context: max abs diff "
          f"{d_file:.2e} < 1e-5")
    check(np.mean(tuned) > np.mean(plain), f"tuned beats the plain text on the references: "
          f"{np.mean(tuned):.4f} > {np.mean(plain):.4f}")
    check(np.mean(tuned) > np.mean(ens), f"tuned beats the 80-template ensemble on the references: "
          f"{np.mean(tuned):.4f} > {np.mean(ens):.4f}")
    loo_t, loo_p = float(np.mean([r["tuned"] for r in loo])), float(np.mean([r["plain"] for r in loo]))
    check(loo_t > loo_p, f"leave-one-out: held-out references score higher tuned than plain on average "
          f"({loo_t:.4f} > {loo_p:.4f}; {wins} of {k} held-out references individually)")

    total = time.perf_counter() - t_start
    report = {
        "format": FORMAT, "goal": args.goal, "model": shown(model.root), "clip_fingerprint": fingerprint,
        "references": [shown(p) for p in refs], "m": args.m, "k": k, "steps": args.steps, "lr": args.lr,
        "seed": args.seed, "threads": args.threads, "goal_tokens": len(prompt.body),
        "checks": {"interpreter_vs_onnx_max_abs_diff": diff, "cut_graph_random_context_max_abs_diff": diff_cut,
                   "cut_graph_vs_original_max_abs_diff": diff_orig, "file_vs_onnx_max_abs_diff": d_file,
                   "failed": failures},
        "train": {"plain": float(np.mean(plain)), "ensemble": float(np.mean(ens)), "tuned": float(np.mean(tuned)),
                  "image_goal": float(np.mean(bound)), "per_reference": {"plain": plain, "ensemble": ens,
                                                                          "tuned": tuned}},
        "leave_one_out": {"k": k, "wins": wins, "tuned_mean": loo_t, "plain_mean": loo_p,
                          "ensemble_mean": float(np.mean([r["ensemble"] for r in loo])),
                          "image_goal_mean": float(np.mean([r["image_goal"] for r in loo])), "folds": loo},
        "holdout": holdout,
        "contrast": contrast_figures,
        "loss": {"first": losses[0], "last": losses[-1]},
        "seconds": {"tune": t_tune, "leave_one_out": t_loo, "total": total},
        "files": {"prompt": out.name, "loss_curve": plot_path.name},
        "versions": versions(),
    }
    report_path.write_text(json.dumps(report, indent=1) + "\n")
    log(f"wrote {shown(out)}, {plot_path.name}, {report_path.name} in {total:.1f} s")
    if failures:
        log(f"{len(failures)} check(s) FAILED")
        return 1
    log("all checks passed")
    return 0


def versions() -> dict:
    from importlib.metadata import version

    import onnx
    import onnxruntime

    return {"python": sys.version.split()[0], "autograd": version("autograd"), "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "snake-clip", help="CLIP model directory")
    ap.add_argument("--goal", help="the goal text, e.g. 'a green L'")
    ap.add_argument("--references", type=Path, help="folder of the K reference pictures of the goal")
    ap.add_argument("--out", type=Path, help="learned-prompt file to write (.safetensors)")
    ap.add_argument("--m", type=int, default=16, help="learned context vectors (M)")
    ap.add_argument("--steps", type=int, default=300, help="Adam steps (each leave-one-out run takes as many)")
    ap.add_argument("--lr", type=float, default=0.01, help="Adam learning rate")
    ap.add_argument("--seed", type=int, default=0, help="seed of the context's init")
    ap.add_argument("--holdout", type=Path, help="pictures (folder or file) to score but never tune on")
    ap.add_argument("--contrast", type=Path,
                    help="a `snake-ppo dataset` folder: also score its pictures that show the goal (by caption) "
                         "against the others")
    ap.add_argument("--templates", type=Path, default=TEMPLATES_FILE, help="the 80 ImageNet templates")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime threads (numpy's BLAS runs on one)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--table", type=Path, help="print a markdown table of the JSON reports in this folder; exit")
    args = ap.parse_args(argv)
    if args.table:
        print(table(args.table))
        return 0
    if not (args.goal and args.references and args.out):
        ap.error("--goal, --references and --out are required")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
