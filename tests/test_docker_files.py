"""docker/: the Dockerfile and compose.yaml are well-formed and agree with the project.

No Docker engine runs here, so the image is never built in the tests; these checks keep the files
honest instead: the services exist and share one image, the Python and torch versions are the
project's, the driver runs a real `snnsweep` command on a sweep file that exists, every mounted or
copied path exists, and the Ray flags the project's rules ask for (explicit CPU/memory/object
store, token authentication) are present on every node.
"""
from __future__ import annotations

import re
import shlex
import subprocess
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml
from packaging.specifiers import SpecifierSet
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
IMAGE_WORKDIR = "/work"


def _interpolate(value: str) -> str:
    """Compose's ${VAR:-default} / ${VAR:?message} with no variables set: defaults, or a marker."""
    value = re.sub(r"\$\{[A-Z_][A-Z0-9_]*:-([^}]*)\}", r"\1", value)
    return re.sub(r"\$\{[A-Z_][A-Z0-9_]*:\?[^}]*\}", "<required>", value)


def _size(text: str) -> int:
    """Bytes in a compose size ("512m", "1g") or a plain integer."""
    m = re.fullmatch(r"(\d+)([kmg]?)b?", text.strip().lower())
    assert m, f"not a size: {text!r}"
    return int(m.group(1)) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30}[m.group(2)]


def _flags(command: list[str]) -> dict[str, str]:
    """--name=value flags (and bare --name switches, as "") of a command list, interpolated."""
    out = {}
    for arg in map(_interpolate, command):
        if arg.startswith("--"):
            name, _, val = arg.partition("=")
            out[name] = val
    return out


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


@pytest.fixture(scope="module")
def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", (DOCKER / "Dockerfile").read_text())
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    return [(ln.split(None, 1)[0].upper(), ln.split(None, 1)[1] if " " in ln else "") for ln in lines]


def _instr(dockerfile, name: str) -> list[str]:
    return [args for ins, args in dockerfile if ins == name]


def _args(dockerfile) -> dict[str, str]:
    return dict(a.split("=", 1) for a in _instr(dockerfile, "ARG"))


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_python_version_is_one_the_project_allows(dockerfile):
    (base,) = _instr(dockerfile, "FROM")
    m = re.fullmatch(r"python:(\d+\.\d+)-slim", base)
    assert m, f"base image should be python:X.Y-slim, got {base!r}"
    assert Version(m.group(1)) in SpecifierSet(_pyproject()["project"]["requires-python"])
    assert m.group(1) == "3.11"


def test_torch_is_the_makefile_pin_from_the_cpu_index(dockerfile):
    makefile_pin = re.search(r"^TORCH\s*:=\s*(torch==\S+)", (ROOT / "Makefile").read_text(), re.M).group(1)
    torch_version = _args(dockerfile)["TORCH_VERSION"]
    assert f"torch=={torch_version}" == makefile_pin
    runs = _instr(dockerfile, "RUN")
    torch_runs = [r for r in runs if "torch==${TORCH_VERSION}" in r]
    assert torch_runs and "--index-url https://download.pytorch.org/whl/cpu" in torch_runs[0]
    # torch is installed before the project, so the project's torch>=... is already satisfied
    project_run = next(i for i, r in enumerate(runs) if "/opt/snnsweep/src" in r and "pip install" in r)
    assert runs.index(torch_runs[0]) < project_run


def test_ray_pin_is_the_tested_version_and_allowed_by_the_project(dockerfile):
    ray_version = _args(dockerfile)["RAY_VERSION"]
    assert ray_version == version("ray"), "the image must run the Ray the test suite runs (clusters need one version)"
    ray_dep = next(d for d in _pyproject()["project"]["dependencies"] if d.startswith("ray"))
    assert Version(ray_version) in SpecifierSet(ray_dep.split("]", 1)[-1])


def test_entrypoint_user_and_copied_paths(dockerfile):
    assert _instr(dockerfile, "ENTRYPOINT") == ['["snnsweep"]']
    assert _pyproject()["project"]["scripts"]["snnsweep"] == "snnsweep.cli:main"
    user = _instr(dockerfile, "USER")[-1]
    assert user not in ("root", "0"), "the image must not run as root"
    assert _instr(dockerfile, "WORKDIR")[-1] == IMAGE_WORKDIR
    assert "RAY_USAGE_STATS_ENABLED=0" in " ".join(_instr(dockerfile, "ENV"))
    ignore = (DOCKER / "Dockerfile.dockerignore").read_text().splitlines()
    assert "*" in ignore, "the build context is an allow-list (never the .venv or storage/)"
    for args in _instr(dockerfile, "COPY"):
        *sources, _dest = args.split()
        for src in sources:
            assert (ROOT / src).exists(), f"COPY {src}: no such path in the repository"
            # the context is filtered to an allow-list: every copied path must be let through
            assert f"!{src}" in ignore or f"!{src}/" in ignore, f"{src} is excluded by Dockerfile.dockerignore"


