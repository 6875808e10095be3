#!/usr/bin/env python3
"""Checks the Kubernetes manifests offline: renders deploy/kubernetes/base and every overlay with
`kubectl kustomize` (the kubectl that scripts/setup.sh installs beside kubernetes-validate),
validates each object against the Kubernetes JSON schemas that kubernetes-validate carries
(strict: an unknown field is an error) at the oldest Kubernetes the manifests support (1.27: gRPC
probes) and the newest the package has, then asserts the facts the deployment relies on
(docs/deployment.md): probes, one trainer, the lean serving image, grace periods, placeholders,
and every prrd flag, variable and config key in docs/configuration.md.

Run with the Python of scripts/setup.sh's venv: `$PRR_CACHE/kubernetes-validate/bin/python
scripts/check-manifests.py [--self-test]`. `--self-test` first plants broken manifests in a copy
and requires each to fail with its own message.
"""
import argparse
import base64
import functools
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import kubernetes_validate
import yaml

# Each object reads the same schema files again: read each once (the self-test checks 12 copies).
kubernetes_validate.utils.schema_contents = functools.lru_cache(maxsize=None)(kubernetes_validate.utils.schema_contents)
VERSIONS = ["1.27.0", kubernetes_validate.utils.latest_version()]


class Problems(list):
    def add(self, where, what):
        self.append(f"{where}: {what}")


def render(kdir):
    # The venv's own kubectl (setup.sh installs it next to this Python), else $KUBECTL or PATH's.
    venv_kubectl = Path(sys.executable).parent / "kubectl"
    kubectl = os.environ.get("KUBECTL") or (str(venv_kubectl) if venv_kubectl.exists() else "kubectl")
    if shutil.which(kubectl) is None:
        sys.exit(f"check-manifests: no {kubectl} (it renders the kustomizations): run scripts/setup.sh")
    out = subprocess.run([kubectl, "kustomize", str(kdir)], capture_output=True, text=True)
    if out.returncode != 0:
        return None, out.stderr.strip()
    return [d for d in yaml.safe_load_all(out.stdout) if d], None


def config_table(path):
    """The flags, variables and TOML keys of docs/configuration.md's table."""
    flags, variables, keys = set(), set(), set()
    for line in path.read_text().splitlines():
        # A cell's `|` is escaped (`<ADDR\\|off>`).
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        if len(cells) < 3 or not cells[0].startswith("`--"):
            continue
        flags.add(cells[0].strip("`").split()[0])
        variables.add(cells[1].strip("`"))
        if cells[2]:
            keys.add(cells[2].strip("`"))
    return flags, variables, keys


def pod_spec(obj):
    return obj.get("spec", {}).get("template", {}).get("spec", {})


def component(obj):
    labels = obj.get("metadata", {}).get("labels", {})
    return labels.get("app.kubernetes.io/component")


def image_name(image):
    return image.rsplit("/", 1)[-1].split(":")[0].split("@")[0]


def opt(args, flag):
    """The value of `flag` in an argument list (`--flag V` or `--flag=V`), or None."""
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def seconds(value):
    m = re.fullmatch(r"\s*([0-9.]+)\s*(ms|s|m)?\s*", str(value))
    if not m:
        return None
    return float(m.group(1)) * {"ms": 0.001, "s": 1, "m": 60, None: 1}[m.group(2)]


