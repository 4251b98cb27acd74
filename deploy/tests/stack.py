"""A real monitoring stack on loopback: reward-server, a Prometheus scraping it, and the PromQL of
the dashboard and the alert rules.

The dashboard and the rules are only worth something if their expressions are valid and find the
series the server really exports, so the tests (and render_preview.py, which draws docs/deployment.md's
picture) run Debian's `prometheus` against the real binary and ask its query API. Prometheus
gets a throwaway config, data directory and port; it scrapes every second.
"""

from __future__ import annotations

import copy
import fnmatch
import hashlib
import json
import os
import re
import struct
import shutil
import subprocess
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from reward_client.testing import LocalServer, free_port, repo_root, wait_for

REPO = repo_root(__file__)
MODEL = REPO / "models" / "tiny-clip"
# A head trained on tiny-clip (plumbing only), so the reward-head series exist.
HEAD = MODEL / "heads" / "synth" / "head.safetensors"
DASHBOARD = REPO / "deploy" / "grafana" / "reward-server.json"
ALERTS = REPO / "deploy" / "prometheus" / "alerts.yml"
ALERTS_TEST = REPO / "deploy" / "prometheus" / "alerts_test.yml"
RATE_INTERVAL = "15s"
"""What Grafana's $__rate_interval stands for here (at least 4 scrapes of 1 s)."""


def server_binary() -> Path:
    """The reward-server binary: REWARD_SERVER_BIN, else the debug build."""
    path = Path(os.environ.get("REWARD_SERVER_BIN", REPO / "target" / "debug" / "reward-server"))
    return path if path.is_absolute() else REPO / path


def model_fingerprint(model: Path = MODEL) -> str:
    """The server's fingerprint of `model`: SHA-256 over its vision graph, text graph and
    tokenizer, in that order (src/model_dir.rs)."""
    digest = hashlib.sha256()
    for name in ("onnx/vision_model.onnx", "onnx/text_model.onnx", "tokenizer.json"):
        digest.update((model / name).read_bytes())
    return digest.hexdigest()


def write_learned_prompt(path: Path, embedding: list[float], goal: str, model: Path = MODEL) -> Path:
    """A learned-prompt file (the safetensors layout tools/tune_prompt.py writes) for `model`,
    with no context vectors: plumbing, so the prompt series exist in the stack's metrics."""
    data = struct.pack(f"<{len(embedding)}f", *embedding)
    header = {
        "embedding": {"dtype": "F32", "shape": [len(embedding)], "data_offsets": [0, len(data)]},
        "context": {"dtype": "F32", "shape": [0, 0], "data_offsets": [len(data), len(data)]},
        "__metadata__": {
            "format": "reward-server learned prompt v1",
            "goal": goal,
            "m": "0",
            "k": "0",
            "clip_fingerprint": model_fingerprint(model),
        },
    }
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return path


def start_server(*args: str) -> LocalServer:
    """reward-server on tiny-clip with its reward head and a plumbing learned prompt, free
    loopback ports, one intra-op thread, and `args`."""
    head = ["--head", f"synth={HEAD.relative_to(REPO)}"]
    prompt_dir = Path(tempfile.mkdtemp(prefix="reward-prompt-"))
    prompt = write_learned_prompt(prompt_dir / "plumbing.safetensors", [1.0] * 32, "a robot")
    return LocalServer(
        server_binary(),
        MODEL,
        args=["--threads", "1", *head, "--prompt", f"plumbing={prompt}", *args],
        cwd=REPO,
    ).start()


@dataclass(frozen=True)
class Query:
    """One PromQL expression and where it comes from (a panel target or an alert rule)."""

    source: str
    expr: str


def dashboard_queries(path: Path = DASHBOARD) -> list[Query]:
    """Every target expression of the dashboard, with $__rate_interval filled in and the
    instance and pod variables at "All" (`.*`, which also matches a series without the label)."""
    dashboard = json.loads(path.read_text())
    queries = []
    for panel in dashboard["panels"]:
        for target in panel.get("targets", []):
            expr = target["expr"].replace("$__rate_interval", RATE_INTERVAL)
            expr = expr.replace("$instance", ".*").replace("$pod", ".*")
            queries.append(Query(f"{panel['title']} [{target['refId']}]", expr))
    return queries


