"""What ties deploy/k8s together, checked on the objects kubectl decoded (see validate.sh).

    python3 check_manifests.py OBJECTS.json BUILT.json SNIPPET.yaml NGINX.conf OUT_TOML

OBJECTS.json and BUILT.json are `kubectl ... -o json` of the files and of the kustomize build
(a single object or a `List`). Writes the ConfigMap's htsched.toml to OUT_TOML for the binary to
serve. Exits 1 naming every failed check.
"""

from __future__ import annotations

import json
import re
import sys
import tomllib
from typing import Any, Dict, List

failures: List[str] = []


def check(ok: bool, what: str) -> None:
    if not ok:
        failures.append(what)


def items(path: str) -> List[Dict[str, Any]]:
    with open(path, encoding="utf-8") as handle:
        text = handle.read()
    # kubectl prints one JSON document per object when given several files.
    decoder = json.JSONDecoder()
    out: List[Dict[str, Any]] = []
    index = 0
    while index < len(text):
        while index < len(text) and text[index].isspace():
            index += 1
        if index >= len(text):
            break
        value, index = decoder.raw_decode(text, index)
        out.extend(value["items"] if value.get("kind") == "List" else [value])
    return out


def by_kind(objects: List[Dict[str, Any]]) -> Dict[str, Dict[str, Dict[str, Any]]]:
    table: Dict[str, Dict[str, Dict[str, Any]]] = {}
    for obj in objects:
        check("apiVersion" in obj and "kind" in obj, f"an object without apiVersion/kind: {obj}")
        table.setdefault(obj["kind"], {})[obj["metadata"]["name"]] = obj
    return table


def main(objects_path: str, built_path: str, snippet_path: str, nginx_path: str, out_toml: str) -> int:
    objects = items(objects_path)
    built = items(built_path)
    kinds = by_kind(objects)
    key = lambda o: (o["kind"], o["metadata"]["name"])  # noqa: E731
    check(sorted(map(key, built)) == sorted(map(key, objects)), "the kustomization lists every manifest")

    sts = kinds.get("StatefulSet", {}).get("htsched")
    if sts is None:
        failures.append("no StatefulSet htsched")
        return report()
    spec = sts["spec"]
    pod = spec["template"]["spec"]
    labels = spec["template"]["metadata"]["labels"]
    check(spec["selector"]["matchLabels"].items() <= labels.items(), "the selector matches the pod labels")
    check(spec.get("replicas", 1) >= 3, "three replicas")

    services = kinds.get("Service", {})
    governing = services.get(spec["serviceName"])
    check(governing is not None, f"the governing Service {spec['serviceName']} exists")
    if governing is not None:
        check(governing["spec"].get("clusterIP") == "None", "the governing Service is headless")
        check(governing["spec"]["selector"].items() <= labels.items(), "the headless Service selects the pods")

    # The volume per replica, mounted where the config puts server.data_dir.
    claims = {c["metadata"]["name"]: c for c in spec.get("volumeClaimTemplates", [])}
    check("data" in claims, "a volumeClaimTemplate `data`")
    if "data" in claims:
        check(claims["data"]["spec"]["accessModes"] == ["ReadWriteOnce"], "one writer per volume")
    container = pod["containers"][0]
    mounts = {m["name"]: m for m in container.get("volumeMounts", [])}
    config_maps = kinds.get("ConfigMap", {})
    config_volume = next(v for v in pod["volumes"] if "configMap" in v)
    cm = config_maps.get(config_volume["configMap"]["name"])
    check(cm is not None, "the config volume's ConfigMap exists")
    if cm is None:
        return report()
    toml_text = cm["data"]["htsched.toml"]
    config = tomllib.loads(toml_text)
    with open(out_toml, "w", encoding="utf-8") as handle:
        handle.write(toml_text)
    data_dir = config.get("server", {}).get("data_dir")
    check(data_dir is not None, "the config sets server.data_dir (durability)")
    check("data" in mounts and mounts["data"]["mountPath"] == data_dir, "the volume is mounted at server.data_dir")
    config_mount = mounts.get(config_volume["name"])
    check(config_mount is not None, "the ConfigMap is mounted")
    if config_mount is not None:
        arg = container["args"][container["args"].index("--config") + 1]
        check(arg == f"{config_mount['mountPath']}/htsched.toml", "--config points into the ConfigMap's mount")
    bind = config.get("server", {}).get("bind", "")
    port = int(bind.rsplit(":", 1)[1]) if ":" in bind else None
    check(bind.startswith("0.0.0.0:"), "the replicas listen on every interface of the pod")
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    check(ports.get("http") == port, "the container port is the config's bind port")
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        get = container.get(probe, {}).get("httpGet", {})
        check(get.get("port") == "http" and get.get("path") in ("/healthz", "/readyz"), f"{probe} on /healthz or /readyz")
    check(pod.get("securityContext", {}).get("runAsUser") == 10001, "runs as the Dockerfile's user")
    check(pod.get("securityContext", {}).get("fsGroup") == 10001, "the volume is writable by that user")

    for name, svc in services.items():
        for p in svc["spec"]["ports"]:
            check(p.get("targetPort") == "http", f"Service {name} targets the named port")
    certs = services.get("htsched-certificates")
    check(certs is not None, "a Service for the certificate replica")
    if certs is not None:
        check(
            certs["spec"]["selector"].get("statefulset.kubernetes.io/pod-name") == f"{sts['metadata']['name']}-0",
            "certificates go to pod 0 alone",
        )

    # The ingress: a consistent hash of the session id over the session Service.
    ingresses = kinds.get("Ingress", {})
    sessions = ingresses.get("htsched-sessions")
    check(sessions is not None, "Ingress htsched-sessions")
    if sessions is not None:
        notes = sessions["metadata"].get("annotations", {})
        check(notes.get("nginx.ingress.kubernetes.io/upstream-hash-by") == "$htsched_session", "hashes $htsched_session")
        check(notes.get("nginx.ingress.kubernetes.io/proxy-next-upstream") == "off", "never retried on another pod")
        check(notes.get("nginx.ingress.kubernetes.io/proxy-body-size") == "0", "bodies not capped by the ingress")
        paths = {p["path"]: p for r in sessions["spec"]["rules"] for p in r["http"]["paths"]}
        check("/v1/sessions/" in paths, "the session routes are routed")
        check(paths.get("/v1/sessions/", {}).get("pathType") == "ImplementationSpecific", "a plain nginx prefix")
        check("/v1/sessions" not in paths and "/metrics" not in paths, "the list, POST-create and metrics are not routed")
    for ingress in ingresses.values():
        for rule in ingress["spec"]["rules"]:
            for p in rule["http"]["paths"]:
                name = p["backend"]["service"]["name"]
                check(name in services, f"ingress backend {name} is a Service here")
                check(p["backend"]["service"]["port"].get("name") == "http", "backends use the named port")

    # The snippet's map must be the one deploy/nginx uses (and that the nginx test exercises).
    with open(snippet_path, encoding="utf-8") as handle:
        snippet = handle.read()
    with open(nginx_path, encoding="utf-8") as handle:
        nginx = handle.read()
    pattern = re.compile(r"map \$uri \$htsched_session \{\s*(\"[^\"]+\") \$1;")
    a, b = pattern.search(snippet), pattern.search(nginx)
    check(a is not None and b is not None and a.group(1) == b.group(1), "the snippet's map equals deploy/nginx's")
    return report()


def report() -> int:
    for failure in failures:
        print(f"FAIL: {failure}", file=sys.stderr)
    if not failures:
        print("ok: manifests agree with each other and with the config")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:6]))