def check_objects(name, by_kind, keys, p):
    """Schemas, config files and Secrets; returns the TOML files and the ConfigMaps' data."""
    for objs in by_kind.values():
        for o in objs:
            where = f"{name}: {o['kind']} {o['metadata'].get('name')}"
            for v in VERSIONS:
                try:
                    kubernetes_validate.validate(o, v, strict=True)
                except kubernetes_validate.ValidationError as e:
                    path = ".".join(str(x) for x in e.path)
                    p.add(where, f"does not validate against Kubernetes {v}: {path}: {e.message}")
                except (kubernetes_validate.SchemaNotFoundError, kubernetes_validate.InvalidSchemaError) as e:
                    p.add(where, f"no schema for Kubernetes {v}: {e}")
    configs, cm_data = {}, {}
    for cm in by_kind.get("ConfigMap", []):
        cm_data[cm["metadata"]["name"]] = cm.get("data") or {}
        for key, text in cm_data[cm["metadata"]["name"]].items():
            if not key.endswith(".toml"):
                continue
            where = f"{name}: ConfigMap {cm['metadata']['name']} {key}"
            try:
                config = configs[(cm["metadata"]["name"], key)] = tomllib.loads(text)
            except tomllib.TOMLDecodeError as e:
                p.add(where, f"is not TOML: {e}")
                continue
            for k in config:
                if k not in keys:
                    p.add(where, f"key `{k}` is not a key of docs/configuration.md's table")
    # No real key in the repository: every Secret value is a placeholder.
    for s in by_kind.get("Secret", []):
        for key, value in (s.get("data") or {}).items():
            if b"placeholder" not in base64.b64decode(value):
                p.add(f"{name}: Secret {s['metadata']['name']}", f"`{key}` is not a placeholder")
    return configs, cm_data


def check_probes(where, c, ports, tls, p):
    """gRPC probes on grpc.health.v1, or with TLS on, /readyz and /livez on the metrics port."""
    for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
        probe = c.get(kind)
        if probe is None:
            if kind != "startupProbe":
                p.add(where, f"container prrd has no {kind}")
            continue
        handlers = [h for h in ("grpc", "httpGet", "tcpSocket", "exec") if h in probe]
        if len(handlers) != 1:
            p.add(where, f"{kind} has {len(handlers)} handlers {handlers}; a probe takes one")
        elif tls:
            # Kubelet's gRPC probe speaks plaintext: against a TLS listener it always fails.
            want = "/livez" if kind == "livenessProbe" else "/readyz"
            h = probe.get("httpGet")
            if h is None:
                p.add(where, f"{kind} is {handlers[0]}, but the gRPC port serves TLS: use httpGet {want} on the metrics port")
            elif h.get("path") != want or h.get("port") not in ("metrics", ports.get("metrics")):
                p.add(where, f"{kind} gets {h.get('path')} on port {h.get('port')}, not {want} on the metrics port")
        else:
            g = probe.get("grpc")
            if g is None:
                p.add(where, f"{kind} is {handlers[0]}, not kubelet's gRPC probe on grpc.health.v1")
            elif g.get("port") != ports.get("grpc") or g.get("service") != "":
                p.add(where, f"{kind} probes port {g.get('port')} service {g.get('service')!r}, not the grpc port {ports.get('grpc')} service ''")


