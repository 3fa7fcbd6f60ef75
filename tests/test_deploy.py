"""The deployment kit, checked offline: the Kubernetes manifests against the Kubernetes API schemas
(kubernetes-validate, strict: unknown fields are errors), the probes and ports against what the
server really serves, the compose file and the Grafana provisioning against the files they name."""

from __future__ import annotations

from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from d3p_server.settings import ServerSettings

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
K8S_VERSION = "1.33.0"
MANIFESTS = sorted((DEPLOY / "k8s").glob("*.yaml"))


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.name)
def test_manifests_are_valid_kubernetes(path: Path) -> None:
    for doc in _docs(path):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_the_validator_catches_a_misspelt_field() -> None:
    (doc,) = _docs(DEPLOY / "k8s" / "deployment.yaml")
    container = doc["spec"]["template"]["spec"]["containers"][0]
    container["readinessProbes"] = container.pop("readinessProbe")
    with pytest.raises(kubernetes_validate.ValidationError, match="readinessProbes"):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def _deployment() -> dict:
    return next(d for p in MANIFESTS for d in _docs(p) if d["kind"] == "Deployment")


def test_deployment_probes_ports_and_grace_match_the_server() -> None:
    pod = _deployment()["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    defaults = ServerSettings()
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"grpc": defaults.grpc_port, "http": defaults.http_port}
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"  # false while draining
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz" and c["startupProbe"]["httpGet"]["path"] == "/healthz"
    env = {e["name"]: e["value"] for e in c["env"]}
    assert pod["terminationGracePeriodSeconds"] > float(env["D3P_DRAIN_TIMEOUT_S"]), "the kubelet must not kill a draining pod"
    assert c["resources"]["requests"]["cpu"] and c["resources"]["requests"]["memory"]


def test_hpa_scales_the_deployment_on_an_exported_metric() -> None:
    docs = {d["kind"]: d for p in MANIFESTS for d in _docs(p)}
    hpa, rules = docs["HorizontalPodAutoscaler"], yaml.safe_load(docs["ConfigMap"]["data"]["config.yaml"])
    assert hpa["spec"]["scaleTargetRef"]["name"] == _deployment()["metadata"]["name"]
    (metric,) = hpa["spec"]["metrics"]
    published = {r["name"]["as"] for r in rules["rules"]}
    assert metric["pods"]["metric"]["name"] in published
    from d3p_server.engine.metrics import EngineMetrics

    assert "d3p_inflight_requests" in EngineMetrics().exposition().decode()


def test_compose_and_grafana_provisioning_name_real_files() -> None:
    compose_dir = DEPLOY / "compose"
    compose = yaml.safe_load((compose_dir / "docker-compose.yml").read_text())
    assert set(compose["services"]) == {"d3p", "prometheus", "grafana"}
    for service in compose["services"].values():
        for volume in service.get("volumes", []):
            source = (compose_dir / volume.split(":")[0]).resolve()
            assert source.exists(), f"compose mounts {volume.split(':')[0]}, which does not exist"
    assert (compose_dir / compose["services"]["d3p"]["build"]["context"] / "Dockerfile").exists()
    scrape = yaml.safe_load((compose_dir / "prometheus.yml").read_text())
    assert scrape["scrape_configs"][0]["static_configs"][0]["targets"] == [f"d3p:{ServerSettings().http_port}"]
    prov = DEPLOY / "grafana" / "provisioning"
    ds = yaml.safe_load((prov / "datasources" / "prometheus.yaml").read_text())["datasources"][0]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    board_dir = yaml.safe_load((prov / "dashboards" / "d3p.yaml").read_text())["providers"][0]["options"]["path"]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in compose["services"]["grafana"]["volumes"]}
    assert (compose_dir / mounts[board_dir] / "d3p-dashboard.json").exists()


@pytest.mark.parametrize("package", ["proto", "policy", "sim", "client", "server", "training", "loadtest"])
def test_every_subpackage_is_packaged(package: str) -> None:
    """A wheel (the Docker image installs them, not editable) holds only the packages a pyproject
    lists: every folder with an __init__.py must be among them, or the installed server cannot
    import its own wings."""
    import tomllib

    root = Path(__file__).resolve().parent.parent / package
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in root.glob("**/__init__.py") if "build" not in p.parts}
    assert found <= listed, sorted(found - listed)
    assert all((root / name.replace(".", "/")).is_dir() for name in listed), sorted(listed)
