"""The compose deployment's Zenoh security, for real: certificates from
``docker/make-certs.sh``, the router configuration ``docker/zenoh-router.json5`` (mutual TLS,
access control by certificate name) loaded into a Zenoh router session on loopback (the
same engine ``zenohd`` runs), and our ``Bus`` sessions configured as the compose services
configure theirs (``--zenoh-set`` TLS keys).

What must hold: the vehicle's telemetry reaches the ground; the ground cannot publish a
model onto the vehicle's keys; a session without a certificate of the CA, or over plain
TCP, does not get in.
"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import free_port, wait_until

from dfav_fc.adapters.zenoh_bus import Bus, BusConfig, BusError
from dfav_fc.schema import ModelUpdate, StateMsg

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run([str(REPO / "docker" / "make-certs.sh"), str(out), "dfav1"], check=True,
                   capture_output=True, timeout=120)
    return out


def _router(certs: Path, port: int):
    conf = zenoh.Config.from_file(str(REPO / "docker" / "zenoh-router.json5"))
    for k, v in (("listen/endpoints", f'["tls/127.0.0.1:{port}"]'),
                 ("transport/link/tls/root_ca_certificate", f'"{certs / "ca.pem"}"'),
                 ("transport/link/tls/listen_certificate", f'"{certs / "zenoh.pem"}"'),
                 ("transport/link/tls/listen_private_key", f'"{certs / "zenoh.key"}"')):
        conf.insert_json5(k, v)
    return zenoh.open(conf)


def _client(certs: Path, port: int, name: str | None, vehicle_id: str,
            scheme: str = "tls") -> Bus:
    tls = [("transport/link/tls/root_ca_certificate", f'"{certs / "ca.pem"}"')]
    if name is not None:
        tls += [("transport/link/tls/connect_certificate", f'"{certs / (name + ".pem")}"'),
                ("transport/link/tls/connect_private_key", f'"{certs / (name + ".key")}"'),
                ("transport/link/tls/enable_mtls", "true")]
    return Bus(BusConfig(mode="client", listen=(), connect=(f"{scheme}/localhost:{port}",),
                         overrides=tuple(tls), connect_retry_max_ms=200), vehicle_id)


def _state(t_us: int) -> StateMsg:
    return StateMsg(t_us, "dfav1", (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0))


def test_tls_and_access_control_of_the_compose_router(certs):
    port = free_port()
    router = _router(certs, port)
    try:
        vehicle = _client(certs, port, "dfav1", "dfav1")
        ground = _client(certs, port, "gcs", "dfav1")
        try:
            states, models = [], []
            ground.subscribe("state", lambda m: states.append(m.t_us), "dfav1")
            vehicle.subscribe("model", models.append, "dfav1")
            time.sleep(0.5)        # declarations travel through the router
            for i in range(20):
                assert vehicle.publish("state", _state(i))
            assert wait_until(lambda: len(states) == 20, 10.0), states

            # The ground's certificate may not write the vehicle's keys: nothing arrives.
            coef = np.zeros((1, 6))
            forged = ModelUpdate.create(1, "dfav1", 99, None, ("1",), ("ax", "ay", "az",
                                        "p_dot", "q_dot", "r_dot"), coef)
            assert ground.publish("model", forged)          # sent; the router drops it
            own = threading.Event()
            vehicle.subscribe("state", lambda m: own.set(), "dfav1")
            time.sleep(0.3)
            assert vehicle.publish("state", _state(99))     # a later message on the link
            assert wait_until(own.is_set, 10.0)
            time.sleep(0.5)
            assert models == []
        finally:
            ground.close()
            vehicle.close()

        # No client certificate (mutual TLS) / plain TCP: the session cannot connect.
        for name, scheme in ((None, "tls"), ("dfav1", "tcp")):
            with pytest.raises(BusError):
                _client(certs, port, name, "dfav1", scheme)
    finally:
        router.close()
