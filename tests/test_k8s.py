"""deploy/k8s/: the Kubernetes manifests are well-formed and agree with the programs they run.

No cluster is needed. The manifests are parsed, the two kustomizations rendered (their
resources and namespace), the pods' scripts run in a shell with stand-in programs that
record their argv, and each argv is read by the real ``cvfl-server`` / ``cvfl-vehicle``
parser (as tests/test_docker_files.py does for compose). A StatefulSet pod's name is run
through the vehicle's scripts against a real PKI: the ordinal becomes ``--vehicle-id``
and the certificate the vehicle loads names that vehicle. ``kubernetes-validate``
checks every object against the Kubernetes schemas, offline. Where kubectl exists,
``kubectl kustomize`` must render the same objects and ``kubectl create secret``
accept the documented commands; where an API server answers too, ``kubectl apply
--dry-run=client`` must accept the manifests.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from cvfl.cli import options as opt
from cvfl.core.errors import ExitCode
from cvfl.learning.datasets import DEBIAN_FASHION_MNIST_DIR
from cvfl.transport import pki as pki_lib
from cvfl.transport.probes import MEC_JOIN
from tests.cli_argv import SCRIPTS, parse_cli

yaml = pytest.importorskip("yaml", reason="PyYAML parses the manifests (pip install pyyaml)")

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
OVERLAYS = ("service", "job")  # the server as a Deployment / as a Job
SERVER_KIND = {"service": "Deployment", "job": "Job"}
DOC = ROOT / "docs" / "kubernetes.md"
API_VERSIONS = {
    "ConfigMap": "v1",
    "Service": "v1",
    "PersistentVolumeClaim": "v1",
    "Pod": "v1",
    "Deployment": "apps/v1",
    "StatefulSet": "apps/v1",
    "Job": "batch/v1",
}
WORKLOADS = ("Deployment", "StatefulSet", "Job")
SECRET_FILES = {  # what each Secret may hold: never ca.key (it issues and revokes), the server's key only the server's
    "cvfl-server-tls": {"ca.crt", "crl.pem", "server.crt", "server.key"},
    "cvfl-vehicle-tls": {"ca.crt", "crl.pem", "vehicle-<i>.crt", "vehicle-<i>.key"},
}


# --- reading the manifests -------------------------------------------------------------


def manifest_files() -> list[Path]:
    """Return every YAML file under deploy/k8s."""
    return sorted(K8S.rglob("*.yaml"))


def load(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def render(directory: Path) -> list[dict]:
    """Return the objects ``kubectl kustomize directory`` makes: its resources, recursively, in its namespace.

    Only what these kustomizations use is understood; any other field fails, so the
    rendering here cannot silently differ from kustomize's.
    """
    (kustomization,) = load(directory / "kustomization.yaml")
    assert kustomization["kind"] == "Kustomization"
    unknown = set(kustomization) - {"apiVersion", "kind", "namespace", "resources"}
    assert not unknown, f"{directory}: kustomization fields this test does not render: {unknown}"
    objects = []
    for resource in kustomization["resources"]:
        path = (directory / resource).resolve()
        objects += render(path) if path.is_dir() else load(path)
    if "namespace" in kustomization:
        objects = [{**o, "metadata": {**o["metadata"], "namespace": kustomization["namespace"]}} for o in objects]
    return objects


def by_kind(objects: list[dict], kind: str) -> dict[str, dict]:
    return {o["metadata"]["name"]: o for o in objects if o["kind"] == kind}


def the(objects: list[dict], kind: str, name: str) -> dict:
    found = by_kind(objects, kind)
    assert name in found, f"no {kind} {name} (have {sorted(found)})"
    return found[name]


def pod_template(workload: dict) -> dict:
    """Return the pod (metadata and spec) a workload or a Pod runs."""
    return workload if workload["kind"] == "Pod" else workload["spec"]["template"]


def container(workload: dict, name: str, init: bool = False) -> dict:
    containers = pod_template(workload)["spec"]["initContainers" if init else "containers"]
    (found,) = [c for c in containers if c["name"] == name]
    return found


def mounts(pod: dict, box: dict) -> dict[str, dict]:
    """Return a container's mounts by mount path, each with its pod volume under ``"volume"``."""
    volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
    return {m["mountPath"]: {**m, "volume": volumes[m["name"]]} for m in box.get("volumeMounts", [])}


def server(objects: list[dict]) -> dict:
    (workload,) = [o for o in objects if o["kind"] in ("Deployment", "Job") and o["metadata"]["name"] == "cvfl-server"]
    return workload


# --- running the pods' scripts ---------------------------------------------------------


