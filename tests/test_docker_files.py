"""docker/: the Dockerfile and compose files are well-formed and agree with the programs they run.

No Docker engine is needed: the files are parsed, their commands are parsed by the
real ``cvfl certs`` / ``cvfl-server`` / ``cvfl-vehicle`` command-line parsers, the
configuration they mount is loaded, the ``certs`` service's script is run against a
directory of this machine, and — where a Docker Compose v2 CLI exists — ``docker
compose config`` validates them offline.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

from cvfl.cli import options as opt
from cvfl.learning.datasets import DEBIAN_FASHION_MNIST_DIR
from cvfl.transport.probes import MEC, MEC_JOIN, SERVING, Health, serve_health
from tests.cli_argv import parse_cli

yaml = pytest.importorskip("yaml", reason="PyYAML parses the compose files (pip install pyyaml)")

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]  # console script -> "module:function"

BASE = ("compose.yaml",)
SHIFT = ("compose.yaml", "compose.shift.yaml")
_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
_VARIABLE = re.compile(rf"\$(?:\{{(?P<braced>{_NAME})(?P<op>:?[-?])?(?P<arg>[^}}]*)\}}|(?P<bare>{_NAME}))")


# --- reading the files -------------------------------------------------------------


def dockerfile() -> list[tuple[str, str]]:
    """Return the Dockerfile's instructions as (KEYWORD, arguments), continuation lines joined."""
    instructions, pending = [], ""
    for line in (DOCKER / "Dockerfile").read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.lstrip().startswith("#"):  # a comment inside a continued instruction
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        keyword, _, arguments = (pending + line).strip().partition(" ")
        instructions.append((keyword.upper(), arguments.strip()))
        pending = ""
    assert not pending, "the Dockerfile ends inside a continued line"
    return instructions


def env_example() -> tuple[dict[str, str], dict[str, str]]:
    """Return docker/.env.example's settings and its commented-out examples (``#NAME=value``)."""
    active, examples = {}, {}
    for line in (DOCKER / ".env.example").read_text().splitlines():
        match = re.fullmatch(r"(#\s*)?([A-Z][A-Z0-9_]*)=(.*)", line.strip())
        if match:
            (examples if match[1] else active)[match[2]] = match[3]
    return active, examples


def interpolate(value, env: dict[str, str]):
    """Return ``value`` with compose's ``${NAME}``, ``${NAME:-default}`` and ``$$`` substituted."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match) -> str:
        name = match["braced"] or match["bare"]
        given = env.get(name)
        if match["op"] in (":-", "-"):
            use_default = given is None or (match["op"] == ":-" and given == "")
            return match["arg"] if use_default else given
        if match["op"] in (":?", "?"):
            assert given, f"{name} is required: {match['arg']}"
        return given or ""

    return "\x00".join(_VARIABLE.sub(substitute, part) for part in value.split("$$")).replace("\x00", "$")


def merge(base: dict, override: dict) -> dict:
    """Return compose's merge of an override file into a base model (mappings merge, the rest replaces)."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def compose_model(files=BASE, env: dict[str, str] | None = None, profiles=("hosts",)) -> dict:
    """Return the compose model the files describe, interpolated with ``env`` (default: .env.example)."""
    env = env_example()[0] if env is None else env
    model: dict = {}
    for name in files:
        model = merge(model, yaml.safe_load((DOCKER / name).read_text()))
    model = interpolate(model, env)
    model["services"] = {
        name: service
        for name, service in model["services"].items()
        if not set(service.get("profiles", [])) - set(profiles)
    }
    for service in model["services"].values():
        if isinstance(service.get("command"), str):
            service["command"] = shlex.split(service["command"])
    return model


_SHELL_CONTROL = {";", "&&", "||", "|", "(", ")", ");", "if", "then", "elif", "else", "fi", "[", "]"}


