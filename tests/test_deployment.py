"""The compose file and Dockerfiles (no Docker engine here: checked as files)."""

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _stages(dockerfile: Path) -> dict[str, str]:
    """Stage name -> the text of that stage, for a multi-stage Dockerfile."""
    stages: dict[str, str] = {}
    name = None
    for line in dockerfile.read_text().splitlines():
        match = re.match(r"FROM\s+\S+\s+AS\s+(\S+)", line, re.IGNORECASE)
        if match:
            name = match.group(1)
            stages[name] = ""
        if name is not None:
            stages[name] += line + "\n"
    return stages


def test_every_compose_service_builds_a_dockerfile_stage_with_a_healthcheck_and_its_server():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert {"simulator", "policy", "mpm", "mcm", "orchestrator"} <= set(compose["services"])
    for name, service in compose["services"].items():
        build = service["build"]
        dockerfile = ROOT / build["context"] / build.get("dockerfile", "Dockerfile")
        stages = _stages(dockerfile)
        stage = stages[build["target"]]
        assert "FROM base AS" in stage, name  # the project is installed once, in `base`
        assert "HEALTHCHECK" in stage and f"phoenix serve {name}" in stage, name
        assert "/healthz" in " ".join(service["healthcheck"]["test"])
        port = service["ports"][0].split(":")[-1]
        assert f"--port {port}" in stage, name
    assert "COPY orchestrator" in stages["base"] and "pip install" in stages["base"]


def test_the_orchestrator_waits_for_the_four_healthy_servers_and_keeps_its_runs():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    orchestrator = compose["services"]["orchestrator"]
    assert orchestrator["depends_on"] == {n: {"condition": "service_healthy"} for n in ("simulator", "policy", "mpm", "mcm")}
    environment = orchestrator["environment"]
    for name in ("simulator", "policy", "mpm", "mcm"):
        port = compose["services"][name]["ports"][0].split(":")[-1]
        assert environment[f"PHOENIX_{name.upper()}_URL"] == f"http://{name}:{port}"  # compose's network names
    run_dir = _stages(ROOT / "Dockerfile")["orchestrator"].split("PHOENIX_ORCHESTRATOR_RUN_DIR=")[1].split()[0]
    assert any(v.split(":")[1] == run_dir for v in orchestrator["volumes"])  # the log outlives the container


def test_ci_runs_the_readme_test_command():
    assert "make test" in (ROOT / ".ci/run").read_text()
    readme = (ROOT / "README.md").read_text().splitlines()
    head = "\n".join(readme[:6])
    assert "make demo" in head and "make test" in head


def test_every_container_binds_with_a_token_or_says_insecure():
    stages = _stages(ROOT / "Dockerfile")
    for name in ("simulator", "policy", "mpm", "mcm", "orchestrator"):
        cmd = next(line for line in stages[name].splitlines() if line.startswith("CMD"))
        assert cmd.count("--host 0.0.0.0") == cmd.count("--auth-token-env") == cmd.count("--insecure") >= 1, name