class Pod:
    """A container's mounts as directories of ``tmp``, its env, and stand-ins for the programs its script runs."""

    def __init__(self, objects: list[dict], workload: dict, box: dict, tmp: Path, env: dict[str, str] | None = None):
        self.pod, self.box, self.tmp = pod_template(workload), box, tmp
        self.execed: bool | None = None  # after run(): whether the program replaced the shell (exec)
        self.mounts = mounts(self.pod, box)
        self.paths = {target: tmp / "mnt" / target.strip("/").replace("/", "_") for target in self.mounts}
        for target, path in self.paths.items():
            path.mkdir(parents=True, exist_ok=True)
            volume = self.mounts[target]["volume"]
            if "configMap" in volume:  # the ConfigMap's keys are its files
                for key, text in the(objects, "ConfigMap", volume["configMap"]["name"])["data"].items():
                    (path / key).write_text(text)
        directory, name = os.path.split(box["command"][1])
        assert directory in self.paths, f"{box['name']}: its script {box['command'][1]} is on no mounted volume"
        self.script = (self.paths[directory] / name).read_text()
        self.env = {e["name"]: e["value"] for e in box.get("env", []) if "value" in e} | (env or {})
        self.bin = tmp / "bin"
        self.bin.mkdir(exist_ok=True)
        for program in (*SCRIPTS, "sleep"):  # each records its argv, NUL-separated, and exits 0
            stand_in = self.bin / program
            stand_in.write_text(
                f'#!/bin/sh\necho $$ > "$ARGV_LOG.pid"\nprintf "%s\\0" "{program}" "$@" > "$ARGV_LOG"\n'
            )
            stand_in.chmod(0o755)

    def host_path(self, path: str) -> Path:
        """Return where ``path`` of the container lies in ``tmp``."""
        for target in sorted(self.paths, key=len, reverse=True):
            if path == target or path.startswith(target + "/"):
                return self.paths[target] / path[len(target) :].lstrip("/")
        raise AssertionError(f"{path} is on no volume of {self.box['name']}")

    def run(self, extra_env: dict[str, str] | None = None) -> tuple[subprocess.CompletedProcess, list[str] | None]:
        """Run the script; return its result and the argv of the program it ran (container paths), or None."""
        text = self.script
        for target in sorted(self.paths, key=len, reverse=True):  # container paths -> tmp, whole path words only
            text = re.sub(rf"(?<![\w/]){re.escape(target)}(?=/|\b|$)", str(self.paths[target]), text)
        log = self.tmp / "argv"
        log.unlink(missing_ok=True)
        Path(f"{log}.pid").unlink(missing_ok=True)
        env = {"PATH": f"{self.bin}:/usr/bin:/bin", "ARGV_LOG": str(log), **self.env, **(extra_env or {})}
        shell = subprocess.Popen(["sh", "-c", text], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        stdout, stderr = shell.communicate()
        done = subprocess.CompletedProcess(shell.args, shell.returncode, stdout, stderr)
        if not log.exists():
            self.execed = None
            return done, None
        self.execed = int(Path(f"{log}.pid").read_text()) == shell.pid  # the program took the shell's place: PID 1
        argv = log.read_bytes().decode().split("\0")[:-1]
        for target in sorted(self.paths, key=len, reverse=True):  # tmp -> container paths
            argv = [word.replace(str(self.paths[target]), target) for word in argv]
        return done, argv


# --- the files ---------------------------------------------------------------------------


def test_every_manifest_parses_as_objects_of_known_kinds_with_names():
    assert manifest_files()
    for path in manifest_files():
        documents = load(path)
        assert documents, f"{path}: empty"
        for document in documents:
            kind = document.get("kind")
            if kind in ("Kustomization", "Cluster"):  # kustomize's and kind's own files
                continue
            assert API_VERSIONS.get(kind) == document.get("apiVersion"), f"{path}: {kind} {document.get('apiVersion')}"
            assert re.fullmatch(r"[a-z0-9]([-a-z0-9]*[a-z0-9])?", document["metadata"]["name"]), path
            assert "namespace" not in document["metadata"], f"{path}: the kustomization sets the namespace"


def test_each_overlay_renders_the_common_objects_and_its_own_server_in_one_namespace():
    common = {(o["kind"], o["metadata"]["name"]) for o in render(K8S / "common")}
    assert common == {
        ("ConfigMap", "cvfl-config"),
        ("ConfigMap", "cvfl-scripts"),
        ("PersistentVolumeClaim", "cvfl-runs"),
        ("Service", "cvfl-server"),
        ("Service", "cvfl-vehicle"),
        ("StatefulSet", "cvfl-vehicle"),
    }
    for overlay in OVERLAYS:
        objects = render(K8S / overlay)
        names = [(o["kind"], o["metadata"]["name"]) for o in objects]
        assert len(names) == len(set(names)), f"{overlay}: an object twice"
        assert set(names) == common | {(SERVER_KIND[overlay], "cvfl-server")}, overlay
        assert {o["metadata"]["namespace"] for o in objects} == {"cvfl"}
    # every file is in a kustomization, or is one of the two applied by hand
    used = {
        p.resolve()
        for overlay in ("common", *OVERLAYS)
        for p in [
            K8S / overlay / "kustomization.yaml",
            *(K8S / overlay / r for r in load(K8S / overlay / "kustomization.yaml")[0]["resources"]),
        ]
    }
    assert {p.resolve() for p in manifest_files()} - used == {K8S / "kind.yaml", K8S / "tools" / "runs-reader.yaml"}


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_selectors_match_their_pods_and_the_services_select_the_right_ones(overlay):
    objects = render(K8S / overlay)
    workloads = [o for o in objects if o["kind"] in WORKLOADS]
    for workload in workloads:
        labels = pod_template(workload)["metadata"]["labels"]
        if workload["kind"] != "Job":  # a Job makes its own selector
            assert workload["spec"]["selector"]["matchLabels"].items() <= labels.items(), workload["metadata"]["name"]

    def selected(service: dict) -> list[str]:
        return [
            w["metadata"]["name"] + "/" + w["kind"]
            for w in workloads
            if service["spec"]["selector"].items() <= pod_template(w)["metadata"]["labels"].items()
        ]

    services = by_kind(objects, "Service")
    assert selected(services["cvfl-server"]) == [f"cvfl-server/{SERVER_KIND[overlay]}"]
    assert selected(services["cvfl-vehicle"]) == ["cvfl-vehicle/StatefulSet"]
    vehicles = the(objects, "StatefulSet", "cvfl-vehicle")
    assert vehicles["spec"]["serviceName"] == "cvfl-vehicle" and services["cvfl-vehicle"]["spec"]["clusterIP"] == "None"
    if overlay == "service":
        deployment = server(objects)
        assert deployment["spec"]["replicas"] == 1 and deployment["spec"]["strategy"]["type"] == "Recreate"
    else:
        assert pod_template(server(objects))["spec"]["restartPolicy"] == "OnFailure"


def pod_specs() -> list[tuple[str, list[dict], dict]]:
    """Return (where, the objects around it, workload) for every workload of both overlays and the tools' Pod."""
    found = [
        (overlay, render(K8S / overlay), w)
        for overlay in OVERLAYS
        for w in render(K8S / overlay)
        if w["kind"] in WORKLOADS
    ]
    for pod in load(K8S / "tools" / "runs-reader.yaml"):
        found.append(("tools", render(K8S / "job"), pod))
    return found


def test_every_volume_mount_claim_config_map_secret_and_port_a_pod_names_exists():
    secrets = set()
    for where, objects, workload in pod_specs():
        pod = pod_template(workload)
        name = f"{where}: {workload['kind']} {workload['metadata']['name']}"
        volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
        assert len(volumes) == len(pod["spec"]["volumes"]), f"{name}: two volumes of one name"
        boxes = pod["spec"]["containers"] + pod["spec"].get("initContainers", [])
        used = {m["name"] for box in boxes for m in box.get("volumeMounts", [])}
        assert used == set(volumes), f"{name}: mounts {used}, volumes {set(volumes)}"
        for volume in volumes.values():
            if "persistentVolumeClaim" in volume:
                the(objects, "PersistentVolumeClaim", volume["persistentVolumeClaim"]["claimName"])
            if "configMap" in volume:
                the(objects, "ConfigMap", volume["configMap"]["name"])
            if "secret" in volume:  # made by hand (docs/kubernetes.md): only the two documented ones
                secret = volume["secret"]["secretName"]
                assert secret in SECRET_FILES, f"{name}: Secret {secret}"
                secrets.add(secret)
                for item in volume["secret"].get("items", []):
                    assert item["key"] in SECRET_FILES[secret], f"{name}: {secret} holds no {item['key']}"
                assert volume["secret"]["defaultMode"] & 0o7027 == 0, f"{name}: keys readable by others"
            if "hostPath" in volume:  # the data set: Debian's, where compose's DATA_DIR points by default
                assert volume["hostPath"] == {"path": str(DEBIAN_FASHION_MNIST_DIR), "type": "Directory"}
        for box in boxes:
            ports = {p["name"]: p["containerPort"] for p in box.get("ports", [])}
            probe = box.get("readinessProbe", {}).get("grpc", {}).get("port")  # the kubelet's grpc.health.v1
            assert probe is None or probe == ports.get("health"), f"{name}: probe port {probe}"
            for target, mount in mounts(pod, box).items():
                # written: the server's results, and the vehicle's own /pki by the init container that fills it
                writable = (box["name"], target) in {("server", "/runs"), ("pki", "/pki")}
                assert mount.get("readOnly", False) != writable, (
                    f"{name}: {box['name']} mounts {target} {'read-only' if writable else 'writable'}"
                )
    assert secrets == set(SECRET_FILES)


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_service_ports_are_the_ports_the_programs_listen_on(overlay, tmp_path):
    objects = render(K8S / overlay)
    services = by_kind(objects, "Service")
    mec = server(objects)
    argv = Pod(objects, mec, container(mec, "server"), tmp_path / "server").run()[1]
    listen_port = int(parse_cli(argv)["listen"].rsplit(":", 1)[1])
    (port,) = services["cvfl-server"]["spec"]["ports"]
    server_ports = {p["name"]: p["containerPort"] for p in container(mec, "server")["ports"]}
    assert port["port"] == server_ports[port["targetPort"]] == listen_port
    vehicles = the(objects, "StatefulSet", "cvfl-vehicle")
    env = {"POD_NAME": "cvfl-vehicle-0", "POD_IP": "10.244.0.9"}
    vehicle = parse_cli(Pod(objects, vehicles, container(vehicles, "vehicle"), tmp_path / "vehicle", env).run()[1])
    # the vehicles call the server by its Service's name and port
    assert vehicle["server"] == f"cvfl-server:{port['port']}"
    (v2v,) = services["cvfl-vehicle"]["spec"]["ports"]
    vehicle_ports = {p["name"]: p["containerPort"] for p in container(vehicles, "vehicle")["ports"]}
    assert int(vehicle["v2v_listen"].rsplit(":", 1)[1]) == vehicle_ports[v2v["targetPort"]] == v2v["port"]
    assert vehicle["v2v_advertise"] == f"10.244.0.9:{v2v['port']}"
    # the kubelet probes each program's plaintext health port (it speaks no TLS), on the pod's address: the
    # server's readiness name (SERVING while vehicles may join: the Service routes them meanwhile), a vehicle's ""
    for workload, params, service in (
        (mec, parse_cli(argv), MEC_JOIN),
        (vehicles, vehicle, None),
    ):
        box = container(workload, workload["metadata"]["labels"]["app.kubernetes.io/component"])
        probe = box["readinessProbe"]["grpc"]
        assert params["health_listen"] == f"0.0.0.0:{probe['port']}" and probe.get("service") == service
        assert {"health": probe["port"]}.items() <= {p["name"]: p["containerPort"] for p in box["ports"]}.items()
    # the image's EXPOSE names both ports
    exposed = set(re.search(r"^EXPOSE (.*)$", (ROOT / "docker" / "Dockerfile").read_text(), re.M)[1].split())
    assert exposed == {str(listen_port), str(v2v["port"])}


# --- the server --------------------------------------------------------------------------


def resolve_config(pod: Pod, params: dict):
    """Return the config the server would run with: its --config file from the ConfigMap, the host's data set."""
    config_file = pod.host_path(str(params["config"]))
    data_dir = DEBIAN_FASHION_MNIST_DIR if DEBIAN_FASHION_MNIST_DIR.is_dir() else None
    return opt.resolve(config_file, list(params["set_"]), data_dir, time_scale=params["time_scale"])


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_the_server_command_parses_and_mounts_what_it_reads_and_writes(overlay, tmp_path):
    objects = render(K8S / overlay)
    mec = server(objects)
    pod = Pod(objects, mec, container(mec, "server"), tmp_path)
    done, argv = pod.run()
    assert done.returncode == 0 and argv[0] == "cvfl-server" and pod.execed, done.stderr
    params = parse_cli(argv)
    assert params["force"] and not params["resume"]  # nothing in /runs/RUN_NAME yet: the run starts
    # it reads its config, the data set and its PKI read-only; writes its run on the claim
    assert pod.mounts[str(params["config"].parent)]["volume"]["configMap"]["name"] == "cvfl-config"
    assert (
        pod.mounts[str(params["data_dir"])]["readOnly"] and "hostPath" in pod.mounts[str(params["data_dir"])]["volume"]
    )
    tls = pod.mounts[str(params["tls_dir"])]
    assert tls["readOnly"] and tls["volume"]["secret"]["secretName"] == "cvfl-server-tls" and not params["insecure"]
    assert (params["tls_ca"], params["tls_cert"], params["tls_key"]) == (None, None, None)
    runs = pod.mounts[str(params["out"].parent)]
    assert runs["volume"]["persistentVolumeClaim"]["claimName"] == "cvfl-runs" and not runs.get("readOnly")
    assert params["out"].name == pod.env["RUN_NAME"] == "demo"
    # the run's configuration: as many vehicles as the StatefulSet runs
    config = resolve_config(pod, params)
    assert config.run.vehicles == the(objects, "StatefulSet", "cvfl-vehicle")["spec"]["replicas"]
    assert config.network.time_scale == 1.0 and config.network.join_timeout_s >= 300


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_a_restarted_server_resumes_its_run_and_a_complete_run_is_not_run_again(overlay, tmp_path):
    objects = render(K8S / overlay)
    mec = server(objects)
    pod = Pod(objects, mec, container(mec, "server"), tmp_path)
    out = pod.host_path(f"/runs/{pod.env['RUN_NAME']}")
    out.mkdir(parents=True)
    (out / "metrics.jsonl").write_text("")  # a start that finished no round: started over
    assert parse_cli(pod.run()[1])["force"]
    (out / "checkpoint.npz").write_bytes(b"")
    (out / "summary.json").write_text(json.dumps({"status": "quorum lost"}, indent=2) + "\n")  # as the runner writes it
    params = parse_cli(pod.run()[1])
    assert params["resume"] and not params["force"]
    (out / "summary.json").write_text(json.dumps({"final_test_accuracy": 0.5, "status": "complete"}, indent=2) + "\n")
    done, argv = pod.run()
    assert done.returncode == 0 and f"run {pod.env['RUN_NAME']} is complete" in done.stdout
    # the Job ends; the Deployment's container stays up (else Kubernetes would restart it over and over)
    assert argv == (None if overlay == "job" else ["sleep", "infinity"])
    done, argv = pod.run({"WHEN_COMPLETE": "later"})
    assert done.returncode == ExitCode.CONFIG and argv is None and len(done.stderr.splitlines()) == 1
    # a degraded run ran all its rounds too: resuming it would only write its summary again, forever
    (out / "summary.json").write_text(json.dumps({"final_test_accuracy": 0.1, "status": "degraded"}, indent=2) + "\n")
    done, argv = pod.run()
    assert done.returncode == 0 and f"run {pod.env['RUN_NAME']} is degraded" in done.stdout


# --- the vehicles: ordinal -> vehicle id -> certificate ---------------------------------


def make_pki(directory: Path, vehicles: int) -> Path:
    pki_lib.create(directory, vehicles, ["cvfl-server"])
    return directory


def vehicle_secret(pki: Path, secret: Path) -> None:
    """Fill ``secret`` as the Secret cvfl-vehicle-tls made by the documented command is mounted."""
    argv = documented_secret_commands(pki)["cvfl-vehicle-tls"]
    secret.mkdir(parents=True, exist_ok=True)
    for name in argv:
        shutil.copy(pki / name, secret / name)


def test_statefulset_ordinals_are_vehicle_ids_and_select_their_certificates(tmp_path):
    objects = render(K8S / "job")
    vehicles = the(objects, "StatefulSet", "cvfl-vehicle")
    replicas = vehicles["spec"]["replicas"]
    assert vehicles["spec"]["podManagementPolicy"] == "Parallel"
    pki = make_pki(tmp_path / "pki", replicas)
    for ordinal in range(replicas):
        pod_name = f"{vehicles['metadata']['name']}-{ordinal}"  # the StatefulSet's pod names
        ip = f"10.244.1.{ordinal + 2}"
        root = tmp_path / pod_name
        init = Pod(objects, vehicles, container(vehicles, "pki", init=True), root, {"POD_NAME": pod_name})
        vehicle_secret(pki, init.host_path("/secret"))
        done, argv = init.run()
        assert done.returncode == 0 and argv is None, done.stderr
        box = container(vehicles, "vehicle")
        main = Pod(objects, vehicles, box, root, {"POD_NAME": pod_name, "POD_IP": ip})
        assert main.paths["/pki"] == init.paths["/pki"]  # one emptyDir, shared by the two containers
        own = main.host_path("/pki")
        assert {p.name: p.stat().st_mode & 0o777 for p in own.iterdir()} == {
            f"vehicle-{ordinal}.crt": 0o444,
            f"vehicle-{ordinal}.key": 0o400,
        }
        for name in ("ca.crt", "crl.pem"):  # the Secret's items at /tls
            shutil.copy(pki / name, main.host_path(f"/tls/{name}"))
        done, argv = main.run()
        assert done.returncode == 0 and argv[0] == "cvfl-vehicle" and main.execed, done.stderr
        params = parse_cli(argv)
        assert params["vehicle_id"] == str(ordinal)
        assert (str(params["tls_cert"]), str(params["tls_key"])) == (
            f"/pki/vehicle-{ordinal}.crt",
            f"/pki/vehicle-{ordinal}.key",
        )
        assert (str(params["tls_ca"]), str(params["tls_crl"])) == ("/tls/ca.crt", "/tls/crl.pem")
        assert params["v2v_advertise"] == f"{ip}:50052" and not params["insecure"]
        # the certificate the vehicle loads names it: cvfl-vehicle's own check passes
        tls = opt.tls_material(
            None,
            *(main.host_path(str(params[k])) for k in ("tls_ca", "tls_cert", "tls_key", "tls_crl")),
            params["insecure"],
        )
        assert tls.vehicle_id == ordinal and tls.revoked() == frozenset()
    # the vehicle's container sees its own key and no other: the Secret of all vehicles is the init container's only
    for target, mount in mounts(pod_template(vehicles), container(vehicles, "vehicle")).items():
        if "secret" in mount["volume"]:
            assert {i["key"] for i in mount["volume"]["secret"]["items"]} == {"ca.crt", "crl.pem"}, target


def test_a_vehicle_pod_without_a_certificate_or_an_ordinal_stops_with_one_line(tmp_path):
    objects = render(K8S / "job")
    vehicles = the(objects, "StatefulSet", "cvfl-vehicle")
    replicas = vehicles["spec"]["replicas"]
    pki = make_pki(tmp_path / "pki", 2)
    for pod_name, expected, code in (
        (f"cvfl-vehicle-{replicas}", f"vehicle-{replicas}.crt", ExitCode.IDENTITY),  # no certificate of its own
        ("cvfl-vehicle-x", "no ordinal", ExitCode.CONFIG),
    ):
        init = Pod(
            objects, vehicles, container(vehicles, "pki", init=True), tmp_path / pod_name, {"POD_NAME": pod_name}
        )
        vehicle_secret(pki, init.host_path("/secret"))
        done, _ = init.run()
        assert done.returncode == code and len(done.stderr.splitlines()) == 1 and expected in done.stderr, done.stderr
        assert not list(init.host_path("/pki").iterdir())


def test_a_vehicle_on_ipv6_advertises_a_bracketed_address(tmp_path):
    objects = render(K8S / "job")
    vehicles = the(objects, "StatefulSet", "cvfl-vehicle")
    pod = Pod(
        objects,
        vehicles,
        container(vehicles, "vehicle"),
        tmp_path,
        {"POD_NAME": "cvfl-vehicle-3", "POD_IP": "fd00:10:244::7"},
    )
    assert parse_cli(pod.run()[1])["v2v_advertise"] == "[fd00:10:244::7]:50052"


def test_a_deleted_pod_stops_its_program_at_once():
    """As PID 1 a process gets only the signals it handles: the hook's SIGINT is Python's from the start (SIGTERM's
    handler is the program's own, installed once it runs: docs/exit-codes.md)."""
    for where, _, workload in pod_specs():
        if where == "tools":
            continue
        for box in pod_template(workload)["spec"]["containers"]:
            assert box["lifecycle"]["preStop"]["exec"]["command"] == ["sh", "-c", "kill -INT 1"], box["name"]
    # the programs, once imported, still stop on SIGINT (KeyboardInterrupt: `cvfl-server: interrupted`)
    code = (
        "import signal, cvfl.cli.server, cvfl.cli.vehicle; "
        "print(signal.getsignal(signal.SIGINT) is signal.default_int_handler, signal.getsignal(signal.SIGTERM) == signal.SIG_DFL)"
    )
    # as a container's PID 1 starts: SIGINT at its default (a shell's background job would inherit it ignored)
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert done.stdout.split() == ["True", "True"]


# --- security ---------------------------------------------------------------------------


def test_every_pod_runs_as_the_image_user_without_privileges_or_an_api_token():
    uid = int(re.search(r"useradd [^\n]*--uid (\d+)", (ROOT / "docker" / "Dockerfile").read_text())[1])
    for where, _, workload in pod_specs():
        spec = pod_template(workload)["spec"]
        name = f"{where}: {workload['metadata']['name']}"
        assert spec["automountServiceAccountToken"] is False, name
        context = spec["securityContext"]
        assert context["runAsNonRoot"] and context["runAsUser"] == context["runAsGroup"] == context["fsGroup"] == uid, (
            name
        )
        for box in spec["containers"] + spec.get("initContainers", []):
            assert box["securityContext"] == {"allowPrivilegeEscalation": False}, name
            assert box["image"] == "cvfl:latest" and box["imagePullPolicy"] == "IfNotPresent", name


# --- the documentation ------------------------------------------------------------------


def doc_commands() -> list[str]:
    """Return the shell command lines of docs/kubernetes.md's ```sh blocks."""
    blocks = re.findall(r"```sh\n(.*?)```", DOC.read_text(), re.S)
    return [
        line.split("  #")[0].strip()
        for block in blocks
        for line in block.splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]


def documented_secret_commands(pki: Path) -> dict[str, list[str]]:
    """Run the doc's ``kubectl create secret`` lines in ``pki``'s parent with a stand-in kubectl; return each Secret's files."""
    lines = [c for c in doc_commands() if re.match(r"kubectl (-n \S+ )?create secret", c)]
    bin_dir = pki.parent / "kubectl-bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "kubectl").write_text('#!/bin/sh\nprintf "%s\\0" "$@" >> "$ARGV_LOG"; printf "\\n" >> "$ARGV_LOG"\n')
    (bin_dir / "kubectl").chmod(0o755)
    log = pki.parent / "kubectl-argv"
    log.unlink(missing_ok=True)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "ARGV_LOG": str(log)}
    for line in lines:
        subprocess.run(["bash", "-c", line], cwd=pki.parent, env=env, check=True)
    secrets = {}
    for call in log.read_text().split("\n")[:-1]:
        argv = call.split("\0")[:-1]
        name = argv[argv.index("generic") + 1]
        files = [a.split("=", 1)[1] for a in argv if a.startswith("--from-file=")]
        assert all(Path(f).parent == Path(pki.name) for f in files), files  # the PKI directory of `cvfl certs`
        secrets[name] = sorted(Path(f).name for f in files)
    return secrets