def shell_invocations(service: dict, program: str) -> list[list[str]]:
    """Return the ``program ...`` command lines of a service's ``sh -c`` script, ``$...`` words replaced by 1.

    Enough shell for the certs service: its commands are separated by ``;``, ``&&``,
    ``||`` and the keywords of ``if``; a word the shell expands (``"$((N - have))"``) is
    a count there, and 1 stands in for it.
    """
    shell, flag, script = service["command"]
    assert (shell, flag) == ("sh", "-c"), service["command"]
    lexer = shlex.shlex(script, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    invocations, current = [], []
    for word in [*lexer, ";"]:
        if word in _SHELL_CONTROL:
            if current[:1] == [program]:
                invocations.append(current)
            current = []
        else:
            current.append("1" if word.startswith("$") else word)
    return invocations


def certs_commands(model: dict) -> dict[str, dict]:
    """Return the ``cvfl certs`` calls of the certs service by mode (``create``, ``add``), as the real parser reads them."""
    calls = {}
    for argv in shell_invocations(model["services"]["certs"], "cvfl"):
        assert argv[1] == "certs", argv
        params = parse_cli(argv)
        mode = "create" if params["vehicles"] is not None else "add" if params["add"] is not None else "other"
        assert mode not in calls, f"two {mode} calls of cvfl certs: {argv}"
        calls[mode] = params
    return calls


def cvfl_services(model: dict) -> dict[str, dict]:
    """Return the services that run a program of the package directly (all but the certs service's script)."""
    return {name: s for name, s in model["services"].items() if s["command"][0] in SCRIPTS}


def volume_targets(service: dict) -> dict[str, dict]:
    """Return a service's mounts by target path, short syntax ("source:target[:mode]") expanded."""
    mounts = {}
    for volume in service.get("volumes", []):
        if isinstance(volume, str):
            source, target, *mode = volume.split(":")
            volume = {"source": source, "target": target, "read_only": mode == ["ro"]}
        mounts[volume["target"]] = volume
    return mounts


def compose_cli() -> list[str] | None:
    """Return the argv of a Docker Compose v2 CLI (``docker compose`` or ``docker-compose``), or None."""
    for argv in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(argv[0]) is None:
            continue
        done = subprocess.run([*argv, "version"], capture_output=True, text=True)
        if done.returncode == 0 and re.search(r"\bv?[2-9]\.\d+", done.stdout):
            return argv
    return None


# --- YAML and variables --------------------------------------------------------------


@pytest.mark.parametrize("name", ["compose.yaml", "compose.shift.yaml"])
def test_compose_files_are_yaml_mappings_with_services(name):
    document = yaml.safe_load((DOCKER / name).read_text())
    assert isinstance(document, dict) and isinstance(document.get("services"), dict)


def test_every_variable_the_compose_files_read_is_in_env_example_with_the_same_default():
    active, examples = env_example()
    documented = active | examples
    used: dict[str, set[str]] = {}
    for name in ("compose.yaml", "compose.shift.yaml"):
        for match in _VARIABLE.finditer((DOCKER / name).read_text().replace("$$", "")):
            variable = match["braced"] or match["bare"]
            assert match["op"] == ":-", f"{name}: ${{{variable}}} needs a default: compose must run without .env"
            used.setdefault(variable, set()).add(match["arg"])
    assert set(used) == set(documented), "variables used by the compose files and listed in .env.example differ"
    for variable, value in active.items():
        assert used[variable] == {value}, (
            f".env.example sets {variable}={value!r}, the compose default is {used[variable]}"
        )
    for variable in examples.keys() - active.keys():
        assert len(used[variable]) > 1 or examples[variable] in used[variable], variable


def test_the_commented_examples_of_env_example_are_valid_settings(tmp_path):
    active, examples = env_example()
    for variable, value in examples.items():
        model = compose_model(SHIFT, active | {variable: value})
        for service in cvfl_services(model).values():
            parse_cli(service["command"])
        certs_commands(model)
        params = parse_cli(model["services"]["server"]["command"])
        resolve_server_config(params, model, tmp_path)


# --- the commands against the real command-line parsers --------------------------------


def resolve_server_config(params: dict, model: dict, tmp_path: Path):
    """Return the config the server would run with: its --config is the mounted compose config."""
    server = model["services"]["server"]
    (mounted,) = [c for c in server["configs"] if c["target"] == str(params["config"])]
    config_file = tmp_path / "config.toml"
    config_file.write_text(model["configs"][mounted["source"]]["content"])
    not_config = (
        "listen",
        "out",
        "resume",
        "force",
        "events",
        "log_level",
        "config",
        "set_",
        "data_dir",
        "time_scale",
        "tls_dir",
        "tls_ca",
        "tls_cert",
        "tls_key",
        "tls_crl",
        "insecure",
        "fail_on_degraded",
        "metrics_listen",
        "health_listen",
        "reflection",
        "linger_s",
    )  # where and how it serves, what it shows an operator, and how it exits
    options = {k: v for k, v in params.items() if k not in not_config}
    # the data set is mounted at --data-dir in the container; here the host's copy stands in
    data_dir = DEBIAN_FASHION_MNIST_DIR if DEBIAN_FASHION_MNIST_DIR.is_dir() else None
    return opt.resolve(config_file, list(params["set_"]), data_dir, time_scale=params["time_scale"], **options)


@pytest.mark.parametrize("files", [BASE, SHIFT], ids=["demo", "shift"])
def test_every_command_and_flag_exists_and_the_server_config_resolves(files, tmp_path):
    model = compose_model(files)
    assert {"certs", "server", "vehicle", "vehicle-host"} <= set(model["services"])
    assert set(model["services"]) - set(cvfl_services(model)) == {"certs"}  # the one shell script
    assert set(certs_commands(model)) == {"create", "add"}
    for name, service in cvfl_services(model).items():
        params = parse_cli(service["command"])
        if service["command"][0] == "cvfl-vehicle":
            assert params["vehicle_id"] == "auto", f"{name}: replicas need --vehicle-id auto"
    params = parse_cli(model["services"]["server"]["command"])
    config = resolve_server_config(params, model, tmp_path)
    assert (
        config.run.vehicles
        == int(model["services"]["vehicle"]["deploy"]["replicas"])
        == int(env_example()[0]["VEHICLES"])
    )
    assert config.network.time_scale == float(env_example()[0]["TIME_SCALE"])
    if files == SHIFT:
        assert config.run.shift and config.clustering.fraction == 1.0
        assert 1 < config.clustering.round < config.run.rounds
        assert str(params["out"]) == "/runs/shift"
    else:
        assert not config.run.shift and str(params["out"]) == "/runs/demo"


@pytest.mark.slow  # runs both programs
def test_the_programs_the_image_runs_are_installed_console_scripts():
    for program in ("cvfl-server", "cvfl-vehicle"):
        assert program in SCRIPTS
        assert shutil.which(program), f"{program} is not on PATH: is the package installed?"
        help_text = subprocess.run([program, "--help"], capture_output=True, text=True, check=True).stdout
        for flag in {
            "cvfl-server": ["--listen", "--vehicles", "--time-scale", "--config", "--out"],
            "cvfl-vehicle": ["--server", "--vehicle-id", "--v2v-listen", "--data-dir"],
        }[program]:
            assert flag in help_text, (program, flag)


def test_addresses_ports_and_mounts_agree_across_services_and_the_image():
    model = compose_model(SHIFT)
    server, vehicle, remote = (model["services"][n] for n in ("server", "vehicle", "vehicle-host"))
    server_params = parse_cli(server["command"])
    vehicle_params, remote_params = parse_cli(vehicle["command"]), parse_cli(remote["command"])
    listen_port = int(server_params["listen"].rsplit(":", 1)[1])
    # vehicles call the server by its service name, on the port it listens on
    assert vehicle_params["server"] == f"server:{listen_port}"
    assert [int(str(p).rsplit(":", 1)[1]) for p in server["ports"]] == [listen_port]
    assert remote_params["server"].rsplit(":", 1)[1] == env_example()[0]["SERVER_PORT"]
    # V2V on 0.0.0.0: the server records the address the vehicle called from
    v2v_port = int(vehicle_params["v2v_listen"].rsplit(":", 1)[1])
    assert vehicle_params["v2v_listen"].startswith("0.0.0.0:") and vehicle_params["v2v_advertise"] is None
    assert remote_params["v2v_listen"] == "0.0.0.0:0" and remote.get("network_mode") == "host"
    # the image's HEALTHCHECK asks each service's plaintext health port, on the container's own loopback: the
    # server's readiness name (SERVING while vehicles may join), a vehicle's as a whole (SERVING once it joined)
    image_env = dict(kv.split("=", 1) for keyword, args in dockerfile() if keyword == "ENV" for kv in shlex.split(args))
    for params, env in ((server_params, image_env), (vehicle_params, vehicle["environment"])):
        host, port = params["health_listen"].rsplit(":", 1)
        assert host == "127.0.0.1" and env["CVFL_HEALTH_PORT"] == port
    assert image_env["CVFL_HEALTH_SERVICE"] == MEC_JOIN and vehicle["environment"]["CVFL_HEALTH_SERVICE"] == ""
    assert remote["environment"]["CVFL_HEALTH_PORT"] == "" and remote_params["health_listen"] is None
    exposed = {int(p) for keyword, args in dockerfile() if keyword == "EXPOSE" for p in args.split()}
    assert exposed == {listen_port, v2v_port}
    # the data set read-only where --data-dir points; results in the named volume; config mounted read-only
    for service, params in ((server, server_params), (vehicle, vehicle_params), (remote, remote_params)):
        data = volume_targets(service)[str(params["data_dir"])]
        assert data["read_only"] and data["source"] == env_example()[0]["DATA_DIR"]
    runs = volume_targets(server)["/runs"]
    assert runs["source"] in model["volumes"] and Path(server_params["out"]).parent == Path("/runs")
    assert {c["target"] for c in server["configs"]} == {str(server_params["config"])}
    assert vehicle["depends_on"]["server"]["condition"] == "service_healthy"


# --- mutual TLS ------------------------------------------------------------------------


@pytest.mark.parametrize("files", [BASE, SHIFT], ids=["demo", "shift"])
def test_the_certs_service_writes_the_pki_the_server_and_vehicles_read_with_tls_dir(files):
    model = compose_model(files)
    services = model["services"]
    calls = certs_commands(model)
    pki = str(calls["create"]["directory"])
    assert str(calls["add"]["directory"]) == pki
    assert (
        calls["create"]["vehicles"]
        == int(services["vehicle"]["deploy"]["replicas"])
        == int(env_example()[0]["VEHICLES"])
    )
    # the server's certificate names the host the vehicles call it by
    vehicle_params = parse_cli(services["vehicle"]["command"])
    assert vehicle_params["server"].rsplit(":", 1)[0] in calls["create"]["server_name"]
    # only the certs service writes the volume, and it reaches no network
    written = volume_targets(services["certs"])[pki]
    assert not written["read_only"] and written["source"] in model["volumes"]
    assert services["certs"]["network_mode"] == "none"
    assert services["server"]["depends_on"]["certs"]["condition"] == "service_completed_successfully"
    for name in ("server", "vehicle", "vehicle-host"):
        params = parse_cli(services[name]["command"])
        assert params["tls_dir"] is not None and not params["insecure"], name
        assert (params["tls_ca"], params["tls_cert"], params["tls_key"]) == (None, None, None), name
        mount = volume_targets(services[name])[str(params["tls_dir"])]
        assert mount["read_only"], f"{name} mounts its PKI writable"
        if name == "vehicle-host":  # another machine: its own share, filled by hand, never the CA's volume
            assert mount["source"] != written["source"] and model["volumes"][mount["source"]]["external"]
        else:
            assert mount["source"] == written["source"], name
    assert parse_cli(services["vehicle-host"]["command"])["vehicle_id"] == "auto"


def test_nothing_runs_in_plaintext_by_default_and_tls_args_is_the_one_switch():
    active, examples = env_example()
    for files in (BASE, SHIFT):
        for env in (active, {}):  # with .env.example, and with the compose files' own defaults
            model = compose_model(files, env)
            assert "--insecure" not in json.dumps(model["services"]), (files, env)
            for name, service in cvfl_services(model).items():
                assert not parse_cli(service["command"])["insecure"], name
    # the opt-out .env.example documents: every program in plaintext, none also given TLS files
    assert examples["TLS_ARGS"] == "--insecure"
    model = compose_model(SHIFT, active | {"TLS_ARGS": "--insecure"})
    for name, service in cvfl_services(model).items():
        p = parse_cli(service["command"])
        assert p["insecure"], name
        assert (
            opt.tls_material(
                p["tls_dir"],
                p["tls_ca"],
                p["tls_cert"],
                p["tls_key"],
                p["tls_crl"],
                p["insecure"],
                server=name == "server",
            )
            is None
        ), name


@pytest.mark.slow  # runs cvfl certs four times
def test_the_certs_script_creates_the_pki_once_then_only_adds_vehicles(tmp_path):
    from cryptography import x509

    assert shutil.which("cvfl"), "cvfl is not on PATH: is the package installed?"

    def run_certs(pki: Path, **env: str) -> None:
        model = compose_model(BASE, env_example()[0] | env)
        (target,) = volume_targets(model["services"]["certs"])
        shell, flag, script = model["services"]["certs"]["command"]
        subprocess.run([shell, flag, script.replace(target, str(pki))], check=True, capture_output=True, text=True)

    def files(pki: Path) -> dict[str, bytes]:
        return {p.name: p.read_bytes() for p in pki.iterdir()}

    pki = tmp_path / "pki"
    pki.mkdir(mode=0o700)  # the image's /pki, the empty volume's first content
    run_certs(pki, VEHICLES="3", CERTS_ARGS="--server-name mec.example.org")
    vehicles = [f"vehicle-{i}.{e}" for i in range(3) for e in ("crt", "key")]
    first = files(pki)
    assert set(first) == {"ca.crt", "ca.key", "server.crt", "server.key", "crl.pem", *vehicles}
    # what the server's and a vehicle's --tls-dir load
    server = opt.tls_material(pki, None, None, None, None, False, server=True)
    names = x509.load_pem_x509_certificate(server.cert).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert {"server", "mec.example.org", "localhost"} <= set(names.value.get_values_for_type(x509.DNSName))
    assert opt.tls_material(pki, None, None, None, None, False, vehicle_id=2).vehicle_id == 2
    # a second `up` keeps the PKI; one with more VEHICLES issues the new ones from the same CA
    run_certs(pki, VEHICLES="3")
    assert files(pki) == first
    run_certs(pki, VEHICLES="5")
    grown = files(pki)
    assert set(grown) - set(first) == {"vehicle-3.crt", "vehicle-3.key", "vehicle-4.crt", "vehicle-4.key"}
    assert {k: grown[k] for k in first if k != "crl.pem"} == {k: v for k, v in first.items() if k != "crl.pem"}
    assert opt.tls_material(pki, None, None, None, None, False, vehicle_id=4).vehicle_id == 4
    # a share filled by hand (no ca.key) is left alone, whatever VEHICLES says
    share = tmp_path / "share"
    share.mkdir(mode=0o700)
    for name in ("ca.crt", "crl.pem", "vehicle-1.crt", "vehicle-1.key"):
        shutil.copy2(pki / name, share / name)
    before = files(share)
    run_certs(share, VEHICLES="10")
    assert files(share) == before


def test_the_several_machines_page_names_the_volumes_services_and_variables_of_compose():
    text = (ROOT / "docs" / "several-machines.md").read_text()
    commands = "\n".join(re.findall(r"```sh\n(.*?)```", text, re.S))
    raw = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    volumes = {(spec or {}).get("name", f"{raw['name']}_{name}") for name, spec in raw["volumes"].items()}
    mounted = set(re.findall(r"-v ([\w.-]+):/pki", commands))
    assert mounted == {"cvfl_pki", "cvfl-vehicle-pki"} and mounted <= volumes
    model = compose_model(BASE)
    services = re.findall(
        r"docker compose -f docker/compose\.yaml (?:up(?: -d)?|run --rm|kill -s HUP) ([\w-]+)", commands
    )
    assert set(services) == {"server", "vehicle-host", "certs"} and set(services) <= set(model["services"])
    active, examples = env_example()
    assert set(re.findall(r"\b([A-Z][A-Z_]+)=", commands)) <= set(active) | set(examples)
    # the files a vehicle machine gets: never the CA's key
    assert "ca.key" not in " ".join(
        re.findall(r"tar -C /pki -cf - (.*)", commands) + re.findall(r'files="(.*)"', commands)
    )


@pytest.mark.slow  # runs python --help and pip install --help
def test_every_environment_variable_the_files_set_is_read():
    """Compose's `environment:` and the Dockerfile's ENV: each one is read by cvfl, the HEALTHCHECK, python or pip."""
    healthcheck = " ".join(args for keyword, args in dockerfile() if keyword == "HEALTHCHECK")
    sources = "\n".join(p.read_text() for p in (ROOT / "cvfl").rglob("*.py"))
    python_env = "".join(
        subprocess.run([sys.executable, flag], capture_output=True, text=True, check=False).stdout
        for flag in ("--help", "--help-env")
    )  # --help-env: Python ≥ 3.11
    pip_install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--help"], capture_output=True, text=True, check=True
    ).stdout
    set_by_compose = {k for s in compose_model(SHIFT)["services"].values() for k in s.get("environment", {})}
    set_by_image = {
        kv.split("=", 1)[0] for keyword, args in dockerfile() if keyword == "ENV" for kv in shlex.split(args)
    }
    assert set_by_compose and set_by_image
    for variable in set_by_compose | set_by_image:
        if variable.startswith("PIP_"):  # pip reads PIP_<OPTION> for --<option>
            option = "--" + variable[4:].lower().replace("_", "-")
            assert re.search(rf"{option}\b", pip_install), f"{variable}: pip install has no {option}"
        elif variable.startswith("PYTHON"):
            assert variable in python_env, f"{variable} is no variable python reads"
        else:
            assert variable in healthcheck or f'"{variable}"' in sources, f"{variable} is set but nothing reads it"


