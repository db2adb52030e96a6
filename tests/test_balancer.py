"""The balancer's config: retries only on pure routes, bounded, passive health per replica;
the rendered config passes ``nginx -t`` where nginx is installed. The behaviour under
faults is docker/faults.sh's to show (it needs a container engine)."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.conftest import REPO

DOCKER = REPO / "docker"


def locations(config: str) -> dict[str, str]:
    """Each ``location`` block of the HTTP server (port 80), by its pattern."""
    http = config[: config.index("listen 81 http2")]
    return {m.group(1).strip(): m.group(2) for m in re.finditer(r"location ([^{]+)\{([^}]*)\}", http)}


def render(tmp_path, upstream: str = "localhost:8000") -> str:
    env = {
        "PATH": "/usr/bin:/bin:/usr/sbin:/sbin",
        "LB_RENDER_ONLY": str(tmp_path),
        "LB_TEMPLATE": str(DOCKER / "nginx.conf.template"),
        "TRFP_UPSTREAM": upstream,
        "TRFP_GRPC_UPSTREAM": upstream.replace("8000", "8001"),
    }
    subprocess.run(["sh", str(DOCKER / "lb-entrypoint.sh")], env=env, check=True, timeout=30)
    return (tmp_path / "nginx.conf").read_text()


def test_only_pure_routes_are_retried_when_they_are_posts(tmp_path):
    config = render(tmp_path)
    blocks = locations(config)
    pure = ["= /act", "= /act/raw", "~ ^/v2/models/[^/]+/infer$"]
    for route in pure:
        assert "proxy_next_upstream error timeout non_idempotent;" in blocks[route], route
    assert "non_idempotent" not in blocks["/"] and "proxy_next_upstream error timeout;" in blocks["/"]
    grpc = config[config.index("listen 81 http2") :]
    assert "grpc_next_upstream error timeout non_idempotent;" in grpc
    # Bounded: tries and time, for HTTP and gRPC alike.
    bounds = ("proxy_next_upstream_tries 3;", "proxy_next_upstream_timeout 30s;", "grpc_next_upstream_tries 3;")
    for directive in (*bounds, "grpc_next_upstream_timeout 30s;"):
        assert directive in config, directive
    assert "__" not in config, "a placeholder was left in the rendered config"


def test_each_replica_address_gets_passive_health(tmp_path):
    render(tmp_path)
    upstreams = (tmp_path / "upstreams.conf").read_text()
    assert re.search(r"upstream policy_http \{[^}]*server 127\.0\.0\.1:8000 max_fails=1 fail_timeout=5s;", upstreams)
    assert re.search(r"upstream policy_grpc \{[^}]*server 127\.0\.0\.1:8001 max_fails=1 fail_timeout=5s;", upstreams)
    render(tmp_path, "no-such-replica.invalid:8000")  # nothing resolves: a valid config all the same
    assert "server 127.0.0.1:8000 down;" in (tmp_path / "upstreams.conf").read_text()


@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed here")
def test_the_rendered_config_passes_nginx_t(tmp_path):
    render(tmp_path)
    proc = subprocess.run(["nginx", "-t", "-c", str(tmp_path / "nginx.conf")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_compose_drains_and_is_never_killed_mid_drain():
    compose = (DOCKER / "compose.yaml").read_text()
    assert "TRFP_DRAIN_DELAY_S: ${TRFP_DRAIN_DELAY_S:-2}" in compose
    assert "TRFP_DRAIN_TIMEOUT_S: ${TRFP_DRAIN_TIMEOUT_S:-10}" in compose
    grace = int(re.search(r"stop_grace_period: (\d+)s", compose).group(1))
    assert grace > 2 + 10
    assert "stop_signal: SIGQUIT" in compose  # nginx's graceful stop