def test_the_documented_pki_commands_make_the_secrets_the_pods_read_and_never_hand_out_ca_key(tmp_path):
    vehicles = the(render(K8S / "job"), "StatefulSet", "cvfl-vehicle")["spec"]["replicas"]
    (certs,) = [shlex.split(c) for c in doc_commands() if c.startswith("cvfl certs ")]
    params = parse_cli(certs)
    assert params["vehicles"] == vehicles and str(params["directory"]) == "pki"
    assert "cvfl-server" in params["server_name"]  # the host name the vehicles call (--server cvfl-server:50051)
    pki = make_pki(tmp_path / "pki", vehicles)
    secrets = documented_secret_commands(pki)
    assert set(secrets) == set(SECRET_FILES)
    assert secrets["cvfl-server-tls"] == sorted(SECRET_FILES["cvfl-server-tls"])
    assert secrets["cvfl-vehicle-tls"] == sorted(
        ["ca.crt", "crl.pem", *(f"vehicle-{i}.{e}" for i in range(vehicles) for e in ("crt", "key"))]
    )
    # what the server's --tls-dir loads from its Secret
    server_dir = tmp_path / "server-secret"
    server_dir.mkdir()
    for name in secrets["cvfl-server-tls"]:
        shutil.copy(pki / name, server_dir / name)
    server_tls = opt.tls_material(server_dir, None, None, None, None, False, server=True)
    assert server_tls.vehicle_id is None
    # a vehicle's files from its Secret complete mutual TLS with the server, dialled by the name of its --server
    objects = render(K8S / "job")
    stateful_set = the(objects, "StatefulSet", "cvfl-vehicle")
    pod = Pod(
        objects,
        stateful_set,
        container(stateful_set, "vehicle"),
        tmp_path / "pod",
        {"POD_NAME": "cvfl-vehicle-3", "POD_IP": "10.0.0.3"},
    )
    params = parse_cli(pod.run()[1])
    host = params["server"].rsplit(":", 1)[0]
    vehicle_tls = opt.tls_material(
        None, pki / "ca.crt", pki / "vehicle-3.crt", pki / "vehicle-3.key", pki / "crl.pem", False
    )
    assert handshake(server_tls, vehicle_tls, host) and not handshake(server_tls, vehicle_tls, "mec.example.org")