# --- the Dockerfile ------------------------------------------------------------------


def _index(instructions, predicate, what):
    for i, instruction in enumerate(instructions):
        if predicate(*instruction):
            return i
    raise AssertionError(f"the Dockerfile has no {what}")


def build_args() -> dict[str, str]:
    """Return the Dockerfile's build arguments and their defaults (``ARG NAME=default``)."""
    return dict(a.partition("=")[::2] for k, a in dockerfile() if k == "ARG")


def with_build_args(text: str, overrides: dict[str, str] | None = None) -> str:
    """Return ``text`` with ``${NAME}`` / ``$NAME`` of the build arguments substituted (defaults, then ``overrides``)."""
    return interpolate(text, {**build_args(), **(overrides or {})})


def test_dockerfile_base_torch_then_dependencies_then_sources():
    steps = dockerfile()
    (first_from,) = [i for i, (k, _) in enumerate(steps) if k == "FROM"]
    assert all(k == "ARG" for k, _ in steps[:first_from])  # only the base image's argument comes before FROM
    base = with_build_args(steps[first_from][1])
    assert re.fullmatch(r"python:3\.11-slim(-\w+)?", base), base  # the online default
    torch = _index(steps, lambda k, a: k == "RUN" and "torch==" in a, "RUN installing torch")
    pinned = re.search(r"torch==([\w.+]+)", steps[torch][1])[1]
    assert Version(pinned) == Version("2.13.0")
    assert build_args()["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"
    assert '--index-url "$TORCH_INDEX"' in steps[torch][1]
    (torch_requirement,) = [
        Requirement(r) for r in PYPROJECT["project"]["dependencies"] if Requirement(r).name == "torch"
    ]
    assert torch_requirement.specifier.contains(pinned), f"torch {pinned} is outside pyproject's {torch_requirement}"
    copy_pyproject = _index(steps, lambda k, a: k == "COPY" and a.split()[0] == "pyproject.toml", "COPY pyproject.toml")
    dependencies = _index(steps, lambda k, a: k == "RUN" and "requirements" in a, "RUN installing the dependencies")
    copy_sources = _index(steps, lambda k, a: k == "COPY" and a.split()[0].rstrip("/") == "cvfl", "COPY cvfl/")
    install = _index(steps, lambda k, a: k == "RUN" and "pip install --no-deps ." in a, "RUN pip install --no-deps .")
    first_copy = _index(steps, lambda k, a: k == "COPY" and a.split()[0] != "${TORCH_WHEELS}/", "COPY")
    assert torch < first_copy <= copy_pyproject < dependencies < copy_sources < install
    # the files copied with pyproject.toml's layer are it and the lock: source edits keep the dependency layer
    assert [a for k, a in steps[torch:dependencies] if k == "COPY"] == [
        "pyproject.toml ./",
        "requirements/lock.txt requirements/",
    ]
    assert "-c requirements/lock.txt" in steps[dependencies][1]  # at the lock's versions, as the README's set-up
    # before torch, only the offline wheels' directory (docker/wheels: README.md alone unless one puts a wheel there)
    assert [a for k, a in steps[:torch] if k == "COPY"] == ["${TORCH_WHEELS}/ /tmp/torch-wheels/"]
    assert build_args()["TORCH_WHEELS"] == "docker/wheels"


@pytest.mark.slow  # runs the torch step's shell twice
def test_dockerfile_torch_step_uses_the_index_or_else_the_wheel_in_the_context(tmp_path):
    run = next(a for k, a in dockerfile() if k == "RUN" and "torch==" in a)
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "pip").write_text('#!/bin/sh\necho "pip $*" >> "$LOG"\n')
    (fake_bin / "pip").chmod(0o755)
    wheels = tmp_path / "tmp" / "torch-wheels"
    wheels.mkdir(parents=True)
    (wheels / "torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl").touch()
    script = run.replace("/tmp/torch-wheels", str(wheels)).replace("/etc/pip-constraints.txt", str(tmp_path / "c"))

    def pip_calls(torch_index: str) -> list[str]:
        log = tmp_path / f"log{len(torch_index)}"
        wheels.mkdir(parents=True, exist_ok=True)
        (wheels / "torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl").touch()
        env = {"PATH": f"{fake_bin}:/usr/bin:/bin", "LOG": str(log), "TORCH_INDEX": torch_index}
        subprocess.run(["sh", "-c", script], env=env, check=True)
        assert (tmp_path / "c").read_text().strip() == "torch==2.13.0"
        return log.read_text().splitlines()

    assert pip_calls(build_args()["TORCH_INDEX"]) == [
        "pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0"
    ]
    assert pip_calls("") == [f"pip install {wheels}/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl"]


