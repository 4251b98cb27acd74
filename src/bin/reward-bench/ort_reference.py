"""The plain reference for reward-bench: one Python onnxruntime session, vision batch 32.

reward-bench runs this between its own windows (same model, same threads, same spinning) and
reports the server's throughput as a share of it as well as of its own raw session. Prints one
JSON line: {"items_per_second": ..., "p50_ms": ..., "calls": ...}.

    python ort_reference.py VISION_ONNX THREADS SPINNING SECONDS BATCH
"""

import json
import sys
import time

import numpy as np
import onnxruntime as ort

path, threads, spinning, seconds, batch = sys.argv[1:6]
options = ort.SessionOptions()
options.intra_op_num_threads = int(threads)
options.inter_op_num_threads = 1
options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning == "true" else "0")
session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
inp = session.get_inputs()[0]
size = inp.shape[-1] if isinstance(inp.shape[-1], int) else 224
x = np.random.default_rng(0).standard_normal((int(batch), 3, size, size)).astype(np.float32)
session.run(None, {inp.name: x})
times = []
started = time.perf_counter()
while time.perf_counter() - started < float(seconds) or len(times) < 3:
    t = time.perf_counter()
    session.run(None, {inp.name: x})
    times.append(time.perf_counter() - t)
elapsed = time.perf_counter() - started
times.sort()
print(json.dumps({
    "items_per_second": len(times) * int(batch) / elapsed,
    "p50_ms": times[len(times) // 2] * 1e3,
    "calls": len(times),
}))
