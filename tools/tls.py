"""TLS between routers of a mesh: a private CA for the run and one certificate per router.

`hunt credentials DIR --router NAME=HOST[,HOST...]` calls `make_router_certificates`, which runs
the openssl command-line tool (present on Debian and in most images; no Python dependency):

    DIR/tls/ca.pem        the run's CA certificate (every router trusts this one CA only)
    DIR/tls/NAME.pem      router NAME's certificate: CN hunt-router, SANs = its HOSTs
    DIR/tls/NAME.key      its private key (mode 0600, like the passwords)

The CA's private key lives in a temporary directory while the certificates are signed and is
deleted afterwards: nobody can add a router to the run later (make new credentials instead).
Routers use the same certificate to listen and to connect, with mutual TLS: a router that
cannot show a certificate of the run's CA is refused by the TLS handshake, before usrpwd.
The names in a certificate are the addresses the other routers connect to (`tls/HOST:PORT`):
the connecting router checks them (zenoh's `verify_name_on_connect`).
"""

from __future__ import annotations

import ipaddress
import re
import secrets
import shutil
import subprocess
import tempfile
from pathlib import Path

from tools.acl import ROUTER_CERT_CN, AclError, _write_private

CERT_DAYS = 30  # validity of the CA and router certificates
_NAME = re.compile(r"[a-z0-9](?:[a-z0-9-]{0,30}[a-z0-9])?")
_HOST = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")
_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def parse_router_spec(spec: str) -> tuple[str, list[str]]:
    """'a=192.0.2.1,host-a' -> ('a', ['192.0.2.1', 'host-a']); raises AclError naming the problem."""
    name, sep, hosts = spec.partition("=")
    if not sep or not _NAME.fullmatch(name):
        raise AclError(f"--router {spec!r}: expected NAME=HOST[,HOST...] with NAME of a-z, 0-9 and '-'")
    out = [h.strip() for h in hosts.split(",") if h.strip()]
    if not out:
        raise AclError(f"--router {spec!r}: no HOST (the address other routers connect to)")
    for h in out:
        if not (_is_ip(h) or _HOST.fullmatch(h)):
            raise AclError(f"--router {spec!r}: {h!r} is neither an IP address nor a host name")
    return name, out


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def _openssl(args: list[str], cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise AclError("making TLS certificates needs the openssl command (apt-get install openssl)")
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise AclError(f"openssl {args[0]} failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")


def make_router_certificates(directory: str | Path, routers: dict[str, list[str]], file_mode: int = 0o600) -> dict[str, Path]:
    """DIR/tls (0700) with ca.pem and NAME.pem / NAME.key per router (see the module text).
    Returns {'ca': path, 'NAME.pem': path, 'NAME.key': path, ...}."""
    out_dir = Path(directory) / "tls"
    out_dir.mkdir(mode=0o700)
    out_dir.chmod(0o700)
    paths = {}
    with tempfile.TemporaryDirectory(prefix="hunt-ca-") as tmp:
        t = Path(tmp)
        _openssl(["req", "-x509", *_EC, "-keyout", "ca.key", "-out", "ca.pem", "-days", str(CERT_DAYS),
                  "-subj", f"/CN=hunt run CA {secrets.token_hex(4)}",
                  "-addext", "basicConstraints=critical,CA:TRUE",
                  "-addext", "keyUsage=critical,keyCertSign,cRLSign"], t)
        paths["ca"] = out_dir / "ca.pem"
        _write_private(paths["ca"], (t / "ca.pem").read_text(), 0o644)
        for name, hosts in routers.items():
            san = ",".join(f"IP:{h}" if _is_ip(h) else f"DNS:{h}" for h in hosts)
            (t / f"{name}.ext").write_text(
                "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={san}\n")
            _openssl(["req", "-new", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                      "-subj", f"/CN={ROUTER_CERT_CN}/O=hunt router {name}"], t)
            _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                      "-set_serial", f"0x{secrets.token_hex(16)}", "-days", str(CERT_DAYS),
                      "-extfile", f"{name}.ext", "-out", f"{name}.pem"], t)
            paths[f"{name}.pem"] = out_dir / f"{name}.pem"
            paths[f"{name}.key"] = out_dir / f"{name}.key"
            _write_private(paths[f"{name}.pem"], (t / f"{name}.pem").read_text(), 0o644)
            _write_private(paths[f"{name}.key"], (t / f"{name}.key").read_text(), file_mode)
    return paths


def tls_settings(ca: str, cert: str, key: str) -> dict[str, str]:
    """A router's zenoh settings for tls/ links: listen and connect with its certificate, trust
    the run's CA only, require the other side's certificate (mutual TLS), check the names."""
    import json

    return {
        "transport/link/tls/root_ca_certificate": json.dumps(str(ca)),
        "transport/link/tls/listen_certificate": json.dumps(str(cert)),
        "transport/link/tls/listen_private_key": json.dumps(str(key)),
        "transport/link/tls/connect_certificate": json.dumps(str(cert)),
        "transport/link/tls/connect_private_key": json.dumps(str(key)),
        "transport/link/tls/enable_mtls": "true",
        "transport/link/tls/verify_name_on_connect": "true",
    }