def check_workload(where, w, role, table, configs, cm_data, p):
    """The prrd container of a serving Deployment or the trainer's StatefulSet."""
    flags, variables, _ = table
    spec = pod_spec(w)
    prrd = [c for c in spec.get("containers", []) if c.get("name") == "prrd"]
    if len(prrd) != 1:
        p.add(where, "has no container `prrd`")
        return
    c = prrd[0]
    args = c.get("args", [])
    if opt(args, "--role") != role:
        p.add(where, f"container prrd runs `--role {opt(args, '--role')}`, not `--role {role}`")
    for a in args:
        if a.startswith("--") and a.split("=", 1)[0] not in flags:
            p.add(where, f"flag `{a.split('=', 1)[0]}` is not in docs/configuration.md's table")
    env = {e["name"]: e.get("value") for e in c.get("env", [])}
    for ef in c.get("envFrom", []):
        ref = ef.get("configMapRef", {}).get("name")
        if ref is not None:
            if ref not in cm_data:
                p.add(where, f"envFrom names ConfigMap {ref}, which is not rendered")
            env.update(cm_data.get(ref, {}))
    for var in env:
        if var.startswith("PRRD_") and var not in variables:
            p.add(where, f"variable `{var}` is not in docs/configuration.md's table")
    # The config file prrd reads, from its mounted ConfigMap.
    config, path = None, opt(args, "--config")
    for m in c.get("volumeMounts", []) if path else []:
        vol = next((v for v in spec.get("volumes", []) if v["name"] == m["name"]), {})
        mount = m["mountPath"].rstrip("/") + "/"
        if vol.get("configMap") and path.startswith(mount):
            config = configs.get((vol["configMap"]["name"], path[len(mount) :]))
    if path and config is None:
        p.add(where, f"--config {path} is not a TOML key of a mounted ConfigMap")
    config = config or {}
    ports = {pt.get("name"): pt["containerPort"] for pt in c.get("ports", [])}
    tls = bool(opt(args, "--tls-cert") or env.get("PRRD_TLS_CERT") or config.get("tls_cert"))
    check_probes(where, c, ports, tls, p)
    listen = config.get("metrics_listen") or env.get("PRRD_METRICS_LISTEN")
    if listen and ports.get("metrics") and not str(listen).endswith(f":{ports['metrics']}"):
        p.add(where, f"metrics_listen {listen} is not the metrics port {ports['metrics']}")
    ann = w["spec"]["template"].get("metadata", {}).get("annotations", {})
    if ann.get("prometheus.io/scrape") != "true" or ann.get("prometheus.io/port") != str(ports.get("metrics")):
        p.add(where, "the pod template lacks prometheus.io/scrape and prometheus.io/port of the metrics port")
    # SIGTERM comes after the preStop; the calls in flight then get prrd's grace period.
    grace = seconds(env.get("PRRD_GRACE_PERIOD_SECS") or config.get("grace_period_secs", 10))
    pre = c.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
    pause = seconds(pre[1]) if len(pre) == 2 and pre[0] == "sleep" else 0.0
    total = spec.get("terminationGracePeriodSeconds", 30)
    if grace is None or pause is None or total <= pause + grace:
        p.add(where, f"terminationGracePeriodSeconds {total} is not above the preStop {pause} s plus grace_period_secs {grace}")
    want_image = f"prrd-{role}"
    for cc in spec.get("containers", []) + spec.get("initContainers", []):
        if image_name(cc.get("image", "")) != want_image:
            p.add(where, f"container {cc['name']} runs {cc.get('image')}, not the {want_image} image")
    res = c.get("resources", {})
    if not res.get("requests", {}).get("cpu") or not res.get("limits", {}).get("memory"):
        p.add(where, "container prrd lacks a CPU request or a memory limit")
    # Every file the config names is on a mounted volume.
    mounts = [m["mountPath"].rstrip("/") + "/" for m in c.get("volumeMounts", [])]
    for k in ("admin_token_file", "policy_token_file", "env_token_file", "tls_cert", "tls_key"):
        f = config.get(k) or env.get("PRRD_" + k.upper())
        if f and not any(f.startswith(m) for m in mounts):
            p.add(where, f"{k} {f} is on no mounted volume")


def check_serving(where, d, by_kind, p):
    """Rollout, HPA, PDB and Services of the serving Deployment."""
    strategy = d["spec"].get("strategy", {})
    if strategy.get("type") != "RollingUpdate" or strategy.get("rollingUpdate", {}).get("maxUnavailable") != 0:
        p.add(where, "the rollout must be RollingUpdate with maxUnavailable 0")
    target = {"kind": "Deployment", "name": d["metadata"]["name"]}
    hpas = [h for h in by_kind.get("HorizontalPodAutoscaler", [])
            if all(h["spec"]["scaleTargetRef"].get(k) == v for k, v in target.items())]
    if len(hpas) != 1:
        p.add(where, f"wants one HorizontalPodAutoscaler, has {len(hpas)}")
    else:
        metrics = hpas[0]["spec"].get("metrics", [])
        if hpas[0]["apiVersion"] != "autoscaling/v2" or not any(
            m.get("type") == "Resource" and m.get("resource", {}).get("name") == "cpu" for m in metrics
        ):
            p.add(f"{where}: its HorizontalPodAutoscaler", "does not scale on CPU (autoscaling/v2)")
        if "replicas" in d["spec"]:
            p.add(where, "sets spec.replicas, which every apply would reset under its HPA")
    labels = d["spec"]["template"]["metadata"]["labels"]

    def selects(sel):
        return bool(sel) and all(labels.get(k) == v for k, v in sel.items())

    if not any(selects(b["spec"]["selector"].get("matchLabels")) for b in by_kind.get("PodDisruptionBudget", [])):
        p.add(where, "no PodDisruptionBudget selects its pods")
    services = [s for s in by_kind.get("Service", []) if selects(s["spec"].get("selector"))]
    if not any(s["spec"].get("clusterIP") == "None" for s in services):
        p.add(where, "no headless Service (clusterIP: None) selects its pods")
    if not any(s["spec"].get("clusterIP") != "None" for s in services):
        p.add(where, "no ClusterIP Service selects its pods")