@pytest.mark.slow  # runs the step's python
def test_dockerfile_dependency_step_installs_exactly_pyproject_dependencies(tmp_path):
    run = next(a for k, a in dockerfile() if k == "RUN" and "requirements" in a)
    code = re.search(r'python -c "(.*?)"\s*>', run)[1]
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    lines = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert lines == PYPROJECT["project"]["dependencies"] and lines
    for line in lines:
        Requirement(line)  # pip -r reads each as a requirement


def test_dockerfile_runs_as_a_non_root_user_it_creates():
    steps = dockerfile()
    users = [a for k, a in steps if k == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    created = _index(steps, lambda k, a: k == "RUN" and "useradd" in a and users[-1] in a, f"useradd {users[-1]}")
    assert created < max(i for i, (k, _) in enumerate(steps) if k == "USER")
    # the results directory is the user's: a named volume on it starts with this owner
    assert any(k == "RUN" and f"chown {users[-1]}" in a and "/runs" in a for k, a in steps)


@pytest.mark.slow  # may run the image's command
def test_dockerfile_entry_point_is_a_console_script():
    steps = dockerfile()
    (cmd,) = [json.loads(a) for k, a in steps if k == "CMD"]
    assert cmd[0] in SCRIPTS and not [a for k, a in steps if k == "ENTRYPOINT"]
    if "--help" in cmd:  # `docker run cvfl` shows the server's options
        assert subprocess.run(cmd, capture_output=True).returncode == 0
    else:
        parse_cli(cmd)


def _healthcheck_code() -> str:
    (args,) = [a for k, a in dockerfile() if k == "HEALTHCHECK"]
    options, _, command = args.partition("CMD ")
    for option in ("--interval", "--timeout", "--retries"):
        assert option in options
    argv = json.loads(command)
    assert argv[:2] == ["python", "-c"], argv
    return argv[2]


@pytest.mark.slow  # runs the check five times
def test_dockerfile_healthcheck_asks_grpc_health_on_the_port_or_checks_the_process():
    code = _healthcheck_code()

    def check(port: str, service: str = MEC_JOIN) -> int:
        env = {**os.environ, "CVFL_HEALTH_PORT": port, "CVFL_HEALTH_SERVICE": service}
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60).returncode

    health = Health([MEC, MEC_JOIN])  # what cvfl-server --health-listen answers
    server, port = serve_health(health, "127.0.0.1:0")
    try:
        assert check(str(port)) != 0  # NOT_SERVING: not healthy
        health.set(SERVING, [MEC_JOIN])
        assert check(str(port)) == 0
        assert check(str(port), "") != 0  # the run has not started: "" is NOT_SERVING still
    finally:
        server.stop(None)
    assert check(str(port)) != 0  # nothing listens any more
    assert check("") == 0  # process check only


