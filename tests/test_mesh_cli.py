"""`hunt router --connect` and `hunt credentials --router` without a network (issue 16): the
usage errors, the certificates, the ACL's router role. In-process and cheap; the real mesh runs
in tests/test_mesh.py (network namespaces, `-m integration`)."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess

import pytest

from agent.transport import ENV_KEYS
from tools import cli
from tools.acl import ALL_MESSAGES, ROUTER_CERT_CN, access_control, credential_users, write_credentials_dir
from tools.router import router_settings


@pytest.fixture(autouse=True)
def own_environment():
    """cli.main runs in this process and `--user/--password-file` go into os.environ (as they
    do in a real `hunt` process): undo that after each test, or every later test of this
    pytest worker would open its sessions with these credentials."""
    saved = {k: os.environ[k] for k in ENV_KEYS if k in os.environ}
    for k in saved:
        del os.environ[k]
    try:
        yield
    finally:
        for k in ENV_KEYS:
            os.environ.pop(k, None)
        os.environ.update(saved)


def error_of(capsys, *argv: str) -> str:
    assert cli.main(list(argv)) == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hunt: error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl command")
    d = tmp_path_factory.mktemp("c") / "creds"
    assert cli.main(["credentials", str(d), "--robots", "2", "--router", "a=192.0.2.1",
                     "--router", "b=192.0.2.2,host-b"]) == 0
    return d


def test_a_plain_tcp_link_to_another_host_needs_insecure(capsys):
    line = error_of(capsys, "router", "--connect", "tcp/192.0.2.1:7447")
    assert "in clear" in line and "--insecure" in line and "tls/" in line
    line = error_of(capsys, "router", "--connect", "tcp/router-a.example:7447")  # a name: another host
    assert "--insecure" in line


@pytest.mark.parametrize("command", [["agent"], ["world", "hunt"], ["record", "out.mcap"]])
def test_a_client_link_to_another_hosts_address_needs_insecure(capsys, command):
    """World, agent and recorder talk to their own host's router: tcp/ to an address this host
    does not have (TEST-NET-1) is refused before any session opens; loopback and names pass."""
    err = error_of(capsys, *command, "--connect", "tcp/192.0.2.9:7447")
    assert "--connect tcp/192.0.2.9:7447: 192.0.2.9 is not an address of this host" in err and "--insecure" in err
    assert cli._local_address("127.0.0.1") and cli._local_address("::1") and not cli._local_address("192.0.2.9")
    assert not cli._local_address("router")  # a name: _check_client_link lets it through (compose)


def test_tls_endpoints_need_the_three_tls_files(capsys, creds):
    assert "--tls-ca" in error_of(capsys, "router", "--listen", "tls/127.0.0.1:7448")
    assert "go together" in error_of(capsys, "router", "--tls-ca", str(creds / "tls" / "ca.pem"))
    assert "cannot read the TLS file" in error_of(
        capsys, "router", "--tls-ca", str(creds / "tls" / "none.pem"), "--tls-cert", str(creds / "tls" / "a.pem"),
        "--tls-key", str(creds / "tls" / "a.key"))
    assert "tcp/HOST:PORT or tls/HOST:PORT" in error_of(capsys, "router", "--connect", "udp/127.0.0.1:7447")


def test_a_mesh_with_access_control_needs_tls_and_the_router_user(capsys, creds):
    tls = ["--tls-ca", str(creds / "tls" / "ca.pem"), "--tls-cert", str(creds / "tls" / "b.pem"),
           "--tls-key", str(creds / "tls" / "b.key")]
    line = error_of(capsys, "router", "--dictionary", str(creds / "users"), "--connect", "tcp/127.0.0.1:7448")
    assert "usrpwd authenticates the connecting side only" in line and "tls/" in line
    line = error_of(capsys, "router", "--dictionary", str(creds / "users"), "--connect", "tls/192.0.2.1:7448", *tls)
    assert "--user router --password-file" in line
    line = error_of(capsys, "router", "--dictionary", str(creds / "users"), "--connect", "tls/192.0.2.1:7448",
                    *tls, "--user", "world", "--password-file", str(creds / "world"))
    assert "got user 'world'" in line
    assert "--user and --password-file are for --connect" in error_of(capsys, "router", "--user", "router")


def test_credentials_make_a_ca_and_one_certificate_per_router(creds):
    files = sorted(p.name for p in (creds / "tls").iterdir())
    assert files == ["a.key", "a.pem", "b.key", "b.pem", "ca.pem"]  # no CA key: it is deleted
    assert stat.S_IMODE((creds / "tls").stat().st_mode) == 0o700
    for name in ("a.key", "b.key"):
        assert stat.S_IMODE((creds / "tls" / name).stat().st_mode) == 0o600
    assert (creds / "router").read_text().strip()
    text = subprocess.run(["openssl", "x509", "-in", str(creds / "tls" / "b.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert f"CN = {ROUTER_CERT_CN}" in text and "IP Address:192.0.2.2, DNS:host-b" in text
    assert "TLS Web Server Authentication, TLS Web Client Authentication" in text
    ok = subprocess.run(["openssl", "verify", "-CAfile", str(creds / "tls" / "ca.pem"), str(creds / "tls" / "a.pem")],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr


@pytest.mark.parametrize(("spec", "needle"), [("a", "NAME=HOST"), ("A=1.2.3.4", "NAME=HOST"), ("a=", "no HOST"),
                                              ("a=bad_host", "neither an IP")])
def test_bad_router_specs_are_usage_errors(capsys, tmp_path, spec, needle):
    assert needle in error_of(capsys, "credentials", str(tmp_path / "c"), "--router", spec)
    assert not (tmp_path / "c").exists()


def test_the_router_role_may_carry_every_message_of_its_run_only():
    acl = access_control(credential_users(1), "demo")
    (rule,) = [r for r in acl["rules"] if r["id"] == "router-all"]
    assert rule["key_exprs"] == ["hunt/demo/**"] and set(rule["messages"]) == set(ALL_MESSAGES)
    assert set(rule["flows"]) == {"ingress", "egress"}
    (pol,) = [p for p in acl["policies"] if p["id"] == "router"]
    assert pol["rules"] == ["router-all"] and pol["subjects"] == ["router", "router-tls"]
    (tls,) = [s for s in acl["subjects"] if s["id"] == "router-tls"]
    assert tls == {"id": "router-tls", "cert_common_names": [ROUTER_CERT_CN]}
    # no other user gets the router's rule; the certificate subject is only there with the user
    assert all(p["rules"] != ["router-all"] for p in acl["policies"] if p["id"] != "router")
    assert "router-tls" not in {s["id"] for s in access_control(["world"], "demo")["subjects"]}


def test_router_settings_are_one_dict_of_zenoh_keys(tmp_path):
    paths = write_credentials_dir(tmp_path / "c", credential_users(1))

    class A:
        dictionary, run, connect = str(paths["users"]), "demo", ["tls/192.0.2.1:7448"]
        tls_ca, tls_cert, tls_key = "ca.pem", "a.pem", "a.key"

    s = router_settings(A)
    assert {"access_control", "transport/auth/usrpwd/dictionary_file", "transport/link/tls/enable_mtls",
            "connect/retry", "connect/timeout_ms"} <= set(s)
    assert s["transport/link/tls/enable_mtls"] == "true" and s["transport/link/tls/verify_name_on_connect"] == "true"
