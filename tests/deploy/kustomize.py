"""A small kustomize for deploy/k8s (resources, strategic merge patches, images), and
``kubectl kustomize`` to compare it with where kubectl is installed."""

from __future__ import annotations

import copy
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from .shipped import load_yaml_documents

#: List fields that a strategic merge patch merges by ``name`` (as Kubernetes' patchMergeKey
#: says for these); every other list is replaced, as for tolerations and HPA metrics.
MERGE_BY_NAME = {"containers", "initContainers", "env", "volumes", "volumeMounts"}
KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "patches", "images"}


def strategic_merge(target: Any, patch: Any, key: str = "") -> Any:
    if isinstance(target, dict) and isinstance(patch, dict):
        merged = dict(target)
        for k, v in patch.items():
            if v is None:  # a null in a patch deletes the field
                merged.pop(k, None)
                continue
            merged[k] = strategic_merge(target[k], v, k) if k in target else copy.deepcopy(v)
        return merged
    if isinstance(target, list) and isinstance(patch, list) and key in MERGE_BY_NAME:
        merged_list = [copy.deepcopy(item) for item in target]
        for item in patch:
            names = [t.get("name") for t in merged_list]
            if item.get("name") in names:
                at = names.index(item["name"])
                merged_list[at] = strategic_merge(merged_list[at], item)
            else:
                merged_list.append(copy.deepcopy(item))
        return merged_list
    return copy.deepcopy(patch)


def pod_containers(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    spec = doc.get("spec", {})
    if doc.get("kind") in ("Deployment", "StatefulSet", "DaemonSet", "Job"):
        return spec["template"]["spec"].get("containers", [])
    if doc.get("kind") == "InferenceService":
        return spec["predictor"].get("containers", [])
    return []


def render_kustomization(folder: Path) -> list[dict[str, Any]]:
    """A small kustomize for the features deploy/k8s uses: ``resources`` (files and
    kustomization folders), ``patches`` (strategic merge patch files, matched by kind and
    name) and ``images`` (newName / newTag). Anything else in a kustomization fails loudly."""
    kustomization = yaml.safe_load((folder / "kustomization.yaml").read_text())
    unknown = set(kustomization) - KUSTOMIZATION_FIELDS
    if unknown:
        raise ValueError(f"{folder}: the test renderer does not implement {sorted(unknown)}")
    docs: list[dict[str, Any]] = []
    for resource in kustomization.get("resources", []):
        path = (folder / resource).resolve()
        docs += render_kustomization(path) if path.is_dir() else load_yaml_documents(path)
    for patch in kustomization.get("patches", []):
        if set(patch) != {"path"}:
            raise ValueError(f"{folder}: only `patches: - path:` is implemented, got {patch}")
        for change in load_yaml_documents(folder / patch["path"]):
            matches = [
                i
                for i, doc in enumerate(docs)
                if doc["kind"] == change["kind"]
                and doc["metadata"]["name"] == change["metadata"]["name"]
            ]
            if len(matches) != 1:
                raise ValueError(f"{folder}/{patch['path']}: {len(matches)} targets")
            docs[matches[0]] = strategic_merge(docs[matches[0]], change)
    for image in kustomization.get("images", []):
        for doc in docs:
            for container in pod_containers(doc):
                name, _, tag = container["image"].rpartition(":")
                if not name or "/" in tag:
                    name, tag = container["image"], ""
                if name == image["name"]:
                    new_name = image.get("newName", name)
                    new_tag = image.get("newTag", tag)
                    container["image"] = f"{new_name}:{new_tag}" if new_tag else new_name
    return docs


def kubectl_kustomize(folder: Path, kubectl: str) -> list[dict[str, Any]]:
    rendered = subprocess.run(
        [kubectl, "kustomize", str(folder)], capture_output=True, text=True, timeout=60, check=False
    )
    if rendered.returncode != 0:
        raise RuntimeError(f"kubectl kustomize {folder}: {rendered.stderr}")
    return [doc for doc in yaml.safe_load_all(rendered.stdout) if doc]


def by_kind_and_name(docs: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], Any]:
    keyed = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    if len(keyed) != len(docs):
        raise ValueError("two resources share a kind and name")
    return keyed