def _dockerignore_admits(path: str, patterns: list[str]) -> bool:
    """Return whether Docker sends ``path`` in the build context (last matching pattern wins)."""
    admitted = True
    for pattern in patterns:
        negated = pattern.startswith("!")
        pattern = os.path.normpath(pattern.lstrip("!"))
        regex = re.escape(pattern).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*").replace(r"\*", "[^/]*")
        regex = regex.replace(r"\?", "[^/]").replace(r"\[", "[").replace(r"\]", "]")
        parts = path.split("/")
        if any(re.fullmatch(regex, "/".join(parts[:n])) for n in range(1, len(parts) + 1)):
            admitted = negated
    return admitted


@pytest.mark.slow  # builds a wheel
def test_build_context_holds_what_the_dockerfile_copies_and_builds_the_package(tmp_path):
    patterns = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    context = [p for p in tracked if _dockerignore_admits(p, patterns)]
    copied = [with_build_args(a).split()[:-1] for k, a in dockerfile() if k == "COPY"]
    for sources in copied:
        for source in sources:
            assert (ROOT / source).exists(), f"COPY {source}: no such file"
            assert any(p == source.rstrip("/") or p.startswith(source.rstrip("/") + "/") for p in context), source
    assert not [p for p in context if p.startswith(("tests/", "docs/", "runs/", ".git"))]
    assert not _dockerignore_admits("cvfl/__pycache__/cli.cpython-311.pyc", patterns)
    assert not _dockerignore_admits("docker/.env", patterns)
    # the offline build's wheel is sent; git keeps it out of the repository
    assert _dockerignore_admits("docker/wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl", patterns)
    ignored = subprocess.run(["git", "check-ignore", "-q", "docker/wheels/torch-2.13.0+cpu-cp311-x.whl"], cwd=ROOT)
    assert ignored.returncode == 0
    # the context alone builds the package (as `pip install --no-deps .` does in the image)
    for path in context:
        (tmp_path / "ctx" / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / path, tmp_path / "ctx" / path)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path / "wheel"),
            str(tmp_path / "ctx"),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "wheel").glob("cvfl-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        entry_points = next(archive.read(n).decode() for n in names if n.endswith("entry_points.txt"))
    assert "cvfl/v1/cvfl_pb2.py" in names and "cvfl/cli/server.py" in names and "cvfl/cli/vehicle.py" in names
    for program in ("cvfl-server", "cvfl-vehicle"):
        assert f"{program} = {SCRIPTS[program]}" in entry_points


# --- docker compose config (offline, no engine) ----------------------------------------


@pytest.mark.slow  # runs docker compose
@pytest.mark.parametrize("files", [BASE, SHIFT], ids=["demo", "shift"])
def test_docker_compose_config_accepts_the_files_and_sees_the_same_commands(files):
    cli = compose_cli()
    if cli is None:
        pytest.skip(
            "no Docker Compose v2 CLI here (`docker compose` / `docker-compose`); "
            "the other tests check the files without it"
        )
    argv = [*cli, "--project-directory", str(DOCKER), "--env-file", str(DOCKER / ".env.example"), "--profile", "hosts"]
    for name in files:
        argv += ["-f", str(DOCKER / name)]
    done = subprocess.run(
        [*argv, "config", "--format", "json"],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k not in env_example()[0]},
    )
    assert done.returncode == 0, done.stderr
    model = json.loads(done.stdout)
    ours = compose_model(files)
    assert set(model["services"]) == set(ours["services"])
    for name, service in model["services"].items():
        # compose prints the model re-loadable: a literal $ of the certs script stays $$
        assert [word.replace("$$", "$") for word in service["command"]] == ours["services"][name]["command"], name
    assert model["configs"]["cvfl-config"]["content"] == ours["configs"]["cvfl-config"]["content"]
    assert model["services"]["vehicle"]["deploy"]["replicas"] == int(env_example()[0]["VEHICLES"])
