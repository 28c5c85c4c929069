"""A real server on 127.0.0.1 (an ephemeral port) over the checked-in tiny checkpoint."""

from pathlib import Path

import pytest

CKPT = Path(__file__).resolve().parents[1] / "models" / "fixtures" / "ckpt_tiny_navcmp_v1"


@pytest.fixture(scope="module")
def service():
    from navcmpo.serve import load_service

    return load_service(CKPT)


@pytest.fixture(scope="module")
def server(service):
    from navcmpo.serve.app import BackgroundServer, create_app

    with BackgroundServer(create_app(service), "127.0.0.1", 0) as srv:
        yield srv
