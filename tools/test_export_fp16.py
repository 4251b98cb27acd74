#!/usr/bin/env python3
"""Offline, torch-free test of the fp16 twins: `tools/export_clip.py --fp16-only MODEL_DIR`.

    tools/.venv/bin/python tools/test_export_fp16.py      # or: python -m pytest tools/test_export_fp16.py

Needs only onnx, onnxconverter-common, onnxruntime and numpy (torch and transformers are blocked in the command
line's process, so a stray import fails the test). It checks, on copies of the committed models:
- the command line adds `onnx/*_fp16.onnx` to a copy of tiny-clip's fp32 files, byte-identical to the committed
  twins (so `models/tiny-clip` stays reproducible), about half the fp32 size, and reports cosines >= 0.999;
- the twins keep the fp32 graphs' input and output names, element types (f32 / i64) and dynamic axes, are
  self-contained and store their weights in float16;
- fresh inputs (batches 1 and 3, rows of 2 to 77 tokens, 49407- and 0-padding) give rows within cosine 0.999 of
  fp32, on tiny-clip and on snake-clip (trained weights);
- `check_fp16` rejects a twin that is not the fp32 graph's, and a failed check leaves no twin behind;
- the command line refuses `--fp16-only` together with SRC/OUT.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
sys.path.insert(0, str(TOOLS))

import export_clip  # noqa: E402

TINY = REPO / "models" / "tiny-clip"
SNAKE = REPO / "models" / "snake-clip"
FP32_FILES = ["config.json", "preprocessor_config.json", "tokenizer.json", "onnx/vision_model.onnx",
              "onnx/text_model.onnx"]
START, END = export_clip.START_OF_TEXT, export_clip.END_OF_TEXT

# Runs export_clip.py's command line with torch and transformers made unimportable.
NO_TORCH = (
    "import runpy, sys\n"
    "for name in ('torch', 'transformers'):\n"
    "    sys.modules[name] = None\n"
    "sys.argv = [sys.argv[1]] + sys.argv[2:]\n"
    "runpy.run_path(sys.argv[0], run_name='__main__')\n"
)


def _copy_fp32(src: Path, dst: Path) -> Path:
    (dst / "onnx").mkdir(parents=True, exist_ok=True)
    for name in FP32_FILES:
        shutil.copy(src / name, dst / name)
    return dst


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, str(TOOLS / "export_clip.py"), *args],
                          capture_output=True, text=True)


def _session(path: Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _min_cosine(a, b) -> float:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return float(np.min(np.sum(a * b, axis=1)))


def test_fp16_only_reproduces_the_committed_tiny_clip_twins_without_torch():
    with tempfile.TemporaryDirectory() as tmp:
        model = _copy_fp32(TINY, Path(tmp) / "tiny")
        report = Path(tmp) / "report.json"
        run = _cli("--fp16-only", str(model), "--report", str(report))
        assert run.returncode == 0, run.stdout + run.stderr
        assert "all checks passed" in run.stdout, run.stdout
        figures = json.loads(report.read_text())
        assert set(figures) == {"vision_model_fp16 cosine to float", "text_model_fp16 cosine to float"}, figures
        assert min(figures.values()) >= export_clip.FP16_MIN_COSINE, figures
        for tower in ("vision", "text"):
            twin = model / "onnx" / f"{tower}_model_fp16.onnx"
            ratio = twin.stat().st_size / (model / "onnx" / f"{tower}_model.onnx").stat().st_size
            assert 0.4 < ratio < 0.6, (tower, ratio)
            committed = TINY / "onnx" / twin.name
            assert twin.read_bytes() == committed.read_bytes(), \
                f"{committed} differs from what --fp16-only writes: rerun it on models/tiny-clip"
        assert sorted(p.name for p in (model / "onnx").iterdir()) == sorted(
            ["vision_model.onnx", "text_model.onnx", "vision_model_fp16.onnx", "text_model_fp16.onnx"])


def _value_infos(graph_values):
    import onnx

    out = []
    for v in graph_values:
        t = v.type.tensor_type
        dims = [d.dim_param if d.dim_param else d.dim_value for d in t.shape.dim]
        out.append((v.name, onnx.TensorProto.DataType.Name(t.elem_type), [d if isinstance(d, int) else "dyn"
                                                                           for d in dims]))
    return out


def test_twins_keep_inputs_outputs_and_axes_and_store_float16_weights():
    import onnx

    for tower in ("vision", "text"):
        full = onnx.load(str(TINY / "onnx" / f"{tower}_model.onnx"))
        half = onnx.load(str(TINY / "onnx" / f"{tower}_model_fp16.onnx"), load_external_data=False)
        onnx.checker.check_model(half)
        assert _value_infos(half.graph.input) == _value_infos(full.graph.input), tower
        assert _value_infos(half.graph.output) == _value_infos(full.graph.output), tower
        batch = [d.dim_param for d in half.graph.input[0].type.tensor_type.shape.dim][0]
        assert batch, f"{tower}: the batch axis must stay dynamic"
        assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in half.graph.initializer), tower
        sizes = {}
        for t in half.graph.initializer:
            name = onnx.TensorProto.DataType.Name(t.data_type)
            sizes[name] = sizes.get(name, 0) + int(np.prod(t.dims))
        assert sizes.get("FLOAT16", 0) > 0.99 * sum(sizes.values()), (tower, sizes)


def _check_against_fp32(model: Path):
    rng = np.random.default_rng(11)
    for tower in ("vision", "text"):
        full = _session(model / "onnx" / f"{tower}_model.onnx")
        half = _session(model / "onnx" / f"{tower}_model_fp16.onnx")
        if tower == "vision":
            size = full.get_inputs()[0].shape[2]
            feeds = [{"pixel_values": rng.standard_normal((n, 3, size, size)).astype(np.float32)} for n in (1, 3)]
        else:
            feeds = []
            for lengths in ([2], [3, 9, 77]):
                rows = export_clip._random_rows(rng, lengths, START)
                for pad, length in ((END, max(lengths)), (0, 77)):
                    ids, mask = export_clip._pad(rows, length, pad)
                    feeds.append({"input_ids": ids, "attention_mask": mask})
        for feed in feeds:
            a, b = full.run(None, feed)[0], half.run(None, feed)[0]
            assert b.dtype == np.float32 and b.shape == a.shape, (b.dtype, b.shape, a.shape)
            assert _min_cosine(a, b) >= 0.999, (model.name, tower, _min_cosine(a, b))


def test_tiny_clip_twins_match_fp32_on_fresh_inputs():
    _check_against_fp32(TINY)


def test_snake_clip_twins_match_fp32_on_fresh_inputs():
    """Trained weights: snake-clip's twins are made here (they are not committed)."""
    with tempfile.TemporaryDirectory() as tmp:
        model = _copy_fp32(SNAKE, Path(tmp) / "snake")
        report = export_clip.add_fp16(model)
        assert min(report.values()) >= export_clip.FP16_MIN_COSINE, report
        _check_against_fp32(model)