def check_trainer(where, s, p):
    """One trainer, its data folder on a volumeClaimTemplate."""
    if s["spec"].get("replicas") != 1:
        p.add(where, f"has {s['spec'].get('replicas')} replicas: the trainer owns its data folder, exactly 1")
    c = next((c for c in pod_spec(s).get("containers", []) if c.get("name") == "prrd"), {})
    data = str(opt(c.get("args", []), "--data-dir")).rstrip("/")
    claims = {t["metadata"]["name"] for t in s["spec"].get("volumeClaimTemplates", [])}
    if not any(m["name"] in claims and m["mountPath"].rstrip("/") == data for m in c.get("volumeMounts", [])):
        p.add(where, f"--data-dir {data} is not a volumeClaimTemplate's mount")


def check_rendered(name, objs, table, p):
    by_kind = {}
    for o in objs:
        by_kind.setdefault(o["kind"], []).append(o)
    configs, cm_data = check_objects(name, by_kind, table[2], p)
    workloads = by_kind.get("Deployment", []) + by_kind.get("StatefulSet", [])
    for role, kind in (("serve", "Deployment"), ("train", "StatefulSet")):
        found = [w for w in workloads if component(w) == role]
        if len(found) != 1 or found[0]["kind"] != kind:
            p.add(name, f"wants one {kind} of component {role}, has {[(w['kind'], w['metadata']['name']) for w in found]}")
        for w in found:
            where = f"{name}: {w['kind']} {w['metadata']['name']}"
            check_workload(where, w, role, table, configs, cm_data, p)
            if w["kind"] == "Deployment":
                check_serving(where, w, by_kind, p)
            else:
                check_trainer(where, w, p)