def alert_rules(path: Path = ALERTS) -> list[dict[str, Any]]:
    """The alerting rules of a rules file."""
    groups = yaml.safe_load(path.read_text())["groups"]
    return [rule for group in groups for rule in group["rules"] if "alert" in rule]


_COMPARISONS = (">=", "<=", "==", "!=", ">", "<")


def split_threshold(expr: str) -> tuple[str, str]:
    """(signal, "op threshold") of an expression `signal op threshold`, split at its last
    top-level comparison; raises ValueError when there is none."""
    depth, quote, cut = 0, "", -1
    i = 0
    while i < len(expr):
        c = expr[i]
        if quote:
            if c == "\\":
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'`":
            quote = c
        elif c in "([{":
            depth += 1
        elif c in ")]}":
            depth -= 1
        elif depth == 0:
            op = next((o for o in _COMPARISONS if expr.startswith(o, i)), "")
            if op:
                cut = i
                i += len(op) - 1
        i += 1
    if cut < 0:
        raise ValueError(f"no top-level comparison in {expr!r}")
    return expr[:cut].strip(), expr[cut:].strip()


def promtool(*args: str) -> subprocess.CompletedProcess[str]:
    """Runs promtool with `args`."""
    binary = shutil.which("promtool")
    if binary is None:
        raise FileNotFoundError("promtool is not installed (Debian package `prometheus`)")
    return subprocess.run([binary, *args], capture_output=True, text=True, timeout=60)