def handshake(server_tls, client_tls, host_name: str) -> bool:
    """Return whether a client with ``client_tls`` completes mutual TLS with a server of ``server_tls``,
    verifying it as ``host_name``."""
    import threading

    import grpc

    from cvfl.transport.tls import bind, open_channel

    mec = grpc.server(ThreadPoolExecutor(max_workers=1))
    port = bind(mec, "127.0.0.1:0", server_tls)
    mec.start()
    channel = open_channel(f"127.0.0.1:{port}", client_tls, [], host_name=host_name)
    settled, states = threading.Event(), []

    def watch(state):
        if state in (grpc.ChannelConnectivity.READY, grpc.ChannelConnectivity.TRANSIENT_FAILURE):
            states.append(state)
            settled.set()

    channel.subscribe(watch, try_to_connect=True)
    try:
        assert settled.wait(timeout=10), "the channel neither connected nor failed"
        return states[0] == grpc.ChannelConnectivity.READY
    finally:
        channel.unsubscribe(watch)
        channel.close()
        mec.stop(grace=None)


def test_the_kubernetes_page_names_the_files_objects_and_namespace_the_manifests_use():
    commands = doc_commands()
    text = "\n".join(commands)
    for path in re.findall(r"deploy/k8s/[\w./-]+", DOC.read_text()):
        assert (ROOT / path).exists(), path
    assert {m for m in re.findall(r"kubectl (?:apply|delete) -k (deploy/k8s/\w+)", text)} == {
        f"deploy/k8s/{o}" for o in OVERLAYS
    }
    assert set(re.findall(r"kubectl -n (\S+)", text)) == {"cvfl"}
    assert "kubectl create namespace cvfl" in commands
    assert "kind create cluster --name cvfl --config deploy/k8s/kind.yaml" in commands
    assert "docker build -f docker/Dockerfile -t cvfl:latest ." in commands
    assert "kind load docker-image cvfl:latest --name cvfl" in commands
    for kind, name in re.findall(r"(?<![\w/])(job|deploy|statefulset|pod)/(cvfl[\w-]*)", text):
        objects = render(K8S / ("service" if kind == "deploy" else "job")) + load(K8S / "tools" / "runs-reader.yaml")
        wanted = {"job": "Job", "deploy": "Deployment", "statefulset": "StatefulSet", "pod": "Pod"}[kind]
        the(objects, wanted, name)
    for run_dir in re.findall(r":/runs/(\w+)", text):
        assert run_dir == "demo"
    assert "docs/kubernetes.md" in (ROOT / "README.md").read_text()


