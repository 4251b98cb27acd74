"""The overlays as kustomize renders them: deploy/k8s-gpu, deploy/k8s-secure and
deploy/k8s-secure-gpu are the base plus kustomize Components (deploy/components/gpu and
deploy/components/secure), which stack in either order.

stack.kustomize_build renders them here (resources, then components in order, then each
kustomization's patches, labels and images, as kustomize does); where kubectl is installed its
render must be the same. k8s-gpu and k8s-secure must keep rendering what they did when they were
single-patch overlays (deploy/tests/renders/, frozen from `kubectl kustomize` then): the same
Deployment, down to the order of its env, so that moving to components rolls no pods.
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import pytest
import yaml
from stack import (
    REPO,
    by_kind,
    container,
    kubectl_kustomize,
    kustomize_build,
    rendered_deployment,
    strategic_merge,
)

DEPLOY = REPO / "deploy"
OVERLAYS = {
    "k8s-gpu": ["../components/gpu"],
    "k8s-secure": ["../components/secure"],
    "k8s-secure-gpu": ["../components/gpu", "../components/secure"],
}
COMPONENTS = ("gpu", "secure")
FROZEN = DEPLOY / "tests" / "renders"


def kustomization(path: Path) -> dict:
    return yaml.safe_load((path / "kustomization.yaml").read_text())


def frozen(overlay: str) -> list[dict]:
    """The overlay's render as frozen in deploy/tests/renders."""
    return [d for d in yaml.safe_load_all((FROZEN / f"{overlay}.yaml").read_text()) if d]


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_each_overlay_is_the_base_plus_components(overlay: str) -> None:
    k = kustomization(DEPLOY / overlay)
    assert (k["apiVersion"], k["kind"]) == ("kustomize.config.k8s.io/v1beta1", "Kustomization")
    assert k["resources"] == ["../k8s"]
    assert k["components"] == OVERLAYS[overlay]
    # Everything the overlay changes is a component's, so any other overlay can reuse it.
    assert set(k) == {"apiVersion", "kind", "resources", "components"}


@pytest.mark.parametrize("name", COMPONENTS)
def test_the_components_are_components_patching_the_deployment(name: str) -> None:
    root = DEPLOY / "components" / name
    k = kustomization(root)
    assert (k["apiVersion"], k["kind"]) == ("kustomize.config.k8s.io/v1alpha1", "Component")
    assert "resources" not in k, "a component adds to what an overlay has, never resources"
    for entry in k["patches"]:
        patch = yaml.safe_load((root / entry["path"]).read_text())
        assert entry["target"] == {"kind": "Deployment", "name": "reward-server"}
        if isinstance(patch, list):
            # A JSON patch only appends to lists (`/-`) or changes a value it has tested, so
            # another component's appended entries never shift what it changes.
            for i, op in enumerate(patch):
                assert op["op"] in ("add", "replace", "test"), op
                if op["op"] == "add" and op["path"].split("/")[-2] in ("env", "volumes"):
                    assert op["path"].endswith("/-"), op
                if op["op"] == "replace":
                    assert patch[i - 1]["op"] == "test", op
        else:
            # Never env: a strategic merge would move the variables it names to the front of
            # the list, and so change the pod template of a running Deployment.
            assert (patch["kind"], patch["metadata"]["name"]) == ("Deployment", "reward-server")
            (c,) = patch["spec"]["template"]["spec"]["containers"]
            assert c["name"] == "reward-server" and "env" not in c


@pytest.mark.parametrize("overlay", ["k8s", *OVERLAYS])
def test_the_renderer_renders_what_kubectl_kustomize_does(overlay: str) -> None:
    rendered = kubectl_kustomize(DEPLOY / overlay)
    if rendered is None:
        pytest.skip("kubectl is not installed (stack.kustomize_build renders alone)")
    assert by_kind(kustomize_build(DEPLOY / overlay)) == by_kind(rendered)


@pytest.mark.parametrize("overlay", ["k8s-gpu", "k8s-secure"])
def test_the_gpu_and_secure_overlays_render_as_before_the_components(overlay: str) -> None:
    refreeze = f"if the change is meant, refreeze {FROZEN / overlay}.yaml (see its header)"
    expected = by_kind(frozen(overlay))
    assert by_kind(kustomize_build(DEPLOY / overlay)) == expected, refreeze
    rendered = kubectl_kustomize(DEPLOY / overlay)
    if rendered is not None:
        assert by_kind(rendered) == expected, refreeze
    # The frozen render is the base's, changed only in the Deployment.
    base = by_kind(kustomize_build(DEPLOY / "k8s"))
    assert {k: v for k, v in expected.items() if k[0] != "Deployment"} == {
        k: v for k, v in base.items() if k[0] != "Deployment"
    }


def test_the_secure_gpu_overlay_makes_both_overlays_changes_together() -> None:
    # k8s-secure-gpu has no earlier render: it must be exactly the two frozen renders' changes
    # to the base, together (the details of each are checked in test_secure_gpu_overlay.py).
    base = rendered_deployment(kustomize_build(DEPLOY / "k8s"))
    gpu = rendered_deployment(frozen("k8s-gpu"))
    secure = rendered_deployment(frozen("k8s-secure"))
    combined = rendered_deployment(kustomize_build(DEPLOY / "k8s-secure-gpu"))
    expected = copy.deepcopy(gpu)
    pod, secure_pod = expected["spec"]["template"]["spec"], secure["spec"]["template"]["spec"]
    c, s, b = container(expected), container(secure), container(base)
    # Lists: the GPU's appended env entries, then the secure ones (components in order); the
    # later component's strategic-merge items first, as kustomize merges them.
    c["env"] += s["env"][len(b["env"]):]
    c["volumeMounts"] = s["volumeMounts"] + c["volumeMounts"]
    pod["volumes"] = secure_pod["volumes"] + pod["volumes"]
    pod["securityContext"] = secure_pod["securityContext"]
    # Probes: the secure handlers and timeouts, the GPU's startup budget.
    c["readinessProbe"], c["livenessProbe"] = s["readinessProbe"], s["livenessProbe"]
    c["startupProbe"] = {
        **s["startupProbe"],
        "periodSeconds": c["startupProbe"]["periodSeconds"],
        "failureThreshold": c["startupProbe"]["failureThreshold"],
    }
    assert combined == expected


