"""The compose file and Dockerfiles (no Docker engine here: checked as files)."""

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_every_compose_service_builds_from_a_dockerfile_and_has_a_healthcheck():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert "simulator" in compose["services"]
    for name, service in compose["services"].items():
        dockerfile = ROOT / service["build"]["context"] / service["build"]["dockerfile"]
        assert dockerfile.is_file(), name
        assert "/healthz" in " ".join(service["healthcheck"]["test"])
        text = dockerfile.read_text()
        assert "HEALTHCHECK" in text and "phoenix serve" in text


def test_ci_runs_the_readme_test_command():
    assert "make test" in (ROOT / ".ci/run").read_text()
    readme = (ROOT / "README.md").read_text().splitlines()
    head = "\n".join(readme[:6])
    assert "make demo" in head and "make test" in head