def test_join_script_is_valid_shell_and_execs_snnsweep(dockerfile):
    script = DOCKER / "join-and-run.sh"
    subprocess.run(["sh", "-n", str(script)], check=True)
    text = script.read_text()
    assert 'exec snnsweep "$@"' in text
    # the helpers it calls are where the image puts them
    copies = {args.split()[-1]: args.split()[0] for args in _instr(dockerfile, "COPY")}
    assert copies["/usr/local/bin/snnsweep-join"] == "docker/join-and-run.sh"
    for path in re.findall(r"/opt/snnsweep/\S+", text):
        assert path in copies, f"join-and-run.sh calls {path}, which the Dockerfile does not install"
    flags = _flags(shlex.split(next(ln for ln in text.splitlines() if ln.startswith("ray start")).rstrip("\\")))
    assert flags["--num-cpus"] == "0" and "--address" in flags


def test_services_share_one_image_built_from_the_dockerfile(compose):
    services = compose["services"]
    assert {"head", "worker", "driver"} <= set(services)
    images = {services[name]["image"] for name in ("head", "worker", "driver")}
    assert images == {"snnsweep:latest"}
    build = services["head"]["build"]
    assert (DOCKER / build["context"]).resolve() == ROOT
    assert (ROOT / build["dockerfile"]).resolve() == (DOCKER / "Dockerfile").resolve()
    for name in ("worker", "driver"):
        assert services[name].get("pull_policy") == "never", f"{name} must use the local build, not a registry"


def test_every_node_has_explicit_resources_and_token_auth(compose):
    services = compose["services"]
    head = services["head"]
    assert head["entrypoint"] == ["ray"]
    hflags = _flags(head["command"])
    assert head["command"][0] == "start" and "--head" in hflags and "--block" in hflags
    port = hflags["--port"]
    worker = services["worker"]
    wflags = _flags(worker["command"])
    assert worker["entrypoint"] == ["ray"] and worker["command"][0] == "start" and "--block" in wflags
    assert wflags["--address"] == f"head:{port}"
    for name, flags in (("head", hflags), ("worker", wflags)):
        for flag in ("--num-cpus", "--memory", "--object-store-memory"):
            assert flags.get(flag, "").isdigit(), f"{name}: {flag} must be explicit"
        store = int(flags["--object-store-memory"])
        assert _size(services[name]["shm_size"]) > store, f"{name}: /dev/shm smaller than the object store"
        assert _size(services[name]["mem_limit"]) > int(flags["--memory"]) + store
    for name in ("head", "worker", "driver"):
        env = services[name]["environment"]
        assert env["RAY_AUTH_MODE"] == "token"
        assert env["RAY_USAGE_STATS_ENABLED"] == "0"
        assert re.fullmatch(r"\$\{RAY_AUTH_TOKEN:\?[^}]+\}", env["RAY_AUTH_TOKEN"]), "the token comes from the environment"
    assert services["driver"]["environment"]["RAY_HEAD"] == f"head:{port}"


def test_driver_runs_a_real_snnsweep_command_on_an_existing_sweep(compose):
    from typer.testing import CliRunner

    from snnsweep.cli import app

    driver = compose["services"]["driver"]
    assert driver["entrypoint"] == ["snnsweep-join"]
    command = driver["command"]
    port = _flags(compose["services"]["head"]["command"])["--port"]
    assert command[command.index("--address") + 1] == f"head:{port}"
    # parsing with --help rejects unknown commands and options without running anything
    res = CliRunner().invoke(app, [*command, "--help"])
    assert res.exit_code == 0, res.output
    from snnsweep.spec import find_spec

    spec_file = find_spec(command[1], command[0])  # where the installed CLI looks: inside the package
    assert spec_file.is_file() and spec_file.resolve().is_relative_to(ROOT / "snnsweep")
    preset = command[command.index("--preset") + 1]
    assert preset in tomllib.loads(spec_file.read_text())["presets"]


def test_mounted_paths_exist_and_match_the_default_storage(compose):
    volumes = compose["services"]["driver"]["volumes"]
    targets = {}
    for vol in volumes:
        host, target = vol.split(":")[:2]
        assert (DOCKER / host).resolve().is_dir(), f"{host} does not exist in the repository"
        targets[(DOCKER / host).resolve().relative_to(ROOT).as_posix()] = target
    assert targets == {"storage": f"{IMAGE_WORKDIR}/storage", "dashboards": f"{IMAGE_WORKDIR}/dashboards"}
    from snnsweep.results.engine import DEFAULT_DB

    assert DEFAULT_DB.startswith("storage/"), "the driver's default database must land in the mounted storage/"
    for name in ("head", "worker"):
        assert "volumes" not in compose["services"][name], "workers share no filesystem with the driver"