def reversed_overlay(tmp_path: Path) -> Path:
    """A copy of the base and the components with an overlay listing them secure first."""
    shutil.copytree(DEPLOY / "k8s", tmp_path / "k8s")
    shutil.copytree(DEPLOY / "components", tmp_path / "components")
    overlay = tmp_path / "k8s-gpu-secure"
    overlay.mkdir()
    k = kustomization(DEPLOY / "k8s-secure-gpu")
    k["components"] = list(reversed(k["components"]))
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump(k))
    return overlay


def normalized(deployment: dict) -> dict:
    """A Deployment with its keyed lists as maps: what does not depend on their order."""
    d = copy.deepcopy(deployment)
    pod = d["spec"]["template"]["spec"]
    c = container(d)
    c["env"] = {e["name"]: e for e in c["env"]}
    c["volumeMounts"] = {m["mountPath"]: m for m in c["volumeMounts"]}
    pod["volumes"] = {v["name"]: v for v in pod["volumes"]}
    return d


def test_the_components_stack_in_either_order(tmp_path: Path) -> None:
    overlay = reversed_overlay(tmp_path)
    forward = rendered_deployment(kustomize_build(DEPLOY / "k8s-secure-gpu"))
    backward = rendered_deployment(kustomize_build(overlay))
    assert normalized(backward) == normalized(forward)
    rendered = kubectl_kustomize(overlay)
    if rendered is not None:
        assert by_kind(rendered) == by_kind(kustomize_build(overlay))


def test_the_renderer_merges_lists_as_kustomize_does(tmp_path: Path) -> None:
    # Items merged by key, the patch's first and in its order, the original's others after;
    # lists without a merge key (tolerations) replaced; a null deletes.
    original = {"spec": {"template": {"spec": {
        "containers": [
            {"name": "c", "image": "i", "env": [{"name": n, "value": n.lower()} for n in "ABCD"]},
            {"name": "e", "image": "j"},
        ],
        "tolerations": [{"key": "k1"}],
        "volumes": [{"name": "v1", "emptyDir": {}}, {"name": "v2", "emptyDir": {}}],
    }}}}
    patch = {"spec": {"template": {"spec": {
        "containers": [
            {"name": "f", "image": "k"},
            {"name": "c", "env": [{"name": "C", "value": "C2"}, {"name": "X", "value": "x"},
                                  {"name": "A", "value": "A2"}]},
        ],
        "tolerations": [{"key": "k2"}],
        "volumes": [{"name": "v3", "emptyDir": {}}, {"name": "v1", "emptyDir": None,
                                                     "secret": {"secretName": "s"}}],
    }}}}
    merged = strategic_merge(original, patch)["spec"]["template"]["spec"]
    assert [c["name"] for c in merged["containers"]] == ["f", "c", "e"]
    assert [(e["name"], e["value"]) for e in merged["containers"][1]["env"]] == [
        ("C", "C2"), ("X", "x"), ("A", "A2"), ("B", "b"), ("D", "d")]
    assert merged["containers"][1]["image"] == "i"
    assert merged["tolerations"] == [{"key": "k2"}]
    assert merged["volumes"] == [{"name": "v3", "emptyDir": {}},
                                 {"name": "v1", "secret": {"secretName": "s"}},
                                 {"name": "v2", "emptyDir": {}}]
    if shutil.which("kubectl") is None:
        return
    deployment = {"apiVersion": "apps/v1", "kind": "Deployment", "metadata": {"name": "d"},
                  **original}
    (tmp_path / "d.yaml").write_text(yaml.safe_dump(deployment))
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(
        {"apiVersion": "apps/v1", "kind": "Deployment", "metadata": {"name": "d"}, **patch}))
    (tmp_path / "kustomization.yaml").write_text(yaml.safe_dump(
        {"resources": ["d.yaml"], "patches": [{"path": "p.yaml"}]}))
    assert kubectl_kustomize(tmp_path) == kustomize_build(tmp_path)


def test_the_renderer_refuses_what_it_does_not_know(tmp_path: Path) -> None:
    # A field it would ignore could make its render differ from kustomize's unnoticed.
    shutil.copytree(DEPLOY / "k8s", tmp_path / "k8s")
    shutil.copytree(DEPLOY / "components", tmp_path / "components")
    overlay = tmp_path / "overlay"
    overlay.mkdir()
    k = {"resources": ["../k8s"], "components": ["../components/gpu"], "namePrefix": "x-"}
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump(k))
    with pytest.raises(ValueError, match="namePrefix"):
        kustomize_build(overlay)
    # A component listed as a resource, or a kustomization as a component, is kustomize's
    # error too.
    k = {"resources": ["../k8s", "../components/gpu"]}
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump(k))
    with pytest.raises(ValueError, match="Component"):
        kustomize_build(overlay)
    k = {"resources": ["../k8s"], "components": ["../k8s"]}
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump(k))
    with pytest.raises(ValueError, match="Kustomization"):
        kustomize_build(overlay)