def test_check_fp16_rejects_a_twin_of_another_graph_and_leaves_no_twin():
    import onnx
    from onnx import numpy_helper

    with tempfile.TemporaryDirectory() as tmp:
        model = _copy_fp32(TINY, Path(tmp) / "tiny")
        export_clip.add_fp16(model)
        # A vision twin made from a graph whose weights were changed: same inputs and outputs, other numbers.
        graph = onnx.load(str(model / "onnx" / "vision_model.onnx"))
        rng = np.random.default_rng(3)
        for i, t in enumerate(graph.graph.initializer):
            w = numpy_helper.to_array(t)
            if w.dtype == np.float32 and w.ndim == 2:
                graph.graph.initializer[i].CopyFrom(
                    numpy_helper.from_array(rng.standard_normal(w.shape).astype(np.float32), t.name))
        other = Path(tmp) / "other.onnx"
        onnx.save(graph, str(other))
        export_clip.to_fp16(other, model / "onnx" / "vision_model_fp16.onnx")
        try:
            export_clip.check_fp16(model)
        except export_clip.ExportCheckError as err:
            assert "vision_model_fp16.onnx" in str(err) and "cosine" in str(err), err
        else:
            raise AssertionError("check_fp16 accepted a twin of another graph")

        # add_fp16 removes both twins when its check fails.
        real_check = export_clip.check_fp16

        def failing(out_dir, seed=0):
            raise export_clip.ExportCheckError("forced")

        export_clip.check_fp16 = failing
        try:
            export_clip.add_fp16(model)
        except export_clip.ExportCheckError:
            pass
        else:
            raise AssertionError("add_fp16 swallowed a failed check")
        finally:
            export_clip.check_fp16 = real_check
        assert not list((model / "onnx").glob("*_fp16.onnx")), list((model / "onnx").iterdir())


def test_the_command_line_refuses_mixed_modes():
    for args in (["--fp16-only", str(TINY), "src"], ["--fp16-only", str(TINY), "--quantize"], []):
        run = _cli(*args)
        assert run.returncode == 2, (args, run.returncode, run.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        run = _cli("--fp16-only", tmp)
        assert run.returncode == 1 and "vision_model.onnx is missing" in run.stderr, run.stdout + run.stderr


if __name__ == "__main__":
    import selftest

    sys.exit(selftest.run(globals()))