def test_the_kind_cluster_mounts_the_data_set_where_the_pods_read_it():
    (cluster,) = load(K8S / "kind.yaml")
    assert cluster["apiVersion"] == "kind.x-k8s.io/v1alpha4" and cluster["kind"] == "Cluster"
    (node,) = cluster["nodes"]
    (mount,) = node["extraMounts"]
    assert mount["containerPath"] == str(DEBIAN_FASHION_MNIST_DIR) and mount["readOnly"]
    paths = {
        v["hostPath"]["path"] for _, _, w in pod_specs() for v in pod_template(w)["spec"]["volumes"] if "hostPath" in v
    }
    assert paths == {mount["containerPath"]}


@pytest.mark.parametrize("version", ["1.25", "latest"])
def test_every_object_is_valid_against_the_kubernetes_schemas(version):
    """Strict: a misspelt or misplaced field fails, as `kubectl apply` would refuse it."""
    kubernetes_validate = pytest.importorskip(
        "kubernetes_validate",
        reason="kubernetes-validate checks the objects against Kubernetes' OpenAPI schemas "
        "offline (pip install kubernetes-validate); the tests above check them without it",
    )
    version = kubernetes_validate.latest_version() if version == "latest" else version
    objects = [*render(K8S / "service"), server(render(K8S / "job")), *load(K8S / "tools" / "runs-reader.yaml")]
    assert len(objects) == 9
    for document in objects:
        try:
            kubernetes_validate.validate(document, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            raise AssertionError(
                f"{document['kind']} {document['metadata']['name']} (Kubernetes {version}): "
                f"{exc.message} at {'.'.join(map(str, exc.path))}"
            ) from None


# --- kubectl, where it exists -----------------------------------------------------------


def kubectl() -> str:
    path = shutil.which("kubectl")
    if path is None:
        pytest.skip("no kubectl here: the tests above check the manifests without it")
    return path


@pytest.mark.slow  # runs kubectl
def test_kubectl_kustomize_renders_the_objects_the_tests_check_and_accepts_the_secret_commands(tmp_path):
    program = kubectl()
    for overlay in OVERLAYS:
        done = subprocess.run([program, "kustomize", str(K8S / overlay)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        ours = {(o["kind"], o["metadata"]["name"]): o for o in render(K8S / overlay)}
        theirs = {(o["kind"], o["metadata"]["name"]): o for o in yaml.safe_load_all(done.stdout)}
        assert theirs == ours, overlay
    pki = make_pki(tmp_path / "pki", 2)
    for line in [c for c in doc_commands() if "create secret" in c]:
        done = subprocess.run(
            ["bash", "-c", f"{line} --dry-run=client -o json"], cwd=tmp_path, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr
        secret = json.loads(done.stdout)
        assert set(secret["data"]) == set(documented_secret_commands(pki)[secret["metadata"]["name"]])


def api_server_answers(program: str) -> bool:
    return subprocess.run([program, "version", "--request-timeout=5s"], capture_output=True).returncode == 0


@pytest.mark.slow  # runs kubectl
@pytest.mark.parametrize("overlay", OVERLAYS)
def test_kubectl_apply_dry_run_client_accepts_the_manifests(overlay):
    program = kubectl()
    if not api_server_answers(program):
        pytest.skip(
            "kubectl reaches no API server here (`kubectl version` fails), and `apply --dry-run=client` needs "
            "its discovery; the tests above check the manifests without one"
        )
    done = subprocess.run(
        [program, "apply", "--dry-run=client", "-k", str(K8S / overlay)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