def check_containerfile(containerfile, p):
    """The serving image is the lean build: its stages copy the prrd that the builder built with
    the `train` feature off, and no libtorch or MuJoCo."""
    stages, parent, current = {}, {}, None
    for line in containerfile.read_text().splitlines():
        m = re.match(r"\s*FROM\s+(\S+)(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            current = (m.group(2) or "").lower()
            stages[current], parent[current] = [], m.group(1).lower()
        elif current is not None:
            stages[current].append(line)
    serve, stage = [], "serve"
    while stage in stages:
        serve += stages[stage]
        stage = parent[stage]
    serve, builder = "\n".join(serve), "\n".join(stages.get("builder", []))
    if "--no-default-features" not in builder or "/out/serve/" not in builder:
        p.add(containerfile.name, "the builder stage does not build the lean prrd (--no-default-features) into /out/serve/")
    if "/out/serve/" not in serve or re.search(r"libtorch|mujoco", serve, re.I):
        p.add(containerfile.name, "the serve image does not take the lean prrd from /out/serve/, or carries libtorch or MuJoCo")


def check(root, only=None):
    """Renders and checks base and every overlay (or the one named `only`)."""
    kube = root / "deploy" / "kubernetes"
    table = config_table(root / "docs" / "configuration.md")
    dirs = [kube / "base"] + sorted(d for d in (kube / "overlays").iterdir() if (d / "kustomization.yaml").exists())
    if only is not None:
        dirs = [kube / only]
    p = Problems()
    for d in dirs:
        name = str(d.relative_to(kube))
        objs, err = render(d)
        if objs is None:
            p.add(name, f"kubectl kustomize failed: {err}")
            continue
        check_rendered(name, objs, table, p)
    check_containerfile(root / "deploy" / "Containerfile", p)
    return dirs, p


# Each plant breaks one thing in a copy: (file under the root, old text, new text, what the check says).
PLANTS = [
    ("deploy/kubernetes/base/train-statefulset.yaml", "  replicas: 1\n", "  replicas: 2\n", "has 2 replicas"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "          readinessProbe:\n            grpc: {port: 50051, service: \"\"}",
     "          readinessProbe:\n            tcpSocket: {port: 50051}", "readinessProbe is tcpSocket"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "      maxUnavailable: 0\n", "      maxUnavailable: 1\n", "maxUnavailable 0"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "    type: RollingUpdate\n", "    type: RollingUpdate\n    paused: yes\n",
     "does not validate against Kubernetes"),
    ("deploy/kubernetes/base/serve-deployment.yaml", '"--config"', '"--modles", "s3://x", "--config"', "flag `--modles`"),
    ("deploy/kubernetes/base/config/prrd.toml", "keep_versions = 2", "keep_version = 2", "key `keep_version`"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "terminationGracePeriodSeconds: 30", "terminationGracePeriodSeconds: 12",
     "terminationGracePeriodSeconds 12"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "          image: prrd-serve\n          imagePullPolicy: IfNotPresent\n          args",
     "          image: prrd-train\n          imagePullPolicy: IfNotPresent\n          args", "not the prrd-serve image"),
    ("deploy/kubernetes/overlays/production/tls.yaml",
     "          readinessProbe:\n            grpc: null\n            httpGet: {path: /readyz, port: metrics}\n", "",
     "readinessProbe is grpc, but the gRPC port serves TLS"),
    ("deploy/kubernetes/overlays/production/tls.yaml", "          livenessProbe:\n            grpc: null\n",
     "          livenessProbe:\n", "livenessProbe has 2 handlers"),
    ("deploy/kubernetes/base/serve-deployment.yaml", "  revisionHistoryLimit: 5\n", "  revisionHistoryLimit: 5\n  replicas: 3\n",
     "sets spec.replicas"),
    ("deploy/kubernetes/base/serve-services.yaml", "  clusterIP: None\n", "", "no headless Service"),
    ("deploy/kubernetes/base/secrets/env.token", "placeholder", "d2f1c0ffee", "`env.token` is not a placeholder"),
    ("deploy/Containerfile", "--no-default-features", "--features train", "does not build the lean prrd"),
]


def self_test(root):
    for rel, old, new, says in PLANTS:
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            shutil.copytree(root / "deploy", t / "deploy")
            (t / "docs").mkdir()
            shutil.copy(root / "docs" / "configuration.md", t / "docs")
            f = t / rel
            text = f.read_text()
            if old not in text:
                sys.exit(f"check-manifests: self-test: {rel} no longer contains {old!r}")
            f.write_text(text.replace(old, new, 1))
            # A plant in an overlay shows in that overlay; one elsewhere, in the base already.
            m = re.match(r"deploy/kubernetes/(overlays/[^/]+)/", rel)
            _, p = check(t, m.group(1) if m else "base")
            if not any(says in x for x in p):
                print(f"check-manifests: self-test: {rel} with {new!r} was not refused with {says!r}; problems: {p}")
                return False
    print(f"check-manifests: self-test: {len(PLANTS)} planted breaks each refused")
    return True


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--self-test", action="store_true", help="first check that planted breaks fail")
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parent.parent)
    a = ap.parse_args()
    if a.self_test and not self_test(a.root):
        return 1
    dirs, p = check(a.root)
    for x in p:
        print(f"check-manifests: {x}")
    if p:
        print(f"check-manifests: {len(p)} problems in {len(dirs)} kustomizations")
        return 1
    print(f"check-manifests: {len(dirs)} kustomizations rendered, valid for Kubernetes {' and '.join(VERSIONS)}, facts hold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
