"""The secured broker configuration: TLS, user/password and access control, with
certificates made on the fly. Wrong credentials are refused; a role publishing on a key
that is not its own (an evolver commanding the robot) is never delivered."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from mdb import keys
from mdb.bus import BROKER_CONFIG, BusError, BusOptions, open_session
from tests.helpers.bus import REPO, child_env, free_port

pytestmark = pytest.mark.integration

ROLES = ["gateway", "behavior", "memory", "evolver", "dms", "observer"]


def make_certificates(d: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make test certificates")
    run = lambda *a: subprocess.run(a, cwd=d, check=True, capture_output=True)  # noqa: E731
    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=mdb-test-ca")
    run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router-key.pem", "-out", "router.csr",
        "-subj", "/CN=localhost")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("openssl", "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
        "-out", "router.pem", "-days", "2", "-extfile", "san.ext")


@pytest.fixture
def secure_router(tmp_path):
    make_certificates(tmp_path)
    (tmp_path / "users.txt").write_text("".join(f"{r}:{r}-secret\n" for r in ROLES))
    port = free_port()
    text = (BROKER_CONFIG / "router-secure.json5").read_text()
    text = text.replace("broker_config/secure/", f"{tmp_path}/").replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{port}")
    (tmp_path / "router.json5").write_text(text)
    client = (BROKER_CONFIG / "client-secure.json5").read_text()
    client = client.replace("broker_config/secure/", f"{tmp_path}/").replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{port}")
    (tmp_path / "client.json5").write_text(client)
    proc = subprocess.Popen([sys.executable, "-m", "mdb", "router", "--zenoh-config", str(tmp_path / "router.json5")],
                            cwd=REPO, env=child_env(), stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:
        if "listening on" in line:
            break
    threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
    yield tmp_path
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        # After a refused login the secured router may not stop on SIGTERM (seen under load):
        # the test is about access, not shutdown, so it is killed.
        proc.kill()
        proc.wait(10)


def session_as(d: Path, user: str, password: str | None = None):
    cfg = d / f"client-{user}.json5"
    text = (d / "client.json5").read_text()
    text = re.sub(r'user: "[^"]*", password: "[^"]*"',
                  f'user: {json.dumps(user)}, password: {json.dumps(password or user + "-secret")}', text)
    cfg.write_text(text)
    return open_session(BusOptions(zenoh_config=cfg))


def test_wrong_credentials_are_refused(secure_router):
    with pytest.raises(BusError, match="cannot open the bus"):
        with session_as(secure_router, "evolver", "guess"):
            pass
    with session_as(secure_router, "observer") as s:  # the right ones get in
        assert s.info.routers_zid()


def test_a_role_cannot_publish_another_roles_keys(secure_router):
    received: dict[str, list] = {"command": [], "best": []}
    got_best = threading.Event()

    def on(kind):
        def cb(sample):
            received[kind].append(sample.payload.to_bytes())
            if kind == "best":
                got_best.set()
        return cb

    with session_as(secure_router, "gateway") as gateway, session_as(secure_router, "evolver") as evolver, \
            session_as(secure_router, "behavior") as behavior:
        subs = [gateway.declare_subscriber(keys.command("aibo"), on("command")),
                gateway.declare_subscriber(keys.model_best("aibo", "w", "x"), on("best"))]
        bad = evolver.declare_publisher(keys.command("aibo"), congestion_control=zenoh.CongestionControl.BLOCK)
        own = evolver.declare_publisher(keys.model_best("aibo", "w", "x"), congestion_control=zenoh.CongestionControl.BLOCK)
        good_command = behavior.declare_publisher(keys.command("aibo"), congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(200):  # until the subscriptions are in place (a positive control)
            bad.put(b"evolver commanding")
            own.put(b"a model")
            if got_best.wait(0.05):
                break
        assert received["best"], "the evolver's own key is delivered"
        bad.put(b"evolver commanding")
        good_command.put(b"behaviour commanding")
        own.put(b"last")  # publications are ordered: once this arrives, the others had their chance
        n = len(received["best"])
        for _ in range(100):
            if len(received["best"]) > n and received["command"]:
                break
            got_best.clear()
            got_best.wait(0.05)
        assert received["command"] and all(p == b"behaviour commanding" for p in received["command"])
        for s in subs:
            s.undeclare()


def test_a_role_cannot_announce_another_service_or_answer_its_queries(secure_router):
    joined: list[str] = []
    seen = threading.Event()

    def on_token(sample):
        joined.append(str(sample.key_expr))
        seen.set()

    with session_as(secure_router, "observer") as observer, session_as(secure_router, "evolver") as evolver, \
            session_as(secure_router, "memory") as memory:
        # history=True: the subscriber's interest and the tokens race to the router; with
        # history the subscriber is told of tokens the router already holds, so the positive
        # control arrives whichever comes first (without it, CI once missed the token).
        watch = observer.liveliness().declare_subscriber(keys.alive("aibo", "*", "*"), on_token, history=True)
        fake = evolver.liveliness().declare_token(keys.alive("aibo", "robot_gateway", "fake"))
        fake_stm = evolver.declare_queryable(keys.stm("aibo", "w"), lambda q: q.reply(keys.stm("aibo", "w"), b"forged"))
        own = evolver.liveliness().declare_token(keys.alive("aibo", "evolver", "e1"))   # a positive control
        assert seen.wait(30), "the evolver's own liveliness token never reached the observer"
        assert set(joined) == {keys.alive("aibo", "evolver", "e1")}
        # No forged snapshot reaches the querier; the memory's own answer does.
        assert [r.ok for r in observer.get(keys.stm("aibo", "w"), timeout=2) if r.ok is not None] == []
        real = memory.declare_queryable(keys.stm("aibo", "w"), lambda q: q.reply(keys.stm("aibo", "w"), b"real"))
        answers: list[bytes] = []
        for _ in range(100):   # until the memory's queryable is known at the router
            answers = [r.ok.payload.to_bytes() for r in observer.get(keys.stm("aibo", "w"), timeout=2)
                       if r.ok is not None]
            if answers:
                break
        assert answers == [b"real"]
        for h in (watch, fake, fake_stm, own, real):
            h.undeclare()
        assert keys.alive("aibo", "robot_gateway", "fake") not in joined
