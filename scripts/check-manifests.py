#!/usr/bin/env python3
"""Checks the Kubernetes manifests offline: renders deploy/kubernetes/base and every overlay with
`kubectl kustomize`, validates each object against the Kubernetes JSON schemas that
kubernetes-validate carries (strict: an unknown field is an error), at the oldest Kubernetes the
manifests support (1.27: gRPC probes) and the newest the package has, then asserts the facts the
deployment relies on (docs/deployment.md): probes, one trainer, the lean serving image, grace
periods, and every prrd flag, variable and config key in docs/configuration.md.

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
PRESTOP_FALLBACK = 0.0


class Problems(list):
    def add(self, where, what):
        self.append(f"{where}: {what}")


def render(kdir):
    kubectl = os.environ.get("KUBECTL", "kubectl")
    if shutil.which(kubectl) is None:
        sys.exit(f"check-manifests: {kubectl} is not on PATH (it renders the kustomizations)")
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


def check_rendered(name, objs, table, containerfile, p):
    flags, variables, keys = table
    by_kind = {}
    for o in objs:
        by_kind.setdefault(o["kind"], []).append(o)
        where = f"{name}: {o['kind']} {o['metadata'].get('name')}"
        for v in VERSIONS:
            try:
                kubernetes_validate.validate(o, v, strict=True)
            except kubernetes_validate.ValidationError as e:
                path = ".".join(str(x) for x in e.path)
                p.add(where, f"does not validate against Kubernetes {v}: {path}: {e.message}")
            except (kubernetes_validate.SchemaNotFoundError, kubernetes_validate.InvalidSchemaError) as e:
                p.add(where, f"no schema for Kubernetes {v}: {e}")
    configs = {}
    for cm in by_kind.get("ConfigMap", []):
        for key, text in (cm.get("data") or {}).items():
            if key.endswith(".toml"):
                where = f"{name}: ConfigMap {cm['metadata']['name']} {key}"
                try:
                    configs[(cm["metadata"]["name"], key)] = tomllib.loads(text)
                except tomllib.TOMLDecodeError as e:
                    p.add(where, f"is not TOML: {e}")
                    continue
                for k in configs[(cm["metadata"]["name"], key)]:
                    if k not in keys:
                        p.add(where, f"key `{k}` is not a key of docs/configuration.md's table")
    # No real key in the repository: every Secret value is a placeholder.
    for s in by_kind.get("Secret", []):
        for key, value in (s.get("data") or {}).items():
            if b"placeholder" not in base64.b64decode(value):
                p.add(f"{name}: Secret {s['metadata']['name']}", f"`{key}` is not a placeholder")
    cm_env = {}
    for cm in by_kind.get("ConfigMap", []):
        cm_env[cm["metadata"]["name"]] = cm.get("data") or {}

    workloads = by_kind.get("Deployment", []) + by_kind.get("StatefulSet", [])
    serve = [w for w in workloads if component(w) == "serve"]
    train = [w for w in workloads if component(w) == "train"]
    if len(serve) != 1 or serve[0]["kind"] != "Deployment":
        p.add(name, f"wants one serving Deployment, has {[(w['kind'], w['metadata']['name']) for w in serve]}")
    if len(train) != 1 or train[0]["kind"] != "StatefulSet":
        p.add(name, f"wants one trainer StatefulSet, has {[(w['kind'], w['metadata']['name']) for w in train]}")
    for w in workloads:
        where = f"{name}: {w['kind']} {w['metadata']['name']}"
        spec = pod_spec(w)
        role = "serve" if w in serve else "train"
        prrd = [c for c in spec.get("containers", []) if c.get("name") == "prrd"]
        if len(prrd) != 1:
            p.add(where, "has no container `prrd`")
            continue
        c = prrd[0]
        args = c.get("args", [])
        if opt(args, "--role") != role:
            p.add(where, f"container prrd runs `--role {opt(args, '--role')}`, not `--role {role}`")
        for a in args:
            if a.startswith("--") and a.split("=", 1)[0] not in flags:
                p.add(where, f"flag `{a.split('=', 1)[0]}` is not in docs/configuration.md's table")
        env = {}
        for e in c.get("env", []):
            env[e["name"]] = e.get("value")
        for ef in c.get("envFrom", []):
            ref = ef.get("configMapRef", {}).get("name")
            if ref is not None:
                if ref not in cm_env:
                    p.add(where, f"envFrom names ConfigMap {ref}, which is not rendered")
                env.update(cm_env.get(ref, {}))
        for var in env:
            if var.startswith("PRRD_") and var not in variables:
                p.add(where, f"variable `{var}` is not in docs/configuration.md's table")
        # The config file prrd reads, from its mounted ConfigMap.
        config = {}
        path = opt(args, "--config")
        if path:
            found = False
            for m in c.get("volumeMounts", []):
                vol = next((v for v in spec.get("volumes", []) if v["name"] == m["name"]), {})
                cmname = vol.get("configMap", {}).get("name")
                if cmname and path.startswith(m["mountPath"].rstrip("/") + "/"):
                    key = path[len(m["mountPath"].rstrip("/")) + 1 :]
                    if (cmname, key) in configs:
                        config, found = configs[(cmname, key)], True
            if not found:
                p.add(where, f"--config {path} is not a TOML key of a mounted ConfigMap")
        ports = {pt.get("name"): pt["containerPort"] for pt in c.get("ports", [])}
        tls = bool(opt(args, "--tls-cert") or env.get("PRRD_TLS_CERT") or config.get("tls_cert"))
        for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
            probe = c.get(kind)
            if probe is None:
                if kind != "startupProbe":
                    p.add(where, f"container prrd has no {kind}")
                continue
            handlers = [h for h in ("grpc", "httpGet", "tcpSocket", "exec") if h in probe]
            if len(handlers) != 1:
                p.add(where, f"{kind} has {len(handlers)} handlers {handlers}; a probe takes one")
                continue
            if tls:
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
                elif g.get("port") != ports.get("grpc") or g.get("service", None) != "":
                    p.add(where, f"{kind} probes port {g.get('port')} service {g.get('service')!r}, not the grpc port {ports.get('grpc')} service ''")
        listen = config.get("metrics_listen") or env.get("PRRD_METRICS_LISTEN")
        if listen and ports.get("metrics") and not str(listen).endswith(f":{ports['metrics']}"):
            p.add(where, f"metrics_listen {listen} is not the metrics port {ports['metrics']}")
        ann = w["spec"]["template"].get("metadata", {}).get("annotations", {})
        if ann.get("prometheus.io/scrape") != "true" or ann.get("prometheus.io/port") != str(ports.get("metrics")):
            p.add(where, "the pod template lacks prometheus.io/scrape and prometheus.io/port of the metrics port")
        # SIGTERM comes after the preStop; the calls in flight then get prrd's grace period.
        grace = seconds(env.get("PRRD_GRACE_PERIOD_SECS") or config.get("grace_period_secs", 10))
        pre = c.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
        pause = seconds(pre[1]) if len(pre) == 2 and pre[0] == "sleep" else PRESTOP_FALLBACK
        total = spec.get("terminationGracePeriodSeconds", 30)
        if grace is None or total <= pause + grace:
            p.add(where, f"terminationGracePeriodSeconds {total} is not above the preStop {pause} s plus grace_period_secs {grace}")
        want_image = "prrd-serve" if role == "serve" else "prrd-train"
        for cc in spec.get("containers", []) + spec.get("initContainers", []):
            if image_name(cc.get("image", "")) != want_image:
                p.add(where, f"container {cc['name']} runs {cc.get('image')}, not the {want_image} image")
        res = c.get("resources", {})
        if not res.get("requests", {}).get("cpu") or not res.get("limits", {}).get("memory"):
            p.add(where, "container prrd lacks a CPU request or a memory limit")
        # Every token file the config names is on a mounted volume.
        mounts = [m["mountPath"].rstrip("/") + "/" for m in c.get("volumeMounts", [])]
        for k in ("admin_token_file", "policy_token_file", "env_token_file", "tls_cert", "tls_key"):
            f = config.get(k) or env.get("PRRD_" + k.upper())
            if f and not any(f.startswith(m) for m in mounts):
                p.add(where, f"{k} {f} is on no mounted volume")

    for d in serve:
        where = f"{name}: Deployment {d['metadata']['name']}"
        ru = d["spec"].get("strategy", {}).get("rollingUpdate", {})
        if d["spec"].get("strategy", {}).get("type") != "RollingUpdate" or ru.get("maxUnavailable") != 0:
            p.add(where, "the rollout must be RollingUpdate with maxUnavailable 0")
        hpas = [h for h in by_kind.get("HorizontalPodAutoscaler", [])
                if h["spec"]["scaleTargetRef"].get("kind") == "Deployment"
                and h["spec"]["scaleTargetRef"].get("name") == d["metadata"]["name"]]
        if len(hpas) != 1:
            p.add(where, f"wants one HorizontalPodAutoscaler, has {len(hpas)}")
        else:
            h = hpas[0]
            if h["apiVersion"] != "autoscaling/v2" or not any(
                m.get("type") == "Resource" and m.get("resource", {}).get("name") == "cpu" for m in h["spec"].get("metrics", [])
            ):
                p.add(f"{name}: HorizontalPodAutoscaler {h['metadata']['name']}", "does not scale on CPU (autoscaling/v2)")
            if "replicas" in d["spec"]:
                p.add(where, "sets spec.replicas, which every apply would reset under its HPA")
        labels = d["spec"]["template"]["metadata"]["labels"]
        selects = lambda sel: sel and all(labels.get(k) == v for k, v in sel.items())
        if not any(selects(b["spec"]["selector"].get("matchLabels")) for b in by_kind.get("PodDisruptionBudget", [])):
            p.add(where, "no PodDisruptionBudget selects its pods")
        services = [s for s in by_kind.get("Service", []) if selects(s["spec"].get("selector"))]
        if not any(s["spec"].get("clusterIP") == "None" for s in services):
            p.add(where, "no headless Service (clusterIP: None) selects its pods")
        if not any(s["spec"].get("clusterIP") != "None" for s in services):
            p.add(where, "no ClusterIP Service selects its pods")
    for s in train:
        where = f"{name}: StatefulSet {s['metadata']['name']}"
        if s["spec"].get("replicas") != 1:
            p.add(where, f"has {s['spec'].get('replicas')} replicas: the trainer owns its data folder, exactly 1")
        c = next((c for c in pod_spec(s).get("containers", []) if c.get("name") == "prrd"), {})
        data = opt(c.get("args", []), "--data-dir")
        claims = {t["metadata"]["name"] for t in s["spec"].get("volumeClaimTemplates", [])}
        if not any(m["name"] in claims and m["mountPath"].rstrip("/") == str(data).rstrip("/") for m in c.get("volumeMounts", [])):
            p.add(where, f"--data-dir {data} is not a volumeClaimTemplate's mount")

    # The serving image is the lean build: its stage copies the prrd that the builder built with
    # the `train` feature off, and no libtorch or MuJoCo.
    stages, current = {}, None
    for line in containerfile.read_text().splitlines():
        m = re.match(r"\s*FROM\s+\S+(?:\s+AS\s+(\S+))?", line, re.I)
        if m:
            current = (m.group(1) or "").lower()
            stages[current] = []
        elif current is not None:
            stages[current].append(line)
    builder = "\n".join(stages.get("builder", []))
    serve_stage = "\n".join(stages.get("serve", []))
    if "--no-default-features" not in builder or "/out/serve/" not in builder:
        p.add(containerfile.name, "the builder stage does not build the lean prrd (--no-default-features) into /out/serve/")
    if "/out/serve/" not in serve_stage or re.search(r"libtorch|mujoco", serve_stage, re.I):
        p.add(containerfile.name, "the serve stage does not take the lean prrd from /out/serve/, or carries libtorch or MuJoCo")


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
        check_rendered(name, objs, table, root / "deploy" / "Containerfile", p)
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
