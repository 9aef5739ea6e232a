"""Test PKI made at test time with the ``openssl`` command (no private key is ever committed).

``make_pki(directory)`` writes two certificate authorities and leaf certificates signed by
them (EC P-256, valid two days, SAN ``IP:127.0.0.1, DNS:localhost`` unless said otherwise),
private keys ``chmod 600``:

| name | signed by | common name | for |
|---|---|---|---|
| ``ca`` | itself | ``agile test CA`` | the fleet's CA |
| ``rogue_ca`` | itself | ``rogue CA`` | a CA nobody trusts |
| ``vehicle`` | ca | ``vehicle.agile.local`` | the vehicle's listener |
| ``misnamed`` | ca | ``elsewhere.agile.local`` | a vehicle certificate for another address (SAN ``DNS:elsewhere.agile.local`` only) |
| ``ground`` | ca | ``ground.agile.local`` | the operator's ground station |
| ``viewer`` | ca | ``viewer.agile.local`` | a second, restricted ground station |
| ``intruder`` | rogue_ca | ``ground.agile.local`` | the ground's name on a certificate of the wrong CA |
"""
from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

LOOPBACK_SAN = "IP:127.0.0.1,DNS:localhost"


@dataclass(frozen=True)
class Cert:
    cert: str
    key: str


@dataclass(frozen=True)
class Pki:
    ca: Cert
    rogue_ca: Cert
    vehicle: Cert
    misnamed: Cert
    ground: Cert
    viewer: Cert
    intruder: Cert


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def _new_key_args(directory: Path, name: str) -> list[str]:
    return ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(directory / f"{name}.key")]


def _ca(directory: Path, name: str, cn: str) -> Cert:
    _openssl("req", "-x509", "-new", *_new_key_args(directory, name), "-out", str(directory / f"{name}.pem"),
             "-days", "2", "-subj", f"/CN={cn}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return _finish(directory, name)


def _leaf(directory: Path, name: str, ca: Cert, cn: str, san: str = LOOPBACK_SAN) -> Cert:
    csr, ext = directory / f"{name}.csr", directory / f"{name}.ext"
    _openssl("req", "-new", *_new_key_args(directory, name), "-out", str(csr), "-subj", f"/CN={cn}")
    ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                   f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName={san}\n")
    _openssl("x509", "-req", "-in", str(csr), "-CA", ca.cert, "-CAkey", ca.key, "-CAcreateserial",
             "-out", str(directory / f"{name}.pem"), "-days", "2", "-extfile", str(ext))
    csr.unlink()
    ext.unlink()
    return _finish(directory, name)


def _finish(directory: Path, name: str) -> Cert:
    key = directory / f"{name}.key"
    key.chmod(0o600)
    return Cert(str(directory / f"{name}.pem"), str(key))


def make_pki(directory: Path) -> Pki:
    """The PKI above in ``directory`` (skips the test when ``openssl`` is not installed)."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make test certificates")
    directory.mkdir(parents=True, exist_ok=True)
    ca = _ca(directory, "ca", "agile test CA")
    rogue = _ca(directory, "rogue_ca", "rogue CA")
    return Pki(
        ca=ca, rogue_ca=rogue,
        vehicle=_leaf(directory, "vehicle", ca, "vehicle.agile.local"),
        misnamed=_leaf(directory, "misnamed", ca, "elsewhere.agile.local", "DNS:elsewhere.agile.local"),
        ground=_leaf(directory, "ground", ca, "ground.agile.local"),
        viewer=_leaf(directory, "viewer", ca, "viewer.agile.local"),
        intruder=_leaf(directory, "intruder", rogue, "ground.agile.local"),
    )