class Prometheus:
    """A Prometheus process on a free loopback port, scraping `metrics_url` every second."""

    def __init__(self, metrics_url: str, rule_files: list[Path] | None = None) -> None:
        self.binary = shutil.which("prometheus")
        if self.binary is None:
            raise FileNotFoundError("prometheus is not installed (Debian package `prometheus`)")
        self.workdir = Path(tempfile.mkdtemp(prefix="reward-prometheus-"))
        target = urllib.parse.urlparse(metrics_url)
        config = {
            "global": {
                "scrape_interval": "1s",
                "scrape_timeout": "1s",
                "evaluation_interval": "1s",
            },
            "rule_files": [str(p) for p in rule_files or []],
            "scrape_configs": [
                {
                    "job_name": "reward-server",
                    "metrics_path": target.path,
                    "static_configs": [{"targets": [target.netloc]}],
                }
            ],
        }
        self.config = self.workdir / "prometheus.yml"
        self.config.write_text(yaml.safe_dump(config))
        self.url = ""
        self._process: subprocess.Popen[bytes] | None = None
        self._log = open(self.workdir / "prometheus.log", "wb")

    def start(self, timeout: float = 30.0) -> Prometheus:
        """Starts Prometheus and waits until it is ready."""
        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        assert self.binary is not None
        self._process = subprocess.Popen(
            [
                self.binary,
                f"--config.file={self.config}",
                f"--storage.tsdb.path={self.workdir / 'data'}",
                f"--web.listen-address=127.0.0.1:{port}",
                "--storage.tsdb.retention.time=1h",
                "--log.level=warn",
            ],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        if not wait_for(self._ready, timeout):
            self.stop()
            raise RuntimeError(f"prometheus did not become ready:\n{self.log()[-4000:]}")
        return self

    def _ready(self) -> bool:
        if self._process is not None and self._process.poll() is not None:
            raise RuntimeError(f"prometheus exited:\n{self.log()[-4000:]}")
        try:
            with urllib.request.urlopen(f"{self.url}/-/ready", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    def log(self) -> str:
        """What Prometheus logged."""
        self._log.flush()
        return (self.workdir / "prometheus.log").read_text(errors="replace")

    def api(self, path: str, **params: Any) -> dict[str, Any]:
        """GET /api/v1/<path>; returns the JSON body, errors included (status "error")."""
        url = f"{self.url}/api/v1/{path}?{urllib.parse.urlencode(params)}"
        try:
            with urllib.request.urlopen(url, timeout=30) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            return json.loads(e.read())

    def query(self, expr: str, at: float | None = None) -> dict[str, Any]:
        """An instant query."""
        params: dict[str, Any] = {"query": expr}
        if at is not None:
            params["time"] = at
        return self.api("query", **params)

    def query_range(self, expr: str, start: float, end: float, step: float = 1.0) -> dict[str, Any]:
        """A range query."""
        return self.api("query_range", query=expr, start=start, end=end, step=step)

    def wait_for_scrape_after(self, moment: float, timeout: float = 20.0) -> bool:
        """Waits until the reward-server target has been scraped after `moment` (unix time)."""

        def scraped() -> bool:
            result = self.query('timestamp(up{job="reward-server"} == 1)')["data"]["result"]
            return bool(result) and float(result[0]["value"][1]) > moment

        return wait_for(scraped, timeout, interval=0.25)

    def stop(self) -> None:
        """Stops Prometheus and removes its data."""
        process, self._process = self._process, None
        if process is not None and process.poll() is None:
            process.terminate()
            try:
                process.wait(15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self._log.close()
        shutil.rmtree(self.workdir, ignore_errors=True)


def finite_points(result: dict[str, Any]) -> int:
    """How many finite sample values a query or query_range answer holds."""
    points = 0
    for series in result.get("data", {}).get("result", []):
        values = series.get("values") or [series.get("value")]
        for _, value in filter(None, values):
            if value not in ("NaN", "+Inf", "-Inf"):
                points += 1
    return points


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs of a Dockerfile, continuation lines joined, comments dropped."""
    lines, current = [], ""
    for raw in path.read_text().splitlines():
        if not current and (not raw.strip() or raw.lstrip().startswith("#")):
            continue
        current += raw.rstrip("\\").strip() + " "
        if not raw.endswith("\\"):
            lines.append(current.strip())
            current = ""
    return [
        (line.split(None, 1)[0].upper(), line.split(None, 1)[1] if " " in line else "")
        for line in lines
    ]


def ignored_by(path: str, ignore_file: Path) -> bool:
    """Whether a build context's ignore file excludes `path` (last matching rule wins)."""
    result = False
    for rule in ignore_file.read_text().splitlines():
        rule = rule.strip()
        if not rule or rule.startswith("#"):
            continue
        negate = rule.startswith("!")
        pattern = rule.lstrip("!").rstrip("/")
        if fnmatch.fnmatch(path, pattern) or path.startswith(pattern + "/"):
            result = not negate
    return result


def container(deployment: dict) -> dict:
    """The reward-server container of a Deployment."""
    return deployment["spec"]["template"]["spec"]["containers"][0]


def container_env(deployment: dict) -> dict[str, str | None]:
    """The reward-server container's environment, name to value."""
    return {e["name"]: e.get("value") for e in container(deployment)["env"]}


# ---------------------------------------------------------------------------------------------
# kustomize, as far as deploy/k8s* use it


KUSTOMIZE_FIELDS = {"apiVersion", "kind", "resources", "components", "patches", "images", "labels"}
"""The kustomization fields the renderer below understands; any other makes it fail."""

# The strategic-merge keys of the lists of a Deployment that have one (Kubernetes' OpenAPI
# `x-kubernetes-patch-merge-key`), by their path with list indices left out. Lists not named here
# are replaced whole by a strategic-merge patch, as Kubernetes' own (tolerations among them).
_POD = ("spec", "template", "spec")
SMP_MERGE_KEYS: dict[tuple[str, ...], str] = {
    _POD + ("volumes",): "name",
    _POD + ("imagePullSecrets",): "name",
    **{
        _POD + (containers, *field): key
        for containers in ("containers", "initContainers")
        for field, key in (((), "name"), (("env",), "name"), (("volumeMounts",), "mountPath"),
                           (("ports",), "containerPort"))
    },
}


def strategic_merge(original: Any, patch: Any, path: tuple[str, ...] = ()) -> Any:
    """`patch` merged into `original` the way kustomize merges a strategic-merge patch of a
    Deployment: maps key by key, a null deleting its key; lists with a merge key (SMP_MERGE_KEYS)
    item by item, the patch's items first in its order (merged with the original's of the same
    key), then the original's other items in theirs; every other list and value replaced. Patch
    directives (`$patch`, `$setElementOrder`, ...) are not supported and raise ValueError."""
    if isinstance(patch, dict):
        directives = [k for k in patch if str(k).startswith("$")]
        if directives:
            raise ValueError(f"{'.'.join(path)}: patch directives {directives} are not supported")
        merged = dict(original) if isinstance(original, dict) else {}
        for key, value in patch.items():
            if value is None:
                merged.pop(key, None)
            else:
                merged[key] = strategic_merge(merged.get(key), value, (*path, key))
        return merged
    if isinstance(patch, list):
        key = SMP_MERGE_KEYS.get(path)
        if key is None:
            return [strategic_merge(None, item, path) for item in patch]
        before = original if isinstance(original, list) else []
        by_key = {item[key]: item for item in before}
        patched = [strategic_merge(by_key.get(item[key]), item, path) for item in patch]
        named = {item[key] for item in patch}
        return patched + [item for item in before if item[key] not in named]
    return patch


def _selected(resource: dict, target: dict) -> bool:
    """Whether a patch's target selects `resource` (by kind and name, all that is used here)."""
    unknown = set(target) - {"kind", "name"}
    if unknown:
        raise ValueError(f"patch target fields {sorted(unknown)} are not supported")
    names = {"kind": resource["kind"], "name": resource["metadata"]["name"]}
    return all(names[field] == value for field, value in target.items())


def _apply_patch(resources: list[dict], root: Path, entry: dict) -> None:
    """Applies one `patches` entry (a file: a JSON patch when it holds a list, else a
    strategic-merge patch) to the resources it targets, in place. A patch that selects nothing
    raises: kustomize skips a targeted one silently, but here that is a broken component."""
    unknown = set(entry) - {"path", "target"}
    if unknown:
        raise ValueError(f"{root}: patch fields {sorted(unknown)} are not supported")
    import jsonpatch  # only the deployment tests have it

    patch = yaml.safe_load((root / entry["path"]).read_text())
    target = entry.get("target")
    if target is None:
        if isinstance(patch, list):
            raise ValueError(f"{root / entry['path']}: a JSON patch needs a target")
        target = {"kind": patch["kind"], "name": patch["metadata"]["name"]}
    selected = [i for i, r in enumerate(resources) if _selected(r, target)]
    if not selected:
        raise ValueError(f"{root / entry['path']}: no resource matches {target}")
    for i in selected:
        if not isinstance(patch, list) and resources[i]["kind"] != "Deployment":
            raise ValueError(f"{root / entry['path']}: merge keys are only known for Deployments")
        if isinstance(patch, list):
            resources[i] = jsonpatch.apply_patch(resources[i], patch)
        else:
            # The patch's own type and name only say what it is for: the target's are kept.
            body = {k: v for k, v in patch.items() if k not in ("apiVersion", "kind", "metadata")}
            metadata = {k: v for k, v in patch.get("metadata", {}).items() if k != "name"}
            if metadata:
                body["metadata"] = metadata
            resources[i] = strategic_merge(resources[i], body)


def _apply_labels(resources: list[dict], root: Path, entry: dict) -> None:
    """Applies one `labels` entry: its pairs on every resource's metadata.labels (the only
    placement used here: includeSelectors and includeTemplates false)."""
    if entry.get("includeSelectors", False) or entry.get("includeTemplates", False):
        raise ValueError(f"{root}: labels on selectors or templates are not supported")
    for resource in resources:
        resource.setdefault("metadata", {}).setdefault("labels", {}).update(entry["pairs"])


def _apply_image(resources: list[dict], root: Path, entry: dict) -> None:
    """Applies one `images` entry (name, newName, newTag) to the containers of the
    resources' pod templates whose image is `name`, with or without a tag."""
    unknown = set(entry) - {"name", "newName", "newTag"}
    if unknown:
        raise ValueError(f"{root}: image fields {sorted(unknown)} are not supported")
    for resource in resources:
        pod = resource.get("spec", {}).get("template", {}).get("spec", {})
        for c in pod.get("containers", []) + pod.get("initContainers", []):
            if "@" in c["image"]:
                raise ValueError(f"{c['image']}: image digests are not supported")
            # The tag is after the last colon, unless that colon is a registry's port.
            name, colon, tag = c["image"].rpartition(":")
            if not colon or "/" in tag:
                name, tag = c["image"], ""
            if name == entry["name"]:
                tag = entry.get("newTag", tag)
                c["image"] = entry.get("newName", name) + (f":{tag}" if tag else "")


def _accumulate(root: Path, resources: list[dict], kind: str) -> list[dict]:
    """kustomize's accumulation of the kustomization in `root` onto `resources`: its resources
    (files, or directories built on their own), then its components in order (each applied to
    everything accumulated so far), then its own patches in order, labels and images."""
    k = yaml.safe_load((root / "kustomization.yaml").read_text())
    if k.get("kind", "Kustomization") != kind:
        raise ValueError(f"{root}: a {k.get('kind', 'Kustomization')} where a {kind} belongs")
    unknown = set(k) - KUSTOMIZE_FIELDS
    if unknown:
        raise ValueError(f"{root}: kustomization fields {sorted(unknown)} are not supported")
    for entry in k.get("resources", []):
        path = root / entry
        if path.is_dir():
            resources += kustomize_build(path)
        else:
            resources += [d for d in yaml.safe_load_all(path.read_text()) if d]
    for entry in k.get("components", []):
        resources = _accumulate(root / entry, resources, "Component")
    for entry in k.get("patches", []):
        _apply_patch(resources, root, entry)
    for entry in k.get("labels", []):
        _apply_labels(resources, root, entry)
    for entry in k.get("images", []):
        _apply_image(resources, root, entry)
    return resources


def kustomize_build(root: Path) -> list[dict]:
    """What `kubectl kustomize root` renders, for the fields deploy/k8s* use (KUSTOMIZE_FIELDS;
    anything else raises instead of being ignored), in the order the resources are listed rather
    than kustomize's order by kind."""
    return _accumulate(root, [], "Kustomization")


def apply_component(resources: list[dict], root: Path) -> list[dict]:
    """The component in `root` applied to `resources`, as an overlay listing it would."""
    return _accumulate(root, copy.deepcopy(resources), "Component")


def kubectl_kustomize(root: Path) -> list[dict] | None:
    """`kubectl kustomize root`, parsed; None when kubectl is not installed."""
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        return None
    out = subprocess.run(
        [kubectl, "kustomize", str(root)], capture_output=True, text=True, check=True
    ).stdout
    return [d for d in yaml.safe_load_all(out) if d]


def by_kind(docs: list[dict]) -> dict[tuple[str, str], dict]:
    """Rendered resources by (kind, name); raises on a duplicate."""
    out: dict[tuple[str, str], dict] = {}
    for doc in docs:
        key = (doc["kind"], doc["metadata"]["name"])
        assert key not in out, f"{key} rendered twice"
        out[key] = doc
    return out


def rendered_deployment(docs: list[dict]) -> dict:
    """The one Deployment of a render."""
    (deployment,) = [d for d in docs if d["kind"] == "Deployment"]
    return deployment


# ---------------------------------------------------------------------------------------------
# ONNX Runtime wheels' libraries and throwaway overlays


def wheel_library(venv: Path) -> Path | None:
    """The libonnxruntime.so.* of the onnxruntime wheel installed in `venv` (relative to the
    repository), found as the Makefile's OPENVINO_LIB is; None when there is none."""
    capi = "lib/python3*/site-packages/onnxruntime/capi"
    found = sorted((REPO / venv).glob(f"{capi}/libonnxruntime.so.*"))
    return found[0] if found else None


def makefile_variable(name: str) -> str:
    """The default of a `NAME ?= value` line of the Makefile."""
    match = re.search(rf"^{name} \?= (\S+)$", (REPO / "Makefile").read_text(), flags=re.M)
    if match is None:
        raise KeyError(f"the Makefile sets no {name} ?= ...")
    return match.group(1)


def overlay_of(tmp_path: Path, components: list[str], name: str = "overlay") -> Path:
    """An overlay `resources: [../k8s]` with `components` (names under deploy/components), over
    copies of deploy/k8s and deploy/components in tmp_path, as a user's own overlay would be."""
    if not (tmp_path / "k8s").exists():
        shutil.copytree(REPO / "deploy" / "k8s", tmp_path / "k8s")
        shutil.copytree(REPO / "deploy" / "components", tmp_path / "components")
    overlay = tmp_path / name
    overlay.mkdir()
    k = {
        "apiVersion": "kustomize.config.k8s.io/v1beta1",
        "kind": "Kustomization",
        "resources": ["../k8s"],
        "components": [f"../components/{c}" for c in components],
    }
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump(k, sort_keys=False))
    return overlay
