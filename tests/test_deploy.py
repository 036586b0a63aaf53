"""Static validation of deploy/: Kubernetes manifests (the official client's typed models),
the compose file and the Dockerfile (no cluster and no Docker daemon needed)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
k8s = pytest.importorskip("kubernetes.client")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
KINDS = {
    ("apps/v1", "Deployment"): "V1Deployment",
    ("v1", "Service"): "V1Service",
    ("v1", "ConfigMap"): "V1ConfigMap",
    ("v1", "Secret"): "V1Secret",
    ("v1", "PersistentVolumeClaim"): "V1PersistentVolumeClaim",
    ("batch/v1", "Job"): "V1Job",
}


def manifests() -> list[tuple[str, dict]]:
    docs = []
    for path in sorted((DEPLOY / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                docs.append((path.name, doc))
    return docs


def unknown_keys(original, sanitized, where="") -> list[str]:
    """Keys of the manifest that the typed model did not keep (misspelled / misplaced fields)."""
    out = []
    if isinstance(original, dict):
        if not isinstance(sanitized, dict):
            return [where or "/"]
        for k, v in original.items():
            if k not in sanitized:
                out.append(f"{where}/{k}")
            else:
                out += unknown_keys(v, sanitized[k], f"{where}/{k}")
    elif isinstance(original, list):
        for i, (a, b) in enumerate(zip(original, sanitized)):
            out += unknown_keys(a, b, f"{where}[{i}]")
    return out


def typed(doc: dict):
    cls = getattr(k8s, KINDS[(doc["apiVersion"], doc["kind"])])
    return cls.from_dict(doc)


def test_every_manifest_deserialises_into_its_typed_model():
    docs = manifests()
    assert any(name == "simulate-indexed-job.yaml" for name, _ in docs)
    api = k8s.ApiClient()
    for name, doc in docs:
        assert (doc.get("apiVersion"), doc.get("kind")) in KINDS, f"{name}: unexpected kind {doc.get('kind')}"
        obj = typed(doc)  # raises on a missing required field or a wrong type
        assert obj.metadata.name and re.fullmatch(r"[a-z0-9]([-a-z0-9]*[a-z0-9])?", obj.metadata.name)
        extra = unknown_keys(doc, api.sanitize_for_serialization(obj))
        assert not extra, f"{name} {doc['kind']}/{obj.metadata.name}: unknown fields {extra}"


def _objects():
    out: dict[str, dict] = {}
    for _, doc in manifests():
        out.setdefault(doc["kind"], {})[doc["metadata"]["name"]] = typed(doc)
    return out


def test_deployments_services_config_fit_together():
    objs = _objects()
    deps, svcs = objs["Deployment"], objs["Service"]
    assert {"lgbnd-api", "lgbnd-worker", "lgbnd-redis"} <= set(deps)
    for name, d in deps.items():
        labels = d.spec.template.metadata.labels
        assert all(labels.get(k) == v for k, v in d.spec.selector.match_labels.items()), name
        for c in d.spec.template.spec.containers:
            for src in c.env_from or []:
                if src.config_map_ref:
                    assert src.config_map_ref.name in objs["ConfigMap"]
                if src.secret_ref:
                    assert src.secret_ref.name in objs["Secret"]
            for e in c.env or []:
                if e.value_from and e.value_from.secret_key_ref:
                    ref = e.value_from.secret_key_ref
                    assert ref.key in objs["Secret"][ref.name].string_data
            for v in d.spec.template.spec.volumes or []:
                if v.persistent_volume_claim:
                    assert v.persistent_volume_claim.claim_name in objs.get("PersistentVolumeClaim", {}), name
    owners = [*deps.values(), *objs.get("Job", {}).values()]  # the training Job's pods answer its headless Service
    for name, s in svcs.items():  # every Service selects some Deployment's or Job's pods, on a named port it has
        targets = [d for d in owners if all(d.spec.template.metadata.labels.get(k) == v for k, v in s.spec.selector.items())]
        assert targets, name
        ports = {p.name for c in targets[0].spec.template.spec.containers for p in c.ports or []}
        assert all(p.target_port in ports or isinstance(p.target_port, int) for p in s.spec.ports), name
    api = deps["lgbnd-api"].spec.template.spec.containers[0]
    assert api.readiness_probe.http_get.path == "/readyz" and api.liveness_probe.http_get.path == "/healthz"
    worker = deps["lgbnd-worker"].spec.template.spec.containers[0]
    assert worker.resources.requests["nvidia.com/gpu"] == "1" and worker.resources.limits["nvidia.com/gpu"] == "1"
    assert "lgbnd worker" in " ".join(worker.args)
    cfg = objs["ConfigMap"]["lgbnd-config"].data
    assert cfg["LGBND_QUEUE_BACKEND"] == "redis" and "LGBND_REDIS_URL" in objs["Secret"]["lgbnd-secrets"].string_data


def _parse_cli(argv: list[str]):
    from lgbnd.cli import build_parser

    return build_parser()[0].parse_args(argv)


def _dockerfile():
    text = (DEPLOY / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)
    return [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]


def test_dockerfile_static():
    import json

    lines = _dockerfile()
    assert lines[0].startswith("ARG BASE_IMAGE=") and lines[1] == "FROM ${BASE_IMAGE}"
    copies = [shlex.split(line)[1:] for line in lines if line.startswith("COPY ")]
    assert copies
    for args in copies:
        for src in [a for a in args if not a.startswith("--")][:-1]:
            assert (ROOT / src).exists(), f"COPY source {src} missing from the build context"
    copied = {a for args in copies for a in args[:-1]}
    for needed in ("pyproject.toml", "lgbnd", "service", "client/lgbnd_client", "client/lgbnd_types"):
        assert needed in copied
    cmd = json.loads(next(line for line in lines if line.startswith("CMD "))[4:])
    assert cmd[0] == "lgbnd" and 'lgbnd = "lgbnd.cli:main"' in (ROOT / "pyproject.toml").read_text()
    args = _parse_cli(cmd[1:])
    assert args.command == "serve" and args.host == "0.0.0.0"


def test_dockerfile_installs_the_cpu_torch_unless_given_a_cuda_index():
    """The default build gets the CPU wheel from its own index (PyPI's x86-64 Linux wheel is a CUDA build);
    a CUDA image is one build argument away, and the build says which torch it got."""
    lines = _dockerfile()
    args = dict(line[4:].split("=", 1) for line in lines if line.startswith("ARG ") and "=" in line)
    assert args["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"
    install = next(line for line in lines if "$TORCH_SPEC" in line)
    assert '--index-url "$TORCH_INDEX_URL"' in install and "torch.version.cuda" in install
    text = (DEPLOY / "Dockerfile").read_text()
    assert "--build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu" in text  # documented in the header


def test_compose_file():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = compose["services"]
    assert {"api", "redis", "worker"} <= set(services)
    assert (ROOT / services["api"]["build"]["context"].replace("..", ".") / services["api"]["build"]["dockerfile"]).is_file()
    worker_cmd = services["worker"]["command"]
    args = _parse_cli(worker_cmd[1:])
    assert args.command == "worker" and args.redis.startswith("redis://redis:") and args.device == "cpu"
    assert services["worker"]["image"] == services["api"]["image"]
    assert "--save" in services["redis"]["command"]
    env = services["api"]["environment"]
    assert env["LGBND_REDIS_URL"].startswith("redis://redis:")


def test_compose_gpu_worker_is_behind_its_profile():
    """The GPU worker starts only with --profile gpu (no GPU needed otherwise), reserves an NVIDIA GPU, runs
    --device cuda, and its image is built from a CUDA torch index."""
    services = yaml.safe_load((DEPLOY / "compose.yaml").read_text())["services"]
    gpu = services["worker-gpu"]
    assert gpu["profiles"] == ["gpu"]
    assert all("profiles" not in services[name] for name in ("api", "redis", "worker"))  # the default stack
    args = _parse_cli(gpu["command"][1:])
    assert args.command == "worker" and args.device == "cuda" and args.redis == services["worker"]["command"][3]
    (device,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and device["capabilities"] == ["gpu"] and device["count"] == 1
    assert "/whl/cu" in gpu["build"]["args"]["TORCH_INDEX_URL"] and gpu["image"] != services["api"]["image"]
    assert gpu["build"]["dockerfile"] == services["api"]["build"]["dockerfile"]


def test_k8s_worker_and_api_commands_parse():
    objs = _objects()
    api = objs["Deployment"]["lgbnd-api"].spec.template.spec.containers[0]
    assert _parse_cli(api.command[1:]).command == "serve"
    worker = objs["Deployment"]["lgbnd-worker"].spec.template.spec.containers[0]
    line = worker.args[0].replace("exec ", "", 1)
    argv = [a if not a.startswith("$") else "x" for a in shlex.split(line.replace('"', ""))]
    args = _parse_cli(argv[1:])
    assert args.command == "worker" and args.device == "cuda"  # the GPU it requests is the one it runs on
    probe = worker.liveness_probe._exec.command
    import importlib

    assert probe[:2] == ["python", "-m"] and importlib.util.find_spec(probe[2]) is not None


def _documented_training_commands() -> dict[str, list[str]]:
    """The training recipe as docs/data-and-training.md states it: the `lgbnd train roi` and `lgbnd train
    dynamics` lines of the bash block under "Training", continuation lines joined, comments dropped."""
    text = (ROOT / "docs" / "data-and-training.md").read_text()
    section = text.split("## Training: `lgbnd train`", 1)[1]
    block = section.split("```bash\n", 1)[1].split("```", 1)[0].replace("\\\n", " ")
    commands = {}
    for line in block.splitlines():
        argv = shlex.split(line, comments=True)
        if argv[:2] == ["lgbnd", "train"] and argv[2] in ("roi", "dynamics"):
            commands[argv[2]] = argv[1:]
    return commands


def test_train_gpu_script_runs_the_documented_recipe(tmp_path):
    """deploy/train-gpu.sh runs the documented training commands with the same steps, batches and recipe
    options; only where data, runs and checkpoints go and the device differ (it once trained 50,000 steps of
    batch 32 while the docs said 20,000 of batch 8)."""
    import os
    import subprocess

    calls = tmp_path / "calls"
    fake = tmp_path / "lgbnd"
    fake.write_text(f'#!/usr/bin/env bash\nprintf "%q " "$@" >> {calls}\necho >> {calls}\n')
    fake.chmod(0o755)
    env = {**os.environ, "LGBND": str(fake), "PATH": os.environ["PATH"]}
    subprocess.run(["bash", str(DEPLOY / "train-gpu.sh"), str(tmp_path / "data"), str(tmp_path / "run")],
                   env=env, check=True, capture_output=True, text=True, timeout=60)
    ran = {argv[1]: argv for argv in (shlex.split(line) for line in calls.read_text().splitlines())}
    documented = _documented_training_commands()
    assert set(documented) == {"roi", "dynamics"} and set(ran) == {"roi", "dynamics"}
    where = {"data", "out", "base", "device", "checkpoint_every"}
    for name in ("roi", "dynamics"):
        doc, script = vars(_parse_cli(documented[name])), vars(_parse_cli(ran[name]))
        assert {k: v for k, v in script.items() if k not in where} == {k: v for k, v in doc.items() if k not in where}, name
        assert script["device"] == "cuda" and str(script["data"]) == str(tmp_path / "data")
    assert str(vars(_parse_cli(ran["dynamics"]))["base"]) == str(tmp_path / "run" / "roi" / "final")


def test_k8s_training_job_runs_the_documented_recipe_under_torchrun():
    """deploy/k8s/train-job.yaml: each pod of the Indexed Job is torchrun's node JOB_COMPLETION_INDEX of as many
    nodes as the Job has pods, found through its headless Service, and runs the documented commands with
    the same steps, batches and recipe options (only where data and runs go, the device and saving differ)."""
    objs = _objects()
    job, service = objs["Job"]["lgbnd-train"], objs["Service"]["lgbnd-train"]
    pod = job.spec.template.spec
    assert job.spec.completion_mode == "Indexed" and job.spec.completions == job.spec.parallelism
    assert service.spec.cluster_ip == "None" and pod.subdomain == service.metadata.name
    container = pod.containers[0]
    env = {e.name: e.value for e in container.env}
    assert int(env["NUM_NODES"]) == job.spec.completions
    assert container.resources.limits["nvidia.com/gpu"] == env["GPUS_PER_NODE"]
    port = next(p.container_port for p in container.ports if p.name == "rendezvous")
    ran = {}
    for line in container.args[0].splitlines():
        argv = shlex.split(line)
        if argv[:1] != ["torchrun"]:
            continue
        split = argv.index("-m")
        launch = dict(zip(argv[1:split:2], argv[2:split:2]))
        assert launch == {"--nnodes": "${NUM_NODES}", "--nproc-per-node": "${GPUS_PER_NODE}",
                          "--node-rank": "${JOB_COMPLETION_INDEX}", "--master-port": str(port),
                          "--master-addr": f"{job.metadata.name}-0.{service.metadata.name}"}
        assert argv[split + 1] == "lgbnd.cli"
        ran[argv[split + 3]] = argv[split + 2:]
    documented = _documented_training_commands()
    assert list(ran) == ["roi", "dynamics"] and set(documented) == set(ran)
    where = {"data", "out", "base", "device", "checkpoint_every"}
    ranks = job.spec.completions * int(env["GPUS_PER_NODE"])
    for name in ("roi", "dynamics"):
        doc, job_args = vars(_parse_cli(documented[name])), vars(_parse_cli(ran[name]))
        assert {k: v for k, v in job_args.items() if k not in where} == {k: v for k, v in doc.items() if k not in where}
        assert job_args["device"] == "cuda" and job_args["batch"] % ranks == 0, name  # the global batch splits evenly
    assert vars(_parse_cli(ran["dynamics"]))["base"] == str(Path(vars(_parse_cli(ran["roi"]))["out"]) / "final")
